# The advice benchmark (docs/advice.md): python recipes/advice_report.py scenarios=[highway,merge]
# Generates (or reuses, resumes, extends) a many-rollout truth set per scenario and scores every effect
# source on it: the simulator with K = 1 (always), the grounder checkpoint(s) in `grounder`, the LLM in `llm`.
scenarios: [highway, merge]   # highway | merge | roundabout | intersection
truth:                        # gapl.evaluation.advice.TruthConfig (the same defaults; a test checks they agree)
  states: 300                 # split equally over the policies
  policies: [random, idm_mobil]  # random | idm_mobil | ppo (ppo needs checkpoint)
  checkpoint: null            # recipes/gapl_ppo.py checkpoint.pt of the ppo behaviour policy; "{scenario}" replaced
  horizon: 10                 # L
  num_rollouts: 8             # K, rollouts per (state, action) for the truth
  gamma: 0.95
  speed_jitter: 0.1
  vehicles_count: 10          # N
  env: {}                     # scenario knobs (lanes_count, vehicles_density, ...)
  seed: 1000                  # episode seed base (warm-up sets use 0 and 1)
  stride: 3                   # decision steps between sampled states of an episode
  per_episode: 10             # sampled states per episode at most
  max_episode_steps: 200
  workers: 2
  out: artifacts/advice/{scenario}-k{num_rollouts}-l{horizon}-s{seed}   # {field}s of truth replaced
generate: true                # false: only use truth sets already on disk (error if missing)
grounder: null                # grounder.pt ("{scenario}" replaced), or a mapping {label: path}; null: none
llm_source: true              # score the LLM in `llm` (one prompt per truth state, the training prompt)
llm:                          # gapl.llm.evaluator.LLMConfig; e.g. llm.model=openai/my-model llm.api_base=http://...
  model: gapl-rules/v1        # any litellm model string; gapl-rules/v1 is rule-based, not a language model
  temperature: 0.7
  n_samples: 3
  api_base: null
  cache_path: artifacts/llm_cache.sqlite
  quantize: false
  concurrency: 4
psi_stats: auto               # auto: the first grounder's target_mean/std, else the truth set's | truth | <grounder.pt>
doc: docs/advice.md           # tables go between <!-- section:<scenario> --> markers
figures: docs/results/advice  # <scenario>_reliability.png
out: artifacts/advice/report  # report-<scenario>.json (all metrics, by behaviour policy)
progress: true

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
