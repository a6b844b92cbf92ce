"""Learning curves of GAPL, plain PPO, w/o LLM and w/o SIM: ``python recipes/learning_curves.py scenarios=[merge]``.

Config: ``recipes/config/learning_curves.yaml`` (fields: :class:`gapl.experiments.curves.CurvesConfig`); library:
:mod:`gapl.experiments.curves`; docs: ``docs/learning_curves.md``.
Runs ``recipes/gapl_ppo.py`` (one run per scenario, variant and seed, ``resume=true``, a curve point every
``every_frames`` frames) and ``recipes/evaluate.py`` (the baselines, on the same evaluation episodes) as
subprocesses, ``workers`` at a time; finished runs are skipped, so the plan spreads over several
invocations and a killed one continues. Then writes ``<out>/curves-<scenario>.csv``, ``.png`` and
``<out>/curves.md``. ``dry_run=true`` prints the plan and a time estimate.
"""

from __future__ import annotations

import json
import sys

import hydra
from omegaconf import DictConfig, OmegaConf

from gapl.experiments.curves import estimate, job_done, make_plan, run_plan, validate, write_outputs  # + its schema


def run(raw: dict) -> dict:
    cfg = validate(raw)
    jobs = make_plan(cfg)
    est = estimate(jobs, cfg)
    print(f"plan: {est['jobs']} jobs, {est['to_run']} to run, ~{est['serial_s'] / 60:.0f} min of single-job time, "
          f"~{est['wall_s'] / 60:.0f} min wall at workers={cfg.workers}")
    if cfg.dry_run:
        for job in jobs:
            print(f"  {'done' if job_done(job, cfg) else 'todo'} {job.scenario}/{job.name} ~{job.estimate_s / 60:.1f} min: "
                  f"{job.command()}")
        return {"estimate": est, "jobs": [f"{j.scenario}/{j.name}" for j in jobs]}
    result = {"ran": 0, "failed": {}} if cfg.aggregate_only else run_plan(jobs, cfg)
    summaries = write_outputs(cfg)
    return {"estimate": est, **result, "scenarios": summaries}


@hydra.main(version_base=None, config_path="config", config_name="learning_curves")
def main(cfg: DictConfig) -> None:
    from gapl.config import ConfigError

    try:
        result = run(OmegaConf.to_container(cfg, resolve=True))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps({k: v for k, v in result.items() if k != "jobs"}, indent=1, default=str))
    if result.get("failed"):
        sys.exit(1)


if __name__ == "__main__":
    main()
