"""Evaluate any planner: ``python recipes/evaluate.py planner=saycan scenario=merge episodes=10 seeds=[0,1,2]``.

Config: :class:`EvaluateConfig` (every field, its default and its allowed values; registered in Hydra as
:data:`SCHEMA_NAME`, composed by ``recipes/config/evaluate.yaml``); planners: :mod:`gapl.evaluation.planners` (``docs/baselines.md``);
metrics: :mod:`gapl.evaluation.metrics` (``docs/metrics.md``).

Every (seed, episode) pair has a fixed env seed and planner seed, so a run is reproducible whatever
the number of workers. Episodes are spread over ``workers`` processes (each builds its own env and
planner); a planner with memory across episodes (Reflexion) runs each seed's episodes in order in
one process. Actions are deterministic (trained policies: argmax). Writes, atomically:

* ``<out>/episodes.jsonl``: one :class:`gapl.evaluation.metrics.EpisodeRecord` per line, sorted by (seed,
  episode), rewritten as results arrive;
* ``<out>/summary.json``: means and stds (:func:`gapl.evaluation.metrics.summarize`), the planner's
  provenance (LLM backend, checkpoints), the training and the evaluation env configuration
  (``train_env``, ``eval_env``, ``env_shift``) and the config;

and prints a table.

A checkpoint (``ppo``, ``gapl``, ``shaped_from``) is evaluated on the env it was trained with
(``env.vehicles_count`` and ``env.knobs`` must match its run's); ``env_shift=true`` evaluates it on
other knobs (e.g. ``env.knobs={lanes_count: 4, vehicles_density: 3}``) when the observation and
action spaces are the same (:func:`gapl.envs.grid.check_env_match`), checked before any episode.

:func:`run` is that config-driven entry point (``recipes/evaluate.py``). Without a config,
:func:`evaluate_planner` plays a planner on given ``(seed, episode)`` pairs and returns their
:class:`~gapl.evaluation.metrics.EpisodeRecord` objects (the same env and planner seeds as :func:`run`), and
:func:`play_episode` plays one episode on a given env.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gapl.config import ConfigError, check_config, check_int, from_mapping, interpolate, option, to_mapping
from gapl.decision.config import EnvConfig
from gapl.envs import SCENARIOS
from gapl.evaluation.planners import PLANNERS, PlannerOptions
from gapl.llm.evaluator import LLMConfig

SCHEMA_NAME = "evaluate_schema"
"""Hydra ``ConfigStore`` name of :class:`EvaluateConfig`'s defaults (``defaults: [evaluate_schema, _self_]`` in
``recipes/config/evaluate.yaml``)."""


@dataclass(frozen=True)
class EvaluateConfig:
    """:func:`run`'s config (``recipes/evaluate.py``): which planner, on which episodes, with what.

    Sections reuse the configs of their parts: ``env:`` is :class:`gapl.decision.config.EnvConfig`,
    ``planner_options:`` :class:`gapl.evaluation.planners.PlannerOptions` and ``llm:``
    :class:`gapl.llm.evaluator.LLMConfig`. ``${...}`` in ``grounder`` and ``out`` are replaced by the
    config's values (:meth:`resolved`)."""

    planner: str = option("idm_mobil", "the planner (docs/baselines.md)", choices=PLANNERS)
    scenario: str = option("highway", "the scenario", choices=SCENARIOS)
    episodes: int = option(4, "episodes per seed", min=1, max=100_000)
    seeds: list = option(default_factory=lambda: [0], doc="fixed evaluation seeds (a non-empty list of distinct "
                         "integers >= 0); each (seed, episode) has its own env seed")
    workers: int = option(2, "processes; each builds its own env and planner", min=1, max=64)
    max_steps: int | None = option(None, "cap on decision steps per episode (null: the env's own end)", min=1)
    checkpoint: str | None = option(None, "ppo / gapl: a recipes/gapl_ppo.py checkpoint.pt; '{seed}' is replaced "
                                    "by each seed")
    grounder: str | None = option("artifacts/grounder/${scenario}-n${env.vehicles_count}/grounder.pt",
                                  "the grounder of saycan, rollout, world_model and greedy")
    shaped_from: str | None = option(None, "a GAPL run's checkpoint.pt ('{seed}' replaced): each episode's "
                                     "shaped_return under that run's shaped reward (gapl.evaluation.shaped_return; "
                                     "docs/metrics.md); null: not scored")
    env_shift: bool = option(False, "true: a checkpoint (ppo, gapl, shaped_from) may be evaluated on other env.knobs "
                             "than it was trained with when the observation and action spaces are the same "
                             "(gapl.envs.grid.check_env_match); false: they must match")
    env: EnvConfig = field(default_factory=EnvConfig)
    planner_options: PlannerOptions = field(default_factory=PlannerOptions)
    llm: LLMConfig = field(default_factory=LLMConfig)
    out: str = option("runs/evaluate/${scenario}-${planner}", "the output directory (episodes.jsonl, summary.json)")
    video: bool = option(False, "MP4 + GIF per selected episode in <out>/videos, effects panel beside the road "
                         "(gapl.video)")
    video_episodes: int = option(1, "video=true: episodes 0..video_episodes-1 of each seed get one", min=1)
    video_fps: int = option(4, "frames (decisions) per second of the videos", min=1, max=60)
    progress: bool = option(True, "progress bar")

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any] | EvaluateConfig) -> EvaluateConfig:
        """The checked config of a plain nested dict (Hydra's; missing keys: the defaults) or of an
        ``EvaluateConfig``; ``${...}`` in ``grounder`` and ``out`` resolved."""
        cfg = raw if isinstance(raw, cls) else from_mapping(cls, raw)
        return check_config(cfg.resolved())

    def to_dict(self) -> dict[str, Any]:
        """The plain nested dict (what ``summary.json`` stores as its ``config``)."""
        return to_mapping(self)

    def resolved(self) -> EvaluateConfig:
        """The config with ``${key}`` / ``${section.key}`` in ``grounder`` and ``out`` replaced by the values."""
        return dataclasses.replace(self, grounder=interpolate(self, self.grounder), out=interpolate(self, self.out))

    def check(self) -> None:
        """Rules about several fields (each value alone is checked by its field's metadata)."""
        check_seeds(self.seeds)
        check_llm_budget(self)
        if getattr(self.env, "grid", None) is not None:
            raise ConfigError(f"env.grid={self.env.grid!r}: an evaluation plays env.knobs; allowed: env.grid=null "
                              "(a grid of cells: one evaluation per cell with env.knobs, "
                              "gapl.experiments.env_sensitivity)")

    def checkpoint_for(self, seed: int, key: str = "checkpoint") -> str | None:
        """``checkpoint`` or ``shaped_from`` (``key``) with ``{seed}`` replaced by ``seed``."""
        ckpt = getattr(self, key)
        return ckpt.replace("{seed}", str(seed)) if isinstance(ckpt, str) else ckpt

    @property
    def env_dict(self) -> dict[str, Any]:
        """The ``env`` section as a plain dict (``{"vehicles_count", "knobs"}``)."""
        return {"vehicles_count": self.env.vehicles_count, "knobs": dict(self.env.knobs)}


