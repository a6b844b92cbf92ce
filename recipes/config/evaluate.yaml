# Evaluate a planner (a trained policy or a baseline): python recipes/evaluate.py planner=idm_mobil scenario=merge
# Planners: idm_mobil | random | ppo | gapl | saycan | reflexion | rollout | world_model | greedy (docs/baselines.md).
# Metrics (docs/metrics.md): collision rate, ADE/FDE against the route centreline at the scenario's
# reference speed, env return, energy, comfort, decision time and LLM calls per step.
planner: idm_mobil
scenario: highway          # highway | merge | roundabout | intersection
episodes: 4                # per seed
seeds: [0]                 # fixed evaluation seeds; each (seed, episode) has its own env seed
workers: 2                 # processes; each builds its own env and planner
max_steps: null            # cap on decision steps per episode (null: the env's own end)
checkpoint: null           # ppo / gapl: a recipes/gapl_ppo.py checkpoint.pt; "{seed}" is replaced by each seed
grounder: artifacts/grounder/${scenario}-n${env.vehicles_count}/grounder.pt  # saycan, rollout, world_model, greedy
shaped_from: null          # a GAPL run's checkpoint.pt ("{seed}" replaced): each episode's shaped_return under
                           # that run's shaped reward (gapl.evaluation.shaped_return; docs/metrics.md); null: not scored
env_shift: false           # true: a checkpoint (ppo, gapl, shaped_from) may be evaluated on other env.knobs than it was
                           # trained with (e.g. lanes_count, vehicles_density) when the observation and action spaces
                           # are the same (N, features, action set; gapl.envs.grid.check_env_match); false: they must match
env:
  vehicles_count: 10       # N
  knobs: {}                # lanes_count, vehicles_density, duration, ... (gapl.envs.scenario_config); fast_sim: false = stock highway-env (default true: gapl.envs.fast_sim, bit-identical)
planner_options:
  horizon: 10              # L: prompt horizon and rollout length
  num_rollouts: 1          # K (rollout)
  top_k: 3                 # LLM candidate set (rollout, world_model); 5 = all actions, no LLM
  saycan_temperature: 1.0  # softmax of the LLM's rewards (saycan)
  max_reflections: 3       # reflexion memory
  greedy_source: grounder  # greedy: argmax psi of the grounder's effects (grounder) or the LLM's (llm)
llm:
  model: gapl-rules/v1     # any litellm model string; gapl-rules/v1 is rule-based, not a language model
  temperature: 0.7
  n_samples: 3
  cache_path: artifacts/llm_cache.sqlite
  quantize: false
  concurrency: 4
  max_answer_chars: 100000 # longer answers are invalid (a parse failure), never read
  max_calls: null          # cap on litellm calls (needs workers=1; null: none; docs/logging.md)
  max_cost_usd: null       # cap on the spent cost [USD] (litellm's cost accounting; offline backends cost 0)
  on_budget: stop          # at a cap: stop (error naming the cap) | fallback (marked fallback, counted)
out: runs/evaluate/${scenario}-${planner}
video: false               # MP4 + GIF per selected episode in <out>/videos, effects panel beside the road (gapl.video)
video_episodes: 1          # video=true: episodes 0..video_episodes-1 of each seed get one
video_fps: 4               # frames (decisions) per second of the videos
progress: true

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
