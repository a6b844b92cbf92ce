"""Evaluate planners and trained policies: ``python recipes/evaluate.py planner=idm_mobil scenario=merge``
(config: recipes/config/evaluate.yaml). The command line over :func:`gapl.evaluation.evaluate.run`."""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from gapl.cli import quiet_warnings, run_command
from gapl.evaluation.evaluate import format_table, run

quiet_warnings()


@hydra.main(version_base=None, config_path="config", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    values, summary = run_command(cfg, run)
    print(format_table(summary))
    print(f"wrote {Path(values['out']) / 'episodes.jsonl'} and summary.json ({summary['wall_s']} s)")


if __name__ == "__main__":
    main()