def check_seeds(seeds: Any, field_name: str = "seeds") -> None:
    """``seeds``: a non-empty list of distinct integers >= 0."""
    if not isinstance(seeds, (list, tuple)) or not seeds:
        raise ConfigError(f"{field_name}={seeds!r} must be a non-empty list of integers, e.g. {field_name}=[0,1,2]")
    for s in seeds:
        check_int(f"{field_name}[]", s, min_value=0)
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"{field_name}={seeds!r} has duplicates")


def check_llm_budget(cfg: EvaluateConfig) -> None:
    """LLM budget caps need ``workers=1`` (each worker process would have a budget of its own)."""
    if (cfg.llm.max_calls is not None or cfg.llm.max_cost_usd is not None) and cfg.workers > 1:
        raise ConfigError(f"llm.max_calls / llm.max_cost_usd need workers=1 (each of workers={cfg.workers} "
                          "processes would have a budget of its own)")


def register_schema() -> None:
    """Register :data:`SCHEMA_NAME` (the defaults of :class:`EvaluateConfig`) in Hydra's ``ConfigStore``."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node=EvaluateConfig().to_dict())


register_schema()


def episode_seeds(seed: int, episode: int) -> tuple[int, int]:
    """``(env seed, planner seed)`` of one (seed, episode) pair: independent of the planner and the worker."""
    import numpy as np

    env_seed, planner_seed = np.random.SeedSequence([int(seed), int(episode)]).generate_state(2)
    return int(env_seed), int(planner_seed)


def validate(cfg: EvaluateConfig | Mapping[str, Any]) -> EvaluateConfig:
    """The checked config of :func:`run` (:meth:`EvaluateConfig.from_dict`), before any work
    (:class:`~gapl.config.ConfigError` naming the field and the allowed values; ``FileNotFoundError`` for a
    missing checkpoint or grounder; a damaged checkpoint fails here)."""
    from gapl.envs import scenario_config
    from gapl.envs.grid import check_env_match
    from gapl.evaluation.planners import NEEDS_CHECKPOINT, NEEDS_GROUNDER
    from gapl.runs import EVAL_FIX, RunCheckpoint

    cfg = EvaluateConfig.from_dict(cfg)
    scenario_config(cfg.scenario, vehicles_count=cfg.env.vehicles_count, **dict(cfg.env.knobs))
    if cfg.shaped_from is not None:
        for s in cfg.seeds:
            path = cfg.checkpoint_for(s, "shaped_from")
            if not os.path.isfile(path):
                raise FileNotFoundError(f"shaped_from={path!r} (seed {s}) does not exist; it must be a "
                                        "recipes/gapl_ppo.py checkpoint.pt of a preset with a shaped reward")
            stored = RunCheckpoint.load(path, fix=EVAL_FIX).raw_config  # a damaged file fails here, before any episode
            if cfg.env_shift and stored.get("scenario") == cfg.scenario:
                check_env_match(cfg.scenario, stored["env"], cfg.env_dict, what=f"shaped_from={path!r}", env_shift=True)
    if cfg.planner in NEEDS_CHECKPOINT:
        if not cfg.checkpoint:
            raise ConfigError(f"planner={cfg.planner!r} needs checkpoint=<recipes/gapl_ppo.py checkpoint.pt>")
        for s in cfg.seeds:
            path = cfg.checkpoint_for(s)
            if not os.path.isfile(path):
                raise FileNotFoundError(f"checkpoint={path!r} (seed {s}) does not exist")
            stored = RunCheckpoint.load(path, fix=EVAL_FIX).raw_config
            if stored.get("scenario") == cfg.scenario and "env" in stored:
                check_env_match(cfg.scenario, stored["env"], cfg.env_dict, what=f"checkpoint {path!r}",
                                env_shift=cfg.env_shift)
    if cfg.planner in NEEDS_GROUNDER and not (cfg.grounder and os.path.isfile(cfg.grounder)):
        raise FileNotFoundError(f"planner={cfg.planner!r} needs grounder=<grounder.pt>; {cfg.grounder!r} "
                                "does not exist (recipes/gapl_ppo.py or recipes/train_grounder.py make one)")
    return cfg

# ------------------------------------------------------------------------------------ worker side

_WORKER: dict[str, Any] = {}


def _init_worker() -> None:
    os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(1)


def _clear_worker_cache() -> None:
    """Closes and forgets this process's envs and planners (:func:`run` calls it before evaluating in
    its own process, so a second run there builds them from its own config)."""
    for key, value in list(_WORKER.items()):
        if isinstance(value, tuple) and len(value) == 2 and isinstance(key, str):  # (env, planner) of build
            for part in value:
                try:
                    part.close()
                except Exception:  # noqa: BLE001 - closing is best effort
                    pass
    _WORKER.clear()


def build(cfg: EvaluateConfig, seed: int):
    """The env and planner of one seed (cached per process: one per checkpoint)."""
    from gapl.envs import make_gym_env
    from gapl.evaluation.planners import make_planner

    ckpt = cfg.checkpoint_for(seed)
    key = ckpt or ""
    if key not in _WORKER:
        e = cfg.env
        env = make_gym_env(cfg.scenario, vehicles_count=e.vehicles_count, **dict(e.knobs))
        planner = make_planner(cfg.planner, scenario=cfg.scenario, vehicles_count=e.vehicles_count,
                               env_knobs=dict(e.knobs), options=cfg.planner_options, llm_config=cfg.llm,
                               grounder=cfg.grounder, checkpoint=ckpt, env_shift=cfg.env_shift)
        if cfg.video:
            from gapl.video import enable_rendering

            enable_rendering(env)  # rgb_array, offscreen: rendered only for the episodes that get a video
        _WORKER[key] = (env, planner)
    return _WORKER[key]


def scorer_for(cfg: EvaluateConfig, seed: int):
    """The :class:`gapl.evaluation.shaped_return.ShapedReturnScorer` of ``shaped_from`` for ``seed`` (one per process), or None."""
    from gapl.evaluation.shaped_return import ShapedReturnScorer

    path = cfg.checkpoint_for(seed, "shaped_from")
    if path is None:
        return None
    key = ("shaped", path)
    if key not in _WORKER:
        scorer = ShapedReturnScorer(path, env=cfg.env_dict if cfg.env_shift else None)
        if scorer.scenario != cfg.scenario:
            raise ConfigError(f"shaped_from={path!r} was trained on scenario={scorer.scenario!r}, not {cfg.scenario!r}")
        _WORKER[key] = scorer
    return _WORKER[key]


def play_episode(env, planner, scenario: str, seed: int, episode: int, *, max_steps: int | None = None,
                 name: str | None = None, make_recorder: Callable[[], Any] | None = None):
    """Plays the (``seed``, ``episode``) episode of ``planner`` on the gym ``env`` and returns its
    :class:`~gapl.evaluation.metrics.EpisodeRecord`.

    The env and the planner are reset with :func:`episode_seeds`; the episode ends when the env ends
    it or after ``max_steps`` decisions (``truncated``). ``name`` is the record's ``planner``
    (default ``planner.name``). ``make_recorder``, called once after the resets, may return a
    :class:`gapl.video.EpisodeRecorder` (or None) that records the episode. The planner's
    ``on_episode_end`` gets the record; ``shaped_return`` stays None (see :func:`evaluate_planner`)."""
    from gapl.evaluation.metrics import EpisodeTracker, goal_reached, route_reference

    env_seed, planner_seed = episode_seeds(seed, episode)
    obs, info = env.reset(seed=env_seed)
    planner.reset(env, planner_seed)
    reference = route_reference(env, scenario)
    tracker = EpisodeTracker(reference, info)
    calls0, prompts0 = planner.llm_counts()
    llm0 = _llm_spent(planner)
    recorder = make_recorder() if make_recorder is not None else None
    limit = max_steps or 10**9
    truncated = False
    while True:
        if recorder is not None:
            recorder.before_decision()
        t0 = time.perf_counter()
        action = planner.act(env, obs, info)
        dt = time.perf_counter() - t0
        if recorder is not None:  # the state of this decision, its effects and the action (after the timing)
            recorder.decision(obs, info, action)
        obs, reward, terminated, truncated, info = env.step(action)
        tracker.step(action, reward, info, decision_s=dt)
        if terminated or truncated:
            break
        if len(tracker.rewards) >= limit:
            truncated = True
            break
    calls, prompts = planner.llm_counts()
    record = tracker.finish(planner=name or planner.name, scenario=scenario, seed=seed, episode=episode,
                            env_seed=env_seed, truncated=truncated, llm_calls=calls - calls0,
                            llm_prompts=prompts - prompts0, arrived=goal_reached(env, scenario, reference))
    record.extra.update({k: v - llm0[k] for k, v in _llm_spent(planner).items()})
    if recorder is not None:
        record.extra["video"] = recorder.finish(info)
    planner.on_episode_end(record)
    return record


def _score(record, scorer) -> None:
    """Fills ``record.shaped_return`` from a :class:`~gapl.evaluation.shaped_return.ShapedReturnScorer`."""
    if scorer is not None:  # after the episode: the replay never touches the evaluated env or planner
        record.shaped_return = scorer.score(record.env_seed, record.actions, record.trajectory)
        record.extra["shaped_from"] = scorer.checkpoint


def evaluate_planner(planner, scenario: str, episodes: Iterable[tuple[int, int]], *, env=None,
                     vehicles_count: int = 10, env_knobs: dict[str, Any] | None = None, max_steps: int | None = None,
                     scorer=None) -> list:
    """Plays ``planner`` (a :class:`gapl.evaluation.planners.Planner`, e.g. from
    :func:`~gapl.evaluation.planners.make_planner`) on the ``(seed, episode)`` pairs ``episodes``, in
    order, and returns their :class:`~gapl.evaluation.metrics.EpisodeRecord` objects.

    An episode's env and planner seeds depend only on its pair (:func:`episode_seeds`), so a pair
    gives the episode ``recipes/evaluate.py seeds=[seed]`` plays as number ``episode`` with the same
    env settings (a planner with memory across episodes, Reflexion, also needs the same earlier
    episodes before it). ``env``: a gym env of ``scenario`` (:func:`gapl.envs.make_gym_env`); when
    None one is made from ``vehicles_count`` and ``env_knobs`` and closed at the end. ``scorer``: a
    :class:`~gapl.evaluation.shaped_return.ShapedReturnScorer` that fills each ``shaped_return``."""
    own_env = env is None
    if own_env:
        from gapl.envs import make_gym_env

        env = make_gym_env(scenario, vehicles_count=vehicles_count, **dict(env_knobs or {}))
    try:
        records = []
        for seed, episode in episodes:
            record = play_episode(env, planner, scenario, int(seed), int(episode), max_steps=max_steps)
            _score(record, scorer)
            records.append(record)
        return records
    finally:
        if own_env:
            env.close()


def run_episode(cfg: EvaluateConfig, env, planner, seed: int, episode: int):
    """:func:`play_episode` with :func:`run`'s config: its ``max_steps``, videos and ``shaped_from`` scorer."""
    record = play_episode(env, planner, cfg.scenario, seed, episode, max_steps=cfg.max_steps, name=cfg.planner, make_recorder=lambda: video_recorder(cfg, env, planner, seed, episode))
    _score(record, scorer_for(cfg, seed))
    return record


