# Score recorded episodes under a GAPL run's shaped reward: python recipes/shaped_return.py
#   episodes=runs/evaluate/highway-idm_mobil/episodes.jsonl checkpoint=runs/gapl_ppo/highway-gapl-s0/checkpoint.pt
# Each episode is replayed from its env seed with its recorded actions through the run's transform stack
# (frozen distiller and Nor(r_env)); the replayed trajectory must match the recorded one. docs/metrics.md.
#
# Every key, its default, its allowed values and what it means: gapl.evaluation.shaped_return.ShapedReturnConfig
# (registered in Hydra as shaped_return_schema): episodes and checkpoint (required), out, tolerance, progress.
defaults:
  - shaped_return_schema
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
