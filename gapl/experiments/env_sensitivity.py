"""The environment-sensitivity table: methods trained at one configuration, evaluated over the paper's grid.

Paper, Sec. "Rollout Length" (a sensitivity analysis on lane count and vehicle density) and
Appendix A's grid, lanes count {2, 3, 4} x vehicles density {2, 3} (:data:`gapl.envs.grid.PAPER_GRID`).
Rows (:data:`METHODS`): GAPL (a ``preset=gapl`` checkpoint, planner ``gapl``), plain PPO (a
``preset=wo_distiller`` checkpoint, planner ``ppo``), IDM/MOBIL, and the ``rollout`` planner as the
advice's reference (simulator rollouts scored by psi). The trained ones are trained at one
configuration (the tables' own, ``docs/paper_tables.md``) and every method is evaluated on every
cell by :func:`gapl.evaluation.evaluate.run` with ``env_shift=true``: the same episodes (seeds)
for every method in a cell. Per cell and method: success [%], CR [%], progress [m] and mean speed
[m/s], each mean ± sample std over seeds (a seed's value is the mean over its episodes) with the
95 % t interval (:mod:`gapl.experiments.tables`).

* :class:`SensitivityConfig`: the typed config (one field per knob, with its doc and default);
* :func:`evaluation_configs`: the ``recipes/evaluate.py`` config of each (method, cell);
* :func:`run`: evaluates them (an evaluation with a finished ``summary.json`` of the same config
  is reused), writes ``<out>/results.json``, ``<out>/env_sensitivity.md`` and
  ``<out>/env_sensitivity.png``, returns the result set;
* :func:`result_entry`: one entry of a result set from an evaluation summary;
* :func:`build_table`: the markdown tables and their numbers from a result set;
* :func:`plot_heatmap`: the heat map (methods x metrics, each panel lanes x density).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gapl.config import ConfigError, check_choice, check_int, option

METHODS: dict[str, tuple[str, str]] = {
    "gapl": ("gapl", "GAPL"),
    "ppo": ("ppo", "PPO"),
    "idm_mobil": ("idm_mobil", "IDM/MOBIL"),
    "rollout": ("rollout", "Rollout (advice reference)"),
}
"""Method name -> (planner of ``recipes/evaluate.py``, row label)."""

GRID_TRAINED: dict[str, tuple[str, str]] = {
    "gapl_grid": ("gapl", "GAPL (trained over the grid)"),
    "ppo_grid": ("ppo", "PPO (trained over the grid)"),
}
"""Rows of the paper-tables version (``recipes/paper_tables.py tables=[envsens]``): GAPL and plain PPO trained
with ``env.grid`` (a cell drawn per episode, warm-up and grounder over the same grid), evaluated on each cell."""


def method_label(method: str) -> str:
    """The row label of a method of :data:`METHODS` or :data:`GRID_TRAINED` (else the name itself)."""
    return {**METHODS, **GRID_TRAINED}.get(method, (method, method))[1]

METRICS: tuple[tuple[str, str, str, float], ...] = (
    ("success", "success", "success [%]", 100.0),
    ("cr", "crashed", "CR [%]", 100.0),
    ("progress", "progress", "progress [m]", 1.0),
    ("speed", "mean_speed", "speed [m/s]", 1.0),
)
"""``(metric, episode-record field, label, display scale)`` of each table."""


@dataclass(frozen=True)
class SensitivityConfig:
    """What :func:`run` evaluates: methods x cells x seeds."""

    scenario: str = option("highway", "scenario; the grid knobs exist for highway only", choices=("highway",))
    grid: dict = option(default_factory=lambda: {"lanes_count": [2, 3, 4], "vehicles_density": [2, 3]},
                        doc="the cells: {knob: [values]} (gapl.envs.grid.EnvGrid; default the paper's grid)")
    methods: tuple = option(("gapl", "ppo", "idm_mobil", "rollout"), "rows, from METHODS")
    seeds: tuple = option((0,), "evaluation seeds; a trained method's seed s is its checkpoint with {seed} = s")
    episodes: int = option(4, "evaluation episodes per seed and cell", min=1, max=10_000)
    max_steps: int | None = option(None, "cap on decisions per episode (null: the env's own end)", min=1)
    vehicles_count: int = option(10, "N, observed vehicles (the checkpoints' and the grounder's)", min=2, max=50)
    gapl_checkpoint: str | None = option(None, "GAPL: a preset=gapl recipes/gapl_ppo.py checkpoint.pt ({seed} replaced)")
    ppo_checkpoint: str | None = option(None, "PPO: a preset=wo_distiller checkpoint.pt ({seed} replaced)")
    grounder: str | None = option(None, "rollout: the grounder.pt whose warm-up statistics psi uses")
    horizon: int = option(10, "L: the rollout planner's rollout length and prompt horizon", min=1, max=100)
    llm_model: str = option("gapl-rules/v1", "litellm model of the rollout planner's candidates (rule-based default)")
    llm_cache_path: str = option("artifacts/llm_cache.sqlite", "LLM answer cache")
    workers: int = option(1, "processes per evaluation (recipes/evaluate.py workers)", min=1, max=64)
    out: str = option("runs/env_sensitivity", "output directory")

    def check(self) -> None:
        from gapl.envs.grid import EnvGrid

        EnvGrid.from_mapping(self.grid, self.scenario, vehicles_count=self.vehicles_count, field="grid")
        if not self.methods:
            raise ConfigError(f"methods={list(self.methods)!r} must name at least one of {list(METHODS)}")
        for m in self.methods:
            check_choice("methods[]", m, METHODS)
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"seeds={list(self.seeds)!r} must be a non-empty list of distinct integers")
        for s in self.seeds:
            check_int("seeds[]", s, min_value=0)
        for method, field in (("gapl", "gapl_checkpoint"), ("ppo", "ppo_checkpoint"), ("rollout", "grounder")):
            if method in self.methods and not getattr(self, field):
                raise ConfigError(f"methods has {method!r}: it needs {field}=<path>")


def cell_label(cell: Mapping[str, Any]) -> str:
    """``"lanes 4, density 3"`` for ``{"lanes_count": 4, "vehicles_density": 3}``."""
    names = {"lanes_count": "lanes", "vehicles_density": "density"}
    return ", ".join(f"{names.get(k, k)} {v:g}" if isinstance(v, float) else f"{names.get(k, k)} {v}"
                     for k, v in cell.items())


def cell_dir(cell: Mapping[str, Any]) -> str:
    """``"lanes4-density3"``: a cell's directory name."""
    return cell_label(cell).replace(", ", "-").replace(" ", "")


