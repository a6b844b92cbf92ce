# Warm-up dataset for the Simulation-based Effect Grounder (gapl/effects/warmup.py documents the format).
# Override any key on the command line: python recipes/warmup.py scenario=merge samples=2000
scenario: highway        # highway | merge | roundabout | intersection
samples: 24000           # (state, action) samples, the paper's warm-up size; states = samples / 5
horizon: 10              # L, decision steps per rollout (paper: 8, 10, 12, 16)
num_rollouts: 1          # K, stochastic rollouts per (state, action); targets are their mean
gamma: 0.95              # reward discount inside a rollout
speed_jitter: 0.1        # other vehicles' desired speed re-drawn within +-10 % per rollout
vehicles_count: 10       # N, observed vehicles including the ego
env: {}                  # more scenario knobs: lanes_count (2,3,4), vehicles_density, simulation_frequency,
                         # policy_frequency, duration, highway_base
workers: 2               # worker processes (this machine has 2 cores)
seed: 0
out: artifacts/warmup/${scenario}
max_episode_steps: 200   # cap on decision steps per warm-up episode
behaviour: random        # random (the paper: uniform random actions) | mixed (every other episode IDM/MOBIL
                         # with epsilon random actions; gapl/effects/warmup.py WARMUP_BEHAVIOURS)
epsilon: 0.2             # behaviour=mixed: random-action chance in the IDM/MOBIL episodes
common_seeds: false      # true: the 5 actions of a state share their rollouts' perturbation seeds
progress: true           # tqdm bar

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
