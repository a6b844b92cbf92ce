"""Warm-up dataset for the Simulation-based Effect Grounder (paper: "Warm-up Pre-training").

A uniform random policy drives episodes (``behaviour=random``, the paper's; ``mixed``:
:data:`WARMUP_BEHAVIOURS`); at every visited state, o^SIM is computed for **all 5
actions** by :func:`gapl.effects.rollouts.simulate_effects`. One *sample* is one (state, action, o^SIM)
triple, so a state gives 5 samples and the paper's 24k samples are 4.8k states.

Work is split by episode: episode ``e`` is fully determined by ``(seed, e)`` (env reset seed,
random actions, rollout seeds), so the dataset is the same for any number of workers. Each
finished episode is written atomically to ``<out>/chunks/ep<e>.npz``: a killed run resumes by
skipping the chunks on disk, losing at most the episodes that were in flight and never
duplicating one. When the first episodes cover the requested number of states, they are
concatenated in episode order, truncated to exactly ``ceil(samples / 5)`` states and written as
a memory-mapped TensorDict in ``<out>/data`` together with ``<out>/meta.json`` (config, package
versions, counts, timing, and the size and SHA-256 of every file under ``data/``).

Integrity: :func:`load_warmup` checks every data file's size and SHA-256 against ``meta.json``
before it maps them (a truncated or overwritten memmap is never read, and never "repaired" by
being zero-filled) and raises :class:`WarmupDataError` naming the file and what to do.
:func:`generate_warmup` runs the same check on an existing dataset and rebuilds a damaged one
(``meta.json`` or ``data/``) from the chunks. Every chunk is read member by member (each member's
zip CRC and the shapes are checked) before it is used; a damaged chunk is deleted and its episode
generated again, which gives the same data (it depends on ``(seed, episode)`` only).

Concurrency: a run that writes (generates, resumes or rebuilds) holds a :class:`gapl.locks.DirLock`
on ``out``; a second writer gets a ``LockedError`` naming the holder. Reading a finished dataset
takes no lock.

Interrupts: with ``workers > 1`` the episodes run in a process pool. SIGINT (Ctrl-C) and SIGTERM
to the main process stop the pool's workers before the main process exits (SIGTERM exits with
code 143; the finished chunks are kept, rerun to resume). On Linux each worker also asks the
kernel (``prctl(PR_SET_PDEATHSIG, SIGKILL)``) to kill it when the main process dies, so even a
``kill -9`` of the main process leaves no worker behind; on other systems that last case is not
covered.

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
import dataclasses
import hashlib
import json
import logging
import math
import multiprocessing as mp
import os
import shutil
import signal
import sys
import threading
import time
import zipfile
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gapl.actions import N_ACTIONS
from gapl.config import ConfigError, check_choice, check_config, check_keys, option
from gapl.effects.rollouts import CONTINUATIONS, RolloutConfig, simulate_effects
from gapl.io import atomic_save_npz, atomic_write_json, package_versions, remove_stale_temps
from gapl.locks import DirLock

log = logging.getLogger("gapl.effects.warmup")

FORMAT = "gapl-warmup-v2"  # v2: meta.json lists the size and SHA-256 of every data file
CHUNK_KEYS = ("observation", "effects", "effects_std", "step")
DATA_KEYS = ("observation", "effects", "effects_std", "step", "episode")


class WarmupDataError(ConfigError):
    """A warm-up dataset on disk is damaged or incomplete; the message names the file (``problem``)
    and what to do (``fix``)."""

    def __init__(self, problem: str, fix: str = ""):
        super().__init__(f"{problem}; {fix}" if fix else problem)  # one argument: the error pickles
        self.problem, self.fix = problem, fix

WARMUP_BEHAVIOURS = ("random", "mixed")
"""Who drives the warm-up episodes: ``random`` (the paper: a uniform random policy) or ``mixed``
(even episodes random, odd episodes highway-env's IDM/MOBIL driver with ``epsilon`` random actions:
the states an ordinary, moving driver visits, which a random policy rarely reaches)."""

WARMUP_DRIVERS = ("idm_mobil", "greedy")
"""Who drives the odd episodes of ``behaviour=mixed``: ``idm_mobil`` (highway-env's IDM/MOBIL driver) or ``greedy``
(:class:`gapl.evaluation.planners.GreedyPlanner` over the grounder ``driver_grounder``: the states that grounder's
advice leads a car into, e.g. waiting before a junction, which neither a random nor an IDM/MOBIL driver reaches;
one round of data aggregation when the next grounder is trained on them)."""

_PAPER_READING = {"behaviour": "random", "epsilon": 0.2, "common_seeds": False, "continuation": "repeat",
                  "driver": "idm_mobil", "driver_grounder": None}
"""Options beyond the paper's warm-up recipe, at the values that reproduce it: left out of a
dataset's identity there, so a ``meta.json`` without these fields matches the paper-reading config."""

def _scenarios() -> tuple[str, ...]:
    from gapl.envs import SCENARIOS

    return tuple(SCENARIOS)


_ENV_KNOBS = (
    "lanes_count", "vehicles_density", "simulation_frequency", "policy_frequency", "duration", "highway_base",
    "fast_sim", "see_behind",
)


@dataclass
class WarmupConfig:
    """Warm-up job settings (``recipes/config/warmup.yaml`` composes their defaults, :data:`SCHEMA_NAME`);
    checked on construction (the ranges of ``horizon``, ``num_rollouts``, ``gamma`` and ``speed_jitter`` are
    :class:`gapl.effects.rollouts.RolloutConfig`'s; the scenario knobs: :func:`gapl.envs.scenario_config`)."""

    scenario: str = option("highway", "highway | merge | roundabout | intersection", choices=_scenarios())
    samples: int = option(24_000, "(state, action) samples, the paper's warm-up size; states = ceil(samples / 5)",
                          min=1)
    horizon: int = option(10, "L, decision steps per rollout (paper: 8, 10, 12, 16)", min=1, max=1000)
    num_rollouts: int = option(1, "K, stochastic rollouts per (state, action); targets are their mean", min=1,
                               max=1000)
    gamma: float = option(0.95, "reward discount inside a rollout", min=0.0, max=1.0, min_inclusive=False)
    speed_jitter: float = option(0.1, "other vehicles' desired speed re-drawn within +-speed_jitter (relative) per "
                                 "rollout", min=0.0, max=0.5)
    vehicles_count: int = option(10, "N, observed vehicles including the ego", min=2, max=50)
    env: dict[str, Any] = option(default_factory=dict, doc="more scenario knobs: lanes_count (2,3,4), vehicles_density, "
                                 "simulation_frequency, policy_frequency, duration, highway_base, fast_sim; "
                                 "grid: {knob: [values]} (gapl.envs.grid.EnvGrid)")
    workers: int = option(2, "worker processes (1: run in this process)", min=1, max=64)
    seed: int = option(0, "episode seed base", min=0)
    out: str = option("artifacts/warmup/highway", "the dataset's directory (recipes/warmup.py: "
                      "artifacts/warmup/<scenario>)")
    max_episode_steps: int = option(200, "cap on decision steps per warm-up episode", min=1)
    behaviour: str = option("random", "random (the paper: uniform random actions) | mixed (every other episode "
                            "IDM/MOBIL with epsilon random actions)", choices=WARMUP_BEHAVIOURS)
    epsilon: float = option(0.2, "behaviour=mixed: random-action chance in the driven (odd) episodes", min=0.0,
                            max=1.0)
    driver: str = option("idm_mobil", "behaviour=mixed: who drives the odd episodes: idm_mobil (highway-env's "
                         "IDM/MOBIL) | greedy (argmax psi of driver_grounder's effects)", choices=WARMUP_DRIVERS)
    driver_grounder: str | None = option(None, "driver=greedy: the grounder.pt whose advice drives (same "
                                            "scenario and vehicles_count)")
    common_seeds: bool = option(False, "true: the 5 actions of a state share their rollouts' perturbation seeds "
                                "(RolloutConfig)")
    continuation: str = option("repeat", "after a rollout's first step: repeat the action (the paper) | idm_mobil "
                               "(highway-env's IDM/MOBIL driver drives on) | slower (the ego brakes; RolloutConfig)",
                               choices=CONTINUATIONS)

    def __post_init__(self):
        check_config(self)

    def check(self) -> None:
        """The env knobs, the rollout settings and the grid (rules beyond one field's type and range)."""
        if not isinstance(self.env, dict):
            raise ConfigError(f"env={self.env!r} must be a mapping of scenario knobs {list(_ENV_KNOBS)}")
        check_keys("env", self.env, _ENV_KNOBS + ("grid",))
        if self.driver == "greedy":
            if self.behaviour != "mixed":
                raise ConfigError(f"driver=greedy needs behaviour=mixed (got behaviour={self.behaviour!r}; allowed: "
                                  f"{list(WARMUP_BEHAVIOURS)})")
            if not self.driver_grounder:
                raise ConfigError("driver=greedy needs driver_grounder=<a grounder.pt> (recipes/train_grounder.py)")
            if not Path(self.driver_grounder).is_file():
                raise ConfigError(f"driver_grounder={self.driver_grounder!r}: no such file")
        elif self.driver_grounder is not None:
            raise ConfigError(f"driver_grounder is used by driver=greedy only (got driver={self.driver!r})")
        self.rollout_config()  # validates horizon, num_rollouts, gamma, speed_jitter
        self.env_kwargs()  # validates the scenario knobs
        grid = self.env_grid()
        if grid is not None:  # plain lists: identity() and meta.json store it
            self.env = {**self.env, "grid": grid.to_mapping()}

    @property
    def states(self) -> int:
        return math.ceil(self.samples / N_ACTIONS)

    def rollout_config(self) -> RolloutConfig:
        return RolloutConfig(self.horizon, self.num_rollouts, self.gamma, True, self.speed_jitter, self.common_seeds,
                             self.continuation)

    def env_kwargs(self) -> dict[str, Any]:
        from gapl.envs import scenario_config

        kwargs = dict(vehicles_count=self.vehicles_count, **{k: v for k, v in self.env.items() if k != "grid"})
        scenario_config(self.scenario, **kwargs)  # raises on a bad knob
        return kwargs

    def env_grid(self):
        """``env["grid"]`` as a validated :class:`gapl.envs.grid.EnvGrid` (``ConfigError`` naming
        ``env.grid.<knob>``), or ``None``. Each warm-up episode then runs in the cell drawn from its
        reset seed (:func:`gapl.envs.grid.seeded_cell_index`), so a smaller dataset stays a prefix of a
        larger one."""
        if self.env.get("grid") is None:
            return None
        from gapl.envs.grid import EnvGrid

        knobs = self.env_kwargs()
        return EnvGrid.from_mapping(self.env["grid"], self.scenario, vehicles_count=knobs.pop("vehicles_count"),
                                    knobs=knobs, field="env.grid")

    def episode_cell(self, episode: int) -> int | None:
        """The grid cell index of warm-up episode ``episode`` (``None`` without a grid)."""
        grid = self.env_grid()
        if grid is None:
            return None
        from gapl.envs.grid import seeded_cell_index

        return seeded_cell_index(grid, _episode_seeds(self.seed, episode)[0])

    def identity(self) -> dict[str, Any]:
        """The settings that determine the data (not samples/workers/out)."""
        d = asdict(self)
        for k in ("samples", "workers", "out"):
            d.pop(k)
        d["env"] = {k: v for k, v in d["env"].items() if k != "fast_sim"}  # bit-identical either way
        if d["driver_grounder"] is not None:  # the data depend on the file's content, not its path
            d["driver_grounder"] = _file_sha256(d["driver_grounder"])
        for k, paper in _PAPER_READING.items():  # at the paper's reading the data do not depend on them
            if d[k] == paper or (k == "epsilon" and d["behaviour"] == "random"):
                d.pop(k)
        return d


def _file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()


# ---------------------------------------------------------------- worker side
_ENV_CACHE: dict[str, Any] = {}
_DRIVER_CACHE: dict[str, Any] = {}


def _driver(cfg: WarmupConfig, episode: int):
    """The planner that drives episode ``episode`` (``None``: uniform random actions)."""
    if cfg.behaviour != "mixed" or episode % 2 == 0:
        return None
    from gapl.evaluation.planners import IDMMobilPlanner, make_planner

    if cfg.driver == "idm_mobil":
        return IDMMobilPlanner()
    key = str(cfg.driver_grounder)
    if key not in _DRIVER_CACHE:  # one grounder per worker process, on one torch thread (the rollouts are the work)
        import torch

        torch.set_num_threads(1)
        _DRIVER_CACHE[key] = make_planner("greedy", scenario=cfg.scenario, vehicles_count=cfg.vehicles_count,
                                          env_knobs=cfg.env_kwargs(), grounder=cfg.driver_grounder)
    return _DRIVER_CACHE[key]


def _episode_seeds(seed: int, episode: int) -> tuple[int, np.random.Generator, np.random.SeedSequence]:
    ss = np.random.SeedSequence([seed, episode])
    reset_ss, action_ss, rollout_ss = ss.spawn(3)
    return int(reset_ss.generate_state(1)[0]), np.random.default_rng(action_ss), rollout_ss


def run_episode(cfg: WarmupConfig, episode: int) -> tuple[int, int]:
    """Generate episode ``episode`` and write its chunk. Returns ``(episode, states)``."""
    from gapl.envs import make_gym_env

    grid = cfg.env.get("grid")
    key = json.dumps([cfg.scenario, cfg.env_kwargs(), grid], sort_keys=True)
    if key not in _ENV_CACHE:  # with a grid: the cell follows from each episode's reset seed
        _ENV_CACHE[key] = make_gym_env(cfg.scenario, grid=grid, **cfg.env_kwargs())
    env = _ENV_CACHE[key]
    reset_seed, action_rng, rollout_ss = _episode_seeds(cfg.seed, episode)
    obs, _ = env.reset(seed=reset_seed)
    driver = _driver(cfg, episode)  # None: uniform random actions
    rcfg = cfg.rollout_config()
    observations, effects, stds = [], [], []
    step_seeds = rollout_ss.spawn(cfg.max_episode_steps)
    for step in range(cfg.max_episode_steps):
        mean, std = simulate_effects(env, None, rcfg, seed=step_seeds[step])
        observations.append(obs)
        effects.append(mean)
        stds.append(std)
        if driver is None or action_rng.random() < cfg.epsilon:
            action = int(action_rng.integers(N_ACTIONS))
        else:
            action = int(driver.act(env, obs, {}))
        obs, _, terminated, truncated, _ = env.step(action)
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


def _worker_init(parent_pid: int) -> None:
    import warnings

    warnings.filterwarnings("ignore")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the parent stops us
    _die_with_parent(parent_pid)


def _die_with_parent(parent_pid: int) -> None:
    """Linux only: have the kernel SIGKILL this process when its parent dies (``PR_SET_PDEATHSIG``),
    whatever kills the parent (``kill -9`` included). Elsewhere a no-op."""
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        if libc.prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0) != 0:
            log.warning("prctl(PR_SET_PDEATHSIG) failed (errno %d): this worker may outlive its parent",
                        ctypes.get_errno())
    if os.getppid() != parent_pid:  # the parent died before the request above
        os._exit(1)


