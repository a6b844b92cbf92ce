"""Offline effect "LLMs" behind litellm, so the whole path (prompt, call, parse, validate, cache) is
the one a hosted model takes.

``gapl-rules/v1`` (the default) is **not a language model**: :func:`rule_based_effects` reads the
prompt's online-data JSON and estimates each action's effects with kinematics. It is deterministic,
needs no network and no key, and every summary names it as the backend that produced the numbers.

Model of one action over the horizon ``T = L * step_seconds``:

* the ego's speed moves towards the action's target speed (FASTER / SLOWER: next target speed
  up / down) with time constant ``TAU``; a lane change shifts the ego one lane (4 m) sideways, and
  is a no-op if that lane does not exist (highway-env ignores it too);
* every observed vehicle moves at constant relative velocity in the ego frame; the crash
  probability of that pair is a logistic function of their closest approach over ``[0, T]`` in a
  metric scaled by the vehicle size (5 m long, 2 m wide); ``Crash = 1 - prod(1 - p_i)``;
* reward: the scenario's speed term on the mean speed plus the right-lane term (highway, merge),
  summed with gamma over L steps, scaled down by the crash probability, minus the collision
  penalty times it, minus a small lane-change cost;
* energy: sum of squared accelerations (plus steering for a lane change); comfort: minus the sum
  of squared acceleration changes (the prompt's sign).

``gapl-rules/v2`` (:func:`rule_based_effects_v2`, opt-in) is also rule-based, not a language model: each
action is **repeated for all L decision steps**, as the simulator rollouts of the grounder's targets and of the
advice benchmark do. It runs one deterministic rollout per action with highway-env's own ego controller,
kinematics, reward config and IDM followers (``docs/llm.md``, section "gapl-rules/v2", with its measurements).
v1 is unchanged; :data:`RULE_MODELS` maps the model name to its rules.

Batched requests: the handler answers several prompts in one ``litellm.completion`` call when the
call carries them as :data:`BATCH_PROMPTS_PARAM` (a list of prompt texts; ``messages`` then holds
the first). The answer has ``n`` choices per prompt, in prompt order (choices ``k*n .. k*n+n-1``
answer prompt ``k``), and the usage is the sum of the per-prompt usages. A handler that does this
says so with the class attribute ``answers_batches = True`` (:func:`answers_batches`), and
:class:`gapl.llm.evaluator.LLMEffectEvaluator` then sends one call per batch of states instead of
one per state: the same answers and counters, without litellm's per-call overhead for every state.
"""

from __future__ import annotations

import json
import math
from typing import Any

from gapl.actions import ACTION_NAMES, PAPER_ACTION_NAMES

TAU = 1.5  # [s] speed-tracking time constant
MAX_ACC = 5.0  # [m/s^2]
LANE_WIDTH = 4.0  # [m]
LANE_CHANGE_STEER = 0.1  # [rad], typical steering during a lane change, for ~2 s
GAMMA = 0.95
SPEED_W, RIGHT_W, COLLISION_W, LANE_CHANGE_W = 0.4, 0.1, 1.0, 0.05


def _target_speed(speed: float, targets: list[float], action: str) -> float:
    targets = sorted(targets) or [speed]
    i = min(range(len(targets)), key=lambda k: abs(targets[k] - speed))
    if action == "FASTER":
        i = min(i + 1, len(targets) - 1)
    elif action == "SLOWER":
        i = max(i - 1, 0)
    return float(targets[i])


def _pair_crash(lon: float, lat: float, ulon: float, ulat: float, horizon_s: float) -> float:
    a, b = 1 / 25.0, 1 / 4.0  # (1/5 m)^2, (1/2 m)^2
    denom = a * ulon**2 + b * ulat**2
    t = 0.0 if denom < 1e-9 else min(max(-(a * lon * ulon + b * lat * ulat) / denom, 0.0), horizon_s)
    d = math.sqrt(a * (lon + ulon * t) ** 2 + b * (lat + ulat * t) ** 2)
    return 1.0 / (1.0 + math.exp(6.0 * (d - 1.2)))


