# Learning curves: python recipes/learning_curves.py scenarios=[highway] (docs/learning_curves.md).
# One recipes/gapl_ppo.py run per (scenario, variant, seed) with resume=true and a curve point every
# every_frames frames on curve_episodes fixed evaluation episodes (env seeds of recipes/evaluate.py
# seeds=[10000]); the baselines on the same episodes; mean and 95 % bands over seeds.
scenarios: [highway]       # any of: highway merge roundabout intersection
variants: [gapl, ppo, wo_llm, wo_sim]  # gapl (preset=gapl), ppo (preset=wo_distiller), wo_llm, wo_sim
seeds: [0, 1, 2]           # training seeds (same initial policy per seed across variants)
frames: 32768              # ppo.total_frames of every run; a multiple of every_frames
every_frames: 2048         # eval.every_frames: a curve point every so many frames (and at frame 0);
                           # a multiple of ppo.frames_per_batch (256 by default)
curve_episodes: 8          # eval.curve_episodes of every run, episodes of every baseline
baselines: [idm_mobil, rollout]  # reference lines (recipes/evaluate.py; rollout with planner_options.top_k=5)
runs: runs/curves          # <runs>/<scenario>/<variant>-s<seed> and <runs>/<scenario>/<baseline>
out: docs/results/curves   # curves-<scenario>.csv, curves-<scenario>.png, curves.md
workers: 1                 # subprocesses at a time: 1 or 2 (this machine has 2 cores)
dry_run: false             # print the plan and the time estimate, run nothing
aggregate_only: false      # write the outputs from the runs finished so far, run nothing
progress: true             # one line per finished run
train: {}                  # extra recipes/gapl_ppo.py overrides of every run, e.g. +train.env.vehicles_count=5;
                           # "{scenario}" in a string is replaced; warm-up and grounder: gapl_ppo's own
                           # warmup.out / grounder.out (shared by every run of a scenario)
evaluate: {}               # extra recipes/evaluate.py overrides of the baselines
# Single-run speeds on this machine (2 cores), used only for the estimate printed before work.
estimate:
  train_frames_per_s: {highway: 30, merge: 42, roundabout: 24, intersection: 16}  # 4 envs, GAPL stack
  eval_steps_per_s: {highway: 6, merge: 9, roundabout: 5, intersection: 3}       # one env, stack built per point:
                           # highway measured (plain PPO, 8 episodes in 38 s, loaded machine), others scaled by env speed
  episode_steps: {highway: 30, merge: 20, roundabout: 11, intersection: 13}
  warmup_samples_per_s: {highway: 18, merge: 40, roundabout: 12, intersection: 7.9}
  run_start_s: 15          # process start, imports, env construction
  rollout_slowdown: 25     # the rollout baseline's time per step over a plain env step (5 actions x L steps simulated)

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
