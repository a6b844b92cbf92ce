"""Evaluate planners and trained policies: ``python recipes/evaluate.py planner=idm_mobil scenario=merge``
(config: recipes/config/evaluate.yaml). The command line over :func:`gapl.evaluation.evaluate.run`."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from gapl.evaluation.evaluate import format_table, run

warnings.filterwarnings("ignore", category=DeprecationWarning)
warnings.filterwarnings("ignore", category=FutureWarning)


@hydra.main(version_base=None, config_path="config", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    from gapl.config import ConfigError

    values = OmegaConf.to_container(cfg, resolve=True)
    try:
        summary = run(values)
    except (ConfigError, FileNotFoundError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    print(format_table(summary))
    print(f"wrote {Path(values['out']) / 'episodes.jsonl'} and summary.json ({summary['wall_s']} s)")


if __name__ == "__main__":
    main()