def rule_based_effects(data: dict[str, Any]) -> list[dict[str, Any]]:
    """Effects of the 5 actions for one online-data dict, as the prompt's JSON objects."""
    ego, road = data["ego"], data["road"]
    horizon = int(data["horizon_steps"])
    dt = float(data["step_seconds"])
    T = horizon * dt
    speed = float(ego["speed"])
    h = math.radians(float(ego["heading_deg"]))
    cos_h, sin_h = math.cos(h), math.sin(h)
    lo, hi = (float(x) for x in road.get("reward_speed_range", [20.0, 30.0]))
    lateral_road = data["scenario"] in ("highway", "merge")
    lanes = max(int(road["lanes"]), 1)
    discount = sum(GAMMA**k for k in range(horizon))
    out = []
    for name in ACTION_NAMES:
        shift = {"LANE_LEFT": -1, "LANE_RIGHT": 1}.get(name, 0)
        possible = (shift < 0 and road["lane_change_left_possible"]) or (shift > 0 and road["lane_change_right_possible"])
        if shift and not possible:
            shift = 0
        v_target = _target_speed(speed, road["target_speeds"], name)
        dv = v_target - speed
        # mean speed change over the horizon under first-order tracking
        dv_mean = dv * (1 - TAU / T * (1 - math.exp(-T / TAU))) if T > 0 else 0.0
        crash_free = 1.0
        for v in data["vehicles"]:
            lon = v["dx"] * cos_h + v["dy"] * sin_h
            lat = -v["dx"] * sin_h + v["dy"] * cos_h
            ulon = v["dvx"] * cos_h + v["dvy"] * sin_h - dv_mean
            ulat = -v["dvx"] * sin_h + v["dvy"] * cos_h
            lat -= shift * LANE_WIDTH  # after the lane change the ego sits one lane over
            crash_free *= 1.0 - _pair_crash(lon, lat, ulon, ulat, T)
        crash = min(max(1.0 - crash_free, 0.0), 1.0)
        mean_speed = speed + dv_mean
        r_speed = min(max((mean_speed - lo) / max(hi - lo, 1e-6), 0.0), 1.0)
        lane_after = min(max(int(ego["lane"]) + shift, 0), lanes - 1)
        r_right = lane_after / (lanes - 1) if lateral_road and lanes > 1 else 0.0
        per_step = SPEED_W * r_speed + RIGHT_W * r_right
        reward = discount * per_step * (1.0 - crash) - COLLISION_W * crash - (LANE_CHANGE_W if shift else 0.0)
        acc0 = max(-MAX_ACC, min(MAX_ACC, dv / TAU))
        accs = [acc0 * math.exp(-k * dt / TAU) for k in range(horizon)]
        energy = sum(a * a for a in accs) + (2 * LANE_CHANGE_STEER**2 if shift else 0.0)
        jerk = sum((accs[k] - (accs[k - 1] if k else 0.0)) ** 2 for k in range(horizon))
        jerk += 2 * LANE_CHANGE_STEER**2 if shift else 0.0
        why = []
        if name in ("LANE_LEFT", "LANE_RIGHT") and not shift:
            why.append("no lane on that side: acts like IDLE")
        why.append(f"target speed {v_target:g} m/s")
        why.append(f"collision risk {crash:.2f} from closest approaches")
        out.append({
            "Action": PAPER_ACTION_NAMES[ACTION_NAMES.index(name)],
            "Reward": round(reward, 4),
            "Crash": round(crash, 4),
            "Energy": round(energy, 4),
            "Comfort": round(-jerk, 4),
            "Explanation": "; ".join(why),
        })
    out.sort(key=lambda e: -e["Reward"])
    return out