def _llm_spent(planner) -> dict[str, float]:
    """Cumulative LLM tokens, cost [USD] and call latency [s] of ``planner`` (zeros without an LLM)."""
    c = planner.llm.evaluator.counters if planner.llm is not None else None
    if c is None:
        return {"llm_tokens": 0, "llm_cost_usd": 0.0, "llm_latency_s": 0.0}
    return {"llm_tokens": c.prompt_tokens + c.completion_tokens, "llm_cost_usd": c.cost_usd,
            "llm_latency_s": c.latency_s}


def video_recorder(cfg: EvaluateConfig, env, planner, seed: int, episode: int):
    """A :class:`gapl.video.EpisodeRecorder` writing ``<out>/videos/s<seed>-e<episode>.mp4`` (and .gif)
    when ``video=true`` and ``episode < video_episodes``, else None."""
    if not cfg.video or episode >= cfg.video_episodes:
        return None
    from gapl.video import EpisodeRecorder, probe_for

    key = ("probe", cfg.checkpoint_for(seed) or "")
    if key not in _WORKER:  # effects for the panel of a trained policy (the others expose their own)
        _WORKER[key] = probe_for(planner, cfg.scenario, llm_config=cfg.llm, vehicles_count=cfg.env.vehicles_count,
                                 env_knobs=dict(cfg.env.knobs))
    return EpisodeRecorder(env, planner, Path(cfg.out) / "videos" / f"s{seed}-e{episode}", probe=_WORKER[key],
                           fps=cfg.video_fps)


