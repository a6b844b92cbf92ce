"""The report of the paper's tables: ``<out>/tables.md``, ``results.json`` and the PNGs."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any

from gapl.experiments.plan import TABLES
from gapl.experiments.plots import plot_appf_curves, plot_case_study, plot_fig3, plot_training_curves
from gapl.experiments.results import BUILDERS, TITLES, paper_comparison
from gapl.experiments.tables import PAPER, markdown_table
from gapl.io import atomic_write_bytes, atomic_write_json, package_versions


def machine() -> str:
    """This machine in words: CPU model, cores, OS (the tables' time columns depend on it)."""
    model = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{model or platform.machine()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
            "no GPU used")


def budget_table(cfg: dict[str, Any]) -> str:
    """The selected budget beside the paper's, one row per size it shrinks."""
    b, p = cfg["budgets"][cfg["budget"]], cfg["budgets"]["paper"]
    rows = [["seeds (Tables 1, 2, 4)", len(b["seeds"]), len(p["seeds"])],
            ["seeds (Table 3, Fig. 3, App. F)", len(b["sensitivity_seeds"]), len(p["sensitivity_seeds"])],
            ["PPO frames per training run", b["frames"], p["frames"]],
            ["parallel envs per training run", b["num_envs"], p["num_envs"]],
            ["evaluation episodes per seed", b["eval_episodes"], p["eval_episodes"]],
            ["evaluation step cap", b["eval_max_steps"] or "none", p["eval_max_steps"] or "none"],
            ["warm-up samples (Table 1)", b["warmup_samples"], p["warmup_samples"]],
            ["vehicles observed N", b["vehicles_count"], p["vehicles_count"]],
            ["grounder max epochs / patience", f"{b['grounder']['max_epochs']} / {b['grounder']['patience']}",
             f"{p['grounder']['max_epochs']} / {p['grounder']['patience']}"]]
    for t, k in (("table1", "scenarios"), ("table1", "methods"), ("table2", "scenarios"), ("table3", "sizes"),
                 ("fig3", "scenarios"), ("fig3", "lengths"), ("appf", "scenarios"), ("table4", "scenarios")):
        rows.append([f"{t}.{k}", ", ".join(map(str, b[t][k])), ", ".join(map(str, p[t][k]))])
    e, pe = b["envsens"], p["envsens"]
    rows += [["envsens: seeds", len(e["seeds"]), len(pe["seeds"])],
             ["envsens: evaluation episodes per seed and cell", e["eval_episodes"], pe["eval_episodes"]],
             ["envsens: methods (trained at the tables' configuration)", ", ".join(e["methods"]) or "—",
              ", ".join(pe["methods"]) or "—"],
             ["envsens: methods trained over the grid", ", ".join(e["grid_methods"]) or "—",
              ", ".join(pe["grid_methods"]) or "—"],
             ["envsens: grid", _grid_text(e["grid"]), _grid_text(pe["grid"])]]
    if b["train_overrides"]:
        rows.append(["other training overrides", ", ".join(f"{k}={v}" for k, v in b["train_overrides"].items()), "—"])
    return markdown_table(["", f"this budget ({cfg['budget']})", "paper budget"], rows, ["l", "r", "r"])


WHY_TEMPLATE = (
    "*Why:* the known "
    "differences from the paper's setup are the LLM backend (`{backend}`: a rule-based estimator, not a "
    "language model, unless `llm.model` names one), the training budget ({frames} PPO frames, {seeds} seeds, "
    "{episodes} evaluation episodes per seed), the target trajectory that ADE/FDE measure (ours: the route "
    "centreline at the scenario's reference speed, `docs/metrics.md`; the paper does not define its own), "
    "the Reward row (ours: env return; the paper's Reward is its shaped reward, our shaped-return row, "
    "scored under our GAPL runs' reward) and the baselines, which are "
    "re-implementations (`docs/baselines.md`). Which of these explains a disagreement is read from the "
    "episodes themselves (the actions each policy takes) and written up by hand in `docs/paper_tables.md`.")


def write_report(cfg, cells, tables, selected, run_info, out: Path) -> dict[str, Any]:
    """``<out>/tables.md``, ``results.json`` and the PNGs from the cells finished so far (a table with
    unfinished cells says how to run them); returns what ``results.json`` holds."""
    from gapl.llm.evaluator import LLMConfig

    b = cfg["budgets"][cfg["budget"]]
    backend = LLMConfig(model=cfg["llm"]["model"]).backend
    md = [f"# The paper's tables, regenerated ({cfg['budget']} budget)", "",
          f"* command: `{run_info['command']}`",
          f"* LLM backend: {backend}",
          f"* machine: {machine()}",
          f"* date: {run_info['date']}",
          f"* wall time of this invocation: {run_info['wall_s'] / 60:.1f} min ({run_info['ran']} cells run, "
          f"{run_info['skipped']} reused from `{cfg['runs']}`); sum of all cells' own wall times: "
          f"{run_info['cells_wall_s'] / 60:.1f} min",
          "* every number: mean ± sample std (ddof 1) over seeds; a seed's value is the mean over its "
          f"{b['eval_episodes']} evaluation episodes (`recipes/evaluate.py`, deterministic, the same episodes for "
          "every method). CR in % of episodes; Success in % of episodes that reach the scenario's goal without "
          "a collision; Progress [m] along the ego's route; Speed [m/s] distance over time; action entropy in bits "
          "(0: one action at every step) with the modal action's share of all steps (`docs/metrics.md`); "
          "ADE/FDE against the route-centreline target (`docs/metrics.md`); "
          "Reward = highway-env's env return; Table 1's shaped return is the paper's Reward, under the same-seed GAPL "
          "run's reward (`docs/metrics.md`). Bold: best in the row.",
          "", "## What this budget shrinks", "", budget_table(cfg), ""]
    results: dict[str, Any] = {"budget": cfg["budget"], "command": run_info["command"], "llm_backend": backend,
                               "machine": machine(), "date": run_info["date"], "run": run_info,
                               "config": {k: cfg[k] for k in ("horizon", "workers", "llm")},
                               "budget_config": b, "tables": {}, "incomplete": {}, "plots": []}
    for t in TABLES:
        entries = tables[t]
        md += [f"## {TITLES[t]}", ""]
        keys = {k for e in entries for k in (*e["evals"], *e["trains"])}
        n_done = sum(cells[k].done for k in keys)
        if not entries or n_done < len(keys):
            hint = f"`python recipes/paper_tables.py budget={cfg['budget']} tables=[{t}]`"
            md += [f"Not generated yet: {n_done} of {len(keys)} cells finished; run {hint}.", ""]
            results["incomplete"][t] = {"cells": len(keys), "done": n_done}
            continue
        text, data = BUILDERS[t](cfg, cells, entries)
        results["tables"][t] = data
        md += [text, ""]
        if t == "table1":
            scores = [k for e in entries for k in e.get("scores", ())]
            md += ["p: two-sided Welch's t-test of GAPL's per-seed values against the best baseline's (highest "
                   "success rate, ties: lowest collision rate, then highest return), one per metric; n/a with fewer "
                   "than 2 seeds or both stds 0. Success, progress, speed and the action entropy with the modal "
                   "action (share of all evaluation steps) are defined in `docs/metrics.md`; cells evaluated "
                   "before they existed show them recomputed from their episodes where the records allow, else "
                   "n/a.", "",
                   "Shaped return: every method's evaluation episodes replayed through the GAPL run of the same "
                   "scenario and seed (its LLM, grounder, frozen distiller and Nor(r_env), weights (w_llm, w_gro, "
                   "w_env)) and its shaped reward summed (`recipes/shaped_return.py`, `docs/metrics.md`). It is the "
                   "quantity GAPL's policy was trained to maximise, so it favours GAPL (as far as a short run got "
                   "near that maximum). "
                   f"{sum(cells[k].done for k in scores)} of {len(scores)} score cells finished.", ""]
        if t == "table3":
            md += ["Size 0 has no grounder, so it is the `wo_sim` preset (the utility psi on the LLM's effects); "
                   "psi's normalisation statistics still come from the Table 1 warm-up set, as in "
                   "`recipes/gapl_ppo.py`. The other sizes are the paper's scaled by this budget "
                   "(paper's size in the second column).", ""]
        if t == "envsens":
            md += [ENVSENS_NOTE, ""]
        if t == "table4":
            md += [f"Ours: {machine()}; LLM backend {backend}. Paper: {_paper_machine()}. `LLM prompts/step`: "
                   "prompts a planner evaluated per decision (the paper's \"calls\", cache hits included); "
                   "`litellm calls/step`: requests actually sent (0 on a cache hit), so it depends on the state of "
                   f"`{cfg['llm']['cache_path']}`. GAPL's trained policy asks no LLM when it acts (the LLM shapes the "
                   "reward in training only: last column); rollout simulates every candidate (top-k = 3) for L "
                   "steps.", ""]
    if "table1" in results["tables"]:
        table, comp = paper_comparison(results["tables"]["table1"])
        results["paper_comparison"] = comp
        md += ["## Compared with the paper's Table 1", "",
               "The paper reports GAPL collision rates of 2.18 / 2.72 / 4.74 / 5.18 % (highway / merge / "
               "roundabout / intersection), the lowest of all methods, with p < 0.05 against its best baseline "
               "(LLMCWM). Generated from this run; GAPL's success and the best baseline's (highest success, "
               "then lowest CR) stand beside the CR, because a car that stops before the junction does not "
               "crash either:", "", table, "",
               WHY_TEMPLATE.format(backend=backend, frames=b["frames"], seeds=len(b["seeds"]),
                                   episodes=b["eval_episodes"]), ""]
    out.mkdir(parents=True, exist_ok=True)
    plots = plot_training_curves(cfg, cells, tables, out)
    if "fig3" in results["tables"]:
        plots += plot_fig3(cfg, results["tables"]["fig3"], out)
    if "appf" in results["tables"]:
        plots += plot_appf_curves(cfg, cells, tables["appf"], out)
    if "table1" in results["tables"]:
        plots += plot_case_study(cfg, cells, tables["table1"], out)
    if "envsens" in results["tables"]:
        from gapl.experiments.env_sensitivity import plot_heatmap

        plots.append(plot_heatmap(results["tables"]["envsens"], out / "env_sensitivity.png").name)
    results["plots"] = plots
    md += ["## Figures", ""] + [f"![{p}]({p})" for p in plots] + [""]
    md += ["## Cells", "", f"{len(cells)} cells in `{cfg['runs']}`; each directory holds `cell.json` (config, "
           "command) and `result.json`. Commands of the Table 1 GAPL cells of the first seed:", ""]
    for e in tables["table1"]:
        if e["method"] == "gapl":
            md += [f"* `{cells[e['trains'][0]].command()}`", f"* `{cells[e['evals'][0]].command()}`"]
    results["cells"] = {k: {"kind": c.kind, "dir": str(c.dir), "done": c.done, "command": c.command()}
                        for k, c in cells.items()}
    results["versions"] = package_versions()
    atomic_write_bytes(out / "tables.md", ("\n".join(md) + "\n").encode())
    atomic_write_json(out / "results.json", results)
    return results


def _grid_text(grid: dict[str, list]) -> str:
    """``lanes_count {2, 3, 4} x vehicles_density {2, 3}``."""
    return " x ".join(f"{k} {{{', '.join(f'{v:g}' for v in vals)}}}" for k, vals in grid.items())


ENVSENS_NOTE = (
    "Each method evaluated with `env_shift=true` on every cell of the grid (`recipes/evaluate.py`, the same "
    "episodes for every method in a cell). GAPL and PPO (plain, wo_distiller) are the Table 1 runs, trained at the "
    "tables' configuration (highway-env's defaults, `docs/paper_tables.md`); the rollout planner uses the Table 1 "
    "grounder; the rows trained over the grid are runs with `env.grid` (a cell drawn per episode from the env's "
    "seed, warm-up and grounder drawn over the same grid). Heat map: `env_sensitivity.png`.")


def _paper_machine() -> str:
    return PAPER["table4_machine"]
