"""The advice benchmark's report (``recipes/advice_report.py``): truth sets, scored sources, report files.

For each scenario of the config (:class:`AdviceReportConfig`, ``recipes/config/advice_report.yaml``): generate (or reuse, resume,
extend) the many-rollout truth set (:func:`gapl.evaluation.advice.generate_truth`), score every
effect source on it (the simulator with K = 1, always; the grounder checkpoint(s) in ``grounder``;
the LLM in ``llm`` when ``llm_source``), and write ``<out>/report-<scenario>.json``,
``<figures>/<scenario>_reliability.png`` and the scenario's section of ``doc``. :func:`validate`
checks every input before the first truth set is generated (a grounder of another scenario or N,
K = 0, a bad LLM config, ...). Metrics and definitions: :mod:`gapl.evaluation.advice`, ``docs/advice.md``.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from dataclasses import fields as dc_fields
from pathlib import Path
from typing import Any

import numpy as np

from gapl.config import ConfigError, check_choice, check_config, check_keys, from_mapping, option, to_mapping
from gapl.envs import SCENARIOS
from gapl.evaluation import advice
from gapl.evaluation.advice import TruthConfig, check_grounder
from gapl.io import atomic_write_json, package_versions
from gapl.llm.evaluator import LLMConfig

SCHEMA_NAME = "advice_report_schema"
"""Hydra ``ConfigStore`` name of :class:`AdviceReportConfig`'s defaults (``recipes/config/advice_report.yaml``)."""

TRUTH_FIELDS = tuple(f.name for f in dc_fields(TruthConfig) if f.name != "scenario")
"""The keys of the ``truth:`` section (:class:`gapl.evaluation.advice.TruthConfig` without ``scenario``)."""


def truth_defaults() -> dict[str, Any]:
    """The ``truth:`` section's defaults: :class:`~gapl.evaluation.advice.TruthConfig`'s, with an ``out`` per
    scenario and truth settings (``{field}`` placeholders, replaced by :func:`truth_config`)."""
    t = {k: v for k, v in dataclasses.asdict(TruthConfig()).items() if k in TRUTH_FIELDS}
    return {**t, "out": "artifacts/advice/{scenario}-k{num_rollouts}-l{horizon}-s{seed}"}


@dataclass(frozen=True)
class AdviceReportConfig:
    """:func:`run`'s config (``recipes/advice_report.py``)."""

    scenarios: list = option(default_factory=lambda: ["highway", "merge"], doc=f"the scenarios, any of "
                             f"{list(SCENARIOS)} (one name: a list of it)")
    truth: dict = option(default_factory=truth_defaults, doc="gapl.evaluation.advice.TruthConfig fields but scenario "
                         "(states, policies, checkpoint, horizon, num_rollouts, ...); '{scenario}' / '{<field>}' in "
                         "out and checkpoint replaced")
    generate: bool = option(True, "generate (or resume, extend) the truth sets; false: only use sets already on disk")
    grounder: str | dict | None = option(None, "grounder.pt ('{scenario}' replaced), or a mapping {label: path}; "
                                         "null: none")
    llm_source: bool = option(True, "score the LLM in llm (one prompt per truth state, the training prompt)")
    llm: LLMConfig = field(default_factory=LLMConfig)
    psi_stats: str = option("auto", "auto: the first grounder's target_mean/std, else the truth set's | truth | "
                            "<grounder.pt>")
    doc: str = option("docs/advice.md", "tables go between <!-- section:<scenario> --> markers")
    figures: str = option("docs/results/advice", "<scenario>_reliability.png")
    out: str = option("artifacts/advice/report", "report-<scenario>.json (all metrics, by behaviour policy)")
    progress: bool = option(True, "progress bars")

    def __post_init__(self):
        if isinstance(self.scenarios, str):
            object.__setattr__(self, "scenarios", [self.scenarios])

    def to_dict(self) -> dict[str, Any]:
        return to_mapping(self)

    def check(self) -> None:
        """The scenario list and the truth section's keys (its values: :func:`truth_config`)."""
        if not isinstance(self.scenarios, list) or not self.scenarios:
            raise ConfigError(f"scenarios={self.scenarios!r} must be a non-empty list of {list(SCENARIOS)}")
        for s in self.scenarios:
            check_choice("scenarios[]", s, SCENARIOS)
        check_keys("truth", self.truth, TRUTH_FIELDS)


