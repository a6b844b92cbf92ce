"""gapl.envs.fast_sim: the fast envs run the stock simulation bit for bit; the version guard refuses a mismatch."""

import copy
import math
import pickle

import numpy as np
import pytest

from gapl.config import ConfigError
from gapl.effects.rollouts import RolloutConfig, clone_env, simulate_effects
from gapl.envs import fast_sim, make_gym_env

SCENARIOS = ("highway", "merge", "roundabout", "intersection")
STEPS = {"highway": 200, "merge": 200, "roundabout": 150, "intersection": 100}  # a few CPU seconds each


def _state(core):
    """Every vehicle's kinematic state and lane, ego first."""
    vs = core.road.vehicles
    return (
        np.array([v.position for v in vs]), np.array([v.heading for v in vs], dtype=np.float64),
        np.array([v.speed for v in vs], dtype=np.float64), [v.lane_index for v in vs],
        [bool(v.crashed) for v in vs], core.vehicle.position.copy(),
    )


def _assert_same_state(a, b, where):
    for x, y in zip(_state(a), _state(b), strict=True):
        if isinstance(x, np.ndarray):
            assert x.shape == y.shape and np.array_equal(x, y), where
        else:
            assert x == y, where


def _side_by_side(scenario, steps, seed=0, **knobs):
    """Step a stock and a fast env with the same seeds and seeded random actions; compare everything."""
    stock, fast = (make_gym_env(scenario, fast_sim=f, **knobs) for f in (False, True))
    assert type(stock.unwrapped).__module__.startswith("highway_env")
    assert isinstance(fast.unwrapped, fast_sim._FastEnv)
    episode = seed
    (o0, i0), (o1, i1) = stock.reset(seed=episode), fast.reset(seed=episode)
    assert np.array_equal(o0, o1)
    actions = np.random.default_rng(seed).integers(5, size=steps)
    episodes = 1
    for t, a in enumerate(actions):
        o0, r0, te0, tr0, i0 = stock.step(int(a))
        o1, r1, te1, tr1, i1 = fast.step(int(a))
        where = f"{scenario} {knobs} step {t}"
        assert o0.dtype == o1.dtype and np.array_equal(o0, o1), where
        assert r0 == r1 and te0 == te1 and tr0 == tr1, where
        for key in i0:
            assert np.array_equal(i0[key], i1[key]), (where, key)
        _assert_same_state(stock.unwrapped, fast.unwrapped, where)
        assert fast.unwrapped.road._gapl_occupancy is None  # the cache lives inside act() only
        if te0 or tr0:
            episode += 1
            episodes += 1
            (o0, _), (o1, _) = stock.reset(seed=episode), fast.reset(seed=episode)
            assert np.array_equal(o0, o1)
    return stock, fast, episodes


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_fast_env_is_bit_identical(scenario):
    stock, fast, episodes = _side_by_side(scenario, STEPS[scenario])
    assert episodes >= 2  # random actions crash: resets are covered too
    core = fast.unwrapped
    assert type(core.road).__name__ in ("FastRoad", "FastRegulatedRoad")
    assert type(core.road.network) is fast_sim.FastRoadNetwork
    assert type(core.observation_type) is fast_sim.FastKinematicObservation
    assert any(isinstance(v, fast_sim._FastIDMMixin) for v in core.road.vehicles)
    assert not any(isinstance(v, fast_sim._FastIDMMixin) for v in stock.unwrapped.road.vehicles)


@pytest.mark.parametrize("knobs", [{"lanes_count": 2}, {"lanes_count": 4}, {"vehicles_density": 2.0},
                                   {"vehicles_density": 3.0}])
