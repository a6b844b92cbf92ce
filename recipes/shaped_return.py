"""Shaped return of recorded episodes: ``python recipes/shaped_return.py episodes=<episodes.jsonl> checkpoint=<ckpt>``.

The paper's "Reward" column is GAPL's shaped reward summed over an episode, for every method. It
is defined relative to one GAPL training run (:mod:`gapl.evaluation.shaped_return`): each episode of an
``episodes.jsonl`` (any planner, ``recipes/evaluate.py``) is replayed from its env seed with its
recorded actions through that run's LLM / grounder / distiller / shaped-reward transforms, frozen,
and its shaped rewards are summed. A replay that does not reproduce the recorded trajectory is an
error. Writes, atomically, ``<out>/episodes.jsonl`` (the records with ``shaped_return`` filled in)
and ``<out>/summary.json`` (:func:`gapl.evaluation.metrics.summarize` + the scorer's provenance).

``recipes/evaluate.py shaped_from=<ckpt>`` does the same while evaluating.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

warnings.filterwarnings("ignore", category=DeprecationWarning)
warnings.filterwarnings("ignore", category=FutureWarning)

TOP_KEYS = ("episodes", "checkpoint", "out", "tolerance", "progress")


def validate(cfg: dict[str, Any]) -> None:
    from gapl.config import ConfigError, check_choice, check_float, check_keys

    check_keys("config", cfg, TOP_KEYS)
    if not isinstance(cfg["episodes"], str) or not Path(cfg["episodes"]).is_file():
        raise FileNotFoundError(f"episodes={cfg['episodes']!r} does not exist (an episodes.jsonl of recipes/evaluate.py)")
    if not isinstance(cfg["checkpoint"], str) or not cfg["checkpoint"]:
        raise ConfigError(f"checkpoint={cfg['checkpoint']!r} must be a recipes/gapl_ppo.py checkpoint.pt path")
    check_float("tolerance", cfg["tolerance"], min_value=0.0, max_value=100.0, min_inclusive=False)
    check_choice("progress", cfg["progress"], (True, False))


def load_records(path: str) -> list[dict[str, Any]]:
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


def run(cfg: dict[str, Any]) -> dict[str, Any]:
    from tqdm.auto import tqdm

    from gapl.io import atomic_write_bytes, atomic_write_json, package_versions
    from gapl.evaluation.metrics import summarize
    from gapl.evaluation.shaped_return import ShapedReturnScorer

    validate(cfg)
    records = load_records(cfg["episodes"])
    out = Path(cfg["out"]) if cfg["out"] else Path(cfg["episodes"]).parent / "shaped"
    out.mkdir(parents=True, exist_ok=True)
    paths = {int(r["seed"]): cfg["checkpoint"].replace("{seed}", str(int(r["seed"]))) for r in records}
    for seed, path in paths.items():
        if not Path(path).is_file():
            raise FileNotFoundError(f"checkpoint={path!r} (seed {seed}) does not exist")
    t0 = time.time()
    scorers: dict[str, ShapedReturnScorer] = {}
    steps = 0
    try:
        for r in tqdm(records, unit="episode", desc="shaped return", disable=not cfg["progress"], dynamic_ncols=True):
            path = paths[int(r["seed"])]
            if path not in scorers:
                scorers[path] = ShapedReturnScorer(path, tolerance=cfg["tolerance"])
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
    atomic_write_json(out / "summary.json", {**summary, "config": cfg, "versions": package_versions()})
    return summary


@hydra.main(version_base=None, config_path="config", config_name="shaped_return")
def main(cfg: DictConfig) -> None:
    from gapl.config import ConfigError
    from gapl.evaluation.shaped_return import ReplayMismatch

    values = OmegaConf.to_container(cfg, resolve=True)
    try:
        summary = run(values)
    except (ConfigError, FileNotFoundError, TypeError, ValueError, ReplayMismatch) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    s = summary["across_seeds"]["shaped_return"]
    print(f"{summary['planner']} on {summary['scenario']}: {summary['n_episodes']} episodes, shaped return "
          f"{s['mean']:.3f} ± {s['std']:.3f} over seeds {summary['seeds']} ({summary['steps_replayed']} steps "
          f"replayed in {summary['wall_s']} s)")


if __name__ == "__main__":
    main()