# ---------------------------------------------------------------------------------------- gapl-rules/v2
# highway-env's own constants (highway_env.vehicle.controller.ControlledVehicle, behavior.IDMVehicle,
# kinematics.Vehicle, the envs' default configs): the simulator the effects are measured in. None is fitted.
HE_TAU_ACC, HE_TAU_HEADING, HE_TAU_LATERAL = 0.6, 0.2, 0.6  # [s] speed, heading and lateral controllers
HE_MAX_STEERING = math.pi / 3  # [rad]
HE_LENGTH, HE_WIDTH = 5.0, 2.0  # [m] every vehicle
IDM_ACC_MAX, IDM_COMFORT_ACC_MAX, IDM_COMFORT_ACC_MIN = 6.0, 3.0, -5.0  # [m/s^2]
IDM_DISTANCE_WANTED, IDM_TIME_WANTED, IDM_DELTA = 5.0 + HE_LENGTH, 1.5, 4.0  # [m], [s], []
ON_LANE_MARGIN = 1.0  # [m] Road.neighbour_vehicles: a vehicle is on a lane within width / 2 + 1 m of its centre
SIMULATION_FREQUENCY = {"highway": 5, "merge": 15, "roundabout": 15, "intersection": 15}
"""Simulator frames per second of gapl's scenario envs (``gapl.envs.scenario_config`` defaults: highway-fast-v0
5 Hz, the others 15 Hz); the prompt does not carry it."""
ENV_REWARD: dict[str, dict[str, Any]] = {
    # highway-env's default reward config per scenario; ``range``: the normalisation interval of
    # ``utils.lmap(reward, range, [0, 1])`` (None: not normalised); ``speed``: forward speed (highway), speed
    # (merge, intersection) or the target-speed index (roundabout), clipped to [0, 1] except on merge; ``right``:
    # the target lane (highway) or the current lane (merge); ``lane_change``: paid on every step whose action is a
    # lane change
    "highway": dict(w_speed=0.4, w_right=0.1, w_lane_change=0.0, w_collision=-1.0, range=(-1.0, 0.5),
                    speed="forward", right="target_lane"),
    "merge": dict(w_speed=0.2, w_right=0.1, w_lane_change=-0.05, w_collision=-1.0, range=(-1.5, 0.3),
                  speed="speed", right="lane", clip_speed=False),
    "roundabout": dict(w_speed=0.2, w_right=0.0, w_lane_change=-0.05, w_collision=-1.0, range=(-1.0, 0.2),
                       speed="index", right="none"),
    "intersection": dict(w_speed=1.0, w_right=0.0, w_lane_change=0.0, w_collision=-5.0, range=None,
                         speed="speed", right="none"),
}
V2_STAGES: tuple[str, ...] = ("repeat", "env_reward", "initial_state", "followers")
"""v2's rule changes over v1, in the order ``docs/llm.md`` measures them; :func:`rule_based_effects_v2` takes
the set that is on (default: all). Off, each falls back to the v1 rule it replaces."""
V2_NOT_KEPT: tuple[str, ...] = ("all_idm", "idm_mixture")
"""Variants measured in ``docs/llm.md`` and not kept (worse on the held-out truth set); :func:`rule_based_effects_v2`
accepts them in ``stages`` to reproduce those rows: ``all_idm``, every observed driver follows its leader (IDM);
``idm_mixture``, the mean of the effects with ``followers`` (or ``constant``) drivers and with ``all_idm`` ones."""
OTHER_DRIVERS: tuple[str, ...] = ("constant", "followers", "idm")
"""Models of the observed drivers in :func:`_rollout_v2` (straight roads; curved roads: always ``constant``)."""


def _speed_index(speed: float, targets: list[float]) -> int:
    """highway-env's ``MDPVehicle.speed_to_index``: the closest target speed on a uniform grid."""
    if len(targets) < 2 or targets[-1] == targets[0]:
        return 0
    x = (speed - targets[0]) / (targets[-1] - targets[0])
    return int(min(max(round(x * (len(targets) - 1)), 0), len(targets) - 1))


