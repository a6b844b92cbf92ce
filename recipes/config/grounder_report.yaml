# How well the grounder predicts simulator rollouts, and how that depends on the warm-up size
# (paper Table 3). Trains transformer and MLP grounders and a mean baseline on the first M samples
# of `data` (split by episode for early stopping) and evaluates all of them on `test_data`, an
# independent set of episodes made with another seed.
#
# Every key, its default, its allowed values and what it means: gapl.grounder.report.GrounderReportConfig
# (registered in Hydra as grounder_report_schema; `python recipes/grounder_report.py --cfg job` prints the
# composed config). Keys: scenario, data, test_data, sizes, archs, out, doc, checkpoint, model, train
# (gapl.grounder.train.TrainConfig), progress.
defaults:
  - grounder_report_schema
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
