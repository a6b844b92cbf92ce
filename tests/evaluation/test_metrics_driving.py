"""Driving metrics (success, progress, mean speed, action histogram and entropy): known answers on short
scripted episodes per scenario, the summaries, and recomputation for records made before the fields existed."""

import json
import math

import numpy as np
import pytest

from gapl.actions import ACTION_INDEX
from gapl.envs import make_gym_env
from gapl.evaluation.metrics import (
    EpisodeTracker,
    action_counts,
    action_entropy,
    action_histogram,
    driving_summary,
    episode_success,
    format_histogram,
    goal_reached,
    modal_action,
    recompute_driving,
    route_reference,
    summarize,
)
from gapl.experiments.tables import best_baseline, wilson_interval

IDLE, FASTER, SLOWER, LEFT = (ACTION_INDEX[n] for n in ("IDLE", "FASTER", "SLOWER", "LANE_LEFT"))
EMPTY_INTERSECTION = {"overrides": {"initial_vehicle_count": 0, "spawn_probability": 0.0}}
DRIVING = ("success", "progress", "mean_speed", "action_entropy", "action_counts")


def scripted(scenario, actions, *, seed=0, alone=False, prepare=None, **knobs):
    """Run ``actions`` (an int, repeated, or a list) until the episode ends, the way recipes/evaluate.py
    records it; ``alone`` removes every other vehicle after the reset. Returns (record, speeds, env)."""
    env = make_gym_env(scenario, **knobs)
    _, info = env.reset(seed=seed)
    core = env.unwrapped
    if alone:
        core.road.vehicles = [core.vehicle]
    if prepare:
        prepare(core)
    reference = route_reference(env, scenario)
    tracker = EpisodeTracker(reference, info)
    speeds, t, truncated = [], 0, False
    while True:
        a = actions if isinstance(actions, int) else actions[min(t, len(actions) - 1)]
        _, reward, terminated, truncated, info = env.step(a)
        tracker.step(a, reward, info)
        speeds.append(float(info["speed"]))
        t += 1
        if terminated or truncated:
            break
    record = tracker.finish(planner="scripted", scenario=scenario, seed=0, episode=0, env_seed=seed,
                            truncated=truncated, arrived=goal_reached(env, scenario, reference))
    return record, speeds, env


# ------------------------------------------------------------------------------------- per scenario


def test_highway_idle_to_the_time_limit_succeeds_at_constant_speed():
    rec, speeds, _ = scripted("highway", IDLE, duration=5)
    assert rec.truncated and not rec.crashed and rec.steps == 5 and rec.success is True
    # IDLE holds the initial 25 m/s in its lane: 5 s x 25 m/s along a straight lane
    assert speeds == pytest.approx([25.0] * 5)
    assert rec.mean_speed == pytest.approx(25.0, abs=1e-3)
    assert rec.progress == pytest.approx(125.0, abs=1e-3)
    assert rec.action_counts == [0, 5, 0, 0, 0] and rec.action_entropy == 0.0


def test_highway_lane_change_counts_progress_along_the_lane_not_the_path():
    rec, _, _ = scripted("highway", [LEFT, IDLE], duration=4, lanes_count=3, alone=True)
    traj = np.asarray(rec.trajectory)
    assert rec.success is True
    assert abs(traj[-1, 1] - traj[0, 1]) == pytest.approx(4.0, abs=0.05)  # one lane (4 m) to the left
    assert rec.progress == pytest.approx(traj[-1, 0] - traj[0, 0], abs=1e-3)  # straight road along x
    path = np.linalg.norm(np.diff(traj, axis=0), axis=1).sum()
    assert rec.mean_speed == pytest.approx(path / 4, abs=1e-4) and path > rec.progress
    assert rec.action_counts == [1, 3, 0, 0, 0]
    assert rec.action_entropy == pytest.approx(-(0.25 * math.log2(0.25) + 0.75 * math.log2(0.75)))


def test_highway_scripted_crash_is_no_success():
    def stopped_car_ahead(core):
        from highway_env.vehicle.kinematics import Vehicle

        ego = core.vehicle
        s, _ = ego.lane.local_coordinates(ego.position)
        core.road.vehicles.append(Vehicle.make_on_lane(core.road, ego.lane_index, s + 30.0, speed=0.0))

    rec, _, _ = scripted("highway", FASTER, duration=5, prepare=stopped_car_ahead)
    assert rec.crashed and not rec.truncated and rec.steps < 5 and rec.success is False
    assert 0.0 < rec.progress < 35.0


