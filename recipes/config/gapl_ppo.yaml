# GAPL end to end: warm-up data -> grounder -> joint PPO + distiller training -> evaluation summary.
# Each stage reuses an existing artifact whose config matches. Small default budget (offline LLM
# default); the paper-size run: python recipes/gapl_ppo.py budget=paper (see README).
scenario: highway          # highway | merge | roundabout | intersection
preset: gapl               # gapl | wo_llm | wo_sim | wo_distiller (ablations, paper Table 2)
seed: 0
out: runs/gapl_ppo/${scenario}-${preset}-s${seed}
resume: false              # continue from <out>/checkpoint.pt
checkpoint_every: 4        # batches between checkpoints
logger: csv                # csv | tensorboard | wandb | mlflow (offline, files in out; <out>/logs CSV always; docs/logging.md)
env:
  vehicles_count: 10       # N
  knobs: {}                # lanes_count, vehicles_density, ... (gapl.envs.scenario_config)
warmup:
  samples: 2000            # paper: 24000
  horizon: 10              # L
  num_rollouts: 1          # K
  workers: 2
  out: artifacts/warmup/${scenario}-n${env.vehicles_count}
grounder:
  out: artifacts/grounder/${scenario}-n${env.vehicles_count}
  max_epochs: 300          # the paper's (Appendix A); 60 left the grounder near the per-action mean (docs/grounder.md)
  patience: 20             # early stopping on the validation loss [epochs]
  lr: 1.0e-4
llm:
  model: gapl-rules/v1     # any litellm model string; gapl-rules/v1 is rule-based, not a language model
  temperature: 0.7
  n_samples: 3
  cache_path: artifacts/llm_cache.sqlite
  quantize: false
  concurrency: 4
  api_base: null           # OpenAI-compatible server for openai/<name> models; keys come from the environment
  timeout: 30.0            # seconds one request may take as a whole (wall clock, answer included)
  max_answer_chars: 100000 # longer answers are invalid (a parse failure), never read
  num_retries: 3           # transport retries per request (exponential backoff, Retry-After honoured)
  max_failure_ratio: 0.5   # stop when more than this share of the last failure_window states fell back
  failure_window: 50
  max_calls: null          # cap on litellm calls of the whole run (retries included; null: none; docs/logging.md)
  max_cost_usd: null       # cap on the spent cost [USD] (litellm's cost accounting; offline backends cost 0)
  on_budget: stop          # at a cap: stop (checkpoint + error naming the cap) | fallback (grounder-only utility, counted)
decision:
  alpha: 0.9               # distiller weight
  utility_baseline: actions  # actions: psi(o[a]) - mean_b psi(o[b]); none: psi(o[a]) as written (docs/decision.md)
  env_reward_norm: running # Nor(r_env) in u_llm / u_gro: running (standardised, statistics of the training steps)
                           # | none (the raw r_env; docs/decision.md)
  w_llm: 0.3               # shaped reward weights (Appendix F, best)
  w_gro: 0.6
  w_env: 0.1
  top_n: 5                 # LLM candidate set size
  mask_actions: false      # restrict the policy to the LLM's candidates
ppo:
  num_envs: 4              # parallel envs (Appendix A); allowed: 1..64
  frames_per_batch: 256
  total_frames: 4096       # small budget (GAPL stops crashing after ~1.5k on highway, docs/decision.md); paper-size: README
                           # allowed: 1..1e9; may grow on resume=true (the one PPO key that may)
  epochs: 4
  minibatch: 128
  gamma: 0.95
  lmbda: 0.95
  clip: 0.2
  entropy: 0.1
  lr: 3.0e-4
  distiller_lr: 3.0e-3
  lambda_ppo: 1.0
  lambda_dis: 1.0
  seq_len: 4               # frames seen by the Transformer policy
  d_model: 64
  max_grad_norm: 0.5
collector:                 # how training batches are collected (gapl.decision.pipeline.TrainingCollection); on-policy either way:
                           # each batch of ppo.frames_per_batch frames comes from the current policy, the update runs
                           # while no env steps, the next batch starts from the updated weights
  kind: multi_sync         # multi_sync: TorchRL MultiSyncCollector, `workers` processes each stepping num_envs/workers
                           # envs with the env-side stages and a policy copy synced every batch, distiller + shaped
                           # reward in the main process (fastest here, docs/benchmarks.md) | single: one Collector over
                           # ParallelEnv(num_envs), the whole stack in the main process (needed for llm.max_calls/max_cost_usd)
  workers: 2               # most multi_sync worker processes (the largest divisor of ppo.num_envs up to it; 2 cores here)
eval:
  episodes: 8              # deterministic evaluation episodes (0: none)
  every_frames: 0          # learning curve: also evaluate every so many training frames (and at frame 0) and
                           # append a row to <out>/curve.csv; a multiple of ppo.frames_per_batch; 0: final only
  curve_episodes: 8        # episodes per curve point, fixed env seeds = recipes/evaluate.py seeds=[10000]
                           # (gapl.experiments.curves.curve_env_seeds; docs/learning_curves.md)
  video: false             # MP4 + GIF of the saved policy in <out>/videos, effects panel beside the road (gapl.video)
  video_episodes: 1        # eval.video=true: how many episodes get a video
progress: true

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
