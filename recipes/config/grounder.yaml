# Train the Simulation-based Effect Grounder on a warm-up dataset (recipes/warmup.py makes one).
# python recipes/train_grounder.py scenario=intersection   (data: artifacts/warmup/intersection)
#
# Every key, its default, its allowed values and what it means: gapl.grounder.train.GrounderRunConfig
# (registered in Hydra as grounder_schema; `python recipes/train_grounder.py --cfg job` prints the composed
# config). Keys: data, scenario, out, limit_samples, model (gapl.grounder.model.GrounderConfig without the
# data's shape), train (gapl.grounder.train.TrainConfig), progress, resume, logger.
defaults:
  - grounder_schema
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