# ---------------------------------------------------------------- main side
def chunk_path(out: str | os.PathLike, episode: int) -> Path:
    return Path(out) / "chunks" / f"ep{episode:06d}.npz"


def read_chunk(path: str | os.PathLike, vehicles_count: int | None = None) -> dict[str, np.ndarray]:
    """Read and check one episode chunk: every member's zip CRC, the keys, the shapes and the steps.

    Raises ``ValueError`` saying what is wrong (a damaged or foreign file)."""
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()  # reads every member and checks its CRC-32
            if bad is not None:
                raise ValueError(f"member {bad!r} fails its CRC check")
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, zipfile.BadZipFile, EOFError) as err:
        raise ValueError(f"not a readable npz file ({type(err).__name__}: {err})") from None
    if sorted(arrays) != sorted(CHUNK_KEYS):
        raise ValueError(f"members {sorted(arrays)}, expected {sorted(CHUNK_KEYS)}")
    n = arrays["step"].shape[0] if arrays["step"].ndim == 1 else -1
    obs, eff, std = arrays["observation"], arrays["effects"], arrays["effects_std"]
    if n < 1 or obs.ndim != 3 or eff.shape != (n, N_ACTIONS, 4) or std.shape != (n, N_ACTIONS, 4) \
            or obs.shape[0] != n or (vehicles_count is not None and obs.shape[1] != vehicles_count) \
            or not np.array_equal(arrays["step"], np.arange(n)):
        raise ValueError(f"inconsistent shapes {({k: v.shape for k, v in arrays.items()})}")
    return arrays


