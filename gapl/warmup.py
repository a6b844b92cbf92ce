"""Warm-up dataset for the Simulation-based Effect Grounder (paper: "Warm-up Pre-training").

A uniform random policy drives episodes; at every visited state, o^SIM is computed for **all 5
actions** by :func:`gapl.rollouts.simulate_effects`. One *sample* is one (state, action, o^SIM)
triple, so a state gives 5 samples and the paper's 24k samples are 4.8k states.

Work is split by episode: episode ``e`` is fully determined by ``(seed, e)`` (env reset seed,
random actions, rollout seeds), so the dataset is the same for any number of workers. Each
finished episode is written atomically to ``<out>/chunks/ep<e>.npz``: a killed run resumes by
skipping the chunks on disk, losing at most the episodes that were in flight and never
duplicating one. When the first episodes cover the requested number of states, they are
concatenated in episode order, truncated to exactly ``ceil(samples / 5)`` states and written as
a memory-mapped TensorDict in ``<out>/data`` together with ``<out>/meta.json`` (config, package
versions, counts, timing).

Dataset format (``load_warmup(out)`` returns it), batch size ``[S]``:

============== ================ ==================================================
key            shape / dtype    meaning
============== ================ ==================================================
observation    [S, N, F] f32    Kinematics obs, columns :data:`gapl.envs.FEATURES`
effects        [S, 5, 4] f32    o^SIM per action (mean over K rollouts)
effects_std    [S, 5, 4] f32    spread over the K rollouts (0 when K = 1)
episode        [S] i64          episode index (use it to split train/validation)
step           [S] i64          decision step within the episode
============== ================ ==================================================
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import math
import multiprocessing as mp
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gapl.actions import N_ACTIONS
from gapl.config import ConfigError, check_choice, check_int, check_keys
from gapl.io import atomic_save_npz, atomic_write_json, package_versions, remove_stale_temps
from gapl.rollouts import RolloutConfig, simulate_effects

_ENV_KNOBS = (
    "lanes_count", "vehicles_density", "simulation_frequency", "policy_frequency", "duration", "highway_base",
)


@dataclass
class WarmupConfig:
    """Warm-up job settings (``recipes/config/warmup.yaml`` mirrors these)."""

    scenario: str = "highway"
    samples: int = 24_000  # (state, action) samples; states = ceil(samples / 5)
    horizon: int = 10  # L, decision steps per rollout
    num_rollouts: int = 1  # K, rollouts per (state, action)
    gamma: float = 0.95  # reward discount inside a rollout
    speed_jitter: float = 0.1  # other vehicles' desired-speed perturbation (relative)
    vehicles_count: int = 10  # N, observed vehicles (ego included)
    env: dict[str, Any] = field(default_factory=dict)  # further scenario knobs (lanes_count, ...)
    workers: int = 2  # worker processes (1 = run in this process)
    seed: int = 0
    out: str = "artifacts/warmup/highway"
    max_episode_steps: int = 200  # cap on decision steps per warm-up episode

    def __post_init__(self):
        from gapl.envs import SCENARIOS

        check_choice("scenario", self.scenario, SCENARIOS)
        check_int("samples", self.samples, min_value=1)
        check_int("workers", self.workers, min_value=1, max_value=64)
        check_int("seed", self.seed, min_value=0)
        check_int("vehicles_count", self.vehicles_count, min_value=2, max_value=50)
        check_int("max_episode_steps", self.max_episode_steps, min_value=1)
        if not isinstance(self.out, str) or not self.out:
            raise ConfigError(f"out={self.out!r} must be a non-empty path")
        if not isinstance(self.env, dict):
            raise ConfigError(f"env={self.env!r} must be a mapping of scenario knobs {list(_ENV_KNOBS)}")
        check_keys("env", self.env, _ENV_KNOBS)
        self.rollout_config()  # validates horizon, num_rollouts, gamma, speed_jitter
        self.env_kwargs()  # validates the scenario knobs

    @property
    def states(self) -> int:
        return math.ceil(self.samples / N_ACTIONS)

    def rollout_config(self) -> RolloutConfig:
        return RolloutConfig(self.horizon, self.num_rollouts, self.gamma, True, self.speed_jitter)

    def env_kwargs(self) -> dict[str, Any]:
        from gapl.envs import scenario_config

        kwargs = dict(vehicles_count=self.vehicles_count, **self.env)
        scenario_config(self.scenario, **kwargs)  # raises on a bad knob
        return kwargs

    def identity(self) -> dict[str, Any]:
        """The settings that determine the data (not samples/workers/out)."""
        d = asdict(self)
        for k in ("samples", "workers", "out"):
            d.pop(k)
        return d


# ---------------------------------------------------------------- worker side
_ENV_CACHE: dict[str, Any] = {}


def _episode_seeds(seed: int, episode: int) -> tuple[int, np.random.Generator, np.random.SeedSequence]:
    ss = np.random.SeedSequence([seed, episode])
    reset_ss, action_ss, rollout_ss = ss.spawn(3)
    return int(reset_ss.generate_state(1)[0]), np.random.default_rng(action_ss), rollout_ss


def run_episode(cfg: WarmupConfig, episode: int) -> tuple[int, int]:
    """Generate episode ``episode`` and write its chunk. Returns ``(episode, states)``."""
    from gapl.envs import make_gym_env

    key = json.dumps([cfg.scenario, cfg.env_kwargs()], sort_keys=True)
    if key not in _ENV_CACHE:
        _ENV_CACHE[key] = make_gym_env(cfg.scenario, **cfg.env_kwargs())
    env = _ENV_CACHE[key]
    reset_seed, action_rng, rollout_ss = _episode_seeds(cfg.seed, episode)
    obs, _ = env.reset(seed=reset_seed)
    rcfg = cfg.rollout_config()
    observations, effects, stds = [], [], []
    step_seeds = rollout_ss.spawn(cfg.max_episode_steps)
    for step in range(cfg.max_episode_steps):
        mean, std = simulate_effects(env, None, rcfg, seed=step_seeds[step])
        observations.append(obs)
        effects.append(mean)
        stds.append(std)
        obs, _, terminated, truncated, _ = env.step(int(action_rng.integers(N_ACTIONS)))
        if terminated or truncated:
            break
    n = len(observations)
    atomic_save_npz(
        chunk_path(cfg.out, episode),
        observation=np.stack(observations).astype(np.float32),
        effects=np.stack(effects).astype(np.float32),
        effects_std=np.stack(stds).astype(np.float32),
        step=np.arange(n, dtype=np.int64),
    )
    return episode, n


def _worker_init() -> None:
    import warnings

    warnings.filterwarnings("ignore")


# ---------------------------------------------------------------- main side
def chunk_path(out: str | os.PathLike, episode: int) -> Path:
    return Path(out) / "chunks" / f"ep{episode:06d}.npz"


def _chunks_on_disk(out: str | os.PathLike) -> dict[int, int]:
    if (Path(out) / "chunks").is_dir():  # before any worker starts: a kill -9 mid-write leaves a temp file
        remove_stale_temps(Path(out) / "chunks", "ep*.npz")
    found = {}
    for p in sorted((Path(out) / "chunks").glob("ep*.npz")):
        try:
            with np.load(p) as z:
                found[int(p.stem[2:])] = int(z["step"].shape[0])
        except Exception:  # an unreadable chunk (should not happen: writes are atomic): redo it
            p.unlink()
    return found


def _check_config_on_disk(cfg: WarmupConfig) -> None:
    path = Path(cfg.out) / "warmup_config.json"
    if path.exists():
        on_disk = json.loads(path.read_text())
        if on_disk != json.loads(json.dumps(cfg.identity())):
            diff = sorted(k for k in set(on_disk) | set(cfg.identity()) if on_disk.get(k) != cfg.identity().get(k))
            raise ConfigError(
                f"out={cfg.out!r} holds warm-up data made with another config (fields {diff} differ); "
                "use another out or delete it"
            )
    else:
        atomic_write_json(path, cfg.identity())


def generate_warmup(cfg: WarmupConfig, progress: bool = True) -> Path:
    """Generate (or resume, or reuse) the warm-up dataset described by ``cfg``; returns ``out``."""
    from tqdm.auto import tqdm

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    meta_path = out / "meta.json"
    if meta_path.exists() and (out / "data").exists():
        meta = json.loads(meta_path.read_text())
        if meta.get("identity") == json.loads(json.dumps(cfg.identity())) and meta.get("states") == cfg.states:
            return out
    _check_config_on_disk(cfg)
    t0 = time.time()
    done = _chunks_on_disk(out)
    resumed_from = sum(done.values())
    need = cfg.states

    def covered() -> int:
        total, e = 0, 0
        while e in done and total < need:
            total += done[e]
            e += 1
        return min(total, need)

    bar = tqdm(total=need * N_ACTIONS, unit="sample", desc=f"warm-up {cfg.scenario}", disable=not progress,
               dynamic_ncols=True, smoothing=0.05)
    bar.update(covered() * N_ACTIONS)

    def next_missing(inflight) -> int:
        e = 0
        while e in done or e in inflight:
            e += 1
        return e

    def want_more(inflight) -> bool:
        if covered() >= need:
            return False
        avg = (sum(done.values()) / len(done)) if done else 10.0
        missing_in_prefix = next_missing(inflight) < max(done, default=-1)
        return missing_in_prefix or not inflight or sum(done.values()) + avg * len(inflight) < need

    if cfg.workers == 1:
        while covered() < need:
            e, n = run_episode(cfg, next_missing(set()))
            before = covered()
            done[e] = n
            bar.update((covered() - before) * N_ACTIONS)
    else:
        ctx = mp.get_context("spawn")
        with cf.ProcessPoolExecutor(cfg.workers, mp_context=ctx, initializer=_worker_init) as pool:
            inflight: dict[cf.Future, int] = {}
            try:
                while covered() < need:
                    while len(inflight) < cfg.workers and want_more(set(inflight.values())):
                        e = next_missing(set(inflight.values()))
                        inflight[pool.submit(run_episode, cfg, e)] = e
                    finished, _ = cf.wait(inflight, return_when=cf.FIRST_COMPLETED)
                    for fut in finished:
                        inflight.pop(fut)
                        e, n = fut.result()
                        before = covered()
                        done[e] = n
                        bar.update((covered() - before) * N_ACTIONS)
            finally:
                for fut in inflight:
                    fut.cancel()
    bar.close()
    elapsed = time.time() - t0
    _assemble(cfg, done, elapsed, resumed_from)
    return out


def _assemble(cfg: WarmupConfig, done: dict[int, int], elapsed: float, resumed_from: int) -> None:
    import torch
    from tensordict import TensorDict

    out = Path(cfg.out)
    need = cfg.states
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("observation", "effects", "effects_std", "step", "episode")}
    total, e = 0, 0
    while total < need:
        with np.load(chunk_path(out, e)) as z:
            take = min(int(z["step"].shape[0]), need - total)
            for k in ("observation", "effects", "effects_std", "step"):
                parts[k].append(z[k][:take])
            parts["episode"].append(np.full(take, e, dtype=np.int64))
        total += take
        e += 1
    data = TensorDict(
        {k: torch.from_numpy(np.concatenate(v)) for k, v in parts.items()}, batch_size=[need]
    )
    tmp, final = out / "data.tmp", out / "data"
    if tmp.exists():
        shutil.rmtree(tmp)
    data.memmap_(tmp)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    from gapl.envs import FEATURES, scenario_config

    env_id, env_config = scenario_config(cfg.scenario, **cfg.env_kwargs())
    atomic_write_json(
        out / "meta.json",
        {
            "format": "gapl-warmup-v1",
            "identity": cfg.identity(),
            "config": asdict(cfg),
            "env_id": env_id,
            "env_config": env_config,
            "features": list(FEATURES),
            "states": need,
            "samples": need * N_ACTIONS,
            "episodes": e,
            "seconds_this_run": round(elapsed, 2),
            "states_resumed_from_chunks": resumed_from,
            "versions": package_versions(),
        },
    )


def load_warmup(out: str | os.PathLike):
    """Load a warm-up dataset: returns ``(TensorDict [S], meta dict)``."""
    from tensordict import TensorDict

    out = Path(out)
    if not (out / "meta.json").exists() or not (out / "data").exists():
        raise FileNotFoundError(f"no warm-up dataset at {str(out)!r} (expected meta.json and data/)")
    meta = json.loads((out / "meta.json").read_text())
    return TensorDict.load_memmap(out / "data"), meta
