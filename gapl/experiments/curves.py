"""Learning curves: evaluation points of a training run, the plan of many runs, aggregation and plots.

Three parts (``docs/learning_curves.md``):

* **Curve points of one run** (used by ``recipes/gapl_ppo.py eval.every_frames=N``): the episodes
  every point is evaluated on (:func:`curve_env_seeds`), one row per point (:func:`curve_row`,
  :data:`CURVE_FIELDS`) and ``<out>/curve.csv`` (:func:`curve_csv_bytes`, :func:`read_curve_csv`).
* **The plan** of ``recipes/learning_curves.py``: :class:`CurvesConfig` (checked before any work),
  :func:`make_plan` (one main-job run per scenario, variant and seed, and the baselines on the same
  evaluation episodes), :func:`run_plan` (subprocesses, ``workers`` at a time, resumable).
* **Aggregation**: :func:`aggregate` (mean and 95 % t interval over seeds per variant and frame),
  :func:`auc` (area under the success curve), :func:`frames_to_reach`, :func:`half_frames_verdict`,
  :func:`write_outputs`
  (``curves-<scenario>.csv``, ``.png`` and ``curves.md``).

Example:
    >>> from gapl.experiments.curves import curve_env_seeds
    >>> len(curve_env_seeds(4))
    4
"""

from __future__ import annotations

import copy
import csv
import io
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gapl.actions import ACTION_NAMES
from gapl.config import (
    ConfigError,
    check_choice,
    check_config,
    check_int,
    check_keys,
    flatten_keys,
    from_mapping,
    option,
    to_mapping,
)
from gapl.decision.pipeline import PRESETS

# ------------------------------------------------------------------------------ evaluation episodes

CURVE_SEED = 10_000
"""The evaluation seed of every curve point: episode ``i`` runs from env seed
:func:`episode_env_seed` ``(CURVE_SEED, i)``, which is ``recipes/evaluate.py``'s env seed of
``seeds=[10000]``, episode ``i`` (so the baselines run on the very same episodes)."""


def episode_env_seed(seed: int, episode: int) -> int:
    """The env seed of ``(seed, episode)``: ``numpy.random.SeedSequence([seed, episode]).generate_state(2)[0]``,
    the same formula as :func:`gapl.evaluation.evaluate.episode_seeds` (a test keeps them equal)."""
    import numpy as np

    return int(np.random.SeedSequence([int(seed), int(episode)]).generate_state(2)[0])


def curve_env_seeds(episodes: int) -> list[int]:
    """The env seeds of the ``episodes`` curve episodes, episode ``i`` first reset with ``reset(seed=...)``."""
    return [episode_env_seed(CURVE_SEED, i) for i in range(episodes)]


def training_env_seeds(seed: int, num_envs: int, max_batches: int) -> set[int]:
    """A superset of the env seeds a ``recipes/gapl_ppo.py`` run of ``seed`` gives its training envs.

    A run that starts (or resumes) after ``k`` batches seeds its collection with ``s_k = seed +
    1_000_003 k``; a batched env seeds its ``j``-th env with the ``j``-th element of TorchRL's chain
    ``s, g(s), g(g(s)), ...`` (``torchrl._utils.seed_generator``), and a multi-process collector
    starts worker ``i``'s chain at ``s_k + 10_007 i``. Returned: every chain of length ``num_envs``
    from ``s_k + 10_007 i``, ``i < num_envs``, ``k = 0..max_batches``."""
    from torchrl._utils import seed_generator

    seeds: set[int] = set()
    for k in range(max_batches + 1):
        for i in range(num_envs):
            s = seed + 1_000_003 * k + 10_007 * i
            for _ in range(num_envs):
                seeds.add(int(s))
                s = seed_generator(s)
    return seeds


def check_curve_settings(every_frames: Any, curve_episodes: Any, frames_per_batch: int, *,
                         prefix: str = "eval.") -> None:
    """``every_frames`` (0 = no curve) must be a non-negative multiple of ``frames_per_batch`` (points
    fall on batch ends) and ``curve_episodes`` a positive integer; ``ConfigError`` naming the field."""
    check_int(f"{prefix}every_frames", every_frames, min_value=0)
    check_int(f"{prefix}curve_episodes", curve_episodes, min_value=1, max_value=100_000)
    if every_frames % frames_per_batch:
        raise ConfigError(f"{prefix}every_frames={every_frames} must be a multiple of "
                          f"ppo.frames_per_batch={frames_per_batch} (0: no learning curve)")


# ------------------------------------------------------------------------------ one run's curve

def _share_field(name: str) -> str:
    return f"share_{name}"


CURVE_FIELDS = ("batch", "frames", "episodes", "success_rate", "collision_rate", "return_env", "return_shaped",
                "mean_speed", "progress", "action_entropy", *(_share_field(a) for a in ACTION_NAMES))
"""Columns of ``curve.csv``: the PPO batches and training frames done, then the evaluation's
metrics (rates over the episodes, the others means over them; ``docs/metrics.md``), then the share of
each action among the evaluation's executed actions (``share_<ACTION>``, empty in files written before
these columns existed)."""


def curve_due(frames: int, every_frames: int) -> bool:
    """Whether a curve point is taken after ``frames`` training frames (frame 0: the initial policy)."""
    return every_frames > 0 and frames % every_frames == 0