def test_merge_faster_alone_passes_the_merge_zone():
    rec, speeds, _ = scripted("merge", FASTER, alone=True)
    traj = np.asarray(rec.trajectory)
    assert not rec.crashed and traj[-1, 0] > 370.0 and traj[-2, 0] <= 370.0 and rec.success is True
    assert rec.steps == 12 and speeds == pytest.approx([30.0] * 12)  # merge-v0's ego starts at its top speed
    assert rec.mean_speed == pytest.approx(30.0, abs=1e-3)
    assert rec.progress == pytest.approx(traj[-1, 0] - traj[0, 0], abs=1e-3) == pytest.approx(360.0, abs=1e-3)


def test_merge_crash_before_the_end_is_no_success():
    rec, _, _ = scripted("merge", FASTER, seed=0)  # seed 0: the ego rear-ends traffic after 4 s
    assert rec.crashed and rec.success is False
    assert np.asarray(rec.trajectory)[-1, 0] < 370.0


def test_intersection_idle_arrives_by_highway_envs_own_test():
    rec, speeds, env = scripted("intersection", IDLE, **EMPTY_INTERSECTION)
    core = env.unwrapped
    assert core.has_arrived(core.vehicle) and not rec.crashed and not rec.truncated and rec.success is True
    assert rec.steps == 9
    # progress = the rest of the approach lane + the turn + the distance into the exit road, from the lanes
    net, ego = core.road.network, core.vehicle
    approach, turn = net.get_lane(("o0", "ir0", 0)), net.get_lane(("ir0", "il1", 0))
    s0 = approach.local_coordinates(np.asarray(rec.trajectory[0]))[0]
    s_exit = ego.lane.local_coordinates(np.asarray(rec.trajectory[-1]))[0]
    assert s_exit >= 25.0  # has_arrived's exit distance
    assert rec.progress == pytest.approx(approach.length - s0 + turn.length + s_exit, abs=0.05)
    assert rec.mean_speed == pytest.approx(np.mean(speeds), rel=0.02)  # ~9 m/s


def test_intersection_waiting_until_the_time_limit_is_no_success():
    rec, speeds, _ = scripted("intersection", SLOWER, **EMPTY_INTERSECTION)
    assert rec.truncated and not rec.crashed and rec.success is False  # CR 0, but it never arrives
    assert speeds[-1] == pytest.approx(0.0, abs=1e-6) and rec.action_counts == [0, 0, 0, 0, rec.steps]


def test_roundabout_success_is_taking_the_planned_exit():
    fast, speeds, env = scripted("roundabout", FASTER, alone=True)
    ego = env.unwrapped.vehicle
    assert fast.truncated and not fast.crashed and fast.success is True  # no arrival test: runs to 11 s
    assert ego.lane_index[:2] in (("nx", "nxs"), ("nxs", "nxr"))
    assert fast.progress == pytest.approx(sum(speeds), rel=0.05)  # 1 s steps: sum of speeds ~ distance
    slow, _, _ = scripted("roundabout", SLOWER, alone=True)
    assert slow.truncated and not slow.crashed and slow.success is False  # stopped short of the ring
    assert slow.progress < 20.0 < fast.progress


def test_roundabout_idle_in_traffic_exits_at_the_last_step_and_a_crash_fails():
    idle, _, _ = scripted("roundabout", IDLE, seed=0)
    assert idle.steps == 11 and idle.success is True  # the 11th step takes the exit nx -> nxs
    crash, _, _ = scripted("roundabout", FASTER, seed=0)  # into the ring's traffic
    assert crash.crashed and crash.success is False


def test_success_rules_and_errors():
    assert episode_success("highway", False, True, None) is True
    assert episode_success("highway", False, False, None) is False
    assert episode_success("merge", True, False, True) is False  # a collision is never a success
    assert episode_success("intersection", False, True, None) is None  # unknown without the arrival test
    with pytest.raises(ValueError, match="not one of"):
        episode_success("parking", False, True, True)
    env = make_gym_env("roundabout")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="RouteReference"):
        goal_reached(env, "roundabout")


# ------------------------------------------------------------------------------ histogram, entropy


