# Train the Simulation-based Effect Grounder on a warm-up dataset (recipes/warmup.py makes one).
# python recipes/train_grounder.py scenario=intersection   (data: artifacts/warmup/intersection)
data: artifacts/warmup/${scenario}   # warm-up dataset folder (meta.json + data/)
scenario: highway                    # must match the dataset's scenario
out: artifacts/grounder/${scenario}  # checkpoint grounder.pt, curves.png, metrics.json, CSV logs
limit_samples: null                  # train on the first M (state, action) samples of the training split
model:
  arch: transformer                  # transformer | mlp (the baseline)
  d_model: 64
  n_heads: 4
  n_layers: 2
  dropout: 0.0
  ego_relative: false                # also feed each vehicle's features minus the ego's (transformer)
train:
  lr: 1.0e-4                         # Adam (paper, Appendix A)
  batch_size: 128                    # states per minibatch (x 5 actions)
  max_epochs: 300
  patience: 20                       # early stopping on the validation loss [epochs]
  val_fraction: 0.2                  # held-out fraction of episodes
  seed: 0
  psi_weight: 0.0                    # weight of the centred-utility (advice) loss; 0 = the paper's effect losses only
progress: true
resume: false                        # continue from out/train_state.pt (written after every epoch)
logger: csv                          # csv | tensorboard | wandb | mlflow (offline; out/logs CSV always; docs/logging.md)

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
