"""Shaped return of any recorded episode: replayed through a GAPL training run's reward stack.

The paper's Table 1 "Reward" is GAPL's shaped reward ``w_env r_env + w_llm u_llm + w_gro u_gro``
summed over an episode, for every method, including those that never saw it. That reward is not a
property of the env: it needs a trained distiller, the running statistics of ``Nor(r_env)``, the
weights and the LLM and grounder effects of every visited state. So a method's shaped return is
defined **relative to one GAPL training run** (``recipes/gapl_ppo.py``'s ``checkpoint.pt``):

1. the run's transformed env is rebuilt (:func:`gapl.decision.pipeline.make_gapl_env_from_config`: the
   same LLMEffectTransform, GrounderTransform, DistillerTransform and ShapedRewardTransform) with
   its distiller and reward normalisation as saved, frozen (``update_reward_norm=False``:
   ``Nor(r_env)`` is not updated by the replay);
2. the episode is reset with its recorded env seed and its recorded actions are stepped;
3. the replayed ego trajectory must match the recorded one (to ``tolerance`` metres): an episode
   that does not replay (another env config, another highway-env version) is an error, never a
   silently different number;
4. the shaped return is the sum of the stack's ``reward`` (= the shaped reward) over the steps.

:func:`run` scores a whole ``episodes.jsonl`` (``recipes/shaped_return.py`` is its command line and
``recipes/paper_tables.py`` calls it for Table 1's shaped-return column; its config:
:class:`ShapedReturnConfig`); ``recipes/evaluate.py shaped_from=<checkpoint.pt>`` scores while
evaluating. Definition and caveats: ``docs/metrics.md``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gapl.config import ConfigError, field_doc, from_mapping, option, to_mapping
from gapl.decision.pipeline import LEGACY_ENV_REWARD_NORM, PRESETS

SHAPED_PRESETS = tuple(name for name, preset in PRESETS.items() if preset.shapes_reward)
"""Training presets whose run has a shaped reward (:attr:`gapl.decision.pipeline.Preset.shapes_reward`;
``wo_distiller`` is plain PPO on the env reward)."""

SCHEMA_NAME = "shaped_return_schema"
"""Hydra ``ConfigStore`` name of :class:`ShapedReturnConfig`'s defaults (``recipes/config/shaped_return.yaml``)."""

REQUIRED = "???"
"""The default of a field the command line must set (OmegaConf's mandatory value)."""


@dataclass(frozen=True)
class ShapedReturnConfig:
    """:func:`run`'s config (``recipes/shaped_return.py``)."""

    episodes: str = option(REQUIRED, "an episodes.jsonl written by recipes/evaluate.py (required)")
    checkpoint: str = option(REQUIRED, "a recipes/gapl_ppo.py checkpoint.pt of a preset with a shaped reward "
                             "(gapl, wo_llm, wo_sim; required); '{seed}' is replaced by each episode's evaluation seed")
    out: str | None = option(None, "directory for episodes.jsonl (scored) and summary.json; null: "
                             "<episodes dir>/shaped")
    tolerance: float = option(0.01, "largest replayed-vs-recorded ego position difference [m]", min=0.0, max=100.0,
                              min_inclusive=False)
    progress: bool = option(True, "progress bar")

    def to_dict(self) -> dict[str, Any]:
        """The plain dict (what ``summary.json`` stores as its ``config``)."""
        return to_mapping(self)


