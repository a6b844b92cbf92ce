"""Grounder accuracy report: ``python recipes/grounder_report.py scenario=intersection``.

For each warm-up size M in ``sizes``: a Transformer grounder, an MLP grounder of similar size and
the training mean (per action and effect dimension) are fit on the first M samples of ``data``
(whole episodes split 80/20 for early stopping) and scored on ``test_data``, held-out episodes
generated with another seed. M = 0 is the untrained Transformer (random weights, no
normalisation). Writes ``report.json`` + training-curve PNGs under ``out`` and markdown tables
into ``doc``. The command line over :func:`gapl.grounder.report.run` (config:
recipes/config/grounder_report.yaml).
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from gapl.cli import USER_ERRORS, command_line, quiet_warnings, run_command
from gapl.grounder.report import run

quiet_warnings()


@hydra.main(version_base=None, config_path="config", config_name="grounder_report")
def main(cfg: DictConfig) -> None:
    values, _ = run_command(cfg, run, command_line("grounder_report.py"), errors=(*USER_ERRORS, ValueError))
    print(f"wrote {values['doc']} and {values['out']}/report.json")


if __name__ == "__main__":
    main()
