"""The paper's tables, regenerated: :func:`run` (``python recipes/paper_tables.py budget=small``).

Config: :class:`gapl.experiments.plan.PaperTablesConfig` (composed by ``recipes/config/paper_tables.yaml``;
the budgets' values: :data:`gapl.experiments.plan.BUDGET_DEFAULTS`); how to run and what each budget shrinks:
``docs/paper_tables.md``.

The job is a plan of **cells** (:mod:`gapl.experiments.plan`), each one directory under ``runs``
with a ``result.json`` written atomically when it finishes:

* ``artifact``: warm-up data and grounder of one (scenario, N, L, samples), built with the main
  job's stage functions (:func:`gapl.decision.train.stage_warmup`, ``stage_grounder``), so training
  reuses them instead of rebuilding; a larger warm-up of the same scenario and L starts from the
  smaller one's episodes (episode ``e`` depends only on the seed and ``e``, so it is a prefix);
* ``train``: one main-job run (:func:`gapl.decision.train.run`; ``recipes/gapl_ppo.py``) of
  (scenario, preset, seed, warm-up size, L, weights);
* ``eval``: one evaluation (:func:`gapl.evaluation.evaluate.run`; ``recipes/evaluate.py``) of one
  planner on one evaluation seed (a trained policy: the checkpoint of the training seed of the same
  number); every method sees the same episodes (env seeds depend only on (seed, episode));
* ``score``: Table 1's shaped return of an evaluation cell's episodes under the same-seed GAPL run's
  reward (:func:`gapl.evaluation.shaped_return.run`; ``recipes/shaped_return.py``).

Cells shared by several tables (GAPL on highway is in Tables 1 and 2, Fig. 3 at L = 10 and
Appendix F's blue) are one cell. Cells run as Ray tasks, up to ``CELLS_PER_WORKER`` per worker process
(:mod:`gapl.experiments.runner`), on an embedded Ray with ``workers`` CPUs or on the cluster at
``cluster.address`` (:mod:`gapl.experiments.ray_cluster`); a rerun skips finished cells, continues
killed training runs from their checkpoint and refuses a cell directory made with another config. Then the report
(:mod:`gapl.experiments.report`): ``tables.md``, ``results.json``, PNGs.
"""

from __future__ import annotations

import datetime as _dt
import json
import time
from pathlib import Path
from typing import Any

from gapl.experiments.plan import (
    PaperTablesConfig,
    check_existing,
    estimate,
    estimate_on_cluster,
    make_plan,
    needed,
    selected_tables,
    validate,
)
from gapl.experiments.report import write_report
from gapl.experiments.runner import execute


def run(cfg: PaperTablesConfig | dict[str, Any], command: str | None = None) -> dict[str, Any]:
    """Validate, plan, run the unfinished cells of the selected tables, write the report.

    ``cfg`` is a :class:`~gapl.experiments.plan.PaperTablesConfig` or a plain dict of its fields (the
    resolved config Hydra composes; missing keys: the defaults), checked by
    :func:`~gapl.experiments.plan.validate`; ``command`` the command line the report names. Bad config raises
    :class:`gapl.config.ConfigError` before any work; failed cells raise RuntimeError after the report is
    written.
    """
    t0 = time.time()
    # Validate and plan (no work yet); the plan, the runner and the report read the checked config's dict
    typed = validate(cfg)
    cfg = typed.to_dict()
    selected = selected_tables(typed)
    cells, tables = make_plan(typed)
    keys = needed(cells, tables, selected)
    check_existing(cells, keys)
    log = print if cfg["progress"] else (lambda *_a, **_k: None)

    # Estimate
    est = estimate(cells, keys, cfg)
    line = (f"paper_tables budget={cfg['budget']} tables={selected}: {est['cells']} cells, {est['to_run']} to run "
            f"(estimated {est['serial_s'] / 60:.0f} min of single-cell time: warm-up/grounder "
            f"{est['artifact_s'] / 60:.0f}, training {est['train_s'] / 60:.0f}, evaluation {est['eval_s'] / 60:.0f}, "
            f"shaped-return scoring {est['score_s'] / 60:.0f}; "
            f"~{est['wall_s'] / 60:.0f} min wall with workers={cfg['workers']})")
    if cfg["dry_run"]:  # and on a cluster of cluster.nodes machines
        on = estimate_on_cluster(cells, keys, cfg)
        line += (f"; on a cluster of cluster.nodes={on['nodes']} machines x cluster.cpus_per_node="
                 f"{on['cpus_per_node']} cores: ~{on['wall_s'] / 60:.0f} min wall (critical path "
                 f"~{on['critical_path_s'] / 60:.0f} min)")
    print(line, flush=True)
    if cfg["dry_run"]:
        for k in keys:
            c = cells[k]
            print(f"  {'done' if c.done else 'todo'} {k} ~{c.estimate_s / 60:.1f} min: {c.command()}")
        return {"estimate": est, "cells": keys}

    # Run the unfinished cells
    if cfg["report_only"]:  # tables from the cells finished so far; unfinished ones are reported missing
        status = {"ran": 0, "skipped": sum(cells[k].done for k in keys), "failed": {}}
    else:
        status = execute(cells, keys, cfg, log)

    # Report
    cells_wall = sum(json.loads(c.result_path.read_text())["wall_s"] for c in cells.values() if c.done)
    run_info = {"command": command or f"python recipes/paper_tables.py budget={cfg['budget']}",
                "date": _dt.datetime.now().isoformat(timespec="seconds"), "wall_s": round(time.time() - t0, 1),
                "ran": status["ran"], "skipped": status["skipped"], "failed": status["failed"],
                "execute_wall_s": status.get("wall_s", 0.0),
                "cells_wall_s": round(cells_wall, 1), "estimate": est, "tables": selected}
    results = write_report(cfg, cells, tables, selected, run_info, Path(cfg["out"]))
    print(f"wrote {Path(cfg['out']) / 'tables.md'} and results.json ({run_info['wall_s']:.0f} s; "
          f"{status['ran']} cells run, {status['skipped']} skipped)")
    if status["failed"]:
        raise RuntimeError("cells failed: " + "; ".join(f"{k}: {v}" for k, v in status["failed"].items()))
    return {"run": run_info, "incomplete": results["incomplete"], "tables": sorted(results["tables"])}
