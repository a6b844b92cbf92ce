"""The advice benchmark: ``python recipes/advice_report.py scenarios=[highway,merge] grounder=<grounder.pt>``.

For each scenario: generate (or reuse, resume, extend) the many-rollout truth set
(:func:`gapl.evaluation.advice.generate_truth`), score every effect source on it (the simulator with K = 1,
always; the grounder checkpoint(s) in ``grounder``; the LLM in ``llm`` when ``llm_source``), and
write ``<out>/report-<scenario>.json``, ``<figures>/<scenario>_reliability.png`` and the
scenario's section of ``doc``. Config: ``recipes/config/advice_report.yaml``; the command line over
:func:`gapl.evaluation.advice_report.run`; metrics and definitions: :mod:`gapl.evaluation.advice`,
``docs/advice.md``. Every input is checked before the first truth set is generated (a grounder of
another scenario or N, K = 0, a bad LLM config, ...).
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from gapl.cli import command_line, quiet_warnings, run_command
from gapl.evaluation.advice_report import format_summary, run

quiet_warnings()


@hydra.main(version_base=None, config_path="config", config_name="advice_report")
def main(cfg: DictConfig) -> None:
    values, reports = run_command(cfg, run, command_line("advice_report.py"))
    for r in reports:
        print(format_summary(r))
    print(f"wrote {values['doc']}, {values['figures']}/ and {values['out']}/")


if __name__ == "__main__":
    main()
