"""GAPL end to end: ``python recipes/gapl_ppo.py scenario=merge`` (config: recipes/config/gapl_ppo.yaml,
fields: :class:`gapl.decision.config.TrainRunConfig`).

The command line over :func:`gapl.decision.train.run`: warm-up data, grounder, joint PPO + distiller
training, evaluation summary (printed as JSON, written to ``<out>/summary.json``), then the policy and
``eval.baseline`` (IDM/MOBIL) on the same evaluation episodes, side by side."""

from __future__ import annotations

import json

import hydra
from omegaconf import DictConfig

from gapl.cli import quiet_warnings, run_command
from gapl.decision.train import format_comparison, run  # also registers the config schema

quiet_warnings()


@hydra.main(version_base=None, config_path="config", config_name="gapl_ppo")
def main(cfg: DictConfig) -> None:
    _, summary = run_command(cfg, run)
    print(json.dumps(summary, indent=1))
    print(format_comparison(summary))


if __name__ == "__main__":
    main()
