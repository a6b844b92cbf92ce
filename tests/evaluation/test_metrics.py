"""Metrics on hand-made trajectories with known answers; properties of the target trajectory."""

import math

import numpy as np
import pytest

from gapl.envs import SCENARIOS, make_gym_env, scenario_config
from gapl.evaluation.metrics import (
    EpisodeTracker,
    ade,
    collision_rate,
    energy_comfort,
    fde,
    reference_speed,
    route_reference,
    summarize,
)


def line(n, dx=1.0, y=0.0):
    return np.stack([np.arange(n) * dx, np.full(n, y)], axis=1)


def test_constant_offset_gives_ade_equal_fde_equal_offset():
    traj = line(6, dx=2.5)
    target = traj + np.array([3.0, 4.0])
    assert ade(traj, target) == pytest.approx(5.0)
    assert fde(traj, target) == pytest.approx(5.0)


def test_growing_offset_known_mean_and_final():
    target = line(4, dx=10.0)
    traj = target + np.array([[0, 1.0], [0, 2.0], [0, 3.0], [0, 6.0]])  # lateral drift 1, 2, 3, 6 m
    assert ade(traj, target) == pytest.approx(3.0)
    assert fde(traj, target) == pytest.approx(6.0)
    assert ade(target, target) == 0.0 and fde(target, target) == 0.0


def test_longitudinal_lag_counts_like_a_lateral_offset():
    target = line(5, dx=25.0)  # 25 m/s for 1 s steps
    traj = line(5, dx=20.0)  # 20 m/s: 5 m more behind every step
    assert ade(traj, target) == pytest.approx(np.mean([0, 5, 10, 15, 20]))
    assert fde(traj, target) == pytest.approx(20.0)


def test_bad_shapes_raise_and_empty_is_nan():
    with pytest.raises(ValueError, match="same shape"):
        ade(line(3), line(4))
    with pytest.raises(ValueError, match=r"\[T, 2\]"):
        fde(np.zeros((3, 3)), np.zeros((3, 3)))
    assert math.isnan(ade(np.zeros((0, 2)), np.zeros((0, 2))))


def test_collision_rate():
    assert collision_rate([True, False, False, True]) == 0.5
    assert collision_rate([False] * 3) == 0.0
    assert math.isnan(collision_rate([]))


def test_energy_and_comfort_known_answers():
    # g_e = acc^2 + steer^2; g_c = (acc_t - acc_{t-1})^2 with acc_{-1} = 0.5
    e, c = energy_comfort([1.0, 2.0, 2.0], [0.0, 0.0, 0.5], [False] * 3, acceleration0=0.5)
    assert e == pytest.approx(1 + 4 + 4.25)
    assert c == pytest.approx(0.25 + 1 + 0)
    # the crash step's artificial stop command is replaced by the previous command
    e, c = energy_comfort([1.0, 2.0, -25.0], [0.0, 0.0, 0.7], [False, False, True])
    assert e == pytest.approx(1 + 4 + 4)
    assert c == pytest.approx(1 + 1 + 0)


def _record(seed, crashed, ade_, ret):
    return {"planner": "p", "scenario": "merge", "seed": seed, "episode": 0, "crashed": crashed, "ade": ade_,
            "fde": ade_, "env_return": ret, "shaped_return": None, "energy": 1.0, "comfort": 2.0, "steps": 10,
            "decision_ms": 1.0, "llm_calls_per_step": 0.0, "llm_prompts_per_step": 0.0}


def test_summary_means_stds_and_seed_aggregation():
    rows = [_record(0, True, 1.0, 2.0), _record(0, False, 3.0, 4.0), _record(1, False, 5.0, 9.0)]
    s = summarize(rows)
    assert s["collision_rate"] == pytest.approx(1 / 3)
    assert s["episodes"]["ade"]["mean"] == pytest.approx(3.0)
    assert s["episodes"]["ade"]["std"] == pytest.approx(2.0)  # sample std of 1, 3, 5
    assert s["per_seed"]["0"]["ade"] == pytest.approx(2.0) and s["per_seed"]["1"]["ade"] == pytest.approx(5.0)
    assert s["across_seeds"]["ade"]["mean"] == pytest.approx(3.5)
    assert s["across_seeds"]["ade"]["std"] == pytest.approx(math.sqrt(4.5))
    assert s["collision_free"]["ade"]["mean"] == pytest.approx(4.0)
    assert s["episodes"]["shaped_return"] == {"mean": None, "std": None, "n": 0}


def test_reference_speeds():
    got = {s: reference_speed(s, scenario_config(s)[1]) for s in SCENARIOS}
    assert got == {"highway": 25.0, "merge": 25.0, "roundabout": 8.0, "intersection": 8.0}


@pytest.fixture(scope="module")
def envs():
    out = {s: make_gym_env(s, vehicles_count=5) for s in SCENARIOS}
    yield out
    for e in out.values():
        e.close()


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_target_starts_at_ego_and_advances_at_reference_speed(envs, scenario):
    env = envs[scenario]
    _, info = env.reset(seed=11)
    ref = route_reference(env, scenario)
    pts = ref.positions(6)
    assert pts.shape == (7, 2)
    np.testing.assert_allclose(pts[0], info["ego_position"], atol=1e-3)  # ego spawns on its lane's centreline
    step = ref.speed * ref.dt
    chords = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert np.all(chords > 0.9 * step)
    if scenario == "roundabout":  # highway-env's ring lanes do not meet the entry/exit lanes: ~2-3 m jumps
        assert np.all(chords <= step + 3.5)
    else:  # arc length v* dt between points: a chord is at most that long (sine lanes: slightly longer)
        assert np.all(chords <= 1.01 * step)
    if scenario in ("highway", "merge"):  # straight lanes: exactly v* dt apart, along x, on the initial lane
        np.testing.assert_allclose(chords, step, rtol=1e-9)
        np.testing.assert_allclose(pts[:, 1], pts[0, 1])
    assert ref.lane_indices[0] == tuple(env.unwrapped.vehicle.lane_index)


@pytest.mark.parametrize("scenario", ["merge", "intersection"])
def test_target_depends_on_the_initial_state_only(envs, scenario):
    env = envs[scenario]
    env.reset(seed=5)
    first = route_reference(env, scenario).positions(8)
    for _ in range(3):  # drive somewhere else, then reset to the same seed
        env.step(3)
    env.reset(seed=5)
    again = route_reference(env, scenario).positions(8)
    np.testing.assert_array_equal(first, again)
    env.reset(seed=6)
    if scenario == "intersection":  # another seed may change the route or the start
        other = route_reference(env, scenario)
        assert other.s0 >= 0.0


def test_keeping_lane_at_reference_speed_tracks_the_target(envs):
    env = envs["highway"]
    _, info = env.reset(seed=3)
    assert float(info["speed"]) == 25.0  # highway-fast's ego starts at v* = 25 m/s
    tracker = EpisodeTracker(route_reference(env, "highway"), info)
    for _ in range(4):
        _, r, term, _, info = env.step(1)  # IDLE
        tracker.step(1, r, info)
        if term:
            break
    rec = tracker.finish(planner="idle", scenario="highway", seed=0, episode=0, env_seed=3, truncated=False)
    if not rec.crashed:
        assert rec.ade < 0.05 and rec.fde < 0.05
    assert len(rec.trajectory) == len(rec.target) == rec.steps + 1