def _chunks_on_disk(out: str | os.PathLike, vehicles_count: int | None = None) -> tuple[dict[int, int], int]:
    """``({episode: states}, damaged chunks deleted)``. Every chunk is fully read and checked; a
    damaged one is deleted so that its episode is generated again (same data: it depends on
    ``(seed, episode)`` only)."""
    if (Path(out) / "chunks").is_dir():  # before any worker starts: a kill -9 mid-write leaves a temp file
        remove_stale_temps(Path(out) / "chunks", "ep*.npz")
    found, redone = {}, 0
    for p in sorted((Path(out) / "chunks").glob("ep*.npz")):
        try:
            found[int(p.stem[2:])] = int(read_chunk(p, vehicles_count)["step"].shape[0])
        except ValueError as err:
            log.warning("warm-up chunk %s is damaged (%s): deleting it; its episode is generated again", p, err)
            p.unlink()
            redone += 1
    return found, redone


def _check_config_on_disk(cfg: WarmupConfig) -> None:
    path = Path(cfg.out) / "warmup_config.json"
    if path.exists():
        try:
            on_disk = json.loads(path.read_text())
            if not isinstance(on_disk, dict):
                raise ValueError(f"a JSON {type(on_disk).__name__}, not an object")
        except (ValueError, UnicodeDecodeError) as err:
            raise WarmupDataError(
                f"{path} cannot be read ({err}); it records the config the chunks in {Path(cfg.out) / 'chunks'} "
                "were made with", "delete the directory (or use another out) to generate the data again") from None
        if on_disk != json.loads(json.dumps(cfg.identity())):
            diff = sorted(k for k in set(on_disk) | set(cfg.identity()) if on_disk.get(k) != cfg.identity().get(k))
            raise ConfigError(
                f"out={cfg.out!r} holds warm-up data made with another config (fields {diff} differ); "
                "use another out or delete it"
            )
    else:
        atomic_write_json(path, cfg.identity())


