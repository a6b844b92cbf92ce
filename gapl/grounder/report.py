"""Grounder accuracy against the warm-up size (paper Table 3; ``recipes/grounder_report.py``).

For each warm-up size M in ``sizes``: a Transformer grounder, an MLP grounder of similar size and
the training mean (per action and effect dimension) are fit on the first M samples of ``data``
(whole episodes split for early stopping) and scored on ``test_data``, held-out episodes
generated with another seed. M = 0 is the untrained Transformer (random weights, no
normalisation). :func:`run` writes ``report.json`` + training-curve PNGs under ``out``, the largest
Transformer to ``checkpoint`` and the scenario's markdown section into ``doc``
(:func:`write_markdown`). Config: :class:`GrounderReportConfig` (``recipes/config/grounder_report.yaml``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gapl.config import (
    ConfigError,
    check_choice,
    check_config,
    check_int,
    check_keys,
    from_mapping,
    interpolate,
    option,
    to_mapping,
)
from gapl.envs import SCENARIOS
from gapl.grounder.model import GrounderConfig
from gapl.grounder.train import MODEL_FIELDS, TrainConfig, in_section, model_defaults

ARCHS = ("transformer", "mlp")
"""The grounder architectures a report can train (``archs``)."""

HEADER = ("| method | reward MAE | reward R² | crash MAE | crash R² | energy MAE | energy R² | comfort MAE | "
          "comfort R² | crash AUROC | crash Brier |\n|---|---|---|---|---|---|---|---|---|---|---|")
"""The markdown table header of :func:`metric_row` rows."""


def fmt(x: float) -> str:
    """A metric with 3 decimals (``nan`` for NaN)."""
    return "nan" if x != x else f"{x:.3f}"


def metric_row(name: str, m: dict) -> str:
    """One markdown table row of :func:`gapl.grounder.train.effect_metrics` output, columns as :data:`HEADER`."""
    cells = [name]
    for dim in ("reward", "crash", "energy", "comfort"):
        cells += [fmt(m[dim]["mae"]), fmt(m[dim]["r2"])]
    cells += [fmt(m["crash"]["auroc"]), fmt(m["crash"]["brier"])]
    return "| " + " | ".join(cells) + " |"


SCHEMA_NAME = "grounder_report_schema"
"""Hydra ``ConfigStore`` name of :class:`GrounderReportConfig`'s defaults (``recipes/config/grounder_report.yaml``)."""

REPORT_MODEL_FIELDS = tuple(f for f in MODEL_FIELDS if f != "arch")
"""The keys of the report's ``model:`` section (``arch`` is ``archs``)."""


@dataclass(frozen=True)
class GrounderReportConfig:
    """:func:`run`'s config (``recipes/grounder_report.py``)."""

    scenario: str = option("intersection", "the scenario of both datasets", choices=SCENARIOS)
    data: str = option("artifacts/warmup/${scenario}", "the warm-up data the grounders train on, e.g. python "
                       "recipes/warmup.py scenario=intersection samples=24000")
    test_data: str = option("artifacts/warmup/${scenario}-test", "independent test episodes (another seed), e.g. "
                            "... samples=4000 seed=1 out=artifacts/warmup/intersection-test")
    sizes: list = option(default_factory=lambda: [0, 8000, 12000, 18000, 24000], doc="warm-up samples (state, "
                         "action pairs), a non-empty list of integers >= 0; 0: the untrained grounder")
    archs: list = option(default_factory=lambda: list(ARCHS), doc=f"the architectures to train, any of {list(ARCHS)}")
    out: str = option("docs/results/grounder_${scenario}", "report.json and curves_<arch>_<size>.png")
    doc: str = option("docs/grounder.md", "the markdown file the scenario's section is written into")
    checkpoint: str = option("artifacts/grounder/${scenario}/grounder.pt", "where the largest transformer is saved")
    model: dict = option(default_factory=lambda: {k: v for k, v in model_defaults().items() if k != "arch"},
                         doc=f"gapl.grounder.model.GrounderConfig fields: {', '.join(REPORT_MODEL_FIELDS)}")
    train: TrainConfig = field(default_factory=TrainConfig)
    progress: bool = option(True, "progress bars")

    def to_dict(self) -> dict[str, Any]:
        return to_mapping(self)

    def resolved(self) -> GrounderReportConfig:
        """``${...}`` in the paths replaced by the config's values."""
        return dataclasses.replace(self, **{k: interpolate(self, getattr(self, k))
                                            for k in ("data", "test_data", "out", "doc", "checkpoint")})

    def check(self) -> None:
        """The lists and the ``model:`` section."""
        if not isinstance(self.sizes, (list, tuple)) or not self.sizes:
            raise ConfigError(f"sizes={self.sizes!r} must be a non-empty list of warm-up sample counts (integers >= 0)")
        for size in self.sizes:
            check_int("sizes[]", size, min_value=0)
        if not isinstance(self.archs, (list, tuple)):
            raise ConfigError(f"archs={self.archs!r} must be a list of {list(ARCHS)}")
        for arch in self.archs:
            check_choice("archs[]", arch, ARCHS)
        check_keys("model", self.model, REPORT_MODEL_FIELDS)
        try:
            GrounderConfig(**self.model)
        except (ConfigError, ValueError) as err:
            raise ConfigError(f"model.{err}") from None


