"""The advice benchmark: how well an effect source tells which action is best (``docs/advice.md``).

GAPL's shaped reward is only as good as the effects it is computed from. This module measures any
*effect source* (anything giving ``[S, 5, 4]`` effects for the states of a truth set: a grounder
checkpoint, an LLM backend through :class:`gapl.llm.evaluator.LLMEffectEvaluator`, the simulator
with one rollout) against many-rollout simulator truth.

**Truth sets** (:class:`TruthConfig`, :func:`generate_truth`, :func:`load_truth`). Behaviour
policies (:data:`BEHAVIOURS`: ``random``, ``idm_mobil`` and, given a ``recipes/gapl_ppo.py``
checkpoint, ``ppo``; all from :mod:`gapl.evaluation.planners`) drive episodes with their own seeds (default
base 1000; warm-up sets use 0 and 1). In each episode a state is sampled every ``stride`` decision
steps from a random offset in ``[0, stride)``, at most ``per_episode`` states, and each of the 5
actions is evaluated with ``K`` perturbed rollouts of length ``L`` (:func:`gapl.effects.rollouts.simulate_effects`,
the grounder's own targets), plus one **independent** rollout per action with other seeds (the
"simulator K = 1" source: the noise ceiling of any learned source trained on K = 1 targets). The
``states`` are split over the policies in equal parts (the first policies get the remainder).

Work is split by (policy, episode): a chunk is fully determined by ``(seed, policy, episode)`` and
the settings, written atomically to ``<out>/chunks/<policy>/ep<e>.npz``; a killed run resumes by
skipping the chunks on disk, and the result is the same for any number of workers. Chunks of a
policy do not depend on the other policies or on ``states``, so a truth set is extended (more
states, or a ``ppo`` policy added) by rerunning with the new settings in the same ``out``. The
assembled set is ``<out>/truth.npz`` + ``<out>/meta.json`` (config, versions, counts, timing):

================= ============== =========================================================
key               shape / dtype  meaning
================= ============== =========================================================
observation       [S, N, F] f32  Kinematics obs, columns :data:`gapl.envs.FEATURES`
effects           [S, 5, 4] f32  truth: mean o^SIM over K rollouts per action
effects_std       [S, 5, 4] f32  spread over the K rollouts
k1_effects        [S, 5, 4] f32  one independent rollout per action (simulator K = 1)
policy            [S] i64        index into ``meta["policies"]``
episode, step     [S] i64        episode of that policy, decision step in it
ego_position      [S, 2] f32     the scene facts the LLM prompt needs (:data:`SCENE_KEYS`)
ego_heading ...   [S]            ... ``speed``, ``ego_lane``, ``lanes_count``, ``can_lane_left/right``
================= ============== =========================================================

**psi** (:func:`psi_values`) is :func:`gapl.decision.utility.psi` with fixed normalisation statistics:
those of a grounder checkpoint (``target_mean`` / ``target_std``: the utility the grounder's
advice enters) when one is given, else mean and std of the truth set's own effects over all
(state, action) pairs. The same statistics score the truth and every source of a report.

**Metrics** (:func:`score_source`), overall and per behaviour policy: argmax-psi agreement with the
truth (the chosen action is one of the truth's psi-best, ties included); mean regret
``psi_truth(best) - psi_truth(chosen)`` next to that of a uniformly random choice and of the best
constant action (the one action with the highest mean truth psi on the scored states); mean per-state Spearman correlation of the 5 psi values; per-effect MAE and R²
over (state, action) pairs; crash Brier score ``mean (p - q)^2`` and expected calibration error
(10 equal-width bins) of the source's crash probability ``p`` against the truth's K-rollout crash
frequency ``q``, and the reliability diagram (:func:`plot_reliability`).
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import math
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gapl.actions import ACTION_NAMES, N_ACTIONS
from gapl.config import ConfigError, check_choice, check_float, check_int
from gapl.effects.functions import EFFECT_NAMES, N_EFFECTS
from gapl.io import atomic_save_npz, atomic_write_bytes, atomic_write_json, package_versions, remove_stale_temps

BEHAVIOURS: tuple[str, ...] = ("random", "idm_mobil", "ppo")
"""Behaviour policies, in the order of their seed code (a chunk's seed is ``(seed, code, episode)``)."""

SCENE_KEYS: tuple[str, ...] = (
    "ego_position", "ego_heading", "speed", "ego_lane", "lanes_count", "can_lane_left", "can_lane_right",
)
"""The env info keys :func:`gapl.llm.prompt.render_online_data` reads besides the observation."""

TRUTH_FORMAT = "gapl-advice-truth-v1"
ARRAY_KEYS: tuple[str, ...] = ("observation", "effects", "effects_std", "k1_effects", "policy", "episode", "step",
                               *SCENE_KEYS)
ECE_BINS = 10


@dataclass
class TruthConfig:
    """Truth-set settings (``truth:`` in ``recipes/config/advice_report.yaml``)."""

    scenario: str = "highway"
    """One of :data:`gapl.envs.SCENARIOS`."""
    states: int = 300
    """States in the set, split equally over ``policies``."""
    policies: list[str] = field(default_factory=lambda: ["random", "idm_mobil"])
    """Behaviour policies (:data:`BEHAVIOURS`); ``ppo`` needs ``checkpoint``."""
    checkpoint: str | None = None
    """``recipes/gapl_ppo.py`` checkpoint.pt driving the ``ppo`` behaviour policy."""
    horizon: int = 10
    """``L``, decision steps per rollout."""
    num_rollouts: int = 8
    """``K``, perturbed rollouts per (state, action) for the truth."""
    gamma: float = 0.95
    """Reward discount inside a rollout."""
    speed_jitter: float = 0.1
    """Other vehicles' desired-speed perturbation (relative), as in the warm-up."""
    continuation: str = "repeat"
    """After a rollout's first step: ``repeat`` the action (the paper), ``idm_mobil`` drives on
    or ``slower`` brakes (:data:`gapl.effects.rollouts.CONTINUATIONS`)."""
    vehicles_count: int = 10
    """``N``, observed vehicles (ego included)."""
    env: dict[str, Any] = field(default_factory=dict)
    """Further scenario knobs (lanes_count, vehicles_density, ...)."""
    seed: int = 1000
    """Seed base of the episodes (warm-up sets use 0, their test sets 1)."""
    stride: int = 3
    """Decision steps between two sampled states of an episode."""
    per_episode: int = 10
    """Cap on sampled states per episode."""
    max_episode_steps: int = 200
    """Cap on decision steps per episode."""
    workers: int = 2
    """Worker processes (1 = in this process)."""
    out: str = "artifacts/advice/highway"
    """Artifact directory (chunks, truth.npz, meta.json)."""

    def __post_init__(self):
        from gapl.envs import SCENARIOS

        check_choice("truth.scenario", self.scenario, SCENARIOS)
        check_int("truth.states", self.states, min_value=1, max_value=1_000_000)
        if isinstance(self.policies, str) or not isinstance(self.policies, (list, tuple)) or not self.policies:
            raise ConfigError(f"truth.policies={self.policies!r} must be a non-empty list of {list(BEHAVIOURS)}")
        self.policies = list(self.policies)
        for p in self.policies:
            check_choice("truth.policies[]", p, BEHAVIOURS)
        if len(set(self.policies)) != len(self.policies):
            raise ConfigError(f"truth.policies={self.policies!r} has duplicates")
        if "ppo" in self.policies:
            if not self.checkpoint:
                raise ConfigError("truth.policies includes 'ppo': set truth.checkpoint=<recipes/gapl_ppo.py checkpoint.pt>")
            if not os.path.isfile(self.checkpoint):
                raise FileNotFoundError(f"truth.checkpoint={self.checkpoint!r} does not exist")
        check_int("truth.horizon", self.horizon, min_value=1, max_value=1000)
        check_int("truth.num_rollouts", self.num_rollouts, min_value=1, max_value=1000)
        check_float("truth.gamma", self.gamma, min_value=0.0, max_value=1.0, min_inclusive=False)
        check_float("truth.speed_jitter", self.speed_jitter, min_value=0.0, max_value=0.5)
        from gapl.effects.rollouts import CONTINUATIONS

        check_choice("truth.continuation", self.continuation, CONTINUATIONS)
        check_int("truth.vehicles_count", self.vehicles_count, min_value=2, max_value=50)
        if not isinstance(self.env, dict):
            raise ConfigError(f"truth.env={self.env!r} must be a mapping of scenario knobs (gapl.envs.scenario_config)")
        check_int("truth.seed", self.seed, min_value=0)
        check_int("truth.stride", self.stride, min_value=1, max_value=1000)
        check_int("truth.per_episode", self.per_episode, min_value=1, max_value=10_000)
        check_int("truth.max_episode_steps", self.max_episode_steps, min_value=1)
        check_int("truth.workers", self.workers, min_value=1, max_value=64)
        if not isinstance(self.out, str) or not self.out:
            raise ConfigError(f"truth.out={self.out!r} must be a non-empty path")
        try:
            self.env_kwargs()
        except (ConfigError, ValueError, TypeError) as err:
            raise ConfigError(f"truth.env: {err}") from err

    def env_kwargs(self) -> dict[str, Any]:
        from gapl.envs import scenario_config

        kwargs = dict(vehicles_count=self.vehicles_count, **self.env)
        scenario_config(self.scenario, **kwargs)  # raises on a bad knob
        return kwargs

    def rollout_config(self, num_rollouts: int | None = None):
        from gapl.effects.rollouts import RolloutConfig

        return RolloutConfig(self.horizon, num_rollouts or self.num_rollouts, self.gamma, True, self.speed_jitter,
                             continuation=self.continuation)

    def quotas(self) -> dict[str, int]:
        """States per policy: ``states`` split equally, the first policies get the remainder."""
        q, r = divmod(self.states, len(self.policies))
        return {p: q + (1 if i < r else 0) for i, p in enumerate(self.policies)}

    def base_identity(self) -> dict[str, Any]:
        """The settings every chunk depends on (not states/policies/checkpoint/workers/out)."""
        d = asdict(self)
        for k in ("states", "policies", "checkpoint", "workers", "out"):
            d.pop(k)
        if d["continuation"] == "repeat":  # the paper's reading: sets made before the option keep their identity
            d.pop("continuation")
        return json.loads(json.dumps(d))

    def policy_identity(self, policy: str) -> dict[str, Any]:
        d = {**self.base_identity(), "policy": policy}
        if policy == "ppo":
            d["checkpoint_sha256"] = _sha256(self.checkpoint)
        return d

    def identity(self) -> dict[str, Any]:
        """Everything that determines the assembled set."""
        return {**self.base_identity(), "states": self.states,
                "policies": {p: self.policy_identity(p) for p in self.policies}}


def _sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ---------------------------------------------------------------- worker side
_CACHE: dict[str, Any] = {}


def _env_and_planner(cfg: TruthConfig, policy: str):
    from gapl.envs import make_gym_env
    from gapl.evaluation.planners import make_planner

    key = json.dumps([cfg.scenario, cfg.env_kwargs(), policy, cfg.checkpoint if policy == "ppo" else None],
                     sort_keys=True)
    if key not in _CACHE:
        env = make_gym_env(cfg.scenario, **cfg.env_kwargs())
        planner = make_planner(policy, scenario=cfg.scenario, vehicles_count=cfg.vehicles_count, env_knobs=dict(cfg.env),
                               checkpoint=cfg.checkpoint if policy == "ppo" else None)
        _CACHE[key] = (env, planner)
    return _CACHE[key]


def episode_seeds(seed: int, policy: str, episode: int):
    """``(env reset seed, planner seed, sampling rng, rollout SeedSequence)`` of one chunk."""
    ss = np.random.SeedSequence([seed, BEHAVIOURS.index(policy), episode])
    reset_ss, planner_ss, sample_ss, rollout_ss = ss.spawn(4)
    return (int(reset_ss.generate_state(1)[0]), int(planner_ss.generate_state(1)[0]),
            np.random.default_rng(sample_ss), rollout_ss)


def run_episode(cfg: TruthConfig, policy: str, episode: int) -> tuple[str, int, int]:
    """Drive episode ``episode`` of ``policy``, evaluate its sampled states, write the chunk.

    Returns ``(policy, episode, states)``."""
    from gapl.effects.rollouts import simulate_effects

    env, planner = _env_and_planner(cfg, policy)
    reset_seed, planner_seed, sample_rng, rollout_ss = episode_seeds(cfg.seed, policy, episode)
    obs, info = env.reset(seed=reset_seed)
    planner.reset(env, planner_seed)
    offset = int(sample_rng.integers(cfg.stride))
    truth_cfg, k1_cfg = cfg.rollout_config(), cfg.rollout_config(1)
    rows: dict[str, list] = {k: [] for k in ARRAY_KEYS if k not in ("policy", "episode")}
    for step in range(cfg.max_episode_steps):
        if step >= offset and (step - offset) % cfg.stride == 0:
            truth_ss, k1_ss = np.random.SeedSequence(rollout_ss.entropy, spawn_key=(*rollout_ss.spawn_key, step)).spawn(2)
            mean, std = simulate_effects(env, None, truth_cfg, seed=truth_ss)
            k1, _ = simulate_effects(env, None, k1_cfg, seed=k1_ss)
            rows["observation"].append(np.asarray(obs, dtype=np.float32))
            rows["effects"].append(mean.astype(np.float32))
            rows["effects_std"].append(std.astype(np.float32))
            rows["k1_effects"].append(k1.astype(np.float32))
            rows["step"].append(step)
            for k in SCENE_KEYS:
                rows[k].append(np.asarray(info[k]))
            if len(rows["step"]) >= cfg.per_episode:
                break
        action = planner.act(env, obs, info)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    n = len(rows["step"])
    arrays = {}
    for k, v in rows.items():
        if n:
            arrays[k] = np.stack(v)
        else:  # an episode that ended before its first sampled step: an empty chunk (still "done")
            arrays[k] = np.zeros((0,), dtype=np.float32)
    arrays["step"] = np.asarray(rows["step"], dtype=np.int64)
    atomic_save_npz(chunk_path(cfg.out, policy, episode), **arrays)
    return policy, episode, n


def _worker_init() -> None:
    import warnings

    os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(1)


# ---------------------------------------------------------------- main side
def chunk_path(out: str | os.PathLike, policy: str, episode: int) -> Path:
    return Path(out) / "chunks" / policy / f"ep{episode:06d}.npz"


def _chunks_on_disk(out: str | os.PathLike, policy: str) -> dict[int, int]:
    d = Path(out) / "chunks" / policy
    found: dict[int, int] = {}
    if not d.is_dir():
        return found
    remove_stale_temps(d, "ep*.npz")  # a kill -9 mid-write leaves a temp file (no worker runs yet)
    for p in sorted(d.glob("ep*.npz")):
        try:
            with np.load(p) as z:
                found[int(p.stem[2:])] = int(z["step"].shape[0])
        except Exception:  # an unreadable chunk (writes are atomic, so only a damaged disk): redo it
            p.unlink()
    return found


def _check_identity_on_disk(cfg: TruthConfig) -> None:
    """Each policy's chunk directory records the settings its chunks were made with."""
    for policy in cfg.policies:
        path = Path(cfg.out) / "chunks" / policy / "identity.json"
        want = cfg.policy_identity(policy)
        if path.exists():
            on_disk = json.loads(path.read_text())
            if on_disk != want:
                diff = sorted(k for k in set(on_disk) | set(want) if on_disk.get(k) != want.get(k))
                raise ConfigError(
                    f"truth.out={cfg.out!r} holds {policy!r} chunks made with other settings (fields {diff} differ: "
                    f"{ {k: on_disk.get(k) for k in diff} } on disk); use another truth.out or delete it")
        else:
            atomic_write_json(path, want)


def _covered(done: dict[int, int], need: int) -> int:
    total, e = 0, 0
    while e in done and total < need:
        total += done[e]
        e += 1
    return min(total, need)


def truth_is_current(cfg: TruthConfig) -> bool:
    """Whether ``cfg.out`` holds an assembled set made with exactly ``cfg``'s settings (it is then reused as is)."""
    out = Path(cfg.out)
    if not ((out / "meta.json").is_file() and (out / "truth.npz").is_file()):
        return False
    try:
        return json.loads((out / "meta.json").read_text()).get("identity") == cfg.identity()
    except (OSError, ValueError):
        return False


def generate_truth(cfg: TruthConfig, progress: bool = True) -> Path:
    """Generate (or resume, or reuse, or extend) the truth set of ``cfg``; returns ``cfg.out``."""
    from tqdm.auto import tqdm

    from gapl.locks import DirLock

    out = Path(cfg.out)
    if truth_is_current(cfg):
        return out
    with DirLock(out, what="truth set directory (truth.out=)"):
        _check_identity_on_disk(cfg)
        t0 = time.time()
        quotas = cfg.quotas()
        done = {p: _chunks_on_disk(out, p) for p in cfg.policies}
        resumed = {p: _covered(done[p], quotas[p]) for p in cfg.policies}

        def covered_all() -> int:
            return sum(_covered(done[p], quotas[p]) for p in cfg.policies)

        bar = tqdm(total=cfg.states, unit="state", desc=f"truth {cfg.scenario}", disable=not progress,
                   dynamic_ncols=True, smoothing=0.05)
        bar.update(covered_all())

        def next_unit(inflight: set[tuple[str, int]]) -> tuple[str, int] | None:
            """The policy furthest behind its quota that may need another episode, and its first missing one."""
            best = None
            for p in cfg.policies:
                need = quotas[p]
                if _covered(done[p], need) >= need:
                    continue
                mine = {e for q, e in inflight if q == p}
                e = 0
                while e in done[p] or e in mine:
                    e += 1
                avg = (sum(done[p].values()) / len(done[p])) if done[p] and sum(done[p].values()) else cfg.per_episode / 2
                gap_in_prefix = e < max(done[p], default=-1)
                expected = sum(done[p].values()) + avg * len(mine)
                if not (gap_in_prefix or not mine or expected < need):
                    continue
                share = _covered(done[p], need) / need
                if best is None or share < best[0]:
                    best = (share, p, e)
            return None if best is None else (best[1], best[2])

        def record(policy: str, e: int, n: int) -> None:
            before = covered_all()
            done[policy][e] = n
            bar.update(covered_all() - before)

        if cfg.workers == 1:
            while covered_all() < cfg.states:
                unit = next_unit(set())
                record(*run_episode(cfg, *unit))
        else:
            ctx = mp.get_context("spawn")
            with cf.ProcessPoolExecutor(cfg.workers, mp_context=ctx, initializer=_worker_init) as pool:
                inflight: dict[cf.Future, tuple[str, int]] = {}
                try:
                    while covered_all() < cfg.states:
                        while len(inflight) < cfg.workers:
                            unit = next_unit(set(inflight.values()))
                            if unit is None:
                                break
                            inflight[pool.submit(run_episode, cfg, *unit)] = unit
                        finished, _ = cf.wait(inflight, return_when=cf.FIRST_COMPLETED)
                        for fut in finished:
                            inflight.pop(fut)
                            record(*fut.result())
                finally:
                    for fut in inflight:
                        fut.cancel()
        bar.close()
        _assemble(cfg, done, time.time() - t0, resumed)
    return out


def _assemble(cfg: TruthConfig, done: dict[str, dict[int, int]], elapsed: float, resumed: dict[str, int]) -> None:
    from gapl.envs import FEATURES, scenario_config

    out = Path(cfg.out)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ARRAY_KEYS}
    episodes = {}
    for pi, policy in enumerate(cfg.policies):
        need, total, e = cfg.quotas()[policy], 0, 0
        while total < need:
            with np.load(chunk_path(out, policy, e)) as z:
                take = min(int(z["step"].shape[0]), need - total)
                if take:
                    for k in ARRAY_KEYS:
                        if k not in ("policy", "episode"):
                            parts[k].append(z[k][:take])
                    parts["policy"].append(np.full(take, pi, dtype=np.int64))
                    parts["episode"].append(np.full(take, e, dtype=np.int64))
            total += take
            e += 1
        episodes[policy] = e
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    atomic_save_npz(out / "truth.npz", **arrays)
    env_id, env_config = scenario_config(cfg.scenario, **cfg.env_kwargs())
    atomic_write_json(out / "meta.json", {
        "format": TRUTH_FORMAT,
        "identity": cfg.identity(),
        "config": asdict(cfg),
        "scenario": cfg.scenario,
        "env_id": env_id,
        "env_config": env_config,
        "features": list(FEATURES),
        "policies": list(cfg.policies),
        "states": cfg.states,
        "states_per_policy": cfg.quotas(),
        "episodes_per_policy": episodes,
        "seconds_this_run": round(elapsed, 2),
        "states_resumed_from_chunks": resumed,
        "rollout_steps_per_state_max": N_ACTIONS * (cfg.num_rollouts + 1) * cfg.horizon,
        "versions": package_versions(),
    })


