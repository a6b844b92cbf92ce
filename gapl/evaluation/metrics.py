"""Evaluation metrics (paper, "Metrics"): collision rate, ADE/FDE against a target trajectory,
env and shaped return, energy and comfort per episode; and whether the episode drove
(:func:`driving_metrics`): success (the scenario's goal without a collision), progress along the
route, mean speed, the action histogram and its entropy. Definitions: ``docs/metrics.md``.

Pure functions work on numpy arrays (positions in metres, world frame, one row per decision
step). :func:`route_reference` builds the **target trajectory** from the env at reset; it depends
only on the scenario and the initial state, never on the method being evaluated:

* the **route centreline**: the ego's initial lane, followed through the road network the way
  highway-env's own lane following does (``RoadNetwork.next_lane``): along the ego's planned
  route where it has one (roundabout, intersection), else along the same lane / nearest lane of
  the next road until the road ends (highway, merge); past the last lane it continues straight
  along the last lane's final heading;
* **advanced at the scenario's reference speed** ``v*`` (:func:`reference_speed`) along arc
  length, one point per decision step ``dt = 1 / policy_frequency``: point ``k`` lies at arc
  length ``s_0 + k v* dt`` on that centreline (lateral offset 0), ``s_0`` being the ego's initial
  longitudinal coordinate on its lane.

ADE and FDE compare the executed positions after steps ``1..T`` with target points ``1..T``
(``T`` = decision steps executed). Energy and comfort reuse :func:`gapl.effects.functions.step_effects`
(``g_e = acc^2 + steer^2``, ``g_c = (acc_t - acc_{t-1})^2``; comfort is a positive *discomfort*
sum, larger is worse, the sign convention of all of gapl).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from gapl.effects.functions import step_effects

# ------------------------------------------------------------------------------------------ errors


def _as_track(name: str, a: Any) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape [T, 2] (x, y in metres), got {list(arr.shape)}")
    return arr


def displacements(trajectory: Any, target: Any) -> np.ndarray:
    """Euclidean distance [m] between matching rows of ``trajectory`` and ``target`` (both ``[T, 2]``)."""
    traj, tgt = _as_track("trajectory", trajectory), _as_track("target", target)
    if traj.shape != tgt.shape:
        raise ValueError(f"trajectory {list(traj.shape)} and target {list(tgt.shape)} must have the same shape")
    return np.linalg.norm(traj - tgt, axis=1)


def ade(trajectory: Any, target: Any) -> float:
    """Average displacement error [m]: mean over the ``T`` rows; NaN for an empty trajectory."""
    d = displacements(trajectory, target)
    return float(d.mean()) if d.size else math.nan


def fde(trajectory: Any, target: Any) -> float:
    """Final displacement error [m]: the distance at the last row; NaN for an empty trajectory."""
    d = displacements(trajectory, target)
    return float(d[-1]) if d.size else math.nan


def collision_rate(crashed: Iterable[bool]) -> float:
    """Fraction of episodes that ended in a collision (NaN for no episodes)."""
    flags = [bool(c) for c in crashed]
    return sum(flags) / len(flags) if flags else math.nan


def energy_comfort(acceleration: Sequence[float], steering: Sequence[float], crashed: Sequence[bool],
                   acceleration0: float = 0.0, steering0: float = 0.0) -> tuple[float, float]:
    """Episode energy ``sum g_e`` and comfort (discomfort) ``sum g_c`` from the per-step commands.

    ``acceleration[t]``, ``steering[t]``, ``crashed[t]``: the ego's command and crash flag after
    decision step ``t``; ``acceleration0``/``steering0``: the command before the first step. The
    crash step reuses the previous command, as :func:`gapl.effects.functions.step_effects` defines.
    """
    if not len(acceleration) == len(steering) == len(crashed):
        raise ValueError("acceleration, steering and crashed must have one entry per step")
    energy = comfort = 0.0
    prev_acc, prev_steer = float(acceleration0), float(steering0)
    for acc, steer, crash in zip(acceleration, steering, crashed):
        g = step_effects(0.0, bool(crash), float(acc), float(steer), prev_acc, prev_steer)
        energy += g[2]
        comfort += g[3]
        if not crash:
            prev_acc, prev_steer = float(acc), float(steer)
    return float(energy), float(comfort)


# ------------------------------------------------------------------------------ target trajectory


def reference_speed(scenario: str, config: dict[str, Any]) -> float:
    """``v*`` [m/s]: the middle of the speed interval the scenario's speed reward maps onto [0, 1].

    highway, merge, intersection: ``reward_speed_range`` (defaults 20-30, 20-30, 7-9 m/s -> 25, 25,
    8); roundabout rewards the meta-action speed index over ``target_speeds`` (default 0, 8, 16
    m/s -> 8).
    """
    if scenario == "roundabout":
        speeds = [float(v) for v in config["action"].get("target_speeds", [0.0, 8.0, 16.0])]
        return 0.5 * (min(speeds) + max(speeds))
    lo, hi = (float(v) for v in config.get("reward_speed_range", [20.0, 30.0]))
    return 0.5 * (lo + hi)


_MAX_LANES = 64  # a route never has more lane segments than this (guards against network cycles)


@dataclass
class RouteReference:
    """The target trajectory of one episode: a lane chain, a start coordinate, a speed and a step.

    Built once at reset by :func:`route_reference`; the road network of highway-env is static, so
    keeping the lane objects is the same as keeping a copy. Lane ``i`` is used from its
    longitudinal coordinate ``starts[i]`` to its end: ``starts[0] = 0``, and a later lane starts at
    the projection of the previous lane's end onto it (where highway-env's vehicles pick it up).
    """

    lanes: list[Any]  # highway-env AbstractLane objects, in driving order
    lane_indices: list[tuple]
    starts: list[float]  # [m] first used longitudinal coordinate on each lane
    s0: float  # [m] ego's initial longitudinal coordinate on lanes[0]
    speed: float  # [m/s] v*
    dt: float  # [s] one decision step
    destination: tuple | None = None  # last road (from, to) of the ego's planned route at reset; None without one

    def point(self, s: float) -> np.ndarray:
        """Centreline point at arc length ``s`` along the chain (``s = s0`` is the ego's start)."""
        for lane, start in zip(self.lanes[:-1], self.starts[:-1]):
            span = max(lane.length - start, 0.0)
            if s <= span:
                return np.asarray(lane.position(start + s, 0.0), dtype=np.float64)
            s -= span
        last, start = self.lanes[-1], self.starts[-1]
        if start + s <= last.length:
            return np.asarray(last.position(start + s, 0.0), dtype=np.float64)
        end = np.asarray(last.position(last.length, 0.0), dtype=np.float64)
        h = float(last.heading_at(last.length))
        return end + (start + s - last.length) * np.array([math.cos(h), math.sin(h)])

    def arc_lengths(self, positions: Any) -> np.ndarray:
        """Arc length [m] along the chain (``s0`` = the ego's start) of each of ``positions`` (``[T, 2]``).

        Each position is projected onto the chain lane nearest to it (lateral offset, plus the distance
        outside the lane's used interval ``[starts[i], length]``), searching only from the lane of the
        previous position onwards, so the route is walked forward (a lane change or a wide turn keeps the
        longitudinal coordinate of the route's own lane). Before the first lane's start and past the last
        lane's end the coordinate extrapolates along that lane.
        """
        pts = _as_track("positions", positions)
        last = len(self.lanes) - 1
        offsets = [0.0]
        for lane, start in zip(self.lanes[:-1], self.starts[:-1]):
            offsets.append(offsets[-1] + max(lane.length - start, 0.0))
        out, first = [], 0
        for p in pts:
            best = None
            for j in range(first, last + 1):
                s, r = (float(v) for v in self.lanes[j].local_coordinates(p))
                lo = self.starts[j] if j > 0 else -math.inf
                hi = self.lanes[j].length if j < last else math.inf
                cost = math.hypot(r, max(lo - s, 0.0, s - hi))
                if best is None or cost < best[0] - 1e-9:
                    best = (cost, j, min(max(s, lo), hi))
            _, first, s = best
            out.append(offsets[first] + s - self.starts[first])
        return np.asarray(out, dtype=np.float64)

    def positions(self, n_steps: int) -> np.ndarray:
        """Target points ``0..n_steps`` as ``[n_steps + 1, 2]``; row ``k`` is at ``s0 + k * speed * dt``."""
        if n_steps < 0:
            raise ValueError(f"n_steps={n_steps} must be >= 0")
        return np.stack([self.point(self.s0 + k * self.speed * self.dt) for k in range(n_steps + 1)])


def route_reference(env: Any, scenario: str | None = None, speed: float | None = None) -> RouteReference:
    """The target trajectory of the episode that ``env`` was just reset into (see the module docstring).

    Args:
        env: a gym env from :func:`gapl.envs.make_gym_env`, a TorchRL env, or a bare highway-env env,
            right after ``reset``.
        scenario: names the scenario for :func:`reference_speed`; read from the env wrapper if omitted.
        speed: override ``v*`` [m/s].
    """
    from gapl.envs import highway_core

    core = highway_core(env)
    if scenario is None:
        scenario = getattr(env, "scenario", None)
        if scenario is None:
            raise ValueError("route_reference needs scenario= for a bare highway-env env")
    ego, network = core.vehicle, core.road.network
    v_star = float(speed) if speed is not None else reference_speed(scenario, core.config)
    dt = 1.0 / float(core.config["policy_frequency"])
    index = tuple(ego.lane_index)
    lane = network.get_lane(index)
    s0 = float(lane.local_coordinates(ego.position)[0])
    indices, lanes, starts = [index], [lane], [0.0]

    def add(next_index):
        end = lanes[-1].position(lanes[-1].length, 0.0)
        nxt = network.get_lane(next_index)
        indices.append(next_index)
        lanes.append(nxt)
        starts.append(float(nxt.local_coordinates(end)[0]))

    if ego.route:  # follow the planned route, resolving unspecified lane ids like highway-env does
        route = [tuple(r) for r in ego.route]
        while route and route[0][:2] != index[:2]:
            route.pop(0)
        for _from, _to, _id in route[1:]:
            prev = indices[-1]
            if _from != prev[1] or len(indices) >= _MAX_LANES:
                break
            end = lanes[-1].position(lanes[-1].length, 0.0)
            _id, _ = network.next_lane_given_next_road(*prev, _to, _id, end)
            add((_from, _to, _id))
    else:  # no route: the road ahead, same lane where the next road has as many lanes, else nearest lane
        rng = np.random.RandomState(0)  # unused by next_lane without a route; fixed for safety
        while len(indices) < _MAX_LANES:
            prev = indices[-1]
            end = lanes[-1].position(lanes[-1].length, 0.0)
            nxt = tuple(network.next_lane(prev, route=None, position=end, np_random=rng))
            if nxt == prev or nxt in indices:
                break
            add(nxt)
    destination = tuple(ego.route[-1][:2]) if ego.route else None
    return RouteReference(lanes=lanes, lane_indices=indices, starts=starts, s0=s0, speed=v_star, dt=dt,
                          destination=destination)


# ------------------------------------------------------------- driving: success, progress, speed, actions

MERGE_END_X: float = 370.0
"""[m] merge-v0 ends an episode once the ego's x exceeds this (``MergeEnv._is_terminated``): the end of the merge zone."""

SUCCESS_RULES: dict[str, str] = {
    "highway": "no collision until the time limit (highway-env's duration, or evaluate's max_steps)",
    "merge": f"no collision and the ego passes the end of the merge zone (x > {MERGE_END_X:g} m)",
    "roundabout": "no collision and the ego leaves the ring by its planned exit (on road nx->nxs or after it)",
    "intersection": "no collision and highway-env's IntersectionEnv.has_arrived (25 m into the exit road)",
}
"""One line per scenario: what ``success`` means (``docs/metrics.md``)."""


def goal_reached(env: Any, scenario: str, reference: RouteReference | None = None) -> bool | None:
    """Whether the ego of ``env`` (its current state) is at the scenario's goal; ``None`` for highway.

    intersection: highway-env's own ``IntersectionEnv.has_arrived(ego)``; roundabout (highway-env has no
    arrival test there): the ego's lane is on the last road of its planned route (``reference.destination``,
    north exit ``nx -> nxs``) or on a road leaving that road's end (``nxs -> nxr``); a vehicle that has taken
    its exit cannot re-enter the ring, so the final state tells whether it ever got there; merge: ego
    ``x > MERGE_END_X``; highway's goal is the time limit, which only the episode's truncation tells.
    """
    from gapl.envs import highway_core

    core = highway_core(env)
    ego = core.vehicle
    if scenario == "intersection":
        return bool(core.has_arrived(ego))
    if scenario == "roundabout":
        if reference is None or reference.destination is None:
            raise ValueError("goal_reached(roundabout) needs the episode's RouteReference with its destination")
        return _on_or_after(tuple(ego.lane_index), reference.destination)
    if scenario == "merge":
        return bool(float(ego.position[0]) > MERGE_END_X)
    if scenario == "highway":
        return None
    raise ValueError(f"scenario={scenario!r} is not one of {list(SUCCESS_RULES)}")


def _on_or_after(lane_index: tuple, destination: tuple) -> bool:
    return tuple(lane_index[:2]) == tuple(destination[:2]) or lane_index[0] == destination[1]


def episode_success(scenario: str, crashed: bool, truncated: bool, arrived: bool | None) -> bool | None:
    """``success`` of one episode (:data:`SUCCESS_RULES`): never with a collision; highway: the episode was
    truncated (reached its time limit); the others: ``arrived`` (:func:`goal_reached` at the last step),
    ``None`` when that is unknown."""
    if scenario not in SUCCESS_RULES:
        raise ValueError(f"scenario={scenario!r} is not one of {list(SUCCESS_RULES)}")
    if crashed:
        return False
    if scenario == "highway":
        return bool(truncated)
    return None if arrived is None else bool(arrived)


def progress(reference: RouteReference, trajectory: Any) -> float:
    """Metres gained along the ego's route: arc length of ``p_T`` minus that of ``p_0`` on the route
    centreline (:meth:`RouteReference.arc_lengths`); 0 for an episode without steps."""
    arc = reference.arc_lengths(trajectory)
    return float(arc[-1] - arc[0]) if arc.size else 0.0


def mean_speed(trajectory: Any, dt: float) -> float:
    """Distance travelled over time [m/s]: ``sum_t ||p_t - p_{t-1}|| / (T dt)`` (chords between decision
    steps); NaN for an episode without steps."""
    traj = _as_track("trajectory", trajectory)
    if dt <= 0:
        raise ValueError(f"dt={dt} must be > 0 (one decision step in seconds)")
    steps = traj.shape[0] - 1
    if steps < 1:
        return math.nan
    return float(np.linalg.norm(np.diff(traj, axis=0), axis=1).sum() / (steps * dt))


def action_counts(actions: Iterable[int]) -> list[int]:
    """How often each of the 5 actions (``gapl.actions.ACTION_NAMES`` order) was executed."""
    from gapl.actions import ACTION_NAMES, N_ACTIONS

    counts = [0] * N_ACTIONS
    for a in actions:
        a = int(a)
        if not 0 <= a < N_ACTIONS:
            raise ValueError(f"action {a} is not an index of {list(ACTION_NAMES)}")
        counts[a] += 1
    return counts


def action_entropy(counts: Sequence[float]) -> float:
    """Shannon entropy [bits] of the action histogram ``counts``: 0 for one action at every step,
    ``log2(5) = 2.32`` for all 5 equally often; NaN for no actions."""
    c = np.asarray(counts, dtype=np.float64)
    if (c < 0).any():
        raise ValueError(f"counts {list(counts)} must be >= 0")
    total = c.sum()
    if total <= 0:
        return math.nan
    p = c[c > 0] / total
    return float(-(p * np.log2(p)).sum()) + 0.0  # + 0.0: no -0.0


def modal_action(counts: Sequence[float]) -> str | None:
    """The name of the most frequent action (lowest index on ties); ``None`` for no actions."""
    from gapl.actions import ACTION_NAMES

    c = list(counts)
    if not c or sum(c) <= 0:
        return None
    return ACTION_NAMES[int(np.argmax(c))]


def driving_metrics(scenario: str, reference: RouteReference, trajectory: Any, actions: Sequence[int], *,
                    crashed: bool, truncated: bool, arrived: bool | None) -> dict[str, Any]:
    """``success``, ``progress``, ``mean_speed``, ``action_counts``, ``action_entropy`` of one episode."""
    counts = action_counts(actions)
    return {"success": episode_success(scenario, crashed, truncated, arrived),
            "progress": progress(reference, trajectory), "mean_speed": mean_speed(trajectory, reference.dt),
            "action_counts": counts, "action_entropy": action_entropy(counts)}


# ------------------------------------------------------------------------------ episode records


@dataclass
class EpisodeRecord:
    """One evaluated episode (one line of ``episodes.jsonl``).

    Lengths/units: ``steps`` decision steps; ``env_return`` sum of highway-env rewards;
    ``shaped_return`` sum of the GAPL shaped reward (None unless a scorer was configured);
    ``ade``/``fde`` [m]; ``energy`` sum g_e; ``comfort`` sum g_c (discomfort, larger is worse);
    ``decision_ms`` mean wall time of the planner's ``act`` per step; ``llm_calls_per_step``
    litellm calls per step (cache misses, retries included); ``llm_prompts_per_step`` prompts the
    planner evaluated per step (cache hits included); ``trajectory``/``target`` ``[steps + 1, 2]``.
    Driving (:func:`driving_metrics`, ``docs/metrics.md``): ``success`` the scenario's goal without a
    collision (:data:`SUCCESS_RULES`), ``progress`` [m] along the route, ``mean_speed`` [m/s] distance
    over time, ``action_counts`` executed actions per index, ``action_entropy`` [bits] of those counts;
    ``None`` (empty counts) in records written before these fields existed.
    """

    planner: str
    scenario: str
    seed: int
    episode: int
    env_seed: int
    steps: int
    crashed: bool
    truncated: bool
    env_return: float
    shaped_return: float | None
    ade: float
    fde: float
    energy: float
    comfort: float
    decision_ms: float
    llm_calls_per_step: float
    llm_prompts_per_step: float
    success: bool | None = None
    progress: float | None = None
    mean_speed: float | None = None
    action_entropy: float | None = None
    action_counts: list[int] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    trajectory: list[list[float]] = field(default_factory=list)
    target: list[list[float]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class EpisodeTracker:
    """Accumulates one episode step by step and turns it into an :class:`EpisodeRecord`.

    Call :meth:`step` after every env step with that step's reward and info (``gapl.envs`` keys).
    """

    def __init__(self, reference: RouteReference, info0: dict[str, Any]):
        self.reference = reference
        self.positions = [np.asarray(info0["ego_position"], dtype=np.float64)]
        self.acc0 = float(info0["ego_acceleration"])
        self.steer0 = float(info0["ego_steering"])
        self.rewards: list[float] = []
        self.shaped: list[float] = []
        self.accs: list[float] = []
        self.steers: list[float] = []
        self.crashes: list[bool] = []
        self.actions: list[int] = []
        self.decision_s: list[float] = []

    def step(self, action: int, reward: float, info: dict[str, Any], decision_s: float = 0.0,
             shaped_reward: float | None = None) -> None:
        self.actions.append(int(action))
        self.rewards.append(float(reward))
        if shaped_reward is not None:
            self.shaped.append(float(shaped_reward))
        self.positions.append(np.asarray(info["ego_position"], dtype=np.float64))
        self.accs.append(float(info["ego_acceleration"]))
        self.steers.append(float(info["ego_steering"]))
        self.crashes.append(bool(info["crashed"]))
        self.decision_s.append(float(decision_s))

    def finish(self, *, planner: str, scenario: str, seed: int, episode: int, env_seed: int, truncated: bool,
               llm_calls: int = 0, llm_prompts: int = 0, extra: dict[str, Any] | None = None,
               arrived: bool | None = None) -> EpisodeRecord:
        """The record; ``arrived``: :func:`goal_reached` after the last step (needed for ``success`` on
        intersection and roundabout; merge falls back on the last ``ego_position``)."""
        steps = len(self.rewards)
        if arrived is None and scenario == "merge":
            arrived = bool(float(self.positions[-1][0]) > MERGE_END_X)
        traj = np.stack(self.positions)
        target = self.reference.positions(steps)
        energy, comfort = energy_comfort(self.accs, self.steers, self.crashes, self.acc0, self.steer0)
        per_step = 1.0 / steps if steps else 0.0
        return EpisodeRecord(
            planner=planner, scenario=scenario, seed=int(seed), episode=int(episode), env_seed=int(env_seed),
            steps=steps, crashed=any(self.crashes), truncated=bool(truncated), env_return=float(sum(self.rewards)),
            shaped_return=float(sum(self.shaped)) if len(self.shaped) == steps and steps else None,
            ade=ade(traj[1:], target[1:]), fde=fde(traj[1:], target[1:]), energy=energy, comfort=comfort,
            decision_ms=1000.0 * float(np.mean(self.decision_s)) if steps else 0.0,
            llm_calls_per_step=llm_calls * per_step, llm_prompts_per_step=llm_prompts * per_step,
            actions=list(self.actions), trajectory=np.round(traj, 4).tolist(), target=np.round(target, 4).tolist(),
            extra=dict(extra or {}),
            **driving_metrics(scenario, self.reference, traj, self.actions, crashed=any(self.crashes),
                              truncated=bool(truncated), arrived=arrived),
        )


DRIVING_FIELDS: tuple[str, ...] = ("success", "progress", "mean_speed", "action_entropy", "action_counts")
"""The :class:`EpisodeRecord` fields of :func:`driving_metrics`."""


def _has_driving(row: dict[str, Any]) -> bool:
    return all(row.get(f) is not None for f in DRIVING_FIELDS) and bool(row.get("action_counts"))


def recompute_driving(rows: Sequence[dict[str, Any]], scenario: str, env: dict[str, Any] | None = None,
                      start_tolerance: float = 0.01) -> list[dict[str, Any]]:
    """The driving fields of episode records written before those fields existed, from what they hold.

    Records that have every field come back unchanged; the others as copies with what can be
    recomputed exactly, and ``extra["recomputed"]`` naming those fields:

    * ``action_counts``/``action_entropy``: from ``actions``;
    * ``mean_speed``: from ``trajectory`` and the scenario's decision step (``env`` knobs or the defaults);
    * ``success``: highway from ``crashed``/``truncated``; merge from the last position; intersection
      from ``crashed``/``truncated`` (an intersection episode that ends neither by a collision nor by
      the time limit ended by highway-env's arrival test, with ``offroad_terminal`` off, as here);
    * ``progress`` and roundabout ``success`` need the route: only with ``env``
      (``{"vehicles_count", "knobs"}`` of the evaluation, its ``summary.json`` config): the env is reset
      at the record's ``env_seed``, and the result is kept only when the ego starts within
      ``start_tolerance`` m of the recorded ``p_0``. Roundabout: the lane nearest the last position, with the
      last step's chord as heading, must be on or after the planned exit (:func:`goal_reached`).

    What cannot be recomputed stays ``None`` (tables show ``n/a``).
    """
    from gapl.envs import scenario_config

    if scenario not in SUCCESS_RULES:
        raise ValueError(f"scenario={scenario!r} is not one of {list(SUCCESS_RULES)}")
    knobs = dict((env or {}).get("knobs") or {})
    n_obs = int((env or {}).get("vehicles_count") or 10)
    _, config = scenario_config(scenario, vehicles_count=n_obs, **knobs)
    dt = 1.0 / float(config["policy_frequency"])
    gym_env = None
    out = []
    for row in rows:
        if _has_driving(row):
            out.append(row)
            continue
        r, done = dict(row), []
        r["extra"] = dict(row.get("extra") or {})
        acts = r.get("actions")
        if acts is not None and (len(acts) or not r.get("steps")):
            r["action_counts"] = action_counts(acts)
            ent = action_entropy(r["action_counts"])
            r["action_entropy"] = None if math.isnan(ent) else ent
            done += ["action_counts", "action_entropy"]
        traj = np.asarray(r.get("trajectory") or [], dtype=np.float64).reshape(-1, 2)
        if traj.shape[0] >= 2:
            r["mean_speed"] = mean_speed(traj, dt)
            done.append("mean_speed")
        crashed, truncated = r.get("crashed"), r.get("truncated")
        if scenario == "highway" and crashed is not None and truncated is not None:
            r["success"] = episode_success(scenario, bool(crashed), bool(truncated), None)
        elif scenario == "merge" and crashed is not None and traj.shape[0]:
            r["success"] = episode_success(scenario, bool(crashed), False, bool(traj[-1, 0] > MERGE_END_X))
        elif (scenario == "intersection" and crashed is not None and truncated is not None
              and not config.get("offroad_terminal", False)):
            r["success"] = episode_success(scenario, bool(crashed), bool(truncated), not truncated)
        if r.get("success") is not None:
            done.append("success")
        if env is not None and r.get("env_seed") is not None and traj.shape[0]:
            if gym_env is None:
                from gapl.envs import make_gym_env

                gym_env = make_gym_env(scenario, vehicles_count=n_obs, **knobs)
            gym_env.reset(seed=int(r["env_seed"]))
            core = gym_env.unwrapped
            if float(np.linalg.norm(np.asarray(core.vehicle.position) - traj[0])) <= start_tolerance:
                ref = route_reference(gym_env, scenario)
                r["progress"] = progress(ref, traj)
                done.append("progress")
                if scenario == "roundabout" and crashed is not None and ref.destination is not None:
                    chord = traj[-1] - traj[-2] if traj.shape[0] >= 2 else np.zeros(2)
                    heading = math.atan2(chord[1], chord[0]) if np.linalg.norm(chord) > 1e-6 else None
                    lane = core.road.network.get_closest_lane_index(traj[-1], heading)
                    r["success"] = episode_success(scenario, bool(crashed), False,
                                                   _on_or_after(tuple(lane), ref.destination))
                    done.append("success")
        if done:
            r["extra"]["recomputed"] = done
        out.append(r)
    if gym_env is not None:
        gym_env.close()
    return out


# ------------------------------------------------------------------------------------- summaries

SUMMARY_METRICS: tuple[str, ...] = ("crashed", "success", "progress", "mean_speed", "action_entropy", "ade", "fde",
                                    "env_return", "shaped_return", "energy", "comfort", "steps", "decision_ms",
                                    "llm_calls_per_step", "llm_prompts_per_step")
"""Per-episode fields that :func:`summarize` aggregates (``crashed`` -> the collision rate, ``success`` -> the
success rate); a field a record lacks (written before it existed) or holds as None is left out."""

RATE_METRICS: tuple[str, ...] = ("crashed", "success")
"""Per-episode 0/1 fields: their 95 % interval over episodes is Wilson's score interval."""


def mean_std(values: Iterable[float | None]) -> dict[str, float | int | None]:
    """``{"mean", "std", "n"}`` of the non-None, finite values; ``std`` with ddof=1 (0 for n=1)."""
    v = np.asarray([float(x) for x in values if x is not None and math.isfinite(float(x))], dtype=np.float64)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0, "n": int(v.size)}


def summarize(records: Sequence[EpisodeRecord | dict[str, Any]]) -> dict[str, Any]:
    """Means and stds of :data:`SUMMARY_METRICS` over episodes, per seed, and across seed means.

    ``episodes``: over all episodes (``crashed`` mean = collision rate); ``seeds``: the mean of
    each seed's episodes, then mean and std over seeds (the paper's "mean over runs");
    ``collision_free``: ADE/FDE/returns over the episodes without a collision (an early crash
    shortens the trajectory, which can only lower ADE/FDE).
    """
    rows = [r.to_json() if isinstance(r, EpisodeRecord) else dict(r) for r in records]
    if not rows:
        raise ValueError("summarize needs at least one episode record")

    def agg(subset):
        return {m: mean_std(float(r[m]) if r.get(m) is not None else None for r in subset) for m in SUMMARY_METRICS}

    seeds = sorted({int(r["seed"]) for r in rows})
    per_seed = {s: agg([r for r in rows if int(r["seed"]) == s]) for s in seeds}
    across = {m: mean_std(per_seed[s][m]["mean"] for s in seeds) for m in SUMMARY_METRICS}
    free = [r for r in rows if not r["crashed"]]
    episodes = agg(rows)
    return {
        "planner": rows[0]["planner"], "scenario": rows[0]["scenario"], "n_episodes": len(rows), "seeds": seeds,
        "collision_rate": collision_rate(r["crashed"] for r in rows),
        "success_rate": episodes["success"]["mean"],
        "episodes": episodes,
        "per_seed": {str(s): {m: v["mean"] for m, v in per_seed[s].items()} for s in seeds},
        "across_seeds": across,
        "ci95": {"episodes": {m: _interval(m, episodes[m], rows) for m in SUMMARY_METRICS},
                 "across_seeds": {m: _t_interval(across[m]) for m in SUMMARY_METRICS}},
        "actions": action_histogram(rows),
        "collision_free": {m: mean_std(r[m] for r in free) for m in ("ade", "fde", "env_return", "shaped_return")},
    }


def driving_summary(records: Sequence[EpisodeRecord | dict[str, Any]]) -> dict[str, Any]:
    """The driving metrics of ``records`` in one place (the main job's summary): ``success_rate`` with its
    Wilson 95 % interval, mean ± std (and t interval) of ``progress`` [m], ``mean_speed`` [m/s] and
    ``action_entropy`` [bits] over episodes, and the pooled action histogram with its modal action."""
    rows = [r.to_json() if isinstance(r, EpisodeRecord) else dict(r) for r in records]
    out: dict[str, Any] = {"episodes": len(rows)}
    flags = [bool(r["success"]) for r in rows if r.get("success") is not None]
    out["success_rate"] = sum(flags) / len(flags) if flags else None
    ci = _interval("success", {}, rows)
    out["success_ci95"] = ci
    for m in ("progress", "mean_speed", "action_entropy"):
        stat = mean_std(r.get(m) for r in rows)
        out[m] = {**stat, "ci95": _t_interval(stat)}
    hist = action_histogram(rows)
    out["actions"] = {k: hist[k] for k in ("names", "counts", "fractions", "modal", "entropy_bits")}
    out["actions_text"] = format_histogram(hist, top=5)
    return out


def _t_interval(stat: dict[str, Any]) -> list[float] | None:
    from gapl.experiments.tables import confidence_interval

    ci = confidence_interval(stat)
    return None if ci is None else [float(ci[0]), float(ci[1])]


def _interval(metric: str, stat: dict[str, Any], rows: Sequence[dict[str, Any]]) -> list[float] | None:
    """95 % interval over episodes: Wilson's for the 0/1 :data:`RATE_METRICS`, Student's t for the others."""
    from gapl.experiments.tables import wilson_interval

    if metric in RATE_METRICS:
        flags = [bool(r[metric]) for r in rows if r.get(metric) is not None]
        ci = wilson_interval(sum(flags), len(flags))
        return None if ci is None else [float(ci[0]), float(ci[1])]
    return _t_interval(stat)


def action_histogram(records: Sequence[EpisodeRecord | dict[str, Any]]) -> dict[str, Any]:
    """The executed actions pooled over ``records``: ``counts`` and ``fractions`` per action (``names``
    order), the ``modal`` action, the pooled histogram's ``entropy_bits``, and ``per_seed`` counts.

    A record's counts are its ``action_counts``, else counted from its ``actions`` list (records written
    before ``action_counts`` existed still hold the actions).
    """
    from gapl.actions import ACTION_NAMES, N_ACTIONS

    total, per_seed = [0] * N_ACTIONS, {}
    for r in records:
        r = r.to_json() if isinstance(r, EpisodeRecord) else r
        counts = r.get("action_counts") or action_counts(r.get("actions") or [])
        seed = per_seed.setdefault(str(int(r.get("seed", 0))), [0] * N_ACTIONS)
        for i, c in enumerate(counts):
            total[i] += int(c)
            seed[i] += int(c)
    n = sum(total)
    entropy = action_entropy(total)
    return {"names": list(ACTION_NAMES), "counts": total, "fractions": [c / n if n else None for c in total],
            "modal": modal_action(total), "entropy_bits": None if math.isnan(entropy) else entropy,
            "per_seed": per_seed}


def format_histogram(hist: dict[str, Any] | None, top: int = 2) -> str:
    """``"SLOWER 88 %, IDLE 12 %"``: the ``top`` most frequent actions of :func:`action_histogram`; ``n/a``."""
    if not hist or not sum(hist.get("counts") or []):
        return "n/a"
    order = sorted(range(len(hist["counts"])), key=lambda i: (-hist["counts"][i], i))
    n = sum(hist["counts"])
    return ", ".join(f"{hist['names'][i]} {100 * hist['counts'][i] / n:.0f} %" for i in order[:top]
                     if hist["counts"][i])


def plot_trajectories(records: Sequence[EpisodeRecord | dict[str, Any]], path: str, title: str = "") -> None:
    """One panel per record: the target trajectory (route centreline at ``v*``) and the executed one,
    with matching steps joined, so each grey segment is one displacement of the ADE."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gapl.io import atomic_write_bytes

    rows = [r.to_json() if isinstance(r, EpisodeRecord) else dict(r) for r in records]
    fig, axes = plt.subplots(1, len(rows), figsize=(4.2 * len(rows), 4.2), squeeze=False)
    for ax, r in zip(axes[0], rows):
        traj, tgt = np.asarray(r["trajectory"]), np.asarray(r["target"])
        for p, q in zip(traj[1:], tgt[1:]):
            ax.plot([p[0], q[0]], [p[1], q[1]], color="0.7", lw=0.8, zorder=1)
        ax.plot(tgt[:, 0], tgt[:, 1], "o-", color="k", ms=3, lw=1.2, label="target", zorder=2)
        ax.plot(traj[:, 0], traj[:, 1], "o-", color="tab:red", ms=3, lw=1.2, label=f"executed ({r['planner']})",
                zorder=3)
        ax.plot(*traj[0], "s", color="tab:blue", ms=6, label="start", zorder=4)
        end = "collision" if r["crashed"] else "end"
        ax.set_title(f"{r['scenario']}: ADE {r['ade']:.1f} m, FDE {r['fde']:.1f} m\n{r['steps']} steps, {end}",
                     fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.invert_yaxis()  # highway-env draws y downwards
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
