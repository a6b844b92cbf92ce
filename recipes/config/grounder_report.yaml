# How well the grounder predicts simulator rollouts, and how that depends on the warm-up size
# (paper Table 3). Trains transformer and MLP grounders and a mean baseline on the first M samples
# of `data` (split by episode for early stopping) and evaluates all of them on `test_data`, an
# independent set of episodes made with another seed.
scenario: intersection
data: artifacts/warmup/${scenario}            # e.g. python recipes/warmup.py scenario=intersection samples=24000
test_data: artifacts/warmup/${scenario}-test  # e.g. ... samples=4000 seed=1 out=artifacts/warmup/intersection-test
sizes: [0, 8000, 12000, 18000, 24000]         # warm-up samples (state, action pairs); 0 = untrained grounder
archs: [transformer, mlp]
out: docs/results/grounder_${scenario}        # report.json, curves_<arch>_<size>.png
doc: docs/grounder.md                         # markdown tables are written here (section for this scenario)
checkpoint: artifacts/grounder/${scenario}/grounder.pt   # the largest transformer is saved here
model:
  d_model: 64
  n_heads: 4
  n_layers: 2
  dropout: 0.0
train:
  lr: 1.0e-4
  batch_size: 128
  max_epochs: 300
  patience: 20
  val_fraction: 0.2
  seed: 0
progress: true

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