@dataclass
class TruthSet:
    """A loaded truth set: numpy arrays (module docstring) and ``meta.json``."""

    path: str
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]

    @property
    def scenario(self) -> str:
        return self.meta["scenario"]

    @property
    def policies(self) -> list[str]:
        return list(self.meta["policies"])

    @property
    def states(self) -> int:
        return int(self.arrays["effects"].shape[0])

    @property
    def config(self) -> dict[str, Any]:
        return self.meta["config"]

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]


def load_truth(path: str | os.PathLike) -> TruthSet:
    """Load and check a truth set; ``ConfigError`` names the problem (missing, empty, truncated)."""
    path = Path(path)
    meta_path, data_path = path / "meta.json", path / "truth.npz"
    if not meta_path.is_file() or not data_path.is_file():
        raise FileNotFoundError(f"truth set {str(path)!r}: no meta.json and truth.npz (generate it with "
                                "recipes/advice_report.py or gapl.evaluation.advice.generate_truth)")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != TRUTH_FORMAT:
        raise ConfigError(f"truth set {str(path)!r}: format {meta.get('format')!r}, expected {TRUTH_FORMAT!r}")
    try:
        with np.load(data_path) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as err:  # noqa: BLE001 - a damaged file
        raise ConfigError(f"truth set {str(path)!r}: truth.npz is unreadable ({type(err).__name__}: {err}); "
                          "delete it and regenerate") from err
    missing = [k for k in ARRAY_KEYS if k not in arrays]
    if missing:
        raise ConfigError(f"truth set {str(path)!r}: truth.npz lacks {missing}; regenerate it")
    want = int(meta.get("states", -1))
    if want <= 0 or arrays["effects"].shape[0] == 0:
        raise ConfigError(f"truth set {str(path)!r} is empty (states={want}, {arrays['effects'].shape[0]} rows); "
                          "regenerate it with truth.states >= 1")
    for k in ARRAY_KEYS:
        if arrays[k].shape[0] != want:
            raise ConfigError(f"truth set {str(path)!r} is truncated: meta.json says states={want} but {k} has "
                              f"{arrays[k].shape[0]} rows; delete truth.npz and rerun to reassemble it from its chunks")
    n = int(meta["config"]["vehicles_count"])
    if arrays["effects"].shape[1:] != (N_ACTIONS, N_EFFECTS) or arrays["observation"].shape[1] != n:
        raise ConfigError(f"truth set {str(path)!r}: effects {arrays['effects'].shape} / observation "
                          f"{arrays['observation'].shape} do not match [S, 5, 4] / [S, {n}, F]")
    return TruthSet(str(path), arrays, meta)