def _idm_acceleration(v: float, v0: float, front: tuple[float, float] | None) -> float:
    """highway-env's ``IDMVehicle.acceleration`` (DELTA = 4) behind ``front = (centre distance, front speed)``,
    clipped to ``ACC_MAX``."""
    acc = IDM_COMFORT_ACC_MAX * (1.0 - (max(v, 0.0) / max(abs(v0), 1e-2)) ** IDM_DELTA)
    if front is not None:
        d, vf = front
        d_star = (IDM_DISTANCE_WANTED + v * IDM_TIME_WANTED
                  + v * (v - vf) / (2 * math.sqrt(-IDM_COMFORT_ACC_MAX * IDM_COMFORT_ACC_MIN)))
        acc -= IDM_COMFORT_ACC_MAX * (d_star / max(d, 1e-2)) ** 2
    return min(max(acc, -IDM_ACC_MAX), IDM_ACC_MAX)


def _step_reward(cfg: dict[str, Any], speed_range: tuple[float, float], step: dict[str, Any], n_index: int,
                 lanes: int, crashed: bool) -> float:
    """One decision step's env reward as highway-env computes it with the scenario's default config."""
    if cfg["speed"] == "index":
        r_speed = step["index"] / max(n_index - 1, 1)
    else:
        lo, hi = speed_range
        v = step["forward"] if cfg["speed"] == "forward" else step["speed"]
        r_speed = (v - lo) / max(hi - lo, 1e-6)
        if cfg.get("clip_speed", True):
            r_speed = min(max(r_speed, 0.0), 1.0)
    lane = {"target_lane": step["target_lane"], "lane": step["lane"]}.get(cfg["right"], 0)
    r = (cfg["w_speed"] * r_speed + cfg["w_right"] * lane / max(lanes - 1, 1)
         + cfg["w_lane_change"] * float(step["lane_action"]) + cfg["w_collision"] * float(crashed))
    if cfg["range"] is not None:
        a, b = cfg["range"]
        r = (r - a) / (b - a)
    return r