def train_env(cfg: EvaluateConfig) -> dict | None:
    """The env section (``{"vehicles_count", "knobs"}``, plus ``grid`` for a grid run) that :func:`run`'s
    planner was trained with: a checkpoint's run (``ppo``, ``gapl``; ``{"by_seed": {seed: section}}``
    when the seeds' checkpoints differ), a grounder's warm-up data (``saycan``, ``rollout``,
    ``world_model``, ``greedy``; with ``"source": "grounder warm-up"``), or None for a planner that
    was not trained (``idm_mobil``, ``random``, ``reflexion``)."""
    from gapl.envs.grid import env_section
    from gapl.evaluation.planners import NEEDS_CHECKPOINT, NEEDS_GROUNDER
    from gapl.runs import EVAL_FIX, RunCheckpoint

    if cfg.planner in NEEDS_CHECKPOINT:
        by_seed = {str(s): env_section(RunCheckpoint.load(cfg.checkpoint_for(s), fix=EVAL_FIX).raw_config["env"])
                   for s in cfg.seeds}
        sections = list(by_seed.values())
        return sections[0] if all(x == sections[0] for x in sections) else {"by_seed": by_seed}
    if cfg.planner in NEEDS_GROUNDER:
        from gapl.grounder.train import load_grounder

        ident = load_grounder(cfg.grounder)[1].get("data_identity") or {}
        if "vehicles_count" not in ident:
            return None
        return {**env_section({"vehicles_count": ident["vehicles_count"], "knobs": ident.get("env") or {}}),
                "source": "grounder warm-up"}
    return None


