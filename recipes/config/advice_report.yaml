# The advice benchmark (docs/advice.md): python recipes/advice_report.py scenarios=[highway,merge]
# Generates (or reuses, resumes, extends) a many-rollout truth set per scenario and scores every effect
# source on it: the simulator with K = 1 (always), the grounder checkpoint(s) in `grounder`, the LLM in `llm`.
#
# Every key, its default, its allowed values and what it means: gapl.evaluation.advice_report.AdviceReportConfig
# (registered in Hydra as advice_report_schema; `python recipes/advice_report.py --cfg job` prints the composed
# config). Keys: scenarios, truth (gapl.evaluation.advice.TruthConfig without scenario), generate, grounder,
# llm_source, llm (gapl.llm.evaluator.LLMConfig; e.g. llm.model=openai/my-model llm.api_base=http://...),
# psi_stats, doc, figures, out, progress.
defaults:
  - advice_report_schema
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root:
      level: WARNING
