# The paper's tables, regenerated: python recipes/paper_tables.py budget=small
# Trains what the tables need (recipes/gapl_ppo.py), evaluates every method (recipes/evaluate.py)
# and writes <out>/tables.md, results.json and PNGs. Each finished cell is skipped on a rerun.
# Budgets and what they shrink: docs/paper_tables.md.
budget: small              # tiny | small | paper
tables: all                # all, or a list of: table1 table2 table3 fig3 appf table4 envsens
out: docs/results/${budget}
runs: runs/paper/${budget} # one directory per cell (training run / evaluation)
artifacts: artifacts/paper # warm-up data and grounders, one per (scenario, N, L, samples); shared by budgets
workers: 2                 # CPUs of the embedded Ray: cells at the same time (each a fresh process)
retries: 2                 # times a cell whose worker process died is run again (it resumes)
cluster:                   # where cells run: gapl/experiments/ray_cluster.py ClusterConfig (docs/paper_tables.md)
  address: null            # null: embedded Ray on this machine; auto | ray://host:port | host:port: join that cluster
  dashboard: false         # the embedded Ray's dashboard (needs ray[default])
  connect_timeout_s: 30    # a cluster at address must answer within this, else the job stops naming cluster.address
  nodes: 1                 # dry_run's cluster estimate: machines ...
  cpus_per_node: null      # ... of this many cores (null: this machine's)
horizon: 10                # L of every table but Fig. 3 (warm-up rollouts, LLM prompt)
dry_run: false             # print the plan and the time estimate, run nothing
report_only: false         # write the tables from the cells finished so far, run nothing
progress: true             # one line per finished cell
llm:
  model: gapl-rules/v1     # any litellm model string; gapl-rules/v1 is rule-based, not a language model
  cache_path: artifacts/llm_cache.sqlite
# Table 1 columns, in order (gapl/evaluation/planners.py; docs/baselines.md): trained methods first.
method_labels:
  gapl: GAPL
  ppo: PPO (plain, wo_distiller)
  idm_mobil: IDM/MOBIL
  random: Random
  saycan: SayCan-style
  reflexion: Reflexion-style
  rollout: Rollout (Plan-R1-like)
  world_model: World model (LLMCWM-like)
# Appendix F: (w_llm, w_gro, w_env), the paper's four schemes; blue is its best and our default.
weight_configs:
  red: [0.3, 0.1, 0.6]
  green: [0.5, 0.2, 0.3]
  yellow: [0.2, 0.6, 0.2]
  blue: [0.3, 0.6, 0.1]
case_study:                # the Fig. 4-like figure: seed 0, episode 0 of each method
  scenarios: [intersection, roundabout]   # those in Table 1; falls back to Table 1's first scenario
  methods: [gapl, ppo, rollout, world_model]
# Single-cell speeds on this machine (2 cores), used only for the time estimate printed before work
# (docs/paper_tables.md says where each number comes from).
estimate:
  train_frames_per_s: {highway: 30, merge: 42, roundabout: 24, intersection: 16}   # 4 envs, GAPL stack
  warmup_samples_per_s: {highway: 18, merge: 40, roundabout: 12, intersection: 7.9} # L = 10, 2 workers
  env_steps_per_s: {highway: 45, merge: 70, roundabout: 38, intersection: 25}       # one core
  episode_steps: {highway: 30, merge: 20, roundabout: 11, intersection: 13}         # full episodes
  score_steps_per_s: 25    # shaped-return replay (recipes/shaped_return.py): measured 11 s per small-budget cell
  cell_start_s: 10         # process start, imports, env construction
  grounder_s: 45
  parallel_speedup: 1.4    # wall-time gain of workers=2 over workers=1 (measured 1.27-1.47x, docs/paper_tables.md)
