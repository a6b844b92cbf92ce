# The paper's tables, regenerated: python recipes/paper_tables.py budget=small
# Trains what the tables need (recipes/gapl_ppo.py), evaluates every method (recipes/evaluate.py)
# and writes <out>/tables.md, results.json and PNGs. Each finished cell is skipped on a rerun.
# Budgets and what they shrink: docs/paper_tables.md.
#
# Every key, its default, its allowed values and what it means: gapl.experiments.plan.PaperTablesConfig
# (registered in Hydra as paper_tables_schema; `python recipes/paper_tables.py --cfg job` prints the composed
# config). Keys: budget, tables, out, runs, artifacts, workers, retries, cluster
# (gapl.experiments.ray_cluster.ClusterConfig), horizon, dry_run, report_only, progress, llm, method_labels,
# weight_configs, case_study, estimate, budgets (tiny, small, paper: gapl.experiments.plan.BudgetConfig, their
# values gapl.experiments.plan.BUDGET_DEFAULTS), e.g. budgets.small.frames=4096.
defaults:
  - paper_tables_schema
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
