# Score recorded episodes under a GAPL run's shaped reward: python recipes/shaped_return.py
#   episodes=runs/evaluate/highway-idm_mobil/episodes.jsonl checkpoint=runs/gapl_ppo/highway-gapl-s0/checkpoint.pt
# Each episode is replayed from its env seed with its recorded actions through the run's transform stack
# (frozen distiller and Nor(r_env)); the replayed trajectory must match the recorded one. docs/metrics.md.
episodes: ???              # an episodes.jsonl written by recipes/evaluate.py
checkpoint: ???            # a recipes/gapl_ppo.py checkpoint.pt (preset gapl, wo_llm or wo_sim); "{seed}" is
                           # replaced by each episode's evaluation seed
out: null                  # directory for episodes.jsonl (scored) and summary.json; null: <episodes dir>/shaped
tolerance: 0.01            # largest replayed-vs-recorded ego position difference [m]
progress: true

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