def evaluation_configs(cfg: SensitivityConfig) -> list[tuple[str, dict[str, Any], dict[str, Any]]]:
    """``[(method, cell, recipes/evaluate.py config), ...]`` in method-major order: every seed of one
    (method, cell) in one evaluation, ``env_shift=true``, the cell's knobs as ``env.knobs``."""
    from gapl.envs.grid import EnvGrid
    from gapl.experiments.plan import compose

    grid = EnvGrid.from_mapping(cfg.grid, cfg.scenario, vehicles_count=cfg.vehicles_count, field="grid")
    out = []
    for method in cfg.methods:
        planner = METHODS[method][0]
        for cell in grid.cells():
            o: dict[str, Any] = {
                "planner": planner, "scenario": cfg.scenario, "episodes": cfg.episodes, "seeds": list(cfg.seeds),
                "workers": cfg.workers, "max_steps": cfg.max_steps, "env.vehicles_count": cfg.vehicles_count,
                "env.knobs": dict(cell), "env_shift": True, "planner_options.horizon": cfg.horizon,
                "llm.model": cfg.llm_model, "llm.cache_path": cfg.llm_cache_path, "progress": False,
                "out": str(Path(cfg.out) / method / cell_dir(cell)),
            }
            if method == "gapl":
                o["checkpoint"] = cfg.gapl_checkpoint
            elif method == "ppo":
                o["checkpoint"] = cfg.ppo_checkpoint
            if cfg.grounder:
                o["grounder"] = cfg.grounder
            out.append((method, dict(cell), compose("evaluate", o)))
    return out