def validate(cfg: GrounderReportConfig | Mapping[str, Any]) -> GrounderReportConfig:
    """The checked config of :func:`run`, before any data is read (:func:`gapl.config.from_mapping` of a plain
    dict, missing keys: the defaults). Raises ``ConfigError`` naming the field and the allowed values."""
    if isinstance(cfg, GrounderReportConfig):
        return check_config(cfg.resolved())
    raw = dict(cfg)
    if isinstance(raw.get("train"), Mapping):
        raw["train"] = in_section("train", lambda: from_mapping(TrainConfig, raw["train"], prefix="train"))
    return check_config(from_mapping(GrounderReportConfig, raw).resolved())


def register_schema() -> None:
    """Register :data:`SCHEMA_NAME` (the defaults of :class:`GrounderReportConfig`) in Hydra's ``ConfigStore``."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node=GrounderReportConfig().to_dict())


register_schema()


def run(cfg: GrounderReportConfig | Mapping[str, Any], command: str) -> dict[str, Any]:
    """Trains and scores the grounders of every size in ``cfg.sizes`` and returns the report (``cfg``: a
    :class:`GrounderReportConfig` or the plain nested dict Hydra composes).

    ``command`` is the command line recorded in ``report.json`` and ``doc``. ``report.json`` is
    written after every size (a killed report keeps the sizes it finished)."""
    import torch

    from gapl.effects.warmup import load_warmup
    from gapl.envs import FEATURES
    from gapl.grounder.model import build_grounder
    from gapl.grounder.train import (
        effect_metrics,
        plot_training_curves,
        predict,
        save_grounder,
        split_by_episode,
        train_grounder,
    )
    from gapl.io import atomic_write_json

    cfg = validate(cfg)
    tcfg = cfg.train
    data, meta = load_warmup(cfg.data)
    test, test_meta = load_warmup(cfg.test_data)
    for m, path in ((meta, cfg.data), (test_meta, cfg.test_data)):
        if m["config"]["scenario"] != cfg.scenario:
            raise ValueError(f"scenario={cfg.scenario!r} but {path!r} holds {m['config']['scenario']!r}")
    if meta["identity"]["seed"] == test_meta["identity"]["seed"]:
        raise ValueError("test_data must be generated with another seed than data (independent episodes)")
    data, test = data.to_tensordict(), test.to_tensordict()
    obs, eff, ep = data["observation"], data["effects"], data["episode"]
    tobs, teff = test["observation"], test["effects"]
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"command": command, "scenario": cfg.scenario, "data": meta["identity"],
                     "test_seed": test_meta["identity"]["seed"],
                     "data_states": meta["states"], "test_states": test_meta["states"], "sizes": {}}
    for size in cfg.sizes:
        n_states = math.ceil(int(size) / 5)
        if n_states > obs.shape[0]:
            raise ValueError(f"sizes: {size} samples requested but {cfg.data!r} has {obs.shape[0] * 5}")
        row = {}
        if n_states == 0:
            torch.manual_seed(tcfg.seed)
            model = build_grounder(GrounderConfig(n_vehicles=obs.shape[1], n_features=obs.shape[2], **cfg.model))
            row["transformer"] = {"metrics": effect_metrics(predict(model, tobs).numpy(), teff.numpy())}
            results["sizes"][str(size)] = row
            continue
        o, e = obs[:n_states], eff[:n_states]
        tr, va = split_by_episode(ep[:n_states], tcfg.val_fraction, tcfg.seed)
        mean = e[tr].mean(0, keepdim=True).expand_as(teff)
        row["training mean"] = {"metrics": effect_metrics(mean.numpy(), teff.numpy())}
        for arch in cfg.archs:
            mcfg = GrounderConfig(arch=arch, n_vehicles=obs.shape[1], n_features=obs.shape[2], **cfg.model)
            t0 = time.time()
            model, hist = train_grounder(o[tr], e[tr], o[va], e[va], mcfg, tcfg, progress=cfg.progress,
                                         desc=f"{arch} M={size}")
            n_params = sum(p.numel() for p in model.parameters())
            row[arch] = {
                "metrics": effect_metrics(predict(model, tobs).numpy(), teff.numpy()),
                "epochs": hist["epochs_run"], "seconds": round(time.time() - t0, 1), "parameters": n_params,
                "train_states": len(tr), "val_states": len(va),
            }
            plot_training_curves(hist, out / f"curves_{arch}_{size}.png",
                                 f"{arch} grounder, {cfg.scenario}, warm-up {size} samples")
            if arch == "transformer" and size == max(cfg.sizes):
                save_grounder(cfg.checkpoint, model, {
                    "scenario": cfg.scenario, "features": list(FEATURES), "data": str(Path(cfg.data).resolve()),
                    "data_identity": meta["identity"], "train_states": len(tr), "val_states": len(va),
                    "train_config": to_mapping(tcfg), "test_metrics": row[arch]["metrics"],
                })
        results["sizes"][str(size)] = row
        atomic_write_json(out / "report.json", results)
    atomic_write_json(out / "report.json", results)
    write_markdown(cfg, results)
    return results


def write_markdown(cfg: GrounderReportConfig | Mapping[str, Any], results: dict[str, Any]) -> None:
    """Writes (or replaces) the scenario's section between ``<!-- section:<scenario> -->`` markers of ``cfg.doc``."""
    from gapl.io import atomic_write_bytes

    cfg = validate(cfg)

    sizes = [str(s) for s in cfg.sizes]
    largest = results["sizes"][sizes[-1]]
    lines = [
        f"<!-- section:{cfg.scenario} -->",
        f"## {cfg.scenario}",
        "",
        f"Command: `{results['command']}`",
        "",
        f"Test set: {results['test_states']} held-out states x 5 actions from independent episodes "
        f"(`{cfg.test_data}`, seed {results['test_seed']}, vs seed {results['data']['seed']} for training); targets are the mean of K perturbed "
        f"rollouts (K = {results['data']['num_rollouts']}, L = {results['data']['horizon']}).",
        "",
        f"### Transformer vs baselines, warm-up {sizes[-1]} samples",
        "",
        HEADER,
    ]
    for name in ("training mean", "mlp", "transformer"):
        if name in largest:
            extra = f" ({largest[name]['parameters']} params)" if "parameters" in largest[name] else ""
            lines.append(metric_row(name + extra, largest[name]["metrics"]))
    lines += ["", "### Error against warm-up size (Transformer; paper Table 3 axis)", "", HEADER.replace("method", "warm-up samples")]
    for s in sizes:
        lines.append(metric_row(s, results["sizes"][s]["transformer"]["metrics"]))
    lines += [f"<!-- end:{cfg.scenario} -->", ""]
    section = "\n".join(lines)
    doc = Path(cfg.doc)
    text = doc.read_text() if doc.exists() else "# Grounder accuracy\n\n"
    start, end = f"<!-- section:{cfg.scenario} -->", f"<!-- end:{cfg.scenario} -->"
    if start in text and end in text:
        text = text[: text.index(start)] + section.rstrip("\n") + text[text.index(end) + len(end):]
    else:
        text = text.rstrip("\n") + "\n\n" + section
    atomic_write_bytes(doc, text.encode())