def register_schema() -> None:
    """Register :data:`SCHEMA_NAME` (the defaults of :class:`ShapedReturnConfig`) in Hydra's ``ConfigStore``."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node=ShapedReturnConfig().to_dict())


register_schema()


class ReplayMismatch(RuntimeError):
    """A recorded episode did not replay to the same ego trajectory."""


class ShapedReturnScorer:
    """Sums a GAPL run's shaped reward over recorded episodes (module docstring).

    Args:
        checkpoint: a ``recipes/gapl_ppo.py`` ``checkpoint.pt`` of a preset in :data:`SHAPED_PRESETS`.
        llm_config: overrides the run's ``llm`` config (e.g. another cache path); default: the run's.
        tolerance: largest allowed distance [m] between a replayed and a recorded ego position.
        env: an ``env`` section (``{"vehicles_count", "knobs"}``) to replay in instead of the run's, for
            episodes evaluated under a configuration shift (``recipes/evaluate.py env_shift=true``); its
            observation and action spaces must be the run's (:func:`gapl.envs.grid.check_env_match`).
    """

    def __init__(self, checkpoint: str | Path, llm_config: Any = None, tolerance: float = 1e-2,
                 env: dict[str, Any] | None = None):
        import torch

        from gapl.decision.pipeline import make_gapl_env_from_config
        from gapl.decision.utility import Distiller, RunningNorm
        from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator
        from gapl.runs import EVAL_FIX, RunCheckpoint

        self.checkpoint = str(checkpoint)
        if not Path(self.checkpoint).is_file():
            raise FileNotFoundError(f"shaped_from={self.checkpoint!r} does not exist (a recipes/gapl_ppo.py checkpoint.pt)")
        state = RunCheckpoint.load(self.checkpoint, fix=EVAL_FIX).state  # a damaged file: DamagedFileError naming it
        if not isinstance(state, dict) or not {"config", "distiller", "reward_norm"} <= set(state):
            raise ConfigError(f"shaped_from={self.checkpoint!r} is not a recipes/gapl_ppo.py checkpoint "
                              "(needs 'config', 'distiller' and 'reward_norm')")
        cfg = state["config"]
        if cfg["preset"] not in SHAPED_PRESETS:
            raise ConfigError(f"shaped_from={self.checkpoint!r} is a preset={cfg['preset']!r} run, which has no shaped "
                              f"reward; allowed presets: {SHAPED_PRESETS}")
        if env is not None:
            from gapl.envs.grid import check_env_match

            check_env_match(cfg["scenario"], cfg["env"], env, what=f"shaped_from={self.checkpoint!r}", env_shift=True)
            cfg = {**cfg, "env": {"vehicles_count": int(env["vehicles_count"]), "knobs": dict(env["knobs"])}}
        self.config = cfg
        self.scenario = cfg["scenario"]
        self.tolerance = float(tolerance)
        distiller = Distiller(torch.zeros(4), torch.ones(4))
        distiller.load_state_dict(state["distiller"])
        reward_norm = RunningNorm()
        reward_norm.load_state_dict(state["reward_norm"])
        preset = PRESETS[cfg["preset"]]
        grounder = None
        if preset.uses_grounder:
            grounder = Path(cfg["grounder"]["out"]) / "grounder.pt"
            if not grounder.is_file():
                raise FileNotFoundError(f"the run {self.checkpoint!r} used the grounder {str(grounder)!r}, "
                                        "which does not exist any more")
        self.evaluator = None
        if preset.uses_llm:
            self.evaluator = LLMEffectEvaluator(llm_config if llm_config is not None else LLMConfig(**cfg["llm"]))
        self.env = make_gapl_env_from_config(cfg, grounder, distiller, reward_norm, self.evaluator, num_envs=1,
                                             seed=None, update_reward_norm=False)

    def describe(self) -> dict[str, Any]:
        d = self.config["decision"]
        return {"checkpoint": self.checkpoint, "preset": self.config["preset"], "scenario": self.scenario,
                "train_seed": self.config.get("seed"), "weights": [d["w_llm"], d["w_gro"], d["w_env"]],
                "alpha": d["alpha"], "utility_baseline": d["utility_baseline"],
                "env_reward_norm": d.get("env_reward_norm", LEGACY_ENV_REWARD_NORM),
                "llm_backend": self.evaluator.config.backend if self.evaluator else None}

    def score(self, env_seed: int, actions: list[int], trajectory: list[list[float]] | None = None) -> float:
        """Shaped return of the episode that starts from ``env_seed`` and plays ``actions``.

        ``trajectory`` (``[len(actions) + 1, 2]`` ego positions, as in ``episodes.jsonl``), when
        given, is checked against the replay (:class:`ReplayMismatch`)."""
        import torch
        from torchrl.envs.utils import step_mdp

        ref = np.asarray(trajectory, dtype=np.float64) if trajectory is not None else None
        if ref is not None and len(ref) != len(actions) + 1:
            raise ValueError(f"trajectory has {len(ref)} points; {len(actions)} actions need {len(actions) + 1}")
        total = 0.0
        with torch.no_grad():
            td = self.env.reset(seed=int(env_seed))
            self._check(ref, 0, td["ego_position"], env_seed)
            for t, a in enumerate(actions):
                if bool(td["done"].any()):
                    raise ReplayMismatch(f"episode with env seed {env_seed} ended after {t} steps in the replay, "
                                         f"{len(actions)} were recorded")
                td["action"] = torch.as_tensor(int(a))
                td = self.env.step(td)
                nxt = td["next"]
                self._check(ref, t + 1, nxt["ego_position"], env_seed)
                total += float(nxt["reward"].sum())  # the ShapedRewardTransform's output (SHAPED_PRESETS)
                td = step_mdp(td)
        return total

    def _check(self, ref, t: int, position, env_seed: int) -> None:
        if ref is None:
            return
        err = float(np.abs(np.asarray(position, dtype=np.float64).reshape(-1)[:2] - ref[t]).max())
        if err > self.tolerance:
            raise ReplayMismatch(f"episode with env seed {env_seed} does not replay: ego position at step {t} is "
                                 f"{err:.4f} m from the recorded one (tolerance {self.tolerance} m); the recording "
                                 "used another env config or highway-env version")

    def score_record(self, record: dict[str, Any]) -> float:
        """:meth:`score` of one ``episodes.jsonl`` record (its scenario must be the run's)."""
        if record["scenario"] != self.scenario:
            raise ConfigError(f"episode of scenario={record['scenario']!r} cannot be scored by the run "
                              f"{self.checkpoint!r}, trained on scenario={self.scenario!r}")
        return self.score(record["env_seed"], record["actions"], record.get("trajectory") or None)

    def close(self) -> None:
        if not self.env.is_closed:
            self.env.close()
        if self.evaluator is not None:
            self.evaluator.close()


def validate(cfg: ShapedReturnConfig | Mapping[str, Any]) -> ShapedReturnConfig:
    """The checked config of :func:`run` (:func:`gapl.config.from_mapping` of a plain dict, missing keys: the
    defaults), before any work (:class:`~gapl.config.ConfigError` naming the field and the allowed values;
    ``FileNotFoundError`` for a missing episodes file)."""
    cfg = from_mapping(ShapedReturnConfig, cfg)
    for name in ("episodes", "checkpoint"):
        if getattr(cfg, name) == REQUIRED:
            raise ConfigError(f"{name} is required: {name}=<path> ({field_doc(ShapedReturnConfig, name)})")
    if not Path(cfg.episodes).is_file():
        raise FileNotFoundError(f"episodes={cfg.episodes!r} does not exist (an episodes.jsonl of recipes/evaluate.py)")
    return cfg


def load_records(path: str | Path) -> list[dict[str, Any]]:
    """The episode records of an ``episodes.jsonl`` (``ValueError`` for a file that is not one)."""
    rows = []
    for i, line in enumerate(Path(path).read_text().splitlines()):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise ValueError(f"{path}: line {i + 1} is not JSON ({err})") from None
    if not rows:
        raise ValueError(f"{path} holds no episode records")
    for key in ("seed", "env_seed", "actions", "scenario"):
        if key not in rows[0]:
            raise ValueError(f"{path}: records have no {key!r} field (not an episodes.jsonl of recipes/evaluate.py)")
    return rows


def run(cfg: ShapedReturnConfig | Mapping[str, Any]) -> dict[str, Any]:
    """Scores every episode of ``cfg.episodes`` under the run ``cfg.checkpoint`` and returns the summary.

    ``cfg``: a :class:`ShapedReturnConfig` or the plain dict Hydra composes from
    ``recipes/config/shaped_return.yaml``; ``"{seed}"`` in the checkpoint path is replaced by each episode's evaluation seed. Writes, atomically,
    ``<out>/episodes.jsonl`` (the records with ``shaped_return`` filled in) and ``<out>/summary.json``
    (:func:`gapl.evaluation.metrics.summarize` + the scorers' provenance, ``wall_s``, ``steps_replayed``).
    """
    from tqdm.auto import tqdm

    from gapl.evaluation.metrics import summarize
    from gapl.io import atomic_write_bytes, atomic_write_json, package_versions

    cfg = validate(cfg)
    records = load_records(cfg.episodes)
    out = Path(cfg.out) if cfg.out else Path(cfg.episodes).parent / "shaped"
    out.mkdir(parents=True, exist_ok=True)
    paths = {int(r["seed"]): cfg.checkpoint.replace("{seed}", str(int(r["seed"]))) for r in records}
    for seed, path in paths.items():
        if not Path(path).is_file():
            raise FileNotFoundError(f"checkpoint={path!r} (seed {seed}) does not exist")
    t0 = time.time()
    scorers: dict[str, ShapedReturnScorer] = {}
    steps = 0
    try:
        for r in tqdm(records, unit="episode", desc="shaped return", disable=not cfg.progress, dynamic_ncols=True):
            path = paths[int(r["seed"])]
            if path not in scorers:
                scorers[path] = ShapedReturnScorer(path, tolerance=cfg.tolerance)
            r["shaped_return"] = scorers[path].score_record(r)
            r.setdefault("extra", {})["shaped_from"] = path
            steps += len(r["actions"])
        provenance = {p: s.describe() for p, s in scorers.items()}
    finally:
        for s in scorers.values():
            s.close()
    rows = sorted(records, key=lambda r: (r["seed"], r["episode"]))
    atomic_write_bytes(out / "episodes.jsonl", "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows).encode())
    summary = summarize(rows)
    summary["provenance"] = {"shaped_from": provenance, "recorded_by": records[0].get("planner")}
    summary["wall_s"] = round(time.time() - t0, 1)
    summary["steps_replayed"] = steps
    atomic_write_json(out / "summary.json", {**summary, "config": cfg.to_dict(), "versions": package_versions()})
    return summary


def format_summary(summary: dict[str, Any]) -> str:
    """The one-line report of :func:`run`'s summary that ``recipes/shaped_return.py`` prints."""
    s = summary["across_seeds"]["shaped_return"]
    return (f"{summary['planner']} on {summary['scenario']}: {summary['n_episodes']} episodes, shaped return "
            f"{s['mean']:.3f} ± {s['std']:.3f} over seeds {summary['seeds']} ({summary['steps_replayed']} steps "
            f"replayed in {summary['wall_s']} s)")