def test_highway_variants_are_bit_identical(knobs):
    _side_by_side("highway", 60, seed=1, **knobs)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_rollout_clones_are_bit_identical(scenario):
    """Stochastic clones (deepcopy + reseed + perturbation) of the two envs simulate the same futures."""
    stock, fast = (make_gym_env(scenario, fast_sim=f) for f in (False, True))
    stock.reset(seed=5)
    fast.reset(seed=5)
    cfg = RolloutConfig(horizon=4)
    for state in range(3):
        m0, s0 = simulate_effects(stock, None, cfg, seed=state)
        m1, s1 = simulate_effects(fast, None, cfg, seed=state)
        assert np.array_equal(m0, m1) and np.array_equal(s0, s1), (scenario, state)
        c0, c1 = clone_env(stock.unwrapped, seed=state), clone_env(fast.unwrapped, seed=state)
        assert type(c1.road) is type(fast.unwrapped.road) and c1.road._gapl_occupancy is None
        for a in (3, 1, 0, 4):
            out0, out1 = c0.step(a), c1.step(a)
            assert out0[1:4] == out1[1:4]
            _assert_same_state(c0, c1, (scenario, state, a))
        _, _, te0, tr0, _ = stock.step(1)
        _, _, te1, tr1, _ = fast.step(1)
        assert (te0, tr0) == (te1, tr1)
        if te0 or tr0:
            stock.reset(seed=6 + state)
            fast.reset(seed=6 + state)


def test_fast_env_pickles_and_deepcopies():
    env = make_gym_env("intersection")
    env.reset(seed=0)
    for copied in (copy.deepcopy(env.unwrapped), pickle.loads(pickle.dumps(env.unwrapped))):
        assert type(copied.road) is fast_sim.FastRegulatedRoad
        assert copied.road._gapl_occupancy is None and copied.road._gapl_predictions is None
        a, b = copy.deepcopy(env.unwrapped), copied
        for _ in range(3):
            assert np.array_equal(a.step(1)[0], b.step(1)[0])


def test_scalar_clip_matches_numpy():
    values = [-0.0, 0.0, 1.0, -1.0, 0.5, -2.0, 2.0, math.nan, math.inf, -math.inf, 1e-300, np.pi / 3]
    values += list(np.random.default_rng(0).uniform(-3, 3, 50))
    bounds = [(0, 1), (-1, 1), (-0.0, 1), (0.0, -0.0), (1, 0), (-np.pi / 4, np.pi / 4), (0, 0), (-6.0, 6.0),
              (0, 30), (math.nan, 1)]
    for x in values:
        for lo, hi in bounds:
            for xx in (float(x), np.float64(x)):
                want, got = np.clip(xx, lo, hi), fast_sim.scalar_clip(xx, lo, hi)
                assert type(got) is type(want), (x, lo, hi)
                assert (math.isnan(want) and math.isnan(got)) or (
                    want == got and math.copysign(1, want) == math.copysign(1, got)), (x, lo, hi)
    arr = np.array([-2.0, 0.5, 2.0])  # not a scalar: numpy's own clip
    assert np.array_equal(fast_sim.scalar_clip(arr, -1, 1), np.clip(arr, -1, 1))
    assert type(fast_sim.scalar_clip(3, 0, 2)) is type(np.clip(3, 0, 2))  # ints: numpy's clip


def test_version_guard_refuses_a_mismatch(monkeypatch):
    fast_sim.check_version()  # the installed highway-env is the checked one
    with pytest.raises(fast_sim.FastSimUnavailable, match=r"highway-env 9\.9\.9 is installed.*fast_sim=False"):
        fast_sim.check_version(installed="9.9.9")
    changed = dict(fast_sim.source_hashes(), **{"Road.neighbour_vehicles": "0" * 16})
    with pytest.raises(fast_sim.FastSimUnavailable, match=r"differs .*Road\.neighbour_vehicles"):
        fast_sim.check_version(hashes=changed)
    # make_gym_env refuses too (a ConfigError, which recipes print as `error: ...`); stock still builds
    monkeypatch.setattr(fast_sim, "CHECKED_VERSION", "0.0.1")
    monkeypatch.setattr(fast_sim, "_checked", False)
    with pytest.raises(ConfigError, match="checked against highway-env 0.0.1"):
        make_gym_env("highway")
    make_gym_env("highway", fast_sim=False).reset(seed=0)


def test_fast_sim_knob_is_validated():
    with pytest.raises(ConfigError, match="fast_sim='yes' must be a boolean"):
        make_gym_env("merge", fast_sim="yes")
    stock = make_gym_env("merge", fast_sim=False)
    assert not isinstance(stock.unwrapped, fast_sim._FastEnv)
    assert stock.unwrapped.config["other_vehicles_type"] == "highway_env.vehicle.behavior.IDMVehicle"
