"""Evaluation metrics (paper, "Metrics"): collision rate, ADE/FDE against a target trajectory,
env and shaped return, energy and comfort per episode. Definitions: ``docs/metrics.md``.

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
(``T`` = decision steps executed). Energy and comfort reuse :func:`gapl.effects.step_effects`
(``g_e = acc^2 + steer^2``, ``g_c = (acc_t - acc_{t-1})^2``; comfort is a positive *discomfort*
sum, larger is worse, the sign convention of all of gapl).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from gapl.effects import step_effects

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
    crash step reuses the previous command, as :func:`gapl.effects.step_effects` defines.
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
    return RouteReference(lanes=lanes, lane_indices=indices, starts=starts, s0=s0, speed=v_star, dt=dt)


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
               llm_calls: int = 0, llm_prompts: int = 0, extra: dict[str, Any] | None = None) -> EpisodeRecord:
        steps = len(self.rewards)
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
        )


# ------------------------------------------------------------------------------------- summaries

SUMMARY_METRICS: tuple[str, ...] = ("crashed", "ade", "fde", "env_return", "shaped_return", "energy", "comfort",
                                    "steps", "decision_ms", "llm_calls_per_step", "llm_prompts_per_step")
"""Per-episode fields that :func:`summarize` aggregates (``crashed`` -> the collision rate)."""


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
        return {m: mean_std(float(r[m]) if r[m] is not None else None for r in subset) for m in SUMMARY_METRICS}

    seeds = sorted({int(r["seed"]) for r in rows})
    per_seed = {s: agg([r for r in rows if int(r["seed"]) == s]) for s in seeds}
    across = {m: mean_std(per_seed[s][m]["mean"] for s in seeds) for m in SUMMARY_METRICS}
    free = [r for r in rows if not r["crashed"]]
    return {
        "planner": rows[0]["planner"], "scenario": rows[0]["scenario"], "n_episodes": len(rows), "seeds": seeds,
        "collision_rate": collision_rate(r["crashed"] for r in rows),
        "episodes": agg(rows),
        "per_seed": {str(s): {m: v["mean"] for m, v in per_seed[s].items()} for s in seeds},
        "across_seeds": across,
        "collision_free": {m: mean_std(r[m] for r in free) for m in ("ade", "fde", "env_return", "shaped_return")},
    }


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
