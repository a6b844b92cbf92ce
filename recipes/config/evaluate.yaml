# Evaluate a planner (a trained policy or a baseline): python recipes/evaluate.py planner=idm_mobil scenario=merge
# Planners: idm_mobil | random | ppo | gapl | saycan | reflexion | rollout | world_model | greedy (docs/baselines.md).
# Metrics (docs/metrics.md): collision rate, ADE/FDE against the route centreline at the scenario's
# reference speed, env return, energy, comfort, decision time and LLM calls per step.
#
# Every key, its default, its allowed values and what it means: gapl.evaluation.evaluate.EvaluateConfig
# (registered in Hydra as evaluate_schema; `python recipes/evaluate.py --cfg job` prints the composed config).
# Keys: planner, scenario, episodes, seeds, workers, max_steps, checkpoint, grounder, shaped_from, env_shift,
# env (vehicles_count, knobs), planner_options (gapl.evaluation.planners.PlannerOptions), llm
# (gapl.llm.evaluator.LLMConfig), out, video, video_episodes, video_fps, progress.
defaults:
  - evaluate_schema
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