budgets:
  tiny:                    # tests: 1 scenario (+2 highway envsens evaluations), 1 seed, 64 frames, 1 short episode per evaluation, 12 cells
    seeds: [0]
    sensitivity_seeds: [0] # Table 3, Fig. 3, Appendix F
    frames: 64
    frames_per_batch: 32
    num_envs: 1            # parallel envs per training run (1: in-process, no env worker start-up)
    eval_episodes: 1
    eval_max_steps: 6      # null: the env's own end
    warmup_samples: 60     # Table 1's warm-up (paper: 24000)
    vehicles_count: 5      # N (paper and other budgets: 10)
    grounder: {max_epochs: 2, patience: 10}
    train_overrides: {ppo.minibatch: 16, ppo.epochs: 1, ppo.d_model: 16}
    table1: {scenarios: [merge], methods: [gapl, idm_mobil, world_model]}
    table2: {scenarios: [merge], presets: [wo_sim, gapl]}
    table3: {scenario: merge, sizes: [0, 60], paper_sizes: [0, 24000]}
    fig3: {scenarios: [merge], lengths: [10]}
    appf: {scenarios: [merge], configs: [blue]}
    table4: {scenarios: [merge]}
    envsens: {scenario: highway, seeds: [0], eval_episodes: 1, methods: [idm_mobil], grid_methods: [],
              grid: {lanes_count: [2, 4], vehicles_density: [2]}}   # 2 cells, no training: the table's code path
  small:                   # fits in 2 hours here (measured without envsens: docs/paper_tables.md; ~1.7 h with it by the estimate)
    seeds: [0, 1]          # Tables 1, 2 (and 4)
    sensitivity_seeds: [0] # Table 3, Fig. 3, Appendix F: one seed (no std); [0, 1] adds ~14 min (estimate)
    frames: 2048           # 8 PPO iterations of 256 frames (4096 frames: over 2 h here)
    frames_per_batch: 256
    num_envs: 4            # paper, Appendix A
    eval_episodes: 8
    eval_max_steps: null
    warmup_samples: 2400   # the paper's sizes / 10
    vehicles_count: 10
    grounder: {max_epochs: 300, patience: 20}  # the paper's; 60 / 10 leaves the grounder near the mean (docs/grounder.md)
    train_overrides: {}
    table1: {scenarios: [highway, merge, roundabout, intersection],
             methods: [gapl, ppo, idm_mobil, random, saycan, reflexion, rollout, world_model]}
    table2: {scenarios: [highway], presets: [wo_llm, wo_sim, wo_distiller, gapl]}
    table3: {scenario: intersection, sizes: [0, 800, 1200, 1800, 2400], paper_sizes: [0, 8000, 12000, 18000, 24000]}
    fig3: {scenarios: [highway], lengths: [8, 10, 12, 16]}   # Appendix A's L
    appf: {scenarios: [highway], configs: [red, green, yellow, blue]}
    table4: {scenarios: [roundabout, intersection]}
    # environment sensitivity: 1 seed (no std), 2 episodes per cell; trained-at-one-configuration GAPL / PPO are
    # Table 1's seed-0 runs, the grid-trained ones 2 more runs and a warm-up + grounder over the grid
    envsens: {scenario: highway, seeds: [0], eval_episodes: 2, methods: [gapl, ppo, idm_mobil, rollout],
              grid_methods: [gapl, ppo], grid: {lanes_count: [2, 3, 4], vehicles_density: [2, 3]}}
  paper:                   # Appendix A sizes; 920 cells, ~16 days wall here by the estimate
    seeds: [0, 1, 2, 3, 4]
    sensitivity_seeds: [0, 1, 2, 3, 4]
    frames: 200000
    frames_per_batch: 256
    num_envs: 4
    eval_episodes: 20
    eval_max_steps: null
    warmup_samples: 24000
    vehicles_count: 10
    grounder: {max_epochs: 300, patience: 20}
    train_overrides: {}
    table1: {scenarios: [highway, merge, roundabout, intersection],
             methods: [gapl, ppo, idm_mobil, random, saycan, reflexion, rollout, world_model]}
    table2: {scenarios: [highway, merge, roundabout, intersection], presets: [wo_llm, wo_sim, wo_distiller, gapl]}
    table3: {scenario: intersection, sizes: [0, 8000, 12000, 18000, 24000],
             paper_sizes: [0, 8000, 12000, 18000, 24000]}
    fig3: {scenarios: [highway, merge, roundabout, intersection], lengths: [8, 10, 12, 16]}  # Appendix A
    appf: {scenarios: [highway, merge, roundabout, intersection], configs: [red, green, yellow, blue]}
    table4: {scenarios: [roundabout, intersection]}
    envsens: {scenario: highway, seeds: [0, 1, 2, 3, 4], eval_episodes: 20, methods: [gapl, ppo, idm_mobil, rollout],
              grid_methods: [gapl, ppo], grid: {lanes_count: [2, 3, 4], vehicles_density: [2, 3]}}  # Appendix A grid

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