def result_entry(method: str, cell: Mapping[str, Any], summary: Mapping[str, Any]) -> dict[str, Any]:
    """One entry of a result set: ``{"method", "cell", "per_seed": {seed: {field: mean}}, "train_env",
    "eval_env", "n_episodes"}`` from a :func:`gapl.evaluation.evaluate.run` summary."""
    fields = [f for _, f, _, _ in METRICS]
    return {"method": method, "cell": dict(cell),
            "per_seed": {str(s): {f: v.get(f) for f in fields} for s, v in summary["per_seed"].items()},
            "train_env": summary.get("train_env"), "eval_env": summary.get("eval_env"),
            "n_episodes": summary.get("n_episodes")}


def build_table(entries: Sequence[Mapping[str, Any]], cells: Sequence[Mapping[str, Any]] | None = None,
                methods: Iterable[str] | None = None) -> tuple[str, dict[str, Any]]:
    """The markdown of a result set (one table per metric: rows methods, columns cells) and its numbers.

    ``data["stats"][method][cell label][metric]`` is a :func:`gapl.experiments.tables.aggregate` over the
    entry's seeds plus ``"ci95"`` (the t interval, None for one seed), in the record's units (rates in
    [0, 1]); the markdown shows rates in %. ``cells``/``methods``: the columns and rows (default: in
    order of first appearance); a missing (method, cell) is ``n/a``. ``data["train_env"][method]``: the
    configuration each method was trained with."""
    from gapl.experiments.tables import aggregate, confidence_interval, fmt_mean_std, markdown_table

    cells = [dict(c) for c in cells] if cells is not None else _unique(dict(e["cell"]) for e in entries)
    methods = list(methods) if methods is not None else _unique(e["method"] for e in entries)
    stats: dict[str, dict[str, dict[str, Any]]] = {m: {} for m in methods}
    train_env: dict[str, Any] = {}
    for e in entries:
        if e["method"] not in stats:
            continue
        per = {}
        for metric, field, _, _ in METRICS:
            s = aggregate(v.get(field) for v in e["per_seed"].values())
            s["ci95"] = confidence_interval(s)
            per[metric] = s
        stats[e["method"]][cell_label(e["cell"])] = per
        train_env.setdefault(e["method"], e.get("train_env"))
    parts = []
    for metric, _, label, scale in METRICS:
        rows = [[method_label(m)] + [fmt_mean_std(stats[m].get(cell_label(c), {}).get(metric), 1, scale)
                                               for c in cells] for m in methods]
        parts.append(f"**{label}**\n\n" + markdown_table(["method"] + [cell_label(c) for c in cells], rows))
    trained = "; ".join(f"{method_label(m)}: {_env_text(train_env.get(m))}" for m in methods)
    md = ("Mean ± std over seeds (a seed's value: the mean over its episodes), evaluated with env_shift=true on "
          f"each cell. Trained with: {trained}.\n\n" + "\n\n".join(parts))
    return md, {"cells": cells, "methods": methods, "stats": stats, "train_env": train_env}


def _unique(items: Iterable[Any]) -> list[Any]:
    out: list[Any] = []
    for x in items:
        if x not in out:
            out.append(x)
    return out


def _env_text(env: Mapping[str, Any] | None) -> str:
    if env is None:
        return "not trained"
    if "by_seed" in env:
        return "per seed " + json.dumps(env["by_seed"], sort_keys=True)
    text = f"N={env['vehicles_count']}, knobs={dict(env['knobs']) or 'the defaults'}"
    return text + (f", over the grid {dict(env['grid'])}" if env.get("grid") else "")