def _rollout_v2(name: str, data: dict[str, Any], stages: frozenset[str], drivers: str) -> dict[str, Any]:
    """A deterministic rollout of action ``name``, repeated every decision step (``repeat``; else taken once, then
    IDLE): the ego under highway-env's MDPVehicle controller and kinematic bicycle model at the simulator's frame
    rate, the observed vehicles as ``drivers`` (:data:`OTHER_DRIVERS`). Returns the per-step ego facts and each
    vehicle's closest approach to the ego (scaled by the vehicle size) with the step it happens in."""
    ego, road, scenario = data["ego"], data["road"], data["scenario"]
    horizon, step_s = int(data["horizon_steps"]), float(data["step_seconds"])
    frames = max(int(round(SIMULATION_FREQUENCY.get(scenario, 15) * step_s)), 1)
    dt = step_s / frames
    straight = scenario in ("highway", "merge")
    lanes = max(int(road["lanes"]), 1)
    lane0 = int(ego["lane"])
    left_edge = 0 if road["lane_change_left_possible"] else lane0
    right_edge = lanes - 1 if road["lane_change_right_possible"] else lane0
    targets = sorted(float(s) for s in road["target_speeds"]) or [float(ego["speed"])]
    v = float(ego["speed"])
    h_world = math.radians(float(ego["heading_deg"]))
    # straight roads: the road frame (x along the road, lane centres at y = lane * LANE_WIDTH); curved roads: the
    # ego's heading frame with lanes as lateral offsets (as v1)
    x, y, h = 0.0, lane0 * LANE_WIDTH, (h_world if straight else 0.0)
    if straight and "y" in ego and abs(float(ego["y"]) - y) < LANE_WIDTH:
        y = float(ego["y"])
    rot = 0.0 if straight else h_world
    cr, sr = math.cos(rot), math.sin(rot)
    evx, evy = v * math.cos(h_world), v * math.sin(h_world)
    others = []
    for o in data["vehicles"]:
        ox, oy = o["dx"] * cr + o["dy"] * sr, -o["dx"] * sr + o["dy"] * cr
        vx, vy = evx + o["dvx"], evy + o["dvy"]
        vx, vy = vx * cr + vy * sr, -vx * sr + vy * cr
        ty = None
        if straight and abs(vy) > 0.1:  # a lane change under way: it ends on the next lane centre
            c = LANE_WIDTH * round((y + oy) / LANE_WIDTH)
            ty = (c if y + oy < c else c + LANE_WIDTH) if vy > 0 else (c if y + oy > c else c - LANE_WIDTH)
        others.append({"x": ox, "y": y + oy, "v": vx if straight else math.hypot(vx, vy), "vx": vx, "vy": vy,
                       "v0": vx, "ty": ty, "acc": 0.0, "dmin": math.inf, "kmin": 0})
    target_lane = lane0
    if "initial_state" in stages and straight:
        off = y - lane0 * LANE_WIDTH
        if abs(off) > 0.05 and math.sin(h) * off > 0:  # heading away from its lane centre: a lane change under way
            target_lane = min(max(lane0 + (1 if off > 0 else -1), 0), lanes - 1)
    index = _speed_index(v, targets)
    # comfort's acc_{-1}: the source state's last command, the speed controller converging on the current target
    # speed: acc = (v_t - v_before) / TAU_ACC with v = v_before + acc * dt
    prev_acc = 0.0
    if "initial_state" in stages:
        prev_acc = (targets[index] - v) / HE_TAU_ACC / max(1.0 - dt / HE_TAU_ACC, 1e-6)
    react = drivers if straight else "constant"

    def approach(k: int) -> None:
        for o in others:
            d = math.sqrt(((o["x"] - x) / HE_LENGTH) ** 2 + ((o["y"] - y) / HE_WIDTH) ** 2)
            if d < o["dmin"]:
                o["dmin"], o["kmin"] = d, k

    approach(0)
    steps = []
    for k in range(horizon):
        act = name if ("repeat" in stages or k == 0) else "IDLE"
        if act == "FASTER":  # MDPVehicle.act: one target speed up from the current speed's index
            index = min(_speed_index(v, targets) + 1, len(targets) - 1)
        elif act == "SLOWER":
            index = max(_speed_index(v, targets) - 1, 0)
        elif act in ("LANE_LEFT", "LANE_RIGHT"):  # ControlledVehicle.act: one lane from the target lane
            new = min(max(target_lane + (-1 if act == "LANE_LEFT" else 1), left_edge), right_edge)
            if abs(y - new * LANE_WIDTH) <= 2 * LANE_WIDTH:  # lane.is_reachable_from
                target_lane = new
        v_target = targets[index]
        acc = steer = 0.0
        for _ in range(frames):
            # the ego's command: speed_control and steering_control on a straight lane
            acc = (v_target - v) / HE_TAU_ACC
            lat_speed = -(y - target_lane * LANE_WIDTH) / HE_TAU_LATERAL
            heading_ref = min(max(math.asin(min(max(lat_speed / max(v, 1e-2), -1.0), 1.0)), -math.pi / 4), math.pi / 4)
            slip = math.asin(min(max(HE_LENGTH / 2 / max(v, 1e-2) * (heading_ref - h) / HE_TAU_HEADING, -1.0), 1.0))
            steer = min(max(math.atan(2 * math.tan(slip)), -HE_MAX_STEERING), HE_MAX_STEERING)
            if react != "constant":  # every command from the same instant: the simulator acts all, then steps all
                for o in others:
                    lane_y = LANE_WIDTH * round(o["y"] / LANE_WIDTH)
                    front, behind_ego = None, False
                    for f in others:
                        if f is not o and f["x"] >= o["x"] and abs(f["y"] - lane_y) <= LANE_WIDTH / 2 + ON_LANE_MARGIN:
                            if front is None or f["x"] - o["x"] < front[0]:
                                front = (f["x"] - o["x"], f["vx"])
                    if x >= o["x"] and abs(y - lane_y) <= LANE_WIDTH / 2 + ON_LANE_MARGIN:
                        if front is None or x - o["x"] < front[0]:
                            front, behind_ego = (x - o["x"], v * math.cos(h)), True
                    o["acc"] = _idm_acceleration(o["v"], o["v0"], front) if react == "idm" or behind_ego else 0.0
            beta = math.atan(0.5 * math.tan(steer))  # Vehicle.step
            x += v * math.cos(h + beta) * dt
            y += v * math.sin(h + beta) * dt
            h += v * math.sin(beta) / (HE_LENGTH / 2) * dt
            v += acc * dt
            for o in others:
                o["x"] += o["vx"] * dt
                if o["ty"] is not None:
                    ny = o["y"] + o["vy"] * dt
                    if (ny - o["ty"]) * (o["y"] - o["ty"]) <= 0:
                        ny, o["vy"], o["ty"] = o["ty"], 0.0, None
                    o["y"] = ny
                elif not straight:
                    o["y"] += o["vy"] * dt
                if react != "constant":
                    o["v"] = o["vx"] = max(o["v"] + o["acc"] * dt, 0.0)
            approach(k)
        steps.append({"speed": v, "forward": v * math.cos(h), "index": index, "target_lane": target_lane,
                      "lane": min(max(int(round(y / LANE_WIDTH)), 0), lanes - 1), "acc": acc, "steer": steer,
                      "lane_action": act in ("LANE_LEFT", "LANE_RIGHT")})
    return {"steps": steps, "others": others, "prev_acc": prev_acc, "n_index": len(targets), "lanes": lanes,
            "lane_changed": target_lane != lane0}