def curve_row(batch: int, frames: int, episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One curve point from the main job's evaluation episodes (:func:`gapl.decision.train.evaluate_policy`'s records:
    ``crashed``, ``success``, ``return_env``, ``return_shaped``, ``mean_speed``, ``progress``, ``action_entropy``
    and the executed actions, pooled into ``share_<ACTION>``)."""
    from gapl.evaluation.metrics import driving_summary

    n = len(episodes)
    if n == 0:
        raise ValueError("a curve point needs at least one evaluation episode")
    drive = driving_summary(episodes)
    mean = lambda key: sum(float(e[key]) for e in episodes) / n  # noqa: E731
    shares = drive["actions"]["fractions"]
    return {"batch": int(batch), "frames": int(frames), "episodes": n, "success_rate": drive["success_rate"],
            "collision_rate": sum(bool(e["crashed"]) for e in episodes) / n, "return_env": mean("return_env"),
            "return_shaped": mean("return_shaped"), "mean_speed": drive["mean_speed"]["mean"],
            "progress": drive["progress"]["mean"], "action_entropy": drive["action_entropy"]["mean"],
            **{_share_field(a): f for a, f in zip(ACTION_NAMES, shares)}}


def curve_csv_bytes(rows: Sequence[dict[str, Any]]) -> bytes:
    """``curve.csv``: a header of :data:`CURVE_FIELDS` and one line per row (``repr`` of floats: exact)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CURVE_FIELDS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row.get(k) is None else row[k] for k in CURVE_FIELDS})
    return buf.getvalue().encode()


