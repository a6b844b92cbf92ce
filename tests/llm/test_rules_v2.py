"""``gapl-rules/v2``: known answers of its repeat-the-action semantics, and ``gapl-rules/v1`` unchanged."""

import numpy as np
import pytest

from gapl.actions import ACTION_INDEX, PAPER_ACTION_NAMES
from gapl.config import ConfigError
from gapl.llm.backends import (
    RULE_MODELS,
    V2_STAGES,
    _rollout_v2,
    _rule_based_answer,
    rule_based_effects,
    rule_based_effects_v2,
    rule_model,
)
from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator
from gapl.llm.prompt import build_prompt

L, C, R, F, S = (ACTION_INDEX[n] for n in ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"))
ALL = frozenset(V2_STAGES)


def road(lanes=3, left=True, right=True):
    return {"lanes": lanes, "lane_change_left_possible": left, "lane_change_right_possible": right,
            "target_speeds": [20.0, 25.0, 30.0], "reward_speed_range": [20.0, 30.0], "notes": ""}


def data(lane=1, speed=25.0, vehicles=(), **road_kw):
    """A hand-made highway online-data dict (``render_online_data``'s fields); vehicles: (dx, dy, dvx)."""
    return {"scenario": "highway", "horizon_steps": 10, "step_seconds": 1.0,
            "ego": {"lane": lane, "lanes_on_road": 3, "x": 100.0, "y": 4.0 * lane, "speed": speed, "heading_deg": 0.0},
            "vehicles": [dict(dx=a, dy=b, dvx=c, dvy=0.0) for a, b, c in vehicles], "road": road(**road_kw)}


def effects(answer):
    """[5, 4] in ACTION_NAMES order, the answer's numbers (Comfort with the prompt's sign)."""
    out = np.zeros((5, 4))
    for e in answer:
        out[PAPER_ACTION_NAMES.index(e["Action"])] = [e["Reward"], e["Crash"], e["Energy"], e["Comfort"]]
    return out


# gapl-rules/v1's answers, computed before gapl-rules/v2 was added (Reward, Crash, Energy, Comfort per action)
V1_KNOWN = {
    "free_lane1_20": (data(1, 20.0), {
        "Acceleration": [1.7659, 0.0, 15.0883, -14.6835], "Turn-Right": [0.7525, 0.0, 0.02, -0.02],
        "IDLE": [0.4013, 0.0, 0.0, -0.0], "Deceleration": [0.4013, 0.0, 0.0, -0.0], "Turn-Left": [-0.05, 0.0, 0.02, -0.02]}),
    "leader_close": (data(1, 25.0, [(20.0, 0.0, -3.0)]), {
        "Turn-Right": [2.3298, 0.0082, 0.02, -0.02], "Turn-Left": [1.5338, 0.0082, 0.02, -0.02],
        "Deceleration": [0.6417, 0.0, 15.0883, -14.6835], "Acceleration": [-0.9967, 0.9993, 15.0883, -14.6835],
        "IDLE": [-0.9978, 0.9993, 0.0, -0.0]}),
    "left_edge_blocked_right": (data(0, 25.0, [(2.0, 4.0, 0.0)], left=False), {
        "Acceleration": [2.9373, 0.0082, 15.0883, -14.6835], "Turn-Left": [1.5883, 0.0064, 0.0, -0.0],
        "IDLE": [1.5883, 0.0064, 0.0, -0.0], "Deceleration": [0.2325, 0.0064, 15.0883, -14.6835],
        "Turn-Right": [-1.0255, 0.9918, 0.02, -0.02]}),
}


@pytest.mark.parametrize("case", sorted(V1_KNOWN))
def test_v1_answers_unchanged(case):
    d, known = V1_KNOWN[case]
    answer = rule_based_effects(d)
    assert [e["Action"] for e in answer] == list(known)  # the same order (by descending reward)
    assert {e["Action"]: [e["Reward"], e["Crash"], e["Energy"], e["Comfort"]] for e in answer} == known
    # the handler's default and the name "v1" answer with v1
    prompt = build_prompt(d, 10)
    assert _rule_based_answer(prompt) == _rule_based_answer(prompt, "v1") != _rule_based_answer(prompt, "v2")


def test_rule_models_registry():
    assert rule_model("v1") is rule_based_effects and rule_model("v2") is rule_based_effects_v2
    assert sorted(RULE_MODELS) == ["v1", "v2"]
    with pytest.raises(ValueError, match="allowed"):
        rule_model("v3")
    with pytest.raises(ConfigError, match="gapl-rules/v2"):
        LLMConfig(model="gapl-rules/v3")
    with pytest.raises(ValueError, match="unknown v2 stage"):
        rule_based_effects_v2(data(), {"repeat", "telepathy"})


def test_repeated_faster_reaches_the_top_target_speed():
    d = data(1, 20.0)
    steps = _rollout_v2("FASTER", d, ALL, "followers")["steps"]
    assert [s["index"] for s in steps[:3]] == [1, 2, 2]  # one target speed up per decision step, to the top
    assert steps[-1]["speed"] == pytest.approx(30.0, abs=1e-3)
    # highway-env's speed controller at 5 Hz: the error shrinks by (1 - 0.2 / 0.6) per frame
    assert steps[0]["speed"] == pytest.approx(25.0 - 5.0 * (2 / 3) ** 5, abs=1e-9)
    assert steps[0]["acc"] == pytest.approx(5.0 * (2 / 3) ** 4 / 0.6, abs=1e-9)  # the command of the last frame
    slower = _rollout_v2("SLOWER", data(1, 30.0), ALL, "followers")["steps"]
    assert [s["index"] for s in slower[:3]] == [1, 0, 0] and slower[-1]["speed"] == pytest.approx(20.0, abs=1e-3)


def test_repeated_faster_against_v1_on_a_free_road():
    v1, v2 = effects(rule_based_effects(data(1, 20.0))), effects(rule_based_effects_v2(data(1, 20.0)))
    # v2 reaches 30 m/s (v1: one step, 25 m/s), and its reward is highway-env's normalised one: (0.4 speed term
    # + 0.1 right-lane term + 1) / 1.5 per step, 0.9667 at 30 m/s in the middle lane, summed with gamma = 0.95
    assert v2[F, 0] > v2[C, 0] >= v2[S, 0] and v2[F, 0] > v1[F, 0]
    assert v2[C, 0] == pytest.approx((0.05 + 1) / 1.5 * sum(0.95**k for k in range(10)), abs=1e-3)
    assert v2[F, 0] < 0.9667 * sum(0.95**k for k in range(10))
    # two 5 m/s steps tracked by the simulator's controller cost less energy than v1's one step (v1 sums an
    # exponential with a 1.5 s time constant from dv / 1.5 s; the simulator samples one command per step)
    expected = (5.0 * (2 / 3) ** 4 / 0.6) ** 2 + ((5.0 + 5.0 * (2 / 3) ** 5) * (2 / 3) ** 4 / 0.6) ** 2
    assert expected < v2[F, 2] < expected + 0.1 < v1[F, 2]
    assert (v2[:, 1] < 0.01).all()


def test_repeated_lane_change_goes_to_the_road_edge():
    d = data(0, 25.0)
    steps = _rollout_v2("LANE_RIGHT", d, ALL, "followers")["steps"]
    assert [s["target_lane"] for s in steps[:3]] == [1, 2, 2] and steps[-1]["lane"] == 2
    assert _rollout_v2("LANE_RIGHT", d, ALL - {"repeat"}, "followers")["steps"][-1]["target_lane"] == 1  # v1's one lane
    e = effects(rule_based_effects_v2(d))
    # the right-lane term: 0.1 / 1.5 per step once the target lane is the rightmost one (less a little forward speed
    # while the ego is turned)
    assert e[R, 0] - e[C, 0] == pytest.approx(0.1 / 1.5 * (0.5 + sum(0.95**k for k in range(1, 10))), abs=5e-3)


def test_lane_left_on_the_leftmost_lane_acts_as_idle():
    for d in (data(0, 25.0, [(30.0, 4.0, -2.0)], left=False), data(0, 22.0)):
        e = effects(rule_based_effects_v2(d))
        np.testing.assert_array_equal(e[L], e[C])
        answer = {a["Action"]: a for a in rule_based_effects_v2(d)}
        assert "acts like IDLE" in answer[PAPER_ACTION_NAMES[L]]["Explanation"]


def test_lane_change_next_to_a_vehicle_is_riskier_than_idle():
    # a car in the right lane 3 m ahead at the ego's speed; the left lane is free
    e = effects(rule_based_effects_v2(data(1, 25.0, [(3.0, 4.0, 0.0)])))
    assert e[R, 1] > 0.5 > 0.05 > e[C, 1]
    assert e[L, 1] < 0.05 and e[R, 0] < e[L, 0] < e[C, 0]  # the left lane is free but less rewarded


def test_follower_brakes_for_the_ego():
    # a car 20 m behind in the ego lane, 5 m/s faster: it brakes (IDM) for the ego, so IDLE does not crash
    d = data(1, 25.0, [(-20.0, 0.0, 5.0)])
    assert effects(rule_based_effects_v2(d, ALL - {"followers"}))[C, 1] > 0.5
    assert effects(rule_based_effects_v2(d))[C, 1] < 0.05


def test_not_kept_variants_stay_reproducible():
    # a leader 30 m ahead, 25 m behind its own slower leader: only IDM drivers make the leader brake
    d = data(1, 25.0, [(30.0, 0.0, -1.0), (55.0, 0.0, -4.0)], left=False, right=False)
    cv, idm = effects(rule_based_effects_v2(d)), effects(rule_based_effects_v2(d, ALL | {"all_idm"}))
    mix = effects(rule_based_effects_v2(d, ALL | {"idm_mixture"}))
    assert idm[C, 1] > cv[C, 1]
    np.testing.assert_allclose(mix[:, :3], (cv[:, :3] + idm[:, :3]) / 2, atol=2e-4)


def test_v2_reproduces_the_simulator_on_an_empty_road():
    """With no other vehicle the simulator is deterministic and v2's ego model is highway-env's: the effects of all
    5 actions match one simulator rollout of each (ego slowed to 20 m/s first, so FASTER is repeated twice)."""
    from gapl.effects.rollouts import RolloutConfig, simulate_effects
    from gapl.envs import make_gym_env, scenario_metadata
    from gapl.llm.prompt import render_online_data

    env = make_gym_env("highway", overrides={"vehicles_count": 0})
    try:
        obs, info = env.reset(seed=3)
        for a in (S, S, R):
            obs, _, _, _, info = env.step(a)
        assert info["speed"] == pytest.approx(20.0, abs=0.05) and int(info["ego_lane"]) == 2
        truth, _ = simulate_effects(env, None, RolloutConfig(horizon=10, num_rollouts=1), seed=0)
        e = effects(rule_based_effects_v2(render_online_data(obs, info, scenario_metadata("highway"), 10)))
    finally:
        env.close()
    e[:, 3] *= -1  # the prompt's comfort sign -> gapl's discomfort
    np.testing.assert_allclose(e[:, 0], truth[:, 0], atol=2e-3)  # reward
    np.testing.assert_allclose(e[:, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(e[:, 2:], truth[:, 2:], atol=0.02)  # energy, discomfort (the prompt rounds the speed)
    assert truth[L, 0] < truth[C, 0] and e[F, 0] == max(e[:, 0])


@pytest.mark.parametrize("quantize", [False, "bins", "sectors"])
def test_v2_through_the_evaluator(tmp_path, quantize):
    from test_llm_prompt_parse import META, SCENE, highway_obs

    from gapl.llm.prompt import render_online_data

    d = render_online_data(highway_obs([(100, 4, 25, 0), (20, 0, -3, 0), (-15, 4, 4, 0)]), SCENE, META, 10,
                           quantize=quantize)
    cache = str(tmp_path / "cache.sqlite")
    out = {}
    for model in ("gapl-rules/v1", "gapl-rules/v2"):
        ev = LLMEffectEvaluator(LLMConfig(model=model, cache_path=cache, n_samples=1))
        try:
            e, ok = ev.evaluate([d], 10)
            assert ok.all() and ev.counters.cache_misses == 1  # v1's cached answer is not v2's
        finally:
            ev.close()
        out[model] = e[0]
    assert np.isfinite(out["gapl-rules/v2"]).all() and not np.allclose(out["gapl-rules/v1"], out["gapl-rules/v2"])
    assert (out["gapl-rules/v2"][:, 1] >= 0).all() and (out["gapl-rules/v2"][:, 1] <= 1).all()
    assert LLMConfig(model="gapl-rules/v2").backend.startswith("gapl-rules/v2 (rule-based")


@pytest.mark.parametrize("scenario", ["merge", "roundabout", "intersection"])
def test_v2_answers_every_scenario(scenario):
    from gapl.envs import make_gym_env, scenario_metadata
    from gapl.llm.prompt import render_online_data

    env = make_gym_env(scenario)
    try:
        obs, info = env.reset(seed=1)
        d = render_online_data(obs, info, scenario_metadata(scenario), 8)
    finally:
        env.close()
    answer = rule_based_effects_v2(d)
    assert sorted(a["Action"] for a in answer) == sorted(PAPER_ACTION_NAMES)
    e = effects(answer)
    assert np.isfinite(e).all() and ((e[:, 1] >= 0) & (e[:, 1] <= 1)).all() and (e[:, 2] >= 0).all()
