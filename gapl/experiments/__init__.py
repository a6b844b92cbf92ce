"""Experiments (paper: Tables 1-4, Fig. 3, Appendix F): the paper's tables, statistics and learning curves.

* :mod:`gapl.experiments.tables`        aggregates over seeds, confidence intervals, tests, markdown
* :mod:`gapl.experiments.curves`        learning curves: evaluation points during training, bands, plots
* :mod:`gapl.experiments.paper_tables`  :func:`~gapl.experiments.paper_tables.run`: the paper's tables
  regenerated (``recipes/paper_tables.py``): validate, plan, run the cells, write the report
* :mod:`gapl.experiments.plan`          the job's config check, its cells and their dependencies
  (``PlanBuilder``, ``make_plan``, ``needed``, ``check_existing``, ``estimate``)
* :mod:`gapl.experiments.runner`        one cell (``run_cell``) and every unfinished cell as a Ray task
  (``execute``)
* :mod:`gapl.experiments.results`       per-seed values from the cells' results, each table's rows
* :mod:`gapl.experiments.plots`         the PNGs (training curves, Fig. 3, Appendix F, case study)
* :mod:`gapl.experiments.report`        ``tables.md`` and ``results.json``
* :mod:`gapl.experiments.env_sensitivity`  the environment-sensitivity table: methods evaluated on each cell
  of the lanes x density grid (``env_shift=true``), heat map
"""
