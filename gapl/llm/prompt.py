"""The structured multi-dimensional effect prompt (paper Appendix B) and its "online data".

:func:`render_online_data` is a pure function of one observation, the step's scene facts (from
``gapl.envs`` info keys) and the scenario metadata (:func:`gapl.envs.scenario_metadata`). It
returns a compact JSON-able dict (ego, nearby vehicles, road structure, horizon) and
:func:`summarize` a short text summary. :func:`build_prompt` fills the Appendix B template with
both. With ``quantize=True`` positions, speeds and angles are rounded to coarse bins, distant
vehicles are dropped and, on the homogeneous highway, the ego's absolute position is left out: nearby states then share a prompt, which raises the cache hit rate (the cost in
estimate error is measured in ``docs/llm.md``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from gapl.actions import ACTION_NAMES, PAPER_ACTION_NAMES

LANE_WIDTH = 4.0  # [m], highway-env's AbstractLane.DEFAULT_WIDTH
VEHICLE_LENGTH = 5.0  # [m]

ROAD_NOTES = {
    "highway": "Straight one-way highway. Lane 0 is the leftmost lane. Driving fast (reward speed range {lo:g}-{hi:g} m/s) "
               "and in the rightmost lanes is rewarded; a collision ends the episode with a penalty.",
    "merge": "Two-lane highway with an on-ramp joining the right lane from the right, roughly between x = 230 m and "
             "x = 310 m; merging vehicles need room. The episode ends at x = 370 m. Speed ({lo:g}-{hi:g} m/s) and the right "
             "lane are rewarded, lane changes slightly penalised, collisions penalised.",
    "roundabout": "Two-lane roundabout (radius about 20 m) entered from the south; the ego follows its route to an exit. "
                  "Vehicles in the ring have priority; lane changes are possible only in the ring. Speed "
                  "({lo:g}-{hi:g} m/s) is rewarded, lane changes slightly penalised, collisions penalised.",
    "intersection": "Four-way unsignalised intersection; the ego follows a route through it (turning left by default). "
                    "There are no lane changes (single lanes); crossing traffic comes from the left and the right. "
                    "Speed ({lo:g}-{hi:g} m/s) and arriving are rewarded, collisions heavily penalised.",
}


@dataclass(frozen=True)
class Quantization:
    """Bin sizes of the quantized rendering (used when ``quantize=True``)."""

    position: float = 10.0  # [m], other vehicles' relative position
    speed: float = 4.0  # [m/s]
    heading: float = 30.0  # [deg]
    ego_position: float = 10.0  # [m], ego position on curved roads and merge (dropped on the homogeneous highway)
    max_distance: float = 50.0  # [m]; farther vehicles are dropped
    max_vehicles: int = 4


def _q(value: float, step: float | None) -> float:
    if step is None:
        return round(float(value), 2)
    return round(round(float(value) / step) * step, 2)


def _denorm(v: np.ndarray, rng: list[float]) -> np.ndarray:
    lo, hi = rng
    return lo + (np.asarray(v, dtype=np.float64) + 1.0) * 0.5 * (hi - lo)


def render_online_data(
    observation: Any,
    scene: dict[str, Any],
    metadata: dict[str, Any],
    horizon: int,
    quantize: bool | Quantization = False,
) -> dict[str, Any]:
    """The online data of one decision step as a JSON-able dict.

    Args:
        observation: ``[N, 5]`` Kinematics rows ``presence, x, y, vx, vy`` (normalised, ego first).
        scene: ``ego_position`` [m], ``ego_heading`` [rad], ``speed`` [m/s], ``ego_lane``,
            ``lanes_count``, ``can_lane_left``, ``can_lane_right`` (the env's info keys).
        metadata: :func:`gapl.envs.scenario_metadata`.
        horizon: rollout horizon L [decision steps].
        quantize: ``True`` (default bins) or a :class:`Quantization` for the coarse rendering.
    """
    q = Quantization() if quantize is True else (quantize or None)
    obs = np.asarray(observation, dtype=np.float64)
    rng = metadata["features_range"]
    xs, ys = _denorm(obs[:, 1], rng["x"]), _denorm(obs[:, 2], rng["y"])
    vxs, vys = _denorm(obs[:, 3], rng["vx"]), _denorm(obs[:, 4], rng["vy"])
    if metadata["absolute"]:  # every row in world coordinates: make the others relative to the ego
        dx, dy, dvx, dvy = xs[1:] - xs[0], ys[1:] - ys[0], vxs[1:] - vxs[0], vys[1:] - vys[0]
    else:  # highway-env already gives the others relative to the ego
        dx, dy, dvx, dvy = xs[1:], ys[1:], vxs[1:], vys[1:]
    lanes = int(scene["lanes_count"])
    lateral = metadata["scenario"] in ("highway", "merge")  # y is the lateral axis of a straight road
    heading = math.degrees(float(scene["ego_heading"]))
    ego = {"lane": int(scene["ego_lane"]), "lanes_on_road": lanes}
    if not (q and metadata["scenario"] == "highway"):  # a straight highway looks the same everywhere
        ego["x"] = _q(scene["ego_position"][0], q.ego_position if q else None)
        ego["y"] = _q(scene["ego_position"][1], q.ego_position if q else None)
    ego["speed"] = _q(scene["speed"], q.speed if q else None)
    ego["heading_deg"] = _q(heading, q.heading if q else None)
    vehicles = []
    for i in np.nonzero(obs[1:, 0] > 0.5)[0]:
        dist = math.hypot(dx[i], dy[i])
        if q and dist > q.max_distance:
            continue
        v = {
            "dx": _q(dx[i], q.position if q else None),
            "dy": _q(dy[i], q.position if q else None),
            "dvx": _q(dvx[i], q.speed if q else None),
            "dvy": _q(dvy[i], q.speed if q else None),
        }
        if lateral:
            v["lane_offset"] = int(round(dy[i] / LANE_WIDTH))  # -1 = one lane to the left
        if lateral:  # time to collision with a leader / follower in the ego lane
            closing = -dvx[i] if dx[i] > 0 else dvx[i]
            gap = abs(dx[i]) - VEHICLE_LENGTH
            if abs(dy[i]) < LANE_WIDTH / 2 and closing > 0.1 and gap > 0:
                v["ttc_s"] = _q(gap / closing, 1.0 if q else None)
        else:  # curved roads: closest approach at constant relative velocity, if approaching
            u2 = dvx[i] ** 2 + dvy[i] ** 2
            t = -(dx[i] * dvx[i] + dy[i] * dvy[i]) / u2 if u2 > 1e-6 else -1.0
            if 0 < t <= horizon / metadata["policy_frequency"]:
                v["closest_in_s"] = _q(t, 1.0 if q else None)
                v["closest_m"] = _q(math.hypot(dx[i] + dvx[i] * t, dy[i] + dvy[i] * t), q.position if q else None)
        vehicles.append((dist, v))
    vehicles.sort(key=lambda t: t[0])
    if q:
        vehicles = vehicles[: q.max_vehicles]
    lo, hi = metadata["reward_speed_range"]
    return {
        "scenario": metadata["scenario"],
        "horizon_steps": int(horizon),
        "step_seconds": round(1.0 / metadata["policy_frequency"], 3),
        "ego": ego,
        "vehicles": [v for _, v in vehicles],
        "road": {
            "lanes": lanes,
            "lane_change_left_possible": bool(scene["can_lane_left"]),
            "lane_change_right_possible": bool(scene["can_lane_right"]),
            "target_speeds": metadata["target_speeds"],
            "reward_speed_range": [lo, hi],
            "notes": ROAD_NOTES[metadata["scenario"]].format(lo=lo, hi=hi),
        },
        "units": ("metres, m/s, seconds; dx, dy, dvx, dvy: other minus ego"
                  + ("; x along the road, dx > 0 ahead, dy < 0 to the left (lane_offset -1 = left lane)" if lateral
                     else "; world frame (ego heading given in degrees)")),
    }


def summarize(data: dict[str, Any]) -> str:
    """A short text summary of the online data (the prompt's 'observe and summarize' context)."""
    ego, road = data["ego"], data["road"]
    ahead = [v for v in data["vehicles"] if v["dx"] > 0 and v.get("lane_offset", 0) == 0]
    lead = min(ahead, key=lambda v: v["dx"], default=None)
    parts = [
        f"{data['scenario']}: ego in lane {ego['lane']} of {road['lanes']} at {ego['speed']:g} m/s, "
        f"heading {ego['heading_deg']:g} deg.",
        f"{len(data['vehicles'])} vehicles observed.",
        f"Leader {lead['dx']:g} m ahead closing at {-lead['dvx']:g} m/s." if lead else "No leader in the ego lane.",
        f"Lane change left {'possible' if road['lane_change_left_possible'] else 'impossible'}, "
        f"right {'possible' if road['lane_change_right_possible'] else 'impossible'}.",
        f"Horizon {data['horizon_steps']} steps of {data['step_seconds']:g} s.",
    ]
    return " ".join(parts)


PROMPT_TEMPLATE = """[Task]
You are an expert in autonomous driving trajectory planning. Your task is to generate structured, multi-dimensional effect estimates for each candidate action, following the four steps below.

(A) Contextual Observation.
You are given a sample of online environment data:
```json
{online_data}
```
Summary: {summary}

Please carefully observe the current environment and summarize key planning relevant factors such as:
- ego vehicle position, lane, and velocity,
- relative positions and velocities of nearby vehicles,
- road structure and available action options.
This information will be used to support subsequent action-conditioned effect evaluation.

(B) Action-Conditioned Rollout Evaluation.
Action-conditioned rollout evaluation defines the potential consequences of executing an action at the current state over the rollout horizon ({horizon} decision steps).
You are given a discrete action set: {{{action_set}}}
For each action a, perform action-conditioned rollout evaluation to estimate the following multi-dimensional effect definitions, explicitly considering key planning-relevant factors such as ego dynamics, surrounding vehicle interactions, and road structure.

(C) Effect-grounded Semantic Definition.
For each action, report the following four effects over the rollout horizon:
- Reward (float): Reward is the expected cumulative reward over the rollout horizon after taking action a. It reflects the benefit of the action in terms of progress and rule compliance. Positive reward for safe maneuver completion and forward movement; penalty for lane departure or traffic violations.
- Crash (float in [0, 1]): Crash is the expected probability of collision over the rollout horizon after taking action a. It captures the risk of hitting any object during execution.
- Energy (float): Energy is the expected energy consumption over the rollout horizon after action a, approximated as the sum of squared acceleration magnitudes.
- Comfort (float): Comfort is the expected driving comfort over the rollout horizon after action a, measured as the negative sum of acceleration change and abrupt directional shifts.

(D) Structured Quantitative Output.
Please return EXACTLY a JSON array of objects, sorted by descending reward.{wrapper}
Each object must include the following fields:
{{"Action": "string", "Reward": float, "Crash": float, "Energy": float, "Comfort": float, "Explanation": "string"}}
All numeric fields must be numeric literals (e.g., 2.34), not words."""

JSON_OBJECT_WRAPPER = ' Because the response must be a JSON object, wrap the array as {"effects": [...]}.'


def build_prompt(online_data: dict[str, Any], horizon: int, json_object: bool = False) -> str:
    """Fill the Appendix B template (the action set uses the paper's names)."""
    return PROMPT_TEMPLATE.format(
        online_data=json.dumps(online_data, separators=(",", ":"), sort_keys=True),
        summary=summarize(online_data),
        horizon=int(horizon),
        action_set=", ".join(f'"{n}"' for n in (PAPER_ACTION_NAMES[1], PAPER_ACTION_NAMES[2], PAPER_ACTION_NAMES[0],
                                                 PAPER_ACTION_NAMES[3], PAPER_ACTION_NAMES[4])),
        wrapper=JSON_OBJECT_WRAPPER if json_object else "",
    )


def extract_online_data(prompt: str) -> dict[str, Any]:
    """Inverse of the embedding in :func:`build_prompt`: the online-data JSON of a prompt."""
    start = prompt.index("```json") + len("```json")
    end = prompt.index("```", start)
    return json.loads(prompt[start:end])


__all__ = ["ACTION_NAMES", "Quantization", "build_prompt", "extract_online_data", "render_online_data", "summarize"]