def run_unit(cfg: EvaluateConfig, seed: int, episodes: list[int]) -> list[dict]:
    """Episodes of one seed, in order, in this process (JSON records; one task of :func:`run`'s worker pool)."""
    env, planner = build(cfg, seed)
    return [run_episode(cfg, env, planner, seed, ep).to_json() for ep in episodes]


# ------------------------------------------------------------------------------------ driver side

SUMMARY_ROWS = (("collision rate", "crashed"), ("success rate", "success"), ("progress [m]", "progress"),
                ("mean speed [m/s]", "mean_speed"), ("action entropy [bits]", "action_entropy"),
                ("ADE [m]", "ade"), ("FDE [m]", "fde"), ("env return", "env_return"),
                ("shaped return", "shaped_return"), ("energy", "energy"), ("comfort (discomfort)", "comfort"),
                ("steps", "steps"), ("decision [ms/step]", "decision_ms"), ("LLM calls/step", "llm_calls_per_step"),
                ("LLM prompts/step", "llm_prompts_per_step"))


def format_table(summary: dict) -> str:
    """The summary as text: mean ± std and the 95 % interval (Wilson for the rates, t otherwise) per metric,
    then the pooled action histogram."""
    from gapl.evaluation.metrics import format_histogram

    def cell(v):
        if v.get("mean") is None:
            return "n/a"
        return f"{v['mean']:.3f} ± {v['std']:.3f}"

    def ci(where, key):
        c = summary.get("ci95", {}).get(where, {}).get(key)
        return "n/a" if c is None else f"[{c[0]:.3f}, {c[1]:.3f}]"

    head = (f"{summary['planner']} on {summary['scenario']}: {summary['n_episodes']} episodes, "
            f"seeds {summary['seeds']}, LLM backend: {summary['provenance'].get('llm_backend')}")
    lines = [head]
    if summary.get("eval_env") is not None:
        env = f"env: {_env_text(summary['eval_env'])}"
        if summary.get("train_env") is not None:
            env += f"; trained with {_env_text(summary['train_env'])}"
        lines.append(env + ("  (env_shift=true)" if summary.get("env_shift") else ""))
    lines += [f"| {'metric':<22} | {'over episodes':>20} | {'95 % CI':>20} | {'over seed means':>20} |",
             f"|{'-' * 24}|{'-' * 22}|{'-' * 22}|{'-' * 22}|"]
    for label, key in SUMMARY_ROWS:
        lines.append(f"| {label:<22} | {cell(summary['episodes'].get(key, {})):>20} | {ci('episodes', key):>20} | "
                     f"{cell(summary['across_seeds'].get(key, {})):>20} |")
    lines.append(f"actions (pooled over episodes): {format_histogram(summary.get('actions'), top=5)}")
    return "\n".join(lines)