def test_action_histogram_and_entropy_known_answers():
    assert action_counts([1, 1, 4, 0, 4, 4]) == [1, 2, 0, 0, 3]
    assert action_entropy([7, 0, 0, 0, 0]) == 0.0
    assert action_entropy([1, 1, 1, 1, 1]) == pytest.approx(math.log2(5))
    assert action_entropy([2, 2, 0, 0, 0]) == pytest.approx(1.0)
    assert action_entropy([3, 0, 0, 1, 0]) == pytest.approx(0.8112781244591328)
    assert math.isnan(action_entropy([0] * 5))
    assert modal_action([0, 2, 0, 2, 1]) == "IDLE" and modal_action([0] * 5) is None  # ties: lowest index
    with pytest.raises(ValueError, match="not an index"):
        action_counts([5])
    rows = [{"seed": 0, "action_counts": [0, 3, 0, 0, 1]}, {"seed": 1, "actions": [4, 4, 4, 4]}]
    hist = action_histogram(rows)
    assert hist["counts"] == [0, 3, 0, 0, 5] and hist["modal"] == "SLOWER"
    assert hist["fractions"] == pytest.approx([0, 3 / 8, 0, 0, 5 / 8])
    assert hist["per_seed"] == {"0": [0, 3, 0, 0, 1], "1": [0, 0, 0, 0, 4]}
    assert format_histogram(hist) == "SLOWER 62 %, IDLE 38 %" and format_histogram(None) == "n/a"


# -------------------------------------------------------------------------------------- summaries


def _row(seed, success, crashed, progress, counts):
    return {"planner": "p", "scenario": "highway", "seed": seed, "episode": 0, "crashed": crashed, "ade": 1.0,
            "fde": 1.0, "env_return": 1.0, "shaped_return": None, "energy": 0.0, "comfort": 0.0, "steps": sum(counts),
            "decision_ms": 0.0, "llm_calls_per_step": 0.0, "llm_prompts_per_step": 0.0, "success": success,
            "progress": progress, "mean_speed": progress / sum(counts), "action_counts": counts,
            "action_entropy": action_entropy(counts)}


def test_summary_success_rate_wilson_interval_and_pooled_actions():
    rows = [_row(0, True, False, 100.0, [0, 4, 0, 0, 0]), _row(0, False, True, 20.0, [0, 0, 0, 2, 0]),
            _row(1, True, False, 60.0, [0, 2, 0, 0, 2]), _row(1, True, False, 80.0, [0, 4, 0, 0, 0])]
    s = summarize(rows)
    assert s["success_rate"] == 0.75 and s["collision_rate"] == 0.25
    assert s["episodes"]["progress"]["mean"] == pytest.approx(65.0)
    assert s["per_seed"]["0"]["success"] == 0.5 and s["per_seed"]["1"]["success"] == 1.0
    assert s["episodes"]["action_entropy"]["mean"] == pytest.approx(0.25)  # one episode of four at 1 bit
    lo, hi = s["ci95"]["episodes"]["success"]
    assert (lo, hi) == pytest.approx(wilson_interval(3, 4))
    assert s["ci95"]["across_seeds"]["success"][0] < 0.75 < s["ci95"]["across_seeds"]["success"][1]
    assert s["actions"]["counts"] == [0, 10, 0, 2, 2] and s["actions"]["modal"] == "IDLE"
    d = driving_summary(rows)
    assert d["success_rate"] == 0.75 and d["success_ci95"] == pytest.approx(list(wilson_interval(3, 4)))
    assert d["actions_text"] == "IDLE 71 %, FASTER 14 %, SLOWER 14 %"


def test_wilson_interval_known_answers():
    lo, hi = wilson_interval(0, 8)
    assert lo == 0.0 and hi == pytest.approx(0.3244, abs=1e-4)  # not the empty [0, 0] of a t interval
    lo, hi = wilson_interval(4, 8)
    assert (lo, hi) == pytest.approx((0.2152, 0.7848), abs=1e-4)
    assert wilson_interval(0, 0) is None
    with pytest.raises(ValueError):
        wilson_interval(9, 8)


def test_summary_of_old_records_without_driving_fields_is_na():
    old = [{k: v for k, v in _row(0, True, False, 1.0, [1, 0, 0, 0, 0]).items() if k not in DRIVING}]
    s = summarize(old)
    assert s["success_rate"] is None and s["episodes"]["progress"] == {"mean": None, "std": None, "n": 0}
    assert s["ci95"]["episodes"]["success"] is None and s["actions"]["modal"] is None


def test_best_baseline_by_success_then_collision_rate():
    def st(success, cr, reward):
        return {"success": {"mean": success}, "cr": {"mean": cr}, "reward": {"mean": reward}}

    stats = {"brakes": st(0.0, 0.0, 5.0), "drives": st(0.75, 0.25, 3.0), "also": st(0.75, 0.125, 1.0),
             "old": {"cr": {"mean": 0.0}, "reward": {"mean": 9.0}}}
    assert best_baseline(stats, ["brakes", "drives", "also"]) == "also"  # success first, then the lower CR
    assert best_baseline(stats, ["brakes", "old"]) == "brakes"  # a missing success ranks below a measured 0
    assert best_baseline(stats, ["brakes", "drives"], success_key=None) == "brakes"  # CR only