def _rollout_effects(roll: dict[str, Any], data: dict[str, Any], stages: frozenset[str]) -> tuple[float, ...]:
    """``(reward, crash, energy, discomfort)`` of one :func:`_rollout_v2`."""
    steps, lanes, horizon = roll["steps"], roll["lanes"], len(roll["steps"])
    # each vehicle's crash probability (v1's logistic of the closest scaled approach), in the step it happens
    hazard = [0.0] * horizon
    for o in roll["others"]:
        p = 1.0 / (1.0 + math.exp(min(6.0 * (o["dmin"] - 1.2), 700.0)))
        hazard[o["kmin"]] = 1.0 - (1.0 - hazard[o["kmin"]]) * (1.0 - p)
    alive = [1.0]  # probability of being alive before each step (a crash ends the rollout)
    for k in range(horizon):
        alive.append(alive[-1] * (1.0 - hazard[k]))
    crash = min(max(1.0 - alive[-1], 0.0), 1.0)
    weights = alive if "env_reward" in stages else [1.0] * (horizon + 1)
    prev, energy, jerk = roll["prev_acc"], 0.0, 0.0
    for k, s in enumerate(steps):
        energy += weights[k] * (s["acc"] ** 2 + s["steer"] ** 2)
        jerk += weights[k] * (s["acc"] - prev) ** 2
        prev = s["acc"]
    lo, hi = (float(v) for v in data["road"].get("reward_speed_range", [20.0, 30.0]))
    if "env_reward" in stages:
        cfg = ENV_REWARD.get(data["scenario"], ENV_REWARD["highway"])
        reward = 0.0
        for k, s in enumerate(steps):
            r_ok = _step_reward(cfg, (lo, hi), s, roll["n_index"], lanes, False)
            r_crash = _step_reward(cfg, (lo, hi), s, roll["n_index"], lanes, True)
            reward += GAMMA**k * (alive[k + 1] * r_ok + (alive[k] - alive[k + 1]) * r_crash)
    else:  # v1's reward: speed and right-lane terms scaled by the crash probability, minus the penalties
        lateral_road = data["scenario"] in ("highway", "merge")
        per_step = 0.0
        for k, s in enumerate(steps):
            r_speed = min(max((s["speed"] - lo) / max(hi - lo, 1e-6), 0.0), 1.0)
            r_right = s["target_lane"] / (lanes - 1) if lateral_road and lanes > 1 else 0.0
            per_step += GAMMA**k * (SPEED_W * r_speed + RIGHT_W * r_right)
        reward = per_step * (1.0 - crash) - COLLISION_W * crash - (LANE_CHANGE_W if roll["lane_changed"] else 0.0)
    return reward, crash, energy, jerk


