"""The paper's tables, regenerated: ``python recipes/paper_tables.py budget=small``.

Config: ``recipes/config/paper_tables.yaml`` (fields: :class:`gapl.experiments.plan.PaperTablesConfig`, the
budgets' values :data:`gapl.experiments.plan.BUDGET_DEFAULTS`); how to run and what each budget shrinks:
``docs/paper_tables.md``. The command line over :func:`gapl.experiments.paper_tables.run` (the plan
of cells: :mod:`gapl.experiments.plan`; cells as Ray tasks: :mod:`gapl.experiments.runner`; the
report: :mod:`gapl.experiments.report`).

    python recipes/paper_tables.py --cfg job                           # the composed config, every field

    python recipes/paper_tables.py budget=small dry_run=true           # the plan, every cell's command
    python recipes/paper_tables.py budget=small tables=[table1,table4] # only some tables
    python recipes/paper_tables.py budget=small report_only=true       # tables from the finished cells
    python recipes/paper_tables.py budget=small cluster.address=auto   # on the Ray cluster of this machine

A rerun skips finished cells and continues killed training runs from their checkpoint.
Exit status: 2 for bad config (before any work), 1 when cells failed, 130 on Ctrl-C.
"""

from __future__ import annotations

import sys
import warnings

import hydra
from omegaconf import DictConfig, OmegaConf

from gapl.experiments.paper_tables import run  # + its schema (gapl.experiments.plan.PaperTablesConfig)

warnings.filterwarnings("ignore", category=DeprecationWarning)
warnings.filterwarnings("ignore", category=FutureWarning)


@hydra.main(version_base=None, config_path="config", config_name="paper_tables")
def main(cfg: DictConfig) -> None:
    from gapl.config import ConfigError
    from gapl.experiments.plan import PaperTablesConfig

    command = "python recipes/paper_tables.py" + "".join(f" {a}" for a in sys.argv[1:])
    try:
        typed = PaperTablesConfig.from_dict(OmegaConf.to_container(cfg, resolve=True))  # every field, before any work
        run(typed, command)
    except (ConfigError, FileNotFoundError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except RuntimeError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted; finished cells are kept, a rerun continues", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
