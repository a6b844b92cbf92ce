import copy

import numpy as np
import pytest

from gapl.config import ConfigError
from gapl.effects.rollouts import RolloutConfig, simulate_effects
from gapl.envs import highway_core, make_env


def _snapshot(core):
    vs = core.road.vehicles
    return (
        core.time, core.steps, len(vs),
        np.array([v.position for v in vs]).copy(), np.array([v.speed for v in vs]).copy(),
        [getattr(v, "target_speed", None) for v in vs], [getattr(v, "DELTA", None) for v in vs],
        copy.deepcopy(core.np_random.bit_generator.state),
    )


@pytest.fixture(scope="module")
def highway_env():
    env = make_env("highway", seed=3, vehicles_count=6)
    env.reset()
    return env


def test_source_env_untouched_and_shapes(highway_env):
    core = highway_core(highway_env)
    before = _snapshot(core)
    mean, std = simulate_effects(highway_env, config=RolloutConfig(horizon=4, num_rollouts=2), seed=0)
    after = _snapshot(core)
    assert before[:3] == after[:3]
    np.testing.assert_array_equal(before[3], after[3])
    np.testing.assert_array_equal(before[4], after[4])
    assert before[5] == after[5] and before[6] == after[6] and before[7] == after[7]
    assert mean.shape == (5, 4) and std.shape == (5, 4)
    assert np.isfinite(mean).all() and (std >= 0).all()
    assert ((mean[:, 1] >= 0) & (mean[:, 1] <= 1)).all()
    # the env still steps normally afterwards, from the same state
    highway_env.rand_step()


def test_same_seed_same_targets_other_seed_differs():
    env = make_env("highway", seed=1, vehicles_count=6)
    env.reset()
    cfg = RolloutConfig(horizon=6, num_rollouts=1)
    a = simulate_effects(env, config=cfg, seed=11)[0]
    b = simulate_effects(env, config=cfg, seed=11)[0]
    np.testing.assert_array_equal(a, b)
    others = [simulate_effects(env, config=cfg, seed=s)[0] for s in range(12, 18)]
    assert any(not np.allclose(a, o) for o in others), "perturbation never changed the outcome"


def test_k_rollouts_spread_and_single_action():
    env = make_env("highway", seed=1, vehicles_count=6)
    env.reset()
    mean, std = simulate_effects(env, actions=3, config=RolloutConfig(horizon=6, num_rollouts=6), seed=0)
    assert mean.shape == (1, 4)
    assert std.max() > 0  # 6 perturbed rollouts of FASTER on a busy highway do not all agree
    _, std1 = simulate_effects(env, actions=[0, 1], config=RolloutConfig(horizon=3, num_rollouts=1), seed=0)
    assert (std1 == 0).all()


def test_no_perturbation_is_deterministic():
    env = make_env("highway", seed=1, vehicles_count=6)
    env.reset()
    cfg = RolloutConfig(horizon=5, perturb=False)
    a = simulate_effects(env, config=cfg, seed=1)[0]
    b = simulate_effects(env, config=cfg, seed=2)[0]
    np.testing.assert_array_equal(a, b)


def _executed_actions(monkeypatch, env, action, cfg, seed):
    """The ego's meta-actions inside one rollout of ``action`` (recorded at the clone's ``step``)."""
    from highway_env.envs.common.abstract import AbstractEnv

    executed = []
    step = AbstractEnv.step

    def spy(self, a):
        executed.append(int(a))
        return step(self, a)

    monkeypatch.setattr(AbstractEnv, "step", spy)
    mean, _ = simulate_effects(env, actions=action, config=cfg, seed=seed)
    monkeypatch.setattr(AbstractEnv, "step", step)
    return executed, mean


def test_idm_mobil_continuation_takes_the_action_once_then_the_driver(monkeypatch):
    from gapl.evaluation.planners import ACTION_INDEX

    env = make_env("highway", seed=2, vehicles_count=6)
    env.reset()
    core = highway_core(env)
    cfg = RolloutConfig(horizon=6, perturb=False, continuation="idm_mobil")
    faster = ACTION_INDEX["FASTER"]
    executed, mean = _executed_actions(monkeypatch, env, faster, cfg, seed=0)
    assert executed[0] == faster and 1 < len(executed) <= 6
    # the later steps are the IDM/MOBIL driver's choices in the clone's own states: replay them by hand
    from gapl.effects.rollouts import clone_env
    from gapl.evaluation.planners import IDMMobilPlanner

    replay, driver = clone_env(core, 0, perturb=False), IDMMobilPlanner()
    replay.step(faster)
    for a in executed[1:]:
        assert driver.act(replay, None, {}) == a
        replay.step(a)
    repeated, rep_mean = _executed_actions(monkeypatch, env, faster, RolloutConfig(horizon=6, perturb=False), seed=0)
    assert set(repeated) == {faster}
    assert executed != repeated and not np.array_equal(mean, rep_mean)
    # one step: nothing to continue, both readings agree exactly
    one = [simulate_effects(env, config=RolloutConfig(horizon=1, continuation=c), seed=4)[0]
           for c in ("repeat", "idm_mobil")]
    np.testing.assert_array_equal(*one)


def test_slower_continuation_takes_the_action_once_then_brakes(monkeypatch):
    from gapl.evaluation.planners import ACTION_INDEX

    env = make_env("intersection", seed=3, vehicles_count=6)
    env.reset()
    faster, slower = ACTION_INDEX["FASTER"], ACTION_INDEX["SLOWER"]
    executed, mean = _executed_actions(monkeypatch, env, faster, RolloutConfig(horizon=5, perturb=False,
                                                                               continuation="slower"), seed=0)
    assert executed[0] == faster and set(executed[1:]) == {slower} and len(executed) > 1
    # braking after one FASTER step is not holding FASTER, and not SLOWER from the start either
    held, held_mean = _executed_actions(monkeypatch, env, faster, RolloutConfig(horizon=5, perturb=False), seed=0)
    braked, braked_mean = _executed_actions(monkeypatch, env, slower, RolloutConfig(horizon=5, perturb=False), seed=0)
    assert set(held) == {faster} and set(braked) == {slower}
    assert not np.array_equal(mean, held_mean) and not np.array_equal(mean, braked_mean)
    # SLOWER first: the continuation is the action itself, so both readings agree exactly
    same = [simulate_effects(env, actions=slower, config=RolloutConfig(horizon=5, continuation=c), seed=4)[0]
            for c in ("repeat", "slower")]
    np.testing.assert_array_equal(*same)


@pytest.mark.parametrize("kwargs,field", [(dict(horizon=0), "horizon"), (dict(num_rollouts=0), "num_rollouts"),
                                          (dict(gamma=0.0), "gamma"), (dict(speed_jitter=0.9), "speed_jitter"),
                                          (dict(continuation="idm"), r"continuation='idm'.*repeat.*idm_mobil.*slower")])
def test_bad_rollout_config(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        RolloutConfig(**kwargs)


def test_bad_action():
    env = make_env("merge", seed=0)
    env.reset()
    with pytest.raises(ConfigError, match=r"action=5.*allowed"):
        simulate_effects(env, actions=5)