def register_schema() -> None:
    """Register :data:`SCHEMA_NAME` (the defaults of :class:`AdviceReportConfig`) in Hydra's ``ConfigStore``."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node=AdviceReportConfig().to_dict())


register_schema()


def truth_config(cfg: AdviceReportConfig, scenario: str) -> TruthConfig:
    """The :class:`gapl.evaluation.advice.TruthConfig` of one scenario (``{scenario}`` / ``{field}`` replaced in paths)."""
    t = dict(cfg.truth)
    check_keys("truth", t, TRUTH_FIELDS)
    fields = {**t, "scenario": scenario}
    for key in ("out", "checkpoint"):
        if isinstance(t.get(key), str):
            try:
                t[key] = t[key].format(**fields)
            except (KeyError, IndexError) as err:
                raise ConfigError(f"truth.{key}={t[key]!r}: unknown placeholder {err}; allowed: "
                                  f"{sorted(fields)}") from err
    return TruthConfig(scenario=scenario, **t)


def grounders_for(cfg: AdviceReportConfig, scenario: str) -> dict[str, str]:
    """``{label: path}`` of the grounder source(s) of a scenario (``grounder`` is a path or a mapping)."""
    g = cfg.grounder
    if g is None:
        return {}
    if isinstance(g, str):
        g = {"grounder": g}
    if not isinstance(g, dict):
        raise ConfigError(f"grounder={g!r} must be null, a grounder.pt path or a mapping {{label: path}}")
    return {str(k): str(v).replace("{scenario}", scenario) for k, v in g.items()}


def validate(cfg: AdviceReportConfig | Mapping[str, Any]) -> AdviceReportConfig:
    """The checked config (:func:`gapl.config.from_mapping` of a plain dict, missing keys: the defaults), before
    any long work (:class:`~gapl.config.ConfigError` naming the field, ``FileNotFoundError`` for a missing
    grounder or truth set); a string ``scenarios`` becomes a list."""
    cfg = check_config(cfg) if isinstance(cfg, AdviceReportConfig) else from_mapping(AdviceReportConfig, cfg)
    psi_stats = cfg.psi_stats
    for s in cfg.scenarios:
        tcfg = truth_config(cfg, s)
        for path in grounders_for(cfg, s).values():
            check_grounder(path, s, tcfg.vehicles_count)
        if psi_stats not in ("auto", "truth"):
            check_grounder(psi_stats.replace("{scenario}", s), s, tcfg.vehicles_count)
        if not cfg.generate or advice.truth_is_current(tcfg):  # a set to be used as is must be whole
            advice.load_truth(tcfg.out)
    return cfg


def machine() -> str:
    """The machine a report was made on (OS, CPU cores, Python), as the report's ``machine`` field."""
    return f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores, no GPU, Python {platform.python_version()}"