def plot_heatmap(data: Mapping[str, Any], path: str | Path) -> Path:
    """The heat map of :func:`build_table`'s ``data``: one row of panels per method, one column per metric,
    each panel lanes count (rows) x vehicles density (columns) with the mean written in each square and one
    colour scale per metric (rates 0-100 %). Needs a lanes_count x vehicles_density grid."""
    import numpy as np

    from gapl.experiments.plots import _pyplot, _savefig

    cells, methods = data["cells"], data["methods"]
    lanes = _unique(c.get("lanes_count") for c in cells)
    dens = _unique(c.get("vehicles_density") for c in cells)
    plt = _pyplot()
    fig, axes = plt.subplots(len(methods), len(METRICS), figsize=(3.2 * len(METRICS), 2.6 * len(methods)),
                             squeeze=False)
    for j, (metric, _, label, scale) in enumerate(METRICS):
        grids = []
        for m in methods:
            g = np.full((len(lanes), len(dens)), np.nan)
            for c in cells:
                s = data["stats"][m].get(cell_label(c), {}).get(metric)
                if s and s.get("mean") is not None:
                    g[lanes.index(c.get("lanes_count")), dens.index(c.get("vehicles_density"))] = s["mean"] * scale
            grids.append(g)
        finite = np.concatenate([g[np.isfinite(g)] for g in grids]) if grids else np.array([])
        vmin, vmax = (0.0, 100.0) if scale == 100.0 else ((float(finite.min()), float(finite.max())) if finite.size
                                                           else (0.0, 1.0))
        if vmax <= vmin:
            vmax = vmin + 1.0
        for i, (m, g) in enumerate(zip(methods, grids)):
            ax = axes[i][j]
            im = ax.imshow(g, vmin=vmin, vmax=vmax, cmap="viridis", aspect="auto")
            for (r, c), v in np.ndenumerate(g):
                ax.text(c, r, "n/a" if not np.isfinite(v) else f"{v:.1f}", ha="center", va="center", fontsize=8,
                        color="white" if np.isfinite(v) and v < (vmin + vmax) / 2 else "black")
            ax.set_xticks(range(len(dens)), [f"{d:g}" for d in dens])
            ax.set_yticks(range(len(lanes)), [str(x) for x in lanes])
            ax.set_xlabel("vehicles density")
            ax.set_ylabel("lanes")
            ax.set_title(f"{method_label(m)}: {label}", fontsize=9)
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    fig.tight_layout()
    path = Path(path)
    _savefig(fig, path)
    return path


def run(cfg: SensitivityConfig | Mapping[str, Any]) -> dict[str, Any]:
    """Evaluates every (method, cell) of ``cfg`` (:func:`evaluation_configs`; each checked by
    :func:`gapl.evaluation.evaluate.validate` before the first evaluation starts) and writes the result set
    (``results.json``), the table (``env_sensitivity.md``) and the heat map (``env_sensitivity.png``) to
    ``cfg.out``. An evaluation directory whose ``summary.json`` holds the same config is reused."""
    from gapl.config import from_mapping
    from gapl.evaluation import evaluate
    from gapl.io import atomic_write_bytes, atomic_write_json

    if not isinstance(cfg, SensitivityConfig):
        cfg = from_mapping(SensitivityConfig, dict(cfg))
    plan = evaluation_configs(cfg)
    for _, _, ev in plan:
        evaluate.validate(ev)
    entries = []
    for method, cell, ev in plan:
        done = Path(ev["out"]) / "summary.json"
        summary = json.loads(done.read_text()) if done.is_file() else None
        if summary is None or summary.get("config") != json.loads(json.dumps(ev)):
            summary = evaluate.run(ev)
        entries.append(result_entry(method, cell, summary))
    from gapl.envs.grid import EnvGrid

    grid = EnvGrid.from_mapping(cfg.grid, cfg.scenario, vehicles_count=cfg.vehicles_count, field="grid")
    md, data = build_table(entries, grid.cells(), cfg.methods)
    out = Path(cfg.out)
    atomic_write_json(out / "results.json", {"entries": entries, "stats": data["stats"], "cells": data["cells"]})
    atomic_write_bytes(out / "env_sensitivity.md", (md + "\n").encode())
    plot_heatmap(data, out / "env_sensitivity.png")
    return {"entries": entries, "markdown": md, "data": data}