def rule_based_effects_v2(data: dict[str, Any], stages: frozenset[str] | set[str] | None = None) -> list[dict[str, Any]]:
    """``gapl-rules/v2``: the effects of the 5 actions for one online-data dict, each action **repeated for all L
    decision steps** as the simulator's rollouts do (``docs/llm.md``, section "gapl-rules/v2").

    ``stages``: the rule changes over v1 that are on (:data:`V2_STAGES`; default all, which is ``gapl-rules/v2``;
    :data:`V2_NOT_KEPT` for the variants that were not kept), for the measurements of ``docs/llm.md``. With none on
    it is still not v1 (that is :func:`rule_based_effects`).
    """
    stages = frozenset(V2_STAGES if stages is None else stages)
    unknown = stages - set(V2_STAGES) - set(V2_NOT_KEPT)
    if unknown:
        raise ValueError(f"unknown v2 stage(s) {sorted(unknown)}; allowed: {list(V2_STAGES + V2_NOT_KEPT)}")
    base = "followers" if "followers" in stages else "constant"
    drivers = [base, "idm"] if "idm_mixture" in stages else ["idm"] if "all_idm" in stages else [base]
    out = []
    for name in ACTION_NAMES:
        rolls = [_rollout_v2(name, data, stages, m) for m in drivers]
        reward, crash, energy, jerk = (sum(e) / len(e) for e in zip(*(_rollout_effects(r, data, stages) for r in rolls)))
        steps = rolls[0]["steps"]
        why = []
        if name in ("LANE_LEFT", "LANE_RIGHT"):
            why.append(f"ends in lane {steps[-1]['target_lane']}" if rolls[0]["lane_changed"]
                       else "no lane on that side: acts like IDLE")
        why.append(f"speed {float(data['ego']['speed']):g} -> {steps[-1]['speed']:.1f} m/s over {len(steps)} steps")
        why.append(f"collision risk {crash:.2f} from closest approaches")
        out.append({
            "Action": PAPER_ACTION_NAMES[ACTION_NAMES.index(name)],
            "Reward": round(reward, 4),
            "Crash": round(min(max(crash, 0.0), 1.0), 4),
            "Energy": round(energy, 4),
            "Comfort": round(-jerk, 4),
            "Explanation": "; ".join(why),
        })
    out.sort(key=lambda e: -e["Reward"])
    return out


BATCH_PROMPTS_PARAM = "gapl_prompts"
"""``litellm.completion`` argument of a batched request: the prompt texts answered in one call."""


def answers_batches(litellm, provider: str) -> bool:
    """Whether ``provider``'s in-process litellm handler answers batched requests (its
    ``answers_batches`` class attribute; see the module docstring)."""
    return any(p.get("provider") == provider and getattr(p.get("custom_handler"), "answers_batches", False)
               for p in litellm.custom_provider_map)


RULE_MODELS = {"v1": rule_based_effects, "v2": rule_based_effects_v2}
"""The ``gapl-rules/<name>`` models: name -> effects of one online-data dict. v1 stays as it is, bit for bit (caches
and earlier runs name it)."""


