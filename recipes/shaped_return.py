"""Shaped return of recorded episodes: ``python recipes/shaped_return.py episodes=<episodes.jsonl> checkpoint=<ckpt>``.

The paper's "Reward" column is GAPL's shaped reward summed over an episode, for every method. It
is defined relative to one GAPL training run (:mod:`gapl.evaluation.shaped_return`): each episode of an
``episodes.jsonl`` (any planner, ``recipes/evaluate.py``) is replayed from its env seed with its
recorded actions through that run's LLM / grounder / distiller / shaped-reward transforms, frozen,
and its shaped rewards are summed. A replay that does not reproduce the recorded trajectory is an
error. Writes, atomically, ``<out>/episodes.jsonl`` (the records with ``shaped_return`` filled in)
and ``<out>/summary.json`` (:func:`gapl.evaluation.metrics.summarize` + the scorer's provenance).
The command line over :func:`gapl.evaluation.shaped_return.run` (config: recipes/config/shaped_return.yaml).

``recipes/evaluate.py shaped_from=<ckpt>`` does the same while evaluating.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from gapl.cli import USER_ERRORS, quiet_warnings, run_command
from gapl.evaluation.shaped_return import ReplayMismatch, format_summary, run

quiet_warnings()


@hydra.main(version_base=None, config_path="config", config_name="shaped_return")
def main(cfg: DictConfig) -> None:
    _, summary = run_command(cfg, run, errors=(*USER_ERRORS, ValueError, ReplayMismatch))
    print(format_summary(summary))


if __name__ == "__main__":
    main()