def read_curve_csv(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of a ``curve.csv`` (numbers parsed, empty cells ``None``); ``ConfigError`` naming the file
    when a column of :data:`CURVE_FIELDS` is missing."""
    path = Path(path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [k for k in ("batch", "frames") if k not in (reader.fieldnames or [])]
        if missing:
            raise ConfigError(f"{path} is not a curve.csv (missing columns {missing})")
        rows = []
        for raw in reader:
            row: dict[str, Any] = {}
            for k, v in raw.items():
                if k is None:
                    continue
                row[k] = None if v in ("", None) else (int(v) if k in ("batch", "frames", "episodes") else float(v))
            rows.append(row)
    return rows


# ------------------------------------------------------------------------------ the plan

VARIANT_PRESETS = {"gapl": "gapl", "ppo": "wo_distiller", "wo_llm": "wo_llm", "wo_sim": "wo_sim"}
"""Variant name -> ``recipes/gapl_ppo.py`` preset (``gapl.decision.pipeline.PRESETS``)."""

VARIANT_LABELS = {"gapl": "GAPL", "ppo": "PPO (plain, wo_distiller)", "wo_llm": "w/o LLM", "wo_sim": "w/o SIM"}

BASELINES = {"idm_mobil": [], "rollout": ["planner_options.top_k=5"]}
"""Reference planners (``recipes/evaluate.py planner=<name>`` plus these overrides), drawn as lines."""

BASELINE_LABELS = {"idm_mobil": "IDM/MOBIL", "rollout": "rollout (top_k=5)"}

PLOT_METRICS = (("success_rate", "success rate"), ("collision_rate", "collision rate"),
                ("return_env", "env return"), ("mean_speed", "mean speed [m/s]"))
"""Metrics drawn in ``curves-<scenario>.png``."""

RATE_METRICS = ("success_rate", "collision_rate")
"""Metrics in [0, 1]: their drawn bands are clipped to it (``curves-<scenario>.csv`` keeps the t interval)."""

SUMMARY_METRICS = (*(m for m, _ in PLOT_METRICS), "progress", *(_share_field(a) for a in ACTION_NAMES))
"""Metrics aggregated over seeds and written to ``curves-<scenario>.csv``: the drawn ones, progress [m] and the
action shares."""

SCENARIOS = ("highway", "merge", "roundabout", "intersection")

ESTIMATE_KEYS = ("train_frames_per_s", "eval_steps_per_s", "episode_steps", "warmup_samples_per_s", "run_start_s",
                 "rollout_slowdown")

ESTIMATE_DEFAULTS: dict[str, Any] = {
    "train_frames_per_s": {"highway": 30, "merge": 42, "roundabout": 24, "intersection": 16},  # 4 envs, GAPL stack
    # one env, stack built per point: highway measured (plain PPO, 8 episodes in 38 s, loaded machine), others
    # scaled by env speed
    "eval_steps_per_s": {"highway": 6, "merge": 9, "roundabout": 5, "intersection": 3},
    "episode_steps": {"highway": 30, "merge": 20, "roundabout": 11, "intersection": 13},
    "warmup_samples_per_s": {"highway": 18, "merge": 40, "roundabout": 12, "intersection": 7.9},
    "run_start_s": 15,  # process start, imports, env construction
    "rollout_slowdown": 25,  # the rollout baseline's time per step over a plain env step (5 actions x L steps)
}
"""Single-run speeds on this machine (2 cores), used only for the estimate printed before work."""

SCHEMA_NAME = "learning_curves_schema"
"""Hydra ``ConfigStore`` name of :class:`CurvesConfig`'s defaults (``recipes/config/learning_curves.yaml``)."""


@dataclass
class CurvesConfig:
    """``recipes/learning_curves.py``'s config as checked values (:func:`validate`); ``main`` is filled by
    :func:`validate` (the composed ``recipes/gapl_ppo.py`` config per scenario), not configured."""

    scenarios: list = option(default_factory=lambda: ["highway"], doc=f"any of {list(SCENARIOS)}")
    variants: list = option(default_factory=lambda: list(VARIANT_PRESETS), doc="gapl (preset=gapl), ppo "
                            "(preset=wo_distiller), wo_llm, wo_sim")
    seeds: list = option(default_factory=lambda: [0, 1, 2], doc="training seeds (same initial policy per seed "
                         "across variants); one run per (scenario, variant, seed)")
    frames: int = option(32768, "ppo.total_frames of every run; a multiple of every_frames", min=1)
    every_frames: int = option(2048, "eval.every_frames: a curve point every so many frames (and at frame 0); a "
                               "multiple of ppo.frames_per_batch (256 by default)", min=1)
    curve_episodes: int = option(8, "eval.curve_episodes of every run, episodes of every baseline", min=1,
                                 max=100_000)
    baselines: list = option(default_factory=lambda: list(BASELINES), doc="reference lines (recipes/evaluate.py; "
                             "rollout with planner_options.top_k=5)")
    runs: str = option("runs/curves", "<runs>/<scenario>/<variant>-s<seed> and <runs>/<scenario>/<baseline>")
    out: str = option("docs/results/curves", "curves-<scenario>.csv, curves-<scenario>.png, curves.md")
    workers: int = option(1, "subprocesses at a time: 1 or 2 (this machine has 2 cores)", min=1, max=2)
    dry_run: bool = option(False, "print the plan and the time estimate, run nothing")
    aggregate_only: bool = option(False, "write the outputs from the runs finished so far, run nothing")
    progress: bool = option(True, "one line per finished run")
    train: dict = option(default_factory=dict, doc="extra recipes/gapl_ppo.py overrides of every run (dotted keys or "
                         "nested), e.g. +train.env.vehicles_count=5; '{scenario}' in a string is replaced; warm-up and "
                         "grounder: gapl_ppo's own warmup.out / grounder.out (shared by every run of a scenario)")
    evaluate: dict = option(default_factory=dict, doc="extra recipes/evaluate.py overrides of the baselines")
    estimate: dict = option(default_factory=lambda: copy.deepcopy(ESTIMATE_DEFAULTS), doc="single-run speeds of "
                            f"this machine for the time estimate: {', '.join(ESTIMATE_KEYS)}")
    main: dict = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The plain nested dict of the configured fields (``main`` left out)."""
        return {k: v for k, v in to_mapping(self).items() if k != "main"}

    def check(self) -> None:
        """The lists (non-empty, no duplicates, allowed values), the plan's own train keys and the estimate's keys."""
        for name, allowed in (("scenarios", SCENARIOS), ("variants", VARIANT_PRESETS), ("seeds", None)):
            _nonempty_list(name, getattr(self, name), allowed)
        for s in self.seeds:
            check_int("seeds[]", s, min_value=0)
        if not isinstance(self.baselines, list) or len(set(self.baselines)) != len(self.baselines):
            raise ConfigError(f"baselines={self.baselines!r} must be a list without duplicates; allowed values: "
                              f"{list(BASELINES)}")
        for b in self.baselines:
            check_choice("baselines[]", b, BASELINES)
        fixed = sorted(set(flatten_keys(self.train)) & set(FIXED_TRAIN_KEYS))
        if fixed:
            raise ConfigError(f"train: {fixed} are set by the plan; use the top-level fields instead "
                              "(scenarios, variants, seeds, frames, every_frames, curve_episodes, runs)")
        check_keys("estimate", self.estimate, ESTIMATE_KEYS)


def _nonempty_list(name: str, value: Any, allowed: Sequence[Any] | None = None) -> None:
    if not isinstance(value, list) or not value:
        hint = f"; allowed values: {list(allowed)}" if allowed else ""
        raise ConfigError(f"{name}={value!r} must be a non-empty list{hint}")
    if len(set(map(str, value))) != len(value):
        raise ConfigError(f"{name}={value!r} has duplicates")
    for v in value:
        if allowed is not None:
            check_choice(f"{name}[]", v, allowed)


def register_schema() -> None:
    """Register :data:`SCHEMA_NAME` (the defaults of :class:`CurvesConfig`) in Hydra's ``ConfigStore``."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node=CurvesConfig().to_dict())


def _for_scenario(overrides: dict[str, Any], scenario: str) -> dict[str, Any]:
    return {k: v.replace("{scenario}", scenario) if isinstance(v, str) else v for k, v in flatten_keys(overrides).items()}


def _cli_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "null"
    if isinstance(v, list):
        return "[" + ",".join(_cli_value(x) for x in v) + "]"
    if isinstance(v, dict):  # Hydra's override grammar: {key:value,...}
        return "{" + ",".join(f"{k}:{_cli_value(x)}" for k, x in v.items()) + "}"
    return str(v)


ROOT = Path(__file__).resolve().parents[2]
MAIN_RECIPE = ROOT / "recipes" / "gapl_ppo.py"
EVAL_RECIPE = ROOT / "recipes" / "evaluate.py"
FIXED_TRAIN_KEYS = ("scenario", "preset", "seed", "out", "resume", "ppo.total_frames", "eval.every_frames",
                    "eval.curve_episodes", "eval.episodes", "progress")
"""``recipes/gapl_ppo.py`` keys the plan sets itself (``train`` may not override them)."""


def compose_main(overrides: dict[str, Any]) -> dict[str, Any]:
    """``recipes/config/gapl_ppo.yaml`` with ``overrides`` (dotted keys) merged in and resolved, without
    Hydra's global state: the values a run of these overrides gets."""
    from omegaconf import OmegaConf

    from gapl.config import load_recipe_config

    base = load_recipe_config(ROOT / "recipes" / "config" / "gapl_ppo.yaml")  # schema defaults + the YAML
    base.pop("hydra", None)
    OmegaConf.set_struct(base, True)
    try:
        merged = OmegaConf.merge(base, OmegaConf.from_dotlist([f"{k}={_cli_value(v)}" for k, v in overrides.items()]))
    except Exception as err:  # an unknown key (struct) or a value of the wrong type
        raise ConfigError(f"train: {' '.join(str(err).split())[:300]}") from None
    return OmegaConf.to_container(merged, resolve=True)


def validate(raw: CurvesConfig | dict[str, Any]) -> CurvesConfig:
    """The checked config (:func:`gapl.config.from_mapping` of a plain dict, missing keys: the defaults), before
    any work; ``ConfigError`` names the field and the allowed values. Fills ``main``."""
    cfg = check_config(raw) if isinstance(raw, CurvesConfig) else from_mapping(CurvesConfig, raw)
    cfg.train, cfg.evaluate, cfg.estimate = dict(cfg.train), dict(cfg.evaluate), dict(cfg.estimate)
    scenarios, seeds, est = cfg.scenarios, cfg.seeds, cfg.estimate
    for scenario in scenarios:
        for key in ("train_frames_per_s", "eval_steps_per_s", "episode_steps", "warmup_samples_per_s"):
            if not isinstance(est[key], dict) or not isinstance(est[key].get(scenario), (int, float)):
                raise ConfigError(f"estimate.{key} lacks scenario {scenario!r}; allowed keys: {list(SCENARIOS)}")
        main = compose_main({"scenario": scenario, **_for_scenario(cfg.train, scenario)})
        fpb = main["ppo"]["frames_per_batch"]
        check_curve_settings(cfg.every_frames, cfg.curve_episodes, fpb, prefix="")
        overlap = set(curve_env_seeds(cfg.curve_episodes)) & set().union(
            *(training_env_seeds(s, main["ppo"]["num_envs"], -(-cfg.frames // fpb)) for s in seeds))
        if overlap:  # never with the seeds in use; a guard, not a tie-break
            raise ConfigError(f"seeds={seeds}: training env seeds {sorted(overlap)} are evaluation env seeds; "
                              "choose other seeds")
        cfg.main[scenario] = main
    if cfg.frames % cfg.every_frames:
        raise ConfigError(f"frames={cfg.frames} must be a multiple of every_frames={cfg.every_frames} "
                          "(the last curve point is the final policy)")
    return cfg


@dataclass
class Job:
    """One subprocess of the plan: a training run or a baseline evaluation."""

    kind: str                     # "train" | "baseline"
    scenario: str
    name: str                     # <variant>-s<seed> | <baseline>
    out: Path                     # its run / evaluation directory
    argv: list[str]               # the command (python recipes/...)
    estimate_s: float             # single-job wall time on this machine
    variant: str | None = None
    seed: int | None = None

    def command(self) -> str:
        return " ".join(self.argv[1:])


def _train_argv(cfg: CurvesConfig, scenario: str, variant: str, seed: int, out: Path) -> list[str]:
    fixed = {"scenario": scenario, "preset": VARIANT_PRESETS[variant], "seed": seed, "out": str(out), "resume": True,
             "ppo.total_frames": cfg.frames, "eval.every_frames": cfg.every_frames,
             "eval.curve_episodes": cfg.curve_episodes, "eval.episodes": 0, "progress": False}
    extra = _for_scenario(cfg.train, scenario)
    return [sys.executable, str(MAIN_RECIPE), *(f"{k}={_cli_value(v)}" for k, v in {**fixed, **extra}.items())]


def _baseline_argv(cfg: CurvesConfig, scenario: str, baseline: str, out: Path) -> list[str]:
    main = cfg.main[scenario]
    args = {"planner": baseline, "scenario": scenario, "episodes": cfg.curve_episodes, "seeds": [CURVE_SEED],
            "workers": 1, "out": str(out), "progress": False, "env.vehicles_count": main["env"]["vehicles_count"],
            "env.knobs": main["env"]["knobs"], "grounder": str(Path(main["grounder"]["out"]) / "grounder.pt")}
    extra = [o.split("=", 1) for o in BASELINES[baseline]]
    args.update({k: v for k, v in extra})
    args.update(_for_scenario(cfg.evaluate, scenario))
    return [sys.executable, str(EVAL_RECIPE), *(f"{k}={_cli_value(v)}" for k, v in args.items())]


def _warmup_on_disk(main: dict[str, Any]) -> bool:
    """Whether the warm-up data of the composed main-job config ``main`` is already on disk (then the plan's first
    run reuses it and its estimate leaves the warm-up out)."""
    from gapl.decision.config import TrainRunConfig
    from gapl.effects.warmup import dataset_on_disk

    run = TrainRunConfig.from_dict(main)
    return dataset_on_disk(run.warmup.config(run.scenario, run.env))


def make_plan(cfg: CurvesConfig) -> list[Job]:
    """The jobs in order: per scenario the training runs (variants with a grounder first, so the first
    run makes the warm-up data and the grounder every later run reuses), then the baselines."""
    est = cfg.estimate
    jobs: list[Job] = []
    order = sorted(cfg.variants, key=lambda v: not PRESETS[VARIANT_PRESETS[v]].uses_grounder)
    for scenario in cfg.scenarios:
        main = cfg.main[scenario]
        points = cfg.frames // cfg.every_frames + 1
        eval_s = points * cfg.curve_episodes * est["episode_steps"][scenario] / est["eval_steps_per_s"][scenario]
        first = True
        for seed in cfg.seeds:
            for variant in order:
                out = Path(cfg.runs) / scenario / f"{variant}-s{seed}"
                t = est["run_start_s"] + cfg.frames / est["train_frames_per_s"][scenario] + eval_s
                if first and not _warmup_on_disk(main):
                    t += main["warmup"]["samples"] / est["warmup_samples_per_s"][scenario]
                jobs.append(Job("train", scenario, f"{variant}-s{seed}", out,
                                _train_argv(cfg, scenario, variant, seed, out), t, variant, seed))
                first = False
        for baseline in cfg.baselines:
            out = Path(cfg.runs) / scenario / baseline
            steps = cfg.curve_episodes * est["episode_steps"][scenario]
            slow = est["rollout_slowdown"] if baseline == "rollout" else 1.0
            jobs.append(Job("baseline", scenario, baseline, out, _baseline_argv(cfg, scenario, baseline, out),
                            est["run_start_s"] + slow * steps / est["eval_steps_per_s"][scenario]))
    return jobs


def job_done(job: Job, cfg: CurvesConfig) -> bool:
    """A training run is done when its ``summary.json`` has the plan's frames and its ``curve.csv`` every
    point; a baseline when its ``summary.json`` has ``curve_episodes`` episodes of the evaluation seed."""
    summary = job.out / "summary.json"
    if not summary.exists():
        return False
    try:
        s = json.loads(summary.read_text())
    except ValueError:
        return False
    if job.kind == "baseline":
        return s.get("n_episodes") == cfg.curve_episodes and s.get("seeds") == [CURVE_SEED]
    if s.get("frames") != cfg.frames or not (job.out / "curve.csv").exists():
        return False
    frames = [r["frames"] for r in read_curve_csv(job.out / "curve.csv")]
    return frames == list(range(0, cfg.frames + 1, cfg.every_frames))


def estimate(jobs: Sequence[Job], cfg: CurvesConfig) -> dict[str, float]:
    """Single-job time of the jobs left, and the wall time at ``workers`` (2 processes on 2 cores: ~1.4x)."""
    todo = [j for j in jobs if not job_done(j, cfg)]
    serial = sum(j.estimate_s for j in todo)
    return {"jobs": len(jobs), "to_run": len(todo), "serial_s": serial,
            "wall_s": serial / (1.4 if cfg.workers > 1 else 1.0)}


def run_plan(jobs: Sequence[Job], cfg: CurvesConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the unfinished jobs as subprocesses, ``workers`` at a time, each writing ``<runs>/<scenario>/logs/<name>.log``.

    A scenario's jobs wait while its first run (which makes the warm-up data and the grounder) is
    unfinished and another of its jobs runs, so two processes never race for those artifacts. A
    failing job is reported and the others go on; a killed plan continues where it stopped when run
    again (each training run has ``resume=true``)."""
    todo = [j for j in jobs if not job_done(j, cfg)]
    ready = {s: any(j.kind == "train" and j.scenario == s and job_done(j, cfg) for j in jobs) for s in cfg.scenarios}
    failed: dict[str, str] = {}
    running: dict[subprocess.Popen, tuple[Job, Any, float]] = {}
    finished = 0
    t0 = time.time()
    env = dict(os.environ, LITELLM_LOCAL_MODEL_COST_MAP="True",
               PYTHONWARNINGS="ignore::DeprecationWarning,ignore::FutureWarning")
    if cfg.workers > 1:
        env["OMP_NUM_THREADS"] = "1"
    try:
        while todo or running:
            for job in list(todo):
                if len(running) >= cfg.workers:
                    break
                busy = any(j.scenario == job.scenario for j, _, _ in running.values())
                if not ready[job.scenario] and busy:
                    continue
                todo.remove(job)
                log_path = Path(cfg.runs) / job.scenario / "logs" / f"{job.name}.log"
                log_path.parent.mkdir(parents=True, exist_ok=True)
                fh = open(log_path, "ab")
                proc = subprocess.Popen(job.argv, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, env=env)
                running[proc] = (job, fh, time.time())
            if not running:
                break
            time.sleep(0.5)
            for proc in [p for p in running if p.poll() is not None]:
                job, fh, started = running.pop(proc)
                fh.close()
                key = f"{job.scenario}/{job.name}"
                if proc.returncode == 0:
                    finished += 1
                    if job.kind == "train":
                        ready[job.scenario] = True
                    if cfg.progress:
                        log(f"[{finished}/{finished + len(todo) + len(running)}] {key}: {time.time() - started:.0f} s "
                            f"(elapsed {(time.time() - t0) / 60:.1f} min)")
                else:
                    failed[key] = f"exit {proc.returncode} (log: {Path(cfg.runs) / job.scenario / 'logs' / job.name}.log)"
                    log(f"FAILED {key}: {failed[key]}")
    finally:
        for proc, (_, fh, _) in running.items():  # interrupted: the runs resume next time
            proc.terminate()
            proc.wait()
            fh.close()
    return {"ran": finished, "failed": failed, "wall_s": round(time.time() - t0, 1)}


# ------------------------------------------------------------------------------ aggregation


def mean_ci(values: Sequence[float]) -> tuple[float | None, float | None, float | None]:
    """Mean and Student-t 95 % interval of ``values`` (interval ``None`` for fewer than 2 values)."""
    from gapl.experiments.tables import aggregate as stat_of
    from gapl.experiments.tables import confidence_interval

    vals = [float(v) for v in values if v is not None]
    if not vals:
        return None, None, None
    stat = stat_of(vals)
    ci = confidence_interval(stat)
    return stat["mean"], (ci[0] if ci else None), (ci[1] if ci else None)


def aggregate(curves: dict[int, list[dict[str, Any]]], metrics: Sequence[str] = SUMMARY_METRICS
              ) -> list[dict[str, Any]]:
    """Per frame (every frame that any seed evaluated, in order): ``seeds`` (how many have the point) and
    ``<metric>_mean``, ``<metric>_lo``, ``<metric>_hi`` (the t interval over the seeds' values)."""
    frames = sorted({r["frames"] for rows in curves.values() for r in rows})
    out = []
    for f in frames:
        at = [r for rows in curves.values() for r in rows if r["frames"] == f]
        row: dict[str, Any] = {"frames": f, "seeds": len(at)}
        for m in metrics:
            row[f"{m}_mean"], row[f"{m}_lo"], row[f"{m}_hi"] = mean_ci([r.get(m) for r in at])
        out.append(row)
    return out


def auc(rows: Sequence[dict[str, Any]], metric: str = "success_rate") -> float | None:
    """Area under ``metric`` against frames (trapezoids) divided by the frame span: the curve's mean
    height over training, in the metric's units (``None`` for fewer than 2 points)."""
    pts = sorted((r["frames"], r[metric]) for r in rows if r.get(metric) is not None)
    if len(pts) < 2 or pts[-1][0] == pts[0][0]:
        return None
    area = sum((f1 - f0) * (y0 + y1) / 2 for (f0, y0), (f1, y1) in zip(pts, pts[1:]))
    return area / (pts[-1][0] - pts[0][0])


def frames_to_reach(mean_rows: Sequence[dict[str, Any]], target: float | None, metric: str = "success_rate"
                    ) -> int | None:
    """The first frame at which the mean curve's ``metric`` is at least ``target`` (``None``: never)."""
    if target is None:
        return None
    for r in mean_rows:
        v = r.get(f"{metric}_mean")
        if v is not None and v >= target - 1e-12:
            return int(r["frames"])
    return None


def half_frames_verdict(frames: int | None, ppo_frames: int | None) -> str:
    """Issue 17's "reaches plain PPO's final success in at most half its frames", from the first frames at
    which a variant's mean success curve (``frames``) and plain PPO's own (``ppo_frames``) reach plain PPO's
    final mean success: ``yes`` (``frames <= ppo_frames / 2``), ``no``, ``trivial`` (plain PPO's curve is there
    at frame 0, so any variant that is there at frame 0 "meets" it) or ``n/a`` (no plain PPO runs)."""
    if ppo_frames is None:
        return "n/a"
    if ppo_frames == 0:
        return "trivial" if frames == 0 else "no"
    return "yes" if frames is not None and 2 * frames <= ppo_frames else "no"


def load_curves(cfg: CurvesConfig, scenario: str) -> dict[str, dict[int, list[dict[str, Any]]]]:
    """``{variant: {seed: curve rows}}`` of the runs of ``scenario`` that have a ``curve.csv``."""
    out: dict[str, dict[int, list[dict[str, Any]]]] = {}
    for variant in cfg.variants:
        for seed in cfg.seeds:
            path = Path(cfg.runs) / scenario / f"{variant}-s{seed}" / "curve.csv"
            if path.exists():
                rows = read_curve_csv(path)
                if rows:
                    out.setdefault(variant, {})[seed] = rows
    return out


def load_baselines(cfg: CurvesConfig, scenario: str) -> dict[str, dict[str, float | None]]:
    """``{baseline: {metric: value}}`` from each finished baseline's ``summary.json``."""
    out = {}
    for b in cfg.baselines:
        path = Path(cfg.runs) / scenario / b / "summary.json"
        if not path.exists():
            continue
        s = json.loads(path.read_text())
        ep = s.get("episodes", {})
        shares = (s.get("actions") or {}).get("fractions") or [None] * len(ACTION_NAMES)
        out[b] = {"success_rate": s.get("success_rate"), "collision_rate": s.get("collision_rate"),
                  "return_env": ep.get("env_return", {}).get("mean"), "mean_speed": ep.get("mean_speed", {}).get("mean"),
                  "progress": ep.get("progress", {}).get("mean"), "episodes": s.get("n_episodes"),
                  **{_share_field(a): f for a, f in zip(ACTION_NAMES, shares)}}
    return out


def scenario_table(curves: dict[str, dict[int, list[dict[str, Any]]]], baselines: dict[str, dict[str, Any]]
                   ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The aggregated CSV rows of one scenario (curves, then baselines) and its markdown summary numbers:
    per variant the final success (mean and CI over seeds), the AUC of success (mean and CI over the
    seeds' AUCs), the frames at which its mean success curve first reaches plain PPO's final mean success and
    whether that is in at most half plain PPO's own frames (:func:`half_frames_verdict`)."""
    rows: list[dict[str, Any]] = []
    means: dict[str, list[dict[str, Any]]] = {}
    for variant, per_seed in curves.items():
        means[variant] = aggregate(per_seed)
        rows += [{"kind": "curve", "name": variant, **r} for r in means[variant]]
    for b, vals in baselines.items():
        rows.append({"kind": "baseline", "name": b, "frames": None, "seeds": None,
                     **{f"{m}_mean": vals.get(m) for m in SUMMARY_METRICS}})
    ppo_final = means["ppo"][-1]["success_rate_mean"] if "ppo" in means else None
    ppo_frames = frames_to_reach(means["ppo"], ppo_final) if "ppo" in means else None
    summary: dict[str, Any] = {"ppo_final_success": ppo_final, "ppo_frames_to_final": ppo_frames, "variants": {}}
    for variant, per_seed in curves.items():
        finals = [rows_[-1].get("success_rate") for rows_ in per_seed.values()]
        last = means[variant][-1]
        reach = frames_to_reach(means[variant], ppo_final)
        summary["variants"][variant] = {
            "seeds": len(per_seed), "last_frames": last["frames"],
            "final_success": mean_ci(finals),
            "final": {m: last[f"{m}_mean"] for m in SUMMARY_METRICS},
            "auc_success": mean_ci([auc(r) for r in per_seed.values()]),
            "auc_minus_ppo": paired_auc_difference(per_seed, curves.get("ppo", {})) if variant != "ppo" else None,
            "frames_to_ppo_final": reach,
            "in_half_ppo_frames": None if variant == "ppo" else half_frames_verdict(reach, ppo_frames)}
    return rows, summary


def paired_auc_difference(variant: dict[int, list[dict[str, Any]]], ppo: dict[int, list[dict[str, Any]]]
                          ) -> dict[str, Any] | None:
    """The variant's AUC of success minus plain PPO's, paired by seed (each seed's variants start from the
    same policy weights): mean and 95 % t interval over the seeds both have, and on how many seeds the
    variant's AUC is above / equal to / below plain PPO's. ``None`` when no seed has both."""
    pairs = [(auc(variant[s]), auc(ppo[s])) for s in sorted(set(variant) & set(ppo))]
    diffs = [a - b for a, b in pairs if a is not None and b is not None]
    if not diffs:
        return None
    return {"seeds": len(diffs), "diff": mean_ci(diffs), "above": sum(d > 1e-12 for d in diffs),
            "equal": sum(abs(d) <= 1e-12 for d in diffs), "below": sum(d < -1e-12 for d in diffs)}


CSV_COLUMNS = ("kind", "name", "frames", "seeds", *(f"{m}_{s}" for m in SUMMARY_METRICS for s in ("mean", "lo", "hi")))


def _fmt(v: float | None, digits: int = 3) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _fmt_ci(triple: tuple[float | None, float | None, float | None]) -> str:
    m, lo, hi = triple
    if m is None:
        return "n/a"
    return f"{m:.3f} [{lo:.3f}, {hi:.3f}]" if lo is not None else f"{m:.3f} (1 seed)"


def markdown(scenario: str, summary: dict[str, Any], baselines: dict[str, dict[str, Any]]) -> str:
    """One scenario's section of ``curves.md``."""
    from gapl.experiments.tables import markdown_table

    ppo = summary["ppo_final_success"]
    lines = [f"## {scenario}", "",
             f"Area under the success curve (mean success over training, trapezoids over the evaluation points; "
             f"mean and 95 % t interval over seeds), its difference to plain PPO's paired by seed (every variant "
             f"of a seed starts from the same policy weights; mean and 95 % t interval of the differences), and "
             f"the frames at which a variant's mean success curve first reaches plain PPO's final mean success "
             f"({_fmt(ppo)}), and whether that is in at most half the frames plain PPO's own mean curve needs "
             f"(yes / no; trivial where plain PPO's is there at frame 0).", ""]
    body = []
    for variant, v in summary["variants"].items():
        reach = v["frames_to_ppo_final"]
        d = v.get("auc_minus_ppo")
        paired = "" if d is None else f"{_fmt_ci(d['diff'])}; {d['above']} / {d['equal']} / {d['below']}"
        body.append([VARIANT_LABELS.get(variant, variant), v["seeds"], v["last_frames"], _fmt_ci(v["final_success"]),
                     _fmt_ci(v["auc_success"]), paired, "not reached" if reach is None else str(reach),
                     v.get("in_half_ppo_frames") or ""])
    lines.append(markdown_table(["variant", "seeds", "frames", "final success", "AUC success",
                                 "AUC minus PPO's, paired by seed; seeds above / equal / below",
                                 "frames to PPO's final success", "in half PPO's frames"], body))
    head = ["success", "CR", "progress [m]", "speed [m/s]", "env return", "actions"]

    def driving(v: dict[str, Any]) -> list[str]:
        return [_fmt(v.get("success_rate")), _fmt(v.get("collision_rate")), _fmt(v.get("progress"), 1),
                _fmt(v.get("mean_speed"), 2), _fmt(v.get("return_env"), 2), _shares_text(v)]

    lines += ["", "At the last point (means over seeds; actions: shares of the evaluation's executed actions):", ""]
    lines.append(markdown_table(["variant", *head], [[VARIANT_LABELS.get(variant, variant), *driving(v["final"])]
                                                     for variant, v in summary["variants"].items()]))
    if baselines:
        lines += ["", "Baselines on the same evaluation episodes (`recipes/evaluate.py seeds=[10000]`):", ""]
        lines.append(markdown_table(["baseline", "episodes", *head],
                                    [[BASELINE_LABELS.get(b, b), v["episodes"], *driving(v)]
                                     for b, v in baselines.items()]))
    return "\n".join(lines) + "\n"


def _shares_text(values: dict[str, Any], top: int = 3) -> str:
    """``"FASTER 67 %, SLOWER 33 %"``: the ``top`` largest ``share_<ACTION>`` of ``values``; ``n/a`` without them."""
    shares = [(a, values.get(_share_field(a))) for a in ACTION_NAMES]
    shares = [(a, f) for a, f in shares if f is not None]
    if not shares:
        return "n/a"
    shares.sort(key=lambda af: -af[1])
    return ", ".join(f"{a} {100 * f:.0f} %" for a, f in shares[:top] if f > 0.005) or "n/a"


def plot(scenario: str, rows: Sequence[dict[str, Any]], path: Path) -> None:
    """``curves-<scenario>.png``: the four metrics against frames, one line and 95 % band per variant,
    the baselines as horizontal dashed lines."""
    from gapl.experiments.plots import _pyplot, _savefig

    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True)
    names = list(dict.fromkeys(r["name"] for r in rows if r["kind"] == "curve"))
    for ax, (m, label) in zip(axes.flat, PLOT_METRICS):
        for i, name in enumerate(names):
            pts = [r for r in rows if r["kind"] == "curve" and r["name"] == name and r[f"{m}_mean"] is not None]
            x = [r["frames"] for r in pts]
            line, = ax.plot(x, [r[f"{m}_mean"] for r in pts], marker=".", label=VARIANT_LABELS.get(name, name),
                            color=f"C{i}")
            band = [(r["frames"], r[f"{m}_lo"], r[f"{m}_hi"]) for r in pts if r[f"{m}_lo"] is not None]
            if m in RATE_METRICS:  # a t interval of a rate can leave [0, 1]; draw the part inside it
                band = [(f, max(lo, 0.0), min(hi, 1.0)) for f, lo, hi in band]
            if band:
                ax.fill_between([b[0] for b in band], [b[1] for b in band], [b[2] for b in band],
                                color=line.get_color(), alpha=0.2, linewidth=0)
        for j, r in enumerate(r for r in rows if r["kind"] == "baseline"):
            if r[f"{m}_mean"] is not None:
                ax.axhline(r[f"{m}_mean"], linestyle="--", color=f"C{len(names) + j}",
                           label=BASELINE_LABELS.get(r["name"], r["name"]))
        ax.set_xlabel("training frames")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"{scenario}: deterministic policy on the fixed evaluation episodes (mean, 95 % band over seeds)")
    path.parent.mkdir(parents=True, exist_ok=True)
    _savefig(fig, path)  # atomically: a kill leaves the previous PNG, not half of one


def write_outputs(cfg: CurvesConfig) -> dict[str, Any]:
    """``<out>/curves-<scenario>.csv`` and ``.png`` per scenario with curves, and ``<out>/curves.md``;
    returns ``{scenario: summary}``."""
    from gapl.io import atomic_write_bytes

    out = Path(cfg.out)
    sections = ["# Learning curves", "",
                f"Runs: `{cfg.runs}`; {cfg.frames} frames, a point every {cfg.every_frames} frames on "
                f"{cfg.curve_episodes} fixed evaluation episodes (env seeds of `recipes/evaluate.py seeds=[{CURVE_SEED}]`); "
                f"seeds {cfg.seeds}. How to read: `docs/learning_curves.md`.", ""]
    result = {}
    for scenario in cfg.scenarios:
        curves, baselines = load_curves(cfg, scenario), load_baselines(cfg, scenario)
        if not curves:
            continue
        rows, summary = scenario_table(curves, baselines)
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        for r in rows:
            writer.writerow({k: "" if r.get(k) is None else r[k] for k in CSV_COLUMNS})
        atomic_write_bytes(out / f"curves-{scenario}.csv", buf.getvalue().encode())
        plot(scenario, rows, out / f"curves-{scenario}.png")
        sections.append(markdown(scenario, summary, baselines))
        result[scenario] = summary
    atomic_write_bytes(out / "curves.md", "\n".join(sections).encode())
    return result


register_schema()
