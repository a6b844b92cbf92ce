"""The structured multi-dimensional effect prompt (paper Appendix B) and its "online data".

:func:`render_online_data` is a pure function of one observation, the step's scene facts (from
``gapl.envs`` info keys) and the scenario metadata (:func:`gapl.envs.scenario_metadata`). It
returns a compact JSON-able dict (ego, nearby vehicles, road structure, horizon) and
:func:`summarize` a short text summary. :func:`build_prompt` fills the Appendix B template with
both. Two optional state abstractions make nearby states share a prompt, which raises the
response cache's hit rate (their cost in estimate error is measured in ``docs/llm.md``):

* ``quantize="bins"`` (or ``True``): positions, speeds and angles rounded to coarse bins, distant
  vehicles dropped, and on the homogeneous highway the ego's absolute position left out.
* ``quantize="sectors"``: only the nearest vehicle in each sector around the ego is kept (straight
  roads: ahead / behind in the ego lane and the two adjacent lanes; curved roads: the four
  90-degree sectors around the ego heading), each reduced to a gap class and a closing-speed class and
  rendered at the class's representative values (:class:`SectorAbstraction`), so the prompt keeps
  the same JSON schema and any backend reads it unchanged.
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


@dataclass(frozen=True)
class SectorAbstraction:
    """Classes of the sector abstraction (used when ``quantize="sectors"``); representatives are class centres."""

    gap_edges: tuple[float, ...] = (0.0, 15.0, 40.0)  # [m] bumper gap (straight) / distance (curved); farther: dropped
    closing_edges: tuple[float, ...] = (3.0,)  # [m/s] closing speed: < 3 steady or opening, >= 3 closing
    closing_reps: tuple[float, ...] = (0.0, 5.0)  # [m/s] representative closing speed per class
    crossing_speed: float = 2.0  # [m/s] curved roads: |tangential speed| above this is "crossing", rendered as 5 m/s
    speed: float = 2.5  # [m/s] ego speed bin
    heading: float = 45.0  # [deg] ego heading bin on curved roads (straight roads: 30)
    ego_position: float = 50.0  # [m] ego position bin (merge x; curved roads x, y); dropped on the highway


def _q(value: float, step: float | None) -> float:
    if step is None:
        return round(float(value), 2)
    return round(round(float(value) / step) * step, 2)


def _denorm(v: np.ndarray, rng: list[float]) -> np.ndarray:
    lo, hi = rng
    return lo + (np.asarray(v, dtype=np.float64) + 1.0) * 0.5 * (hi - lo)


def _add_derived(v: dict, dx: float, dy: float, dvx: float, dvy: float, lateral: bool, horizon_s: float,
                 q: Quantization | None) -> None:
    """Per-vehicle derived fields: lane offset and time to collision (straight roads), or the closest
    approach at constant relative velocity (curved roads)."""
    if lateral:
        v["lane_offset"] = int(round(dy / LANE_WIDTH))  # -1 = one lane to the left
        closing = -dvx if dx > 0 else dvx  # time to collision with a leader / follower in the ego lane
        gap = abs(dx) - VEHICLE_LENGTH
        if abs(dy) < LANE_WIDTH / 2 and closing > 0.1 and gap > 0:
            v["ttc_s"] = _q(gap / closing, 1.0 if q else None)
    else:
        u2 = dvx**2 + dvy**2
        t = -(dx * dvx + dy * dvy) / u2 if u2 > 1e-6 else -1.0
        if 0 < t <= horizon_s:
            v["closest_in_s"] = _q(t, 1.0 if q else None)
            v["closest_m"] = _q(math.hypot(dx + dvx * t, dy + dvy * t), q.position if q else None)


def _class(value: float, edges: tuple[float, ...]) -> int:
    """Index of the interval of ``edges`` holding ``value`` (``len(edges)`` above the last edge)."""
    return sum(value >= e for e in edges)


def _sectors(data: dict[str, Any], metadata: dict[str, Any], horizon: int, a: SectorAbstraction) -> dict[str, Any]:
    """The sector abstraction of an exact rendering (see the module docstring)."""
    lateral = metadata["scenario"] in ("highway", "merge")
    ego = dict(data["ego"])
    ego["speed"] = _q(ego["speed"], a.speed)
    ego["heading_deg"] = _q(ego["heading_deg"], 30.0 if lateral else a.heading)
    if metadata["scenario"] == "highway":
        ego.pop("x", None), ego.pop("y", None)
    else:
        for k in ("x", "y") if not lateral else ("x",):
            ego[k] = _q(ego[k], a.ego_position)
        if lateral:
            ego.pop("y", None)  # the lane says it
    keep: dict[Any, tuple[float, dict]] = {}
    h = math.radians(ego["heading_deg"])
    for v in data["vehicles"]:
        if lateral:
            off = int(round(v["dy"] / LANE_WIDTH))
            if abs(off) > 1:
                continue
            side = 1 if v["dx"] >= 0 else -1
            gap = max(abs(v["dx"]) - VEHICLE_LENGTH, 0.0)
            closing = -side * v["dvx"]
            sector, dist = (off, side), gap
        else:  # bearing relative to the (binned) ego heading: 0 front, 1 at +90 deg (the ego's right in
            # highway-env's y-down frame), 2 back, 3 at -90 deg
            bearing = math.atan2(v["dy"], v["dx"]) - h
            sector = int(((bearing + math.pi / 4) % (2 * math.pi)) // (math.pi / 2))
            dist = math.hypot(v["dx"], v["dy"])
            p = (v["dx"] / max(dist, 1e-6), v["dy"] / max(dist, 1e-6))
            closing = -(p[0] * v["dvx"] + p[1] * v["dvy"])
            crossing = p[0] * v["dvy"] - p[1] * v["dvx"]
        if dist >= a.gap_edges[-1] or (sector in keep and keep[sector][0] <= dist):
            continue
        gi = _class(dist, a.gap_edges) - 1
        gap_rep = 0.5 * (a.gap_edges[gi] + a.gap_edges[gi + 1])
        c_rep = a.closing_reps[_class(closing, a.closing_edges)]
        if lateral:
            off, side = sector
            cls = {"dx": side * (gap_rep + VEHICLE_LENGTH), "dy": off * LANE_WIDTH, "dvx": -side * c_rep, "dvy": 0.0}
        else:
            ang = h + sector * math.pi / 2
            px, py = math.cos(ang), math.sin(ang)
            t_rep = 0.0 if abs(crossing) < a.crossing_speed else math.copysign(5.0, crossing)
            cls = {"dx": gap_rep * px, "dy": gap_rep * py, "dvx": -c_rep * px - t_rep * py, "dvy": -c_rep * py + t_rep * px}
        keep[sector] = (dist, {k: round(x, 2) + 0.0 for k, x in cls.items()})
    vehicles = []
    for sector in sorted(keep):
        v = keep[sector][1]
        _add_derived(v, v["dx"], v["dy"], v["dvx"], v["dvy"], lateral, horizon / metadata["policy_frequency"],
                     Quantization())
        vehicles.append(v)
    return {**data, "ego": ego, "vehicles": vehicles}


QUANTIZE_CHOICES = (False, True, "bins", "sectors")
"""``quantize`` values: exact, bins (``True`` is the same), sectors."""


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
        quantize: ``False`` (exact), ``True`` / ``"bins"`` (default :class:`Quantization`), a
            :class:`Quantization`, ``"sectors"`` (default :class:`SectorAbstraction`) or a
            :class:`SectorAbstraction`.
    """
    if quantize == "sectors" or isinstance(quantize, SectorAbstraction):
        a = quantize if isinstance(quantize, SectorAbstraction) else SectorAbstraction()
        return _sectors(render_online_data(observation, scene, metadata, horizon), metadata, horizon, a)
    if quantize is True or quantize == "bins":
        quantize = Quantization()
    elif not (quantize is False or quantize is None or isinstance(quantize, Quantization)):
        raise ValueError(f"quantize={quantize!r}; allowed: {QUANTIZE_CHOICES} or a Quantization / SectorAbstraction")
    q = quantize or None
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
        _add_derived(v, dx[i], dy[i], dvx[i], dvy[i], lateral, horizon / metadata["policy_frequency"], q)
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


__all__ = ["ACTION_NAMES", "QUANTIZE_CHOICES", "Quantization", "SectorAbstraction", "build_prompt", "extract_online_data", "render_online_data", "summarize"]