def run_scenario(cfg: AdviceReportConfig, scenario: str, command: str) -> dict[str, Any]:
    """The report of one scenario: its truth set (generated, resumed or extended when ``generate``), every
    source scored on it, ``<out>/report-<scenario>.json``, the reliability figure and the ``doc`` section."""
    t0 = time.time()
    tcfg = truth_config(cfg, scenario)
    t_gen = time.time()
    if cfg.generate:
        advice.generate_truth(tcfg, progress=cfg.progress)
    truth = advice.load_truth(tcfg.out)
    tc = truth.config  # what the set on disk was made with (generate=false may load any set)
    sources: dict[str, np.ndarray] = {"simulator K = 1": advice.simulator_effects(truth)}
    valid: dict[str, np.ndarray] = {}
    provenance: dict[str, Any] = {"simulator K = 1": "one independent rollout per action (k1_effects)"}
    models = {}
    for label, path in grounders_for(cfg, scenario).items():
        pred, model = advice.grounder_effects(path, truth)
        sources[label] = pred
        models[label] = model
        provenance[label] = str(path)
    llm_counters = None
    if cfg.llm_source:
        lcfg = cfg.llm
        pred, ok, llm_counters = advice.llm_effects(lcfg, truth, progress=cfg.progress)
        label = f"LLM {lcfg.model}"
        sources[label], valid[label] = pred, ok
        provenance[label] = lcfg.backend
    psi_stats = cfg.psi_stats
    if psi_stats == "auto" and models:
        label = next(iter(models))
        mean, std = models[label].target_mean.numpy(), models[label].target_std.numpy()
        stats_text = f"target_mean/target_std of the grounder `{provenance[label]}`"
    elif psi_stats in ("auto", "truth"):
        mean, std = advice.truth_stats(truth["effects"])
        stats_text = "mean/std of the truth set's own effects (no grounder given)"
    else:
        path = psi_stats.replace("{scenario}", scenario)
        model, _ = advice.check_grounder(path, scenario, tcfg.vehicles_count)
        mean, std = model.target_mean.numpy(), model.target_std.numpy()
        stats_text = f"target_mean/target_std of the grounder `{path}`"
    results = {label: advice.score_source(pred, truth, mean, std, valid.get(label)) for label, pred in sources.items()}
    fig = Path(cfg.figures) / f"{scenario}_reliability.png"
    advice.plot_reliability(results, fig, f"crash reliability, {scenario} ({truth.states} states, "
                                          f"truth K = {tc['num_rollouts']})")
    doc_dir = Path(cfg.doc).resolve().parent
    report = {
        "command": command,
        "scenario": scenario,
        "machine": machine(),
        "psi_stats": stats_text,
        "psi_mean": [float(x) for x in mean],
        "psi_std": [float(x) for x in std],
        "truth": {"path": tcfg.out, "states": truth.states, "states_per_policy": truth.meta["states_per_policy"],
                  "policies": truth.policies, "seed": tc["seed"], "num_rollouts": tc["num_rollouts"],
                  "horizon": tc["horizon"], "continuation": tc.get("continuation", "repeat"),
                  "generation_s": truth.meta.get("seconds_this_run"),
                  "resumed_states": sum(truth.meta.get("states_resumed_from_chunks", {}).values()),
                  "episodes_per_policy": truth.meta["episodes_per_policy"]},
        "sources": results,
        "provenance": provenance,
        "llm_counters": llm_counters,
        "figure": os.path.relpath(fig.resolve(), doc_dir),
        "versions": package_versions(),
        "seconds": round(time.time() - t0, 1),
        "truth_seconds": round(time.time() - t_gen, 1),
    }
    atomic_write_json(Path(cfg.out) / f"report-{scenario}.json", report)
    advice.update_doc(cfg.doc, scenario, advice.render_section(report))
    return report


def run(cfg: AdviceReportConfig | Mapping[str, Any], command: str) -> list[dict]:
    """Validates the whole config (:func:`validate`; an :class:`AdviceReportConfig` or the plain nested dict
    Hydra composes), then :func:`run_scenario` for each of ``cfg.scenarios``.

    ``command`` is the command line recorded in each report (and in ``doc``)."""
    cfg = validate(cfg)
    return [run_scenario(cfg, s, command) for s in cfg.scenarios]


def format_summary(report: dict) -> str:
    """The lines of one scenario's report that ``recipes/advice_report.py`` prints (agreement, regret, ...)."""
    lines = [f"{report['scenario']}: {report['truth']['states']} truth states (K = {report['truth']['num_rollouts']})"]
    for label, res in report["sources"].items():
        o = res["overall"]
        lines.append(f"  {label:<40} agreement {100 * o['agreement']:5.1f} %  regret {o['regret']:.3f}  "
                     f"Spearman {o['spearman']:.3f}  crash ECE {o['crash']['ece']:.3f}")
    o = next(iter(report["sources"].values()))["overall"]
    lines.append(f"  {'uniform random':<40} agreement {100 * o['agreement_random']:5.1f} %  regret {o['regret_random']:.3f}; "
                 f"best constant ({o['constant_action']}) "
                 f"agreement {100 * o['agreement_constant']:.1f} %  regret {o['regret_constant']:.3f}")
    return "\n".join(lines)
