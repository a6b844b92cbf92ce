# Warm-up dataset for the Simulation-based Effect Grounder (gapl/effects/warmup.py documents the format).
# Override any key on the command line: python recipes/warmup.py scenario=merge samples=2000
#
# Every key, its default, its allowed values and what it means: gapl.effects.warmup.WarmupConfig (registered in
# Hydra with `progress`, the tqdm bar, as warmup_schema; `python recipes/warmup.py --cfg job` prints the composed
# config). Keys: scenario, samples, horizon, num_rollouts, gamma, speed_jitter, vehicles_count, env, workers,
# seed, out, max_episode_steps, behaviour, epsilon, driver, driver_grounder, common_seeds, progress.
defaults:
  - warmup_schema
  - _self_

out: artifacts/warmup/${scenario}

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
