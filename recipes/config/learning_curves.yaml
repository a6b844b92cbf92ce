# Learning curves: python recipes/learning_curves.py scenarios=[highway] (docs/learning_curves.md).
# One recipes/gapl_ppo.py run per (scenario, variant, seed) with resume=true and a curve point every
# every_frames frames on curve_episodes fixed evaluation episodes (env seeds of recipes/evaluate.py
# seeds=[10000]); the baselines on the same episodes; mean and 95 % bands over seeds.
#
# Every key, its default, its allowed values and what it means: gapl.experiments.curves.CurvesConfig
# (registered in Hydra as learning_curves_schema; `python recipes/learning_curves.py --cfg job` prints the
# composed config). Keys: scenarios, variants, seeds, frames, every_frames, curve_episodes, baselines, runs,
# out, workers, dry_run, aggregate_only, progress, train, evaluate, estimate (gapl.experiments.curves.ESTIMATE_DEFAULTS).
defaults:
  - learning_curves_schema
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
