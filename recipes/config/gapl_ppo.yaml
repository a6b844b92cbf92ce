# GAPL end to end: warm-up data -> grounder -> joint PPO + distiller training -> evaluation summary.
# Each stage reuses an existing artifact whose config matches. Small default budget (offline LLM
# default); a paper-size run: README (warmup.samples=24000 ... ppo.total_frames=200000).
#
# Every key, its default, its allowed values and what it means: gapl.decision.config.TrainRunConfig
# (registered in Hydra as gapl_ppo_schema; `python recipes/gapl_ppo.py --cfg job` prints the composed
# config). Sections: scenario, preset, seed, out, resume, checkpoint_every, logger, progress, env, warmup,
# grounder, llm (gapl.llm.evaluator.LLMConfig), decision, ppo, collector, eval.
# Override any of them on the command line, e.g. scenario=merge preset=wo_llm ppo.total_frames=8192.
defaults:
  - gapl_ppo_schema
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