def rule_model(name: str):
    """The effects function of ``gapl-rules/<name>``; a ValueError names the known models."""
    if name not in RULE_MODELS:
        raise ValueError(f"gapl-rules model {name!r} is unknown; allowed: {sorted(RULE_MODELS)}")
    return RULE_MODELS[name]


def _rule_based_answer(prompt: str, model: str = "v1") -> str:
    """The answer text of rule model ``model`` (:data:`RULE_MODELS`) to one prompt."""
    from gapl.llm.prompt import extract_online_data

    effects_of = rule_model(model)
    try:
        data = extract_online_data(prompt)
        effects = effects_of(data)
        wrapped = "{\"effects\"" in prompt or '"effects": [...]' in prompt
        return json.dumps({"effects": effects} if wrapped else effects)
    except (ValueError, KeyError) as err:
        return f"cannot read the online data: {err}"


_REGISTERED = False


def register_backends() -> None:
    """Register gapl's offline providers with litellm (idempotent): ``gapl-rules/<name>`` for the names of
    :data:`RULE_MODELS` (``v1``, ``v2``)."""
    global _REGISTERED
    if _REGISTERED:
        return
    import litellm
    from litellm import CustomLLM
    from litellm.types.utils import Choices, Message, Usage

    class RuleBasedEffectLLM(CustomLLM):
        """litellm provider ``gapl-rules``: answers the GAPL prompt with the model's rules
        (:data:`RULE_MODELS`: ``v1`` :func:`rule_based_effects`, ``v2`` :func:`rule_based_effects_v2`);
        one prompt per call, or the prompts of a batched request (:data:`BATCH_PROMPTS_PARAM`)."""

        answers_batches = True

        def completion(self, model, messages, api_base, custom_prompt_dict, model_response, print_verbose,
                       encoding, api_key, logging_obj, optional_params, *args, **kwargs):
            prompts = optional_params.get(BATCH_PROMPTS_PARAM) or [messages[-1]["content"]]
            name = model.split("/", 1)[1] if model.startswith("gapl-rules/") else model
            n = int(optional_params.get("n", 1) or 1)
            choices, prompt_tokens, completion_tokens = [], 0, 0
            for k, prompt in enumerate(prompts):
                text = _rule_based_answer(prompt, name)
                choices += [Choices(index=k * n + i, message=Message(role="assistant", content=text),
                                    finish_reason="stop") for i in range(n)]
                prompt_tokens += len(prompt) // 4
                completion_tokens += len(text) // 4
            model_response.choices = choices
            model_response.model = f"gapl-rules/{name}"
            model_response.usage = Usage(prompt_tokens=prompt_tokens, completion_tokens=completion_tokens,
                                         total_tokens=prompt_tokens + completion_tokens)
            # The rules run here for free: litellm reads a stamped cost instead of pricing the call.
            model_response._hidden_params["response_cost"] = 0.0
            return model_response

        async def acompletion(self, *args, **kwargs):
            return self.completion(*args, **kwargs)

    handlers = [p for p in litellm.custom_provider_map if p.get("provider") != "gapl-rules"]
    litellm.custom_provider_map = handlers + [{"provider": "gapl-rules", "custom_handler": RuleBasedEffectLLM()}]
    litellm.register_model(free_models("gapl-rules", RULE_MODELS))
    _REGISTERED = True


def free_models(provider: str, names) -> dict[str, dict]:
    """``litellm.register_model`` entries pricing ``provider/<name>`` for each of ``names`` at zero per token.

    An in-process provider costs nothing, and a model litellm knows is priced by one lookup: an unknown one
    sends litellm's cost calculator through its fallback generalisations on every call (about a quarter of a
    rule-based call's CPU time, ``docs/benchmarks.md``)."""
    return {f"{provider}/{name}": {"input_cost_per_token": 0.0, "output_cost_per_token": 0.0,
                                   "cache_creation_input_token_cost": 0.0, "cache_read_input_token_cost": 0.0,
                                   "litellm_provider": provider, "mode": "chat"} for name in names}