# --------------------------------------------------------------------------- records made before


@pytest.mark.parametrize("scenario,actions,knobs,alone", [
    ("highway", IDLE, {"duration": 4}, False), ("merge", FASTER, {}, True),
    ("intersection", IDLE, EMPTY_INTERSECTION, False), ("roundabout", FASTER, {}, True),
])
def test_recompute_driving_from_an_old_record_gives_the_live_values(scenario, actions, knobs, alone):
    # the reset at env_seed restores the ego's start and route (vehicles removed by hand do not matter)
    rec, _, _ = scripted(scenario, actions, alone=alone, **knobs)
    old = {k: v for k, v in json.loads(json.dumps(rec.to_json())).items() if k not in DRIVING}
    without_env = recompute_driving([old], scenario)[0]
    assert without_env["action_counts"] == rec.action_counts
    assert without_env["mean_speed"] == pytest.approx(rec.mean_speed, abs=1e-3)
    assert without_env.get("progress") is None  # the route needs the env
    assert without_env.get("success") == (None if scenario == "roundabout" else rec.success)
    full = recompute_driving([old], scenario, env={"vehicles_count": 10, "knobs": knobs})[0]
    assert full["progress"] == pytest.approx(rec.progress, abs=1e-3)
    assert full["success"] == rec.success
    assert set(full["extra"]["recomputed"]) == set(DRIVING)
    assert recompute_driving([rec.to_json()], scenario)[0] == rec.to_json()  # complete records pass unchanged


def test_recompute_refuses_progress_when_the_reset_does_not_match_the_record():
    rec, _, _ = scripted("highway", IDLE, duration=3)
    old = {k: v for k, v in rec.to_json().items() if k not in DRIVING}
    old["trajectory"] = [[x + 5.0, y] for x, y in old["trajectory"]]  # not where env_seed puts the ego
    got = recompute_driving([old], "highway", env={"vehicles_count": 10, "knobs": {"duration": 3}})[0]
    assert got.get("progress") is None and got["success"] is True


def test_paper_tables_recompute_old_cells_and_show_na_where_they_cannot(tmp_path):
    from pathlib import Path

    from omegaconf import OmegaConf

    from gapl.experiments import plan, results

    root = Path(__file__).resolve().parents[2]
    tmp = tmp_path
    cfg = OmegaConf.load(root / "recipes" / "config" / "paper_tables.yaml")
    cfg.pop("hydra")
    cfg.budget, cfg.runs, cfg.artifacts, cfg.out = "tiny", str(tmp / "runs"), str(tmp / "art"), str(tmp / "out")
    cells, tables = plan.make_plan(OmegaConf.to_container(cfg, resolve=True))
    entry = next(e for e in tables["table1"] if e["method"] == "idm_mobil")
    cell = cells[entry["evals"][0]]
    assert cell.meta["scenario"] == "merge"
    rec, _, _ = scripted("merge", FASTER, seed=0)  # crashes: success False, known progress
    old = {k: v for k, v in rec.to_json().items() if k not in DRIVING}
    old["seed"] = cell.meta["seed"]
    cell.dir.mkdir(parents=True)
    (cell.dir / "episodes.jsonl").write_text(json.dumps(old) + "\n")
    old_result = {"per_seed": {str(old["seed"]): {"crashed": 1.0, "ade": 1.0, "fde": 1.0, "env_return": 1.0}}}
    (cell.dir / "result.json").write_text(json.dumps({"wall_s": 1.0, "result": old_result}))
    assert results.per_seed_values(cells, entry, "success") == [0.0]
    assert results.per_seed_values(cells, entry, "progress") == [pytest.approx(rec.progress, abs=1e-3)]
    assert results.per_seed_values(cells, entry, "mean_speed") == [pytest.approx(rec.mean_speed, abs=1e-3)]
    stats = results.entry_stats(cells, entry)
    assert stats["entropy"]["modal"] == "FASTER" and stats["entropy"]["modal_share"] == 1.0
    assert results.cell_text(stats["entropy"], "entropy") == "0.00 (n=1) (FASTER 100 %)"
    # without episodes.jsonl the fields are n/a, and the table still renders
    (cell.dir / "episodes.jsonl").unlink()
    results.clear_recomputed()
    stats = results.entry_stats(cells, entry)
    assert stats["success"]["mean"] is None and results.cell_text(stats["success"], "success") == "n/a"
    assert stats["cr"]["mean"] == 1.0