def generate_warmup(cfg: WarmupConfig, progress: bool = True) -> Path:
    """Generate (or resume, or reuse) the warm-up dataset described by ``cfg``; returns ``out``.

    An intact finished dataset of the same config is reused without a lock. Otherwise the run
    holds the lock of ``out`` (``LockedError`` if another process writes there), rebuilds a
    damaged ``meta.json`` or ``data/`` from the chunks (with a warning), regenerates damaged chunks
    and the missing episodes, and assembles the dataset.
    """
    out = Path(cfg.out)
    if _finished(cfg):
        return out
    if cfg.driver == "greedy":  # a grounder of another scenario or N stops here, not in a worker
        from gapl.envs import FEATURES
        from gapl.grounder.train import load_grounder

        try:
            load_grounder(cfg.driver_grounder, scenario=cfg.scenario, n_vehicles=cfg.vehicles_count,
                          features=list(FEATURES))
        except ConfigError as err:
            raise ConfigError(f"driver_grounder: {err}") from err
    with DirLock(out, what="warm-up directory (out=)"):
        if _finished(cfg, warn=False):  # another process finished it just before we took the lock
            return out
        _generate(cfg, progress)
    return out


def dataset_on_disk(cfg: WarmupConfig) -> bool:
    """True when ``cfg.out``'s ``meta.json`` names ``cfg``'s identity and size: a cheap check for time estimates
    (the files are not verified; :func:`generate_warmup` does that before it reuses them)."""
    try:
        meta = json.loads((Path(cfg.out) / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    return (isinstance(meta, dict) and meta.get("identity") == json.loads(json.dumps(cfg.identity()))
            and meta.get("states") == cfg.states)


def _finished(cfg: WarmupConfig, warn: bool = True) -> bool:
    """True when ``cfg.out`` holds an intact dataset of ``cfg``'s identity and size."""
    out = Path(cfg.out)
    if not (out / "meta.json").exists():
        return False
    try:
        verify_warmup(out)
    except (WarmupDataError, FileNotFoundError) as err:
        if warn:
            log.warning("%s: rebuilding the dataset from the chunks", getattr(err, "problem", err))
        return False
    return dataset_on_disk(cfg)


def _generate(cfg: WarmupConfig, progress: bool) -> None:
    from tqdm.auto import tqdm

    out = Path(cfg.out)
    _check_config_on_disk(cfg)
    t0 = time.time()
    done, chunks_redone = _chunks_on_disk(out, cfg.vehicles_count)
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
        pool = cf.ProcessPoolExecutor(cfg.workers, mp_context=ctx, initializer=_worker_init,
                                      initargs=(os.getpid(),))
        restore = _exit_on_sigterm()
        try:
            inflight: dict[cf.Future, int] = {}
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
        except BaseException:  # SIGINT, SIGTERM (see _exit_on_sigterm), a worker's error: stop the workers now
            _stop_pool(pool)
            raise
        else:
            pool.shutdown(wait=True)
        finally:
            restore()
    bar.close()
    elapsed = time.time() - t0
    _assemble(cfg, done, elapsed, resumed_from, chunks_redone)


def _exit_on_sigterm():
    """While the pool runs, SIGTERM raises ``SystemExit(143)`` in the main thread (so the pool is
    stopped and the lock released) instead of killing the process outright. A handler someone else
    installed, or SIG_IGN, is left alone. Returns a function that restores the previous handler."""
    if threading.current_thread() is not threading.main_thread() \
            or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        return lambda: None

    def handler(signum, frame):
        print("warm-up: stopped by SIGTERM; the finished episodes are kept, rerun to resume", file=sys.stderr)
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _stop_pool(pool: cf.ProcessPoolExecutor) -> None:
    """Cancel the queued episodes and end the workers at once (the episodes in flight are lost; their
    chunks were not written). Uses the executor's private ``_processes`` map (stable since 3.2)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(5)
        if proc.is_alive():
            proc.kill()
            proc.join(5)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _assemble(cfg: WarmupConfig, done: dict[int, int], elapsed: float, resumed_from: int,
              chunks_redone: int = 0) -> None:
    import torch
    from tensordict import TensorDict

    out = Path(cfg.out)
    need = cfg.states
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("observation", "effects", "effects_std", "step", "episode")}
    total, e = 0, 0
    while total < need:
        z = read_chunk(chunk_path(out, e), cfg.vehicles_count)
        take = min(int(z["step"].shape[0]), need - total)
        for k in CHUNK_KEYS:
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
    files = {}
    for f in sorted(tmp.rglob("*")):
        if f.is_file():
            _fsync(f)
            files[str(Path("data") / f.relative_to(tmp))] = {"bytes": f.stat().st_size, "sha256": _sha256(f)}
    _fsync(tmp)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)  # meta.json (written last) still lists the old files' checksums until it is replaced
    from gapl.envs import FEATURES, scenario_config

    env_id, env_config = scenario_config(cfg.scenario, **cfg.env_kwargs())
    atomic_write_json(
        out / "meta.json",
        {
            "format": FORMAT,
            "files": files,
            "chunks_redone_this_run": chunks_redone,
            "identity": cfg.identity(),
            "config": asdict(cfg),
            "env_id": env_id,
            "env_config": env_config,
            "features": list(FEATURES),
            "states": need,
            "samples": need * N_ACTIONS,
            "episodes": e,
            **({"episode_cells": [cfg.episode_cell(i) for i in range(e)]} if cfg.env.get("grid") else {}),
            "seconds_this_run": round(elapsed, 2),
            "states_resumed_from_chunks": resumed_from,
            "versions": package_versions(),
        },
    )


def verify_warmup(out: str | os.PathLike, legacy_ok: bool = False):
    """Check a warm-up dataset without mapping it: ``meta.json`` parses, and every file it lists
    under ``data/`` has the recorded size and SHA-256. Returns ``(files checked, meta)``.

    With ``legacy_ok``, a dataset written without checksums (format ``gapl-warmup-v1``) is accepted
    after a size check of every memmap against its shape (with a warning); otherwise it is an error.
    Raises ``FileNotFoundError`` when there is no dataset and :class:`WarmupDataError` naming the
    damaged file and what to do. Reads each data file once (about as much I/O as loading it)."""
    out = Path(out)
    if not (out / "meta.json").exists() or not (out / "data").exists():
        raise FileNotFoundError(f"no warm-up dataset at {str(out)!r} (expected meta.json and data/)")
    fix = (f"rerun the warm-up with the same settings (recipes/warmup.py or recipes/gapl_ppo.py, out={str(out)!r}): "
           f"it rebuilds the dataset from the episode chunks in {out / 'chunks'}")
    try:
        meta = json.loads((out / "meta.json").read_text())
        if not isinstance(meta, dict):
            raise ValueError(f"a JSON {type(meta).__name__}, not an object")
    except (ValueError, UnicodeDecodeError) as err:
        raise WarmupDataError(f"warm-up metadata {out / 'meta.json'} cannot be read ({err})", fix) from None
    files = meta.get("files")
    if legacy_ok and meta.get("format") == "gapl-warmup-v1":
        return _check_legacy_sizes(out, fix), meta
    if meta.get("format") != FORMAT or not isinstance(files, dict) or not files:
        raise WarmupDataError(f"warm-up metadata {out / 'meta.json'} has format {meta.get('format')!r} without file "
                              f"checksums ({FORMAT!r} expected)", fix)
    for name, want in sorted(files.items()):
        path = out / name
        if not path.is_file():
            raise WarmupDataError(f"warm-up data file {path} is missing", fix)
        size = path.stat().st_size
        if size != want.get("bytes"):
            raise WarmupDataError(f"warm-up data file {path} has {size} bytes, {want.get('bytes')} expected "
                                  "(truncated or overwritten)", fix)
        if _sha256(path) != want.get("sha256"):
            raise WarmupDataError(f"warm-up data file {path} does not match its SHA-256 in {out / 'meta.json'} "
                                  "(overwritten or damaged)", fix)
    return sorted(files), meta


def _check_legacy_sizes(out: Path, fix: str) -> list[str]:
    """A dataset written without checksums: each memmap's size against the shape and dtype that
    tensordict recorded in ``data/meta.json`` (catches truncation, not overwritten bytes)."""
    try:
        td_meta = json.loads((out / "data" / "meta.json").read_text())
        expected = {f"data/{k}.memmap": int(np.prod(v["shape"])) * np.dtype(v["dtype"].split(".")[-1]).itemsize
                    for k, v in td_meta.items() if k in DATA_KEYS}
    except (OSError, ValueError, TypeError, KeyError, AttributeError, UnicodeDecodeError) as err:
        raise WarmupDataError(f"warm-up data description {out / 'data' / 'meta.json'} cannot be read ({err})",
                              fix) from None
    for name, want in sorted(expected.items()):
        size = (out / name).stat().st_size if (out / name).is_file() else None
        if size != want:
            raise WarmupDataError(f"warm-up data file {out / name} has {size} bytes, {want} expected (truncated "
                                  "or overwritten)", fix)
    log.warning("warm-up dataset %s was written without checksums (format 'gapl-warmup-v1'): only the file sizes "
                "were checked; rerun the warm-up with the same settings to add them", out)
    return sorted(expected)


def load_warmup(out: str | os.PathLike):
    """Load a warm-up dataset after :func:`verify_warmup`: returns ``(TensorDict [S], meta dict)``.

    A dataset written without checksums (``gapl-warmup-v1``) loads after a size check, with a warning."""
    from tensordict import TensorDict

    out = Path(out)
    _, meta = verify_warmup(out, legacy_ok=True)
    data = TensorDict.load_memmap(out / "data")
    if tuple(data.batch_size) != (meta.get("states"),) or sorted(data.keys()) != sorted(DATA_KEYS):
        raise WarmupDataError(f"warm-up data in {out / 'data'} has batch size {list(data.batch_size)} and keys "
                              f"{sorted(data.keys())}, not [{meta.get('states')}] and {sorted(DATA_KEYS)} as "
                              f"{out / 'meta.json'} says", "rerun the warm-up with the same settings to rebuild it")
    return data, meta


# ------------------------------------------------------------------ the recipe (recipes/warmup.py)
SCHEMA_NAME = "warmup_schema"
"""Hydra ``ConfigStore`` name of ``recipes/warmup.py``'s defaults: :class:`WarmupConfig`'s fields and ``progress``
(``recipes/config/warmup.yaml`` adds ``out: artifacts/warmup/${scenario}``)."""


def run(values: Mapping[str, Any]) -> tuple[Path, dict[str, Any]]:
    """``recipes/warmup.py``: the warm-up dataset of ``values`` (the fields of :class:`WarmupConfig` and
    ``progress``, the tqdm bar; missing keys: the defaults), made or reused by :func:`generate_warmup`.
    Returns ``(its directory, its meta.json)``. Checked before any work (``ConfigError`` naming the field
    and the allowed values)."""
    values = dict(values)
    progress = values.pop("progress", True)
    check_keys("warm-up config", values, [f.name for f in dataclasses.fields(WarmupConfig)])
    check_choice("progress", progress, (True, False))
    out = generate_warmup(WarmupConfig(**values), progress=progress)
    return out, load_warmup(out)[1]


def register_schema() -> None:
    """Register :data:`SCHEMA_NAME` in Hydra's ``ConfigStore``."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node={**asdict(WarmupConfig()), "progress": True})


register_schema()