def _env_text(env: dict) -> str:
    if "by_seed" in env:
        return "; ".join(f"seed {s}: {_env_text(e)}" for s, e in env["by_seed"].items())
    text = f"vehicles_count={env['vehicles_count']}, knobs={env['knobs']}"
    return text + (f", grid={env['grid']}" if env.get("grid") else "")


def _write_episodes(path: Path, records: list[dict]) -> None:
    from gapl.io import atomic_write_bytes

    rows = sorted(records, key=lambda r: (r["seed"], r["episode"]))
    atomic_write_bytes(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows).encode())


def run(cfg: EvaluateConfig | Mapping[str, Any]) -> dict:
    """Evaluates ``cfg.planner`` on ``cfg.episodes`` episodes of each of ``cfg.seeds`` and returns the summary.

    ``cfg``: an :class:`EvaluateConfig` or the plain nested dict Hydra composes from
    ``recipes/config/evaluate.yaml`` (missing keys: the defaults); it is checked first
    (:func:`validate`), then a planner that may ask an LLM checks its provider with one request. Writes
    ``<out>/episodes.jsonl`` (as results arrive) and ``<out>/summary.json`` (module docstring)."""
    from tqdm.auto import tqdm

    from gapl.envs.grid import env_section
    from gapl.evaluation.metrics import summarize
    from gapl.evaluation.planners import PLANNER_CATEGORIES, PLANNER_CLASSES, PLANNERS
    from gapl.io import atomic_write_json, package_versions

    cfg = validate(cfg)
    if PLANNER_CATEGORIES[cfg.planner] != "classical":  # may ask the LLM: a hosted one gets one request first
        from gapl.llm.evaluator import check_provider

        check_provider(cfg.llm, cache=False)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    memory = PLANNER_CLASSES[cfg.planner].episodic_memory
    episodes = list(range(cfg.episodes))
    units = [(s, episodes) for s in cfg.seeds] if memory else [(s, [e]) for s in cfg.seeds for e in episodes]
    workers = min(cfg.workers, len(units))
    records: list[dict] = []
    t0 = time.time()
    bar = tqdm(total=len(cfg.seeds) * cfg.episodes, unit="episode", desc=f"{cfg.planner} {cfg.scenario}",
               disable=not cfg.progress, dynamic_ncols=True)
    if workers == 1:
        _init_worker()
        _clear_worker_cache()
        for seed, eps in units:
            records += run_unit(cfg, seed, eps)
            _write_episodes(out / "episodes.jsonl", records)
            bar.update(len(eps))
        provenance = build(cfg, cfg.seeds[0])[1].describe()
    else:
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker) as pool:
            futures = {pool.submit(run_unit, cfg, seed, eps): (seed, eps) for seed, eps in units}
            for fut in cf.as_completed(futures):
                records += fut.result()
                _write_episodes(out / "episodes.jsonl", records)
                bar.update(len(futures[fut][1]))
            provenance = pool.submit(_describe, cfg).result()
    bar.close()
    summary = summarize(records)
    summary["provenance"] = provenance
    summary["train_env"] = train_env(cfg)
    summary["eval_env"] = env_section(cfg.env_dict)
    summary["env_shift"] = cfg.env_shift
    steps = sum(r["steps"] for r in records) or 1
    spent = {k: sum(r["extra"].get(k, 0) for r in records) for k in ("llm_tokens", "llm_cost_usd", "llm_latency_s")}
    summary["llm"] = {"calls": round(sum(r["llm_calls_per_step"] * r["steps"] for r in records)), **spent,
                      "tokens_per_step": spent["llm_tokens"] / steps, "cost_usd_per_step": spent["llm_cost_usd"] / steps,
                      "latency_s_per_step": spent["llm_latency_s"] / steps}
    summary["videos"] = [r["extra"]["video"] for r in sorted(records, key=lambda r: (r["seed"], r["episode"]))
                         if "video" in r["extra"]]
    summary["wall_s"] = round(time.time() - t0, 1)
    summary["workers"] = workers
    atomic_write_json(out / "summary.json", {**summary, "config": cfg.to_dict(), "versions": package_versions(),
                                             "planners_available": list(PLANNERS)})
    return summary


def _describe(cfg: EvaluateConfig) -> dict:
    return build(cfg, cfg.seeds[0])[1].describe()
