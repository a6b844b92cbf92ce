"""GAPL end to end: ``python recipes/gapl_ppo.py scenario=merge`` (config: recipes/config/gapl_ppo.yaml,
fields: :class:`gapl.decision.config.TrainRunConfig`).

The command line over :func:`gapl.decision.train.run`: warm-up data, grounder, joint PPO + distiller
training, evaluation summary (printed as JSON, written to ``<out>/summary.json``)."""

from __future__ import annotations

import json
import sys
import warnings

import hydra
from omegaconf import DictConfig, OmegaConf

from gapl.decision.train import run  # also registers the config schema (gapl.decision.config)

warnings.filterwarnings("ignore", category=DeprecationWarning)
warnings.filterwarnings("ignore", category=FutureWarning)


@hydra.main(version_base=None, config_path="config", config_name="gapl_ppo")
def main(cfg: DictConfig) -> None:
    from gapl.config import ConfigError

    values = OmegaConf.to_container(cfg, resolve=True)
    try:
        summary = run(values)
    except (ConfigError, FileNotFoundError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