# ---------------------------------------------------------------- psi and metrics
def truth_stats(effects: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of effects ``[S, 5, 4]`` over all (state, action) pairs (std floored at 1e-6)."""
    flat = np.asarray(effects, dtype=np.float64).reshape(-1, N_EFFECTS)
    return flat.mean(0), np.maximum(flat.std(0), 1e-6)


def psi_values(effects: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """psi of effects ``[..., 4]`` -> ``[...]`` (:func:`gapl.decision.utility.psi`) as float64 numpy."""
    import torch

    from gapl.decision.utility import psi

    t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
    return psi(t(effects), t(mean), t(std)).numpy()


def _ranks(x: np.ndarray) -> np.ndarray:
    from scipy.stats import rankdata

    return rankdata(x, axis=-1, method="average")


TIE_ATOL = 1e-6
"""psi units: truth actions this close to a state's best psi are tied for best (identical rollouts give equal psi)."""
_SLOWER = ACTION_NAMES.index("SLOWER")


def decision_metrics(pred_psi: np.ndarray, true_psi: np.ndarray) -> dict[str, Any]:
    """Agreement, regret (with random and constant-action baselines) and Spearman of ``[S, 5]`` psi tables.

    The chosen action is ``argmax pred_psi`` (ties: the lowest index). A choice **agrees** when it is psi-best in
    the truth: within :data:`TIE_ATOL` of the row's maximum, so where the truth ties several actions (a lane change
    that cannot happen, e.g. LANE_LEFT on the leftmost lane, is the same rollouts as IDLE) each of them agrees.
    ``best_share`` counts the truth's ``argmax`` (ties: the lowest index). Spearman is the mean over states where
    both rows vary (``spearman_states`` counts them).

    ``braking`` splits the disagreements by what went wrong, the question behind a policy that brakes everywhere:
    ``missed_go``, the source chose SLOWER where SLOWER is not psi-best in the truth (it braked where another
    action is better); ``missed_brake``, it chose another action where SLOWER is psi-best (it went where braking is
    best); ``wrong_go``, it chose a non-best action other than SLOWER where SLOWER is not best either. Each is a
    share of the states, with ``regret_<kind>`` its part of ``regret`` (the three parts sum to the mean regret up to
    :data:`TIE_ATOL`); ``brake_best`` is the share of states where SLOWER is psi-best (ties included)."""
    pred_psi, true_psi = np.asarray(pred_psi, dtype=np.float64), np.asarray(true_psi, dtype=np.float64)
    s = true_psi.shape[0]
    chosen, best = pred_psi.argmax(1), true_psi.argmax(1)
    top = true_psi.max(1)
    regret = top - true_psi[np.arange(s), chosen]
    is_best = top[:, None] - true_psi <= TIE_ATOL  # [S, 5]: the truth's psi-best actions, ties included
    per_action = (top[:, None] - true_psi).mean(0)  # mean regret of always choosing a
    const = int(per_action.argmin())
    rp, rt = _ranks(pred_psi), _ranks(true_psi)
    rp, rt = rp - rp.mean(1, keepdims=True), rt - rt.mean(1, keepdims=True)
    den = np.sqrt((rp**2).sum(1) * (rt**2).sum(1))
    ok = den > 0
    rho = (rp * rt).sum(1)[ok] / den[ok]
    wrong = ~is_best[np.arange(s), chosen]
    brake_best = is_best[:, _SLOWER]
    kinds = {"missed_go": wrong & (chosen == _SLOWER), "missed_brake": wrong & (chosen != _SLOWER) & brake_best,
             "wrong_go": wrong & (chosen != _SLOWER) & ~brake_best}
    braking = {"brake_best": float(brake_best.mean())}
    for kind, m in kinds.items():
        braking[kind] = float(m.mean())
        braking[f"regret_{kind}"] = float(np.where(m, regret, 0.0).sum() / s)
    return {
        "states": int(s),
        "agreement": float((~wrong).mean()),
        "regret": float(regret.mean()),
        "regret_random": float((top[:, None] - true_psi).mean()),
        "agreement_random": float(is_best.mean()),  # a uniformly random action is psi-best with this probability
        "regret_constant": float(per_action[const]),
        "constant_action": ACTION_NAMES[const],
        "agreement_constant": float(is_best[:, const].mean()),
        "spearman": float(rho.mean()) if ok.any() else math.nan,
        "spearman_states": int(ok.sum()),
        "chosen_share": {ACTION_NAMES[a]: float((chosen == a).mean()) for a in range(N_ACTIONS)},
        "best_share": {ACTION_NAMES[a]: float((best == a).mean()) for a in range(N_ACTIONS)},
        # what the shaped reward pays on average for each action (utility_baseline=actions) if the source were the truth
        "truth_advantage": {ACTION_NAMES[a]: float((true_psi[:, a] - true_psi.mean(1)).mean()) for a in range(N_ACTIONS)},
        "braking": braking,
    }


def effect_errors(pred: np.ndarray, truth: np.ndarray) -> dict[str, dict[str, float]]:
    """MAE and R² per effect over all (state, action) pairs (R² nan where the truth is constant)."""
    p = np.asarray(pred, dtype=np.float64).reshape(-1, N_EFFECTS)
    t = np.asarray(truth, dtype=np.float64).reshape(-1, N_EFFECTS)
    out = {}
    for i, name in enumerate(EFFECT_NAMES):
        sst = float(((t[:, i] - t[:, i].mean()) ** 2).sum())
        sse = float(((p[:, i] - t[:, i]) ** 2).sum())
        out[name] = {"mae": float(np.abs(p[:, i] - t[:, i]).mean()), "r2": 1.0 - sse / sst if sst > 0 else math.nan}
    return out


def calibration(p_pred: np.ndarray, q_true: np.ndarray, bins: int = ECE_BINS) -> dict[str, Any]:
    """Crash Brier ``mean (p - q)^2`` and ECE over ``bins`` equal-width bins of ``p`` (clipped to [0, 1]).

    ``q`` is the truth's crash frequency over its K rollouts. ECE = ``sum_b n_b / n |mean p_b - mean q_b|``;
    ``bins_data`` lists ``[count, mean p, mean q]`` per bin (nan means for empty bins)."""
    p = np.clip(np.asarray(p_pred, dtype=np.float64).reshape(-1), 0.0, 1.0)
    q = np.asarray(q_true, dtype=np.float64).reshape(-1)
    idx = np.minimum((p * bins).astype(int), bins - 1)
    table, ece = [], 0.0
    for b in range(bins):
        m = idx == b
        n = int(m.sum())
        if n:
            mp_, mq = float(p[m].mean()), float(q[m].mean())
            ece += n / p.size * abs(mp_ - mq)
            table.append([n, mp_, mq])
        else:
            table.append([0, math.nan, math.nan])
    return {"brier": float(((p - q) ** 2).mean()), "ece": float(ece), "bins": bins, "bins_data": table}


def score_source(pred: np.ndarray, truth: TruthSet, mean: np.ndarray, std: np.ndarray,
                 valid: np.ndarray | None = None) -> dict[str, Any]:
    """All metrics of effects ``pred [S, 5, 4]`` on ``truth``: ``{"overall": ..., "by_policy": {name: ...}}``."""
    pred = np.asarray(pred, dtype=np.float64)
    if pred.shape != truth["effects"].shape:
        raise ConfigError(f"effect source gives {pred.shape}, the truth set {truth.path!r} has {truth['effects'].shape}")
    true_eff = truth["effects"].astype(np.float64)
    pred_psi, true_psi = psi_values(pred, mean, std), psi_values(true_eff, mean, std)

    def block(m: np.ndarray) -> dict[str, Any]:
        out = decision_metrics(pred_psi[m], true_psi[m])
        out["effects"] = effect_errors(pred[m], true_eff[m])
        out["crash"] = calibration(pred[m][..., 1], true_eff[m][..., 1])
        if valid is not None:
            out["valid"] = float(np.asarray(valid)[m].mean())
        return out

    policy = truth["policy"]
    res = {"overall": block(np.ones(truth.states, dtype=bool)), "by_policy": {}}
    for i, name in enumerate(truth.policies):
        m = policy == i
        if m.any():
            res["by_policy"][name] = block(m)
    return res


# ---------------------------------------------------------------- effect sources
def check_grounder(path: str | os.PathLike, scenario: str, vehicles_count: int):
    """Load a grounder checkpoint for ``scenario`` and ``N``; errors name the ``grounder`` field."""
    from gapl.envs import FEATURES
    from gapl.grounder.train import load_grounder

    if not os.path.isfile(path):
        raise FileNotFoundError(f"grounder={str(path)!r} does not exist (recipes/train_grounder.py makes one)")
    try:
        return load_grounder(path, scenario=scenario, n_vehicles=vehicles_count, features=list(FEATURES))
    except ConfigError as err:
        raise ConfigError(f"grounder: {err}") from err


def grounder_effects(path: str | os.PathLike, truth: TruthSet) -> tuple[np.ndarray, Any]:
    """The grounder's effects ``[S, 5, 4]`` on the truth states, and the model (for its statistics)."""
    import torch

    from gapl.grounder.train import predict

    model, _ = check_grounder(path, truth.scenario, int(truth.config["vehicles_count"]))
    pred = predict(model, torch.as_tensor(truth["observation"], dtype=torch.float32)).numpy()
    return pred.astype(np.float64), model


def llm_effects(llm_config: Any, truth: TruthSet, progress: bool = False,
                batch: int = 16) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """o^LLM ``[S, 5, 4]``, validity ``[S]`` and the evaluator's counters, through the normal
    :class:`gapl.llm.evaluator.LLMEffectEvaluator` and the training prompt (horizon = the truth's L)."""
    from tqdm.auto import tqdm

    from gapl.envs import scenario_metadata
    from gapl.llm.evaluator import LLMEffectEvaluator
    from gapl.llm.prompt import render_online_data

    cfg = truth.config
    metadata = scenario_metadata(truth.scenario, vehicles_count=cfg["vehicles_count"], **dict(cfg["env"]))
    horizon = int(cfg["horizon"])
    ev = LLMEffectEvaluator(llm_config)
    try:
        datas = [render_online_data(truth["observation"][i], {k: truth[k][i] for k in SCENE_KEYS}, metadata, horizon,
                                    quantize=llm_config.quantize) for i in range(truth.states)]
        effects, valid = [], []
        for b in tqdm(range(0, len(datas), batch), desc=f"LLM {llm_config.model}", disable=not progress,
                      dynamic_ncols=True):
            e, v = ev.evaluate(datas[b:b + batch], horizon)
            effects.append(e)
            valid.append(v)
        counters = ev.counters.as_dict()
    finally:
        ev.close()
    return np.concatenate(effects).astype(np.float64), np.concatenate(valid), counters


def simulator_effects(truth: TruthSet) -> np.ndarray:
    """The independent single rollout per action stored with the truth (simulator K = 1)."""
    return truth["k1_effects"].astype(np.float64)


# ---------------------------------------------------------------- figures and markdown
def plot_reliability(results: dict[str, dict[str, Any]], path: str | os.PathLike, title: str) -> None:
    """Reliability diagram (mean truth crash frequency against mean predicted crash probability per
    bin, overall) of every source in ``results`` (``{label: score_source(...)}``)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.8, 4.4), dpi=110)
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfect")
    for label, res in results.items():
        c = res["overall"]["crash"]
        pts = [(p, q, n) for n, p, q in c["bins_data"] if n]
        if pts:
            ax.plot([p for p, _, _ in pts], [q for _, q, _ in pts], marker="o", ms=3,
                    label=f"{label} (ECE {c['ece']:.3f})")
    ax.set_xlabel("predicted crash probability (bin mean)")
    ax.set_ylabel("truth crash frequency (bin mean)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _f(x: float, digits: int = 3) -> str:
    return "n/a" if x is None or x != x else f"{x:.{digits}f}"


def _pct(x: float) -> str:
    return "n/a" if x is None or x != x else f"{100 * x:.1f} %"


def render_section(report: dict[str, Any]) -> str:
    """Markdown for one scenario's report (:func:`update_doc` puts it between its markers)."""
    sc = report["scenario"]
    t = report["truth"]
    lines = [f"<!-- section:{sc} -->", f"## {sc}", "",
             f"Command: `{report['command']}`", "",
             f"Truth set `{t['path']}`: {t['states']} states ({', '.join(f'{p} {n}' for p, n in t['states_per_policy'].items())}), "
             f"episode seed base {t['seed']}, K = {t['num_rollouts']} rollouts per action, L = {t['horizon']}, "
             f"continuation {t.get('continuation', 'repeat')}; "
             f"its last generation run: {t['generation_s']} s wall, {t.get('resumed_states', 'n/a')} of {t['states']} states "
             f"taken from chunks already on disk; machine: {report['machine']}. psi statistics: {report['psi_stats']}. "
             f"Report: {report['seconds']} s.", "",
             "| source | agreement | regret | Spearman | crash Brier | crash ECE | valid |",
             "|---|---|---|---|---|---|---|"]
    sources = report["sources"]
    for label, res in sources.items():
        o = res["overall"]
        lines.append(f"| {label} | {_pct(o['agreement'])} | {_f(o['regret'])} | {_f(o['spearman'])} | "
                     f"{_f(o['crash']['brier'])} | {_f(o['crash']['ece'])} | {_pct(o.get('valid', 1.0))} |")
    base = next(iter(sources.values()))["overall"]
    lines += [f"| uniform random choice | {_pct(base['agreement_random'])} | {_f(base['regret_random'])} | — | — | — | — |",
              f"| best constant action ({base['constant_action']}) | {_pct(base['agreement_constant'])} | "
              f"{_f(base['regret_constant'])} | — | — | — | — |", ""]
    lines += ["Argmax-psi agreement / mean regret by behaviour policy (regret baselines: random, best constant):", "",
              "| source | " + " | ".join(t["policies"]) + " |", "|---|" + "---|" * len(t["policies"])]
    for label, res in sources.items():
        cells = [f"{_pct(res['by_policy'][p]['agreement'])} / {_f(res['by_policy'][p]['regret'])}"
                 if p in res["by_policy"] else "n/a" for p in t["policies"]]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    bp = next(iter(sources.values()))["by_policy"]
    cells = [f"{_f(bp[p]['regret_random'])}, {_f(bp[p]['regret_constant'])} ({bp[p]['constant_action']})"
             if p in bp else "n/a" for p in t["policies"]]
    lines += ["| *uniform random, best constant: regret* | " + " | ".join(cells) + " |", ""]
    lines += ["Share of states where each action is psi-best (truth) or chosen (source):", "",
              "| | " + " | ".join(ACTION_NAMES) + " |", "|---|" + "---|" * N_ACTIONS,
              "| truth (K = {}) | ".format(t["num_rollouts"]) + " | ".join(_pct(base["best_share"][a]) for a in ACTION_NAMES)
              + " |"]
    for label, res in sources.items():
        lines.append(f"| {label} | " + " | ".join(_pct(res["overall"]["chosen_share"][a]) for a in ACTION_NAMES) + " |")
    if "truth_advantage" in base:
        lines += ["", "Mean over states of the truth's `psi(a) - mean_b psi(b)`: what the shaped reward "
                  "(`decision.utility_baseline=actions`) pays on average for each action under perfect advice:", "",
                  "| | " + " | ".join(ACTION_NAMES) + " |", "|---|" + "---|" * N_ACTIONS,
                  "| truth | " + " | ".join(f"{base['truth_advantage'][a]:+.2f}" for a in ACTION_NAMES) + " |"]
    if "braking" in base:
        lines += ["", "Where the disagreements are (share of the states / their part of the mean regret): braked where "
                  "another action is psi-best, went where SLOWER is psi-best, another wrong action (SLOWER psi-best in "
                  f"{_pct(base['braking']['brake_best'])} of the states, ties included):", "",
                  "| source | braked, the truth goes | went, the truth brakes | another wrong action |", "|---|---|---|---|"]
        for label, res in sources.items():
            b = res["overall"]["braking"]
            lines.append(f"| {label} | " + " | ".join(f"{_pct(b[k])} / {_f(b['regret_' + k])}"
                                                      for k in ("missed_go", "missed_brake", "wrong_go")) + " |")
    lines += ["", "Per-effect error over (state, action) pairs (MAE / R²):", "",
              "| source | " + " | ".join(EFFECT_NAMES) + " |", "|---|" + "---|" * N_EFFECTS]
    for label, res in sources.items():
        e = res["overall"]["effects"]
        lines.append(f"| {label} | " + " | ".join(f"{_f(e[n]['mae'])} / {_f(e[n]['r2'], 2)}" for n in EFFECT_NAMES)
                     + " |")
    if report.get("figure"):
        lines += ["", f"![crash reliability, {sc}]({report['figure']})"]
    lines += [f"<!-- end:{sc} -->", ""]
    return "\n".join(lines)


DOC_HEADER = "# The advice benchmark\n\n"


def update_doc(doc: str | os.PathLike, scenario: str, section: str) -> None:
    """Replace (or append) the ``<!-- section:<scenario> -->`` ... ``<!-- end:<scenario> -->`` block of ``doc``."""
    doc = Path(doc)
    text = doc.read_text() if doc.exists() else DOC_HEADER
    start, end = f"<!-- section:{scenario} -->", f"<!-- end:{scenario} -->"
    if start in text and end in text:
        text = text[: text.index(start)] + section.rstrip("\n") + text[text.index(end) + len(end):]
    else:
        text = text.rstrip("\n") + "\n\n" + section
    atomic_write_bytes(doc, text.encode())
