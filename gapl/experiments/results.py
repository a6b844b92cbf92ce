"""Results of the paper's tables: per-seed values from the cells' ``result.json``, each table's
markdown rows and data (:data:`BUILDERS`), and the comparison with the paper's Table 1."""

from __future__ import annotations

import json
from typing import Any

from gapl.evaluation.metrics import action_histogram, mean_std, modal_action, recompute_driving
from gapl.experiments.plan import Cell
from gapl.experiments.tables import (
    PAPER,
    aggregate,
    best_baseline,
    confidence_interval,
    fmt_mean_std,
    fmt_p,
    markdown_table,
    welch,
)

# table metric -> (label, field of gapl.evaluation.metrics.EpisodeRecord, scale, lower is better; None: neither)
METRICS = {"cr": ("CR [%]", "crashed", 100.0, True), "success": ("Success [%]", "success", 100.0, False),
           "progress": ("Progress [m]", "progress", 1.0, False), "speed": ("Speed [m/s]", "mean_speed", 1.0, False),
           "entropy": ("Action entropy [bits] (modal action)", "action_entropy", 1.0, None),
           "ade": ("ADE [m]", "ade", 1.0, True), "fde": ("FDE [m]", "fde", 1.0, True),
           "reward": ("Reward (env return)", "env_return", 1.0, False)}
DRIVING = {"success", "progress", "mean_speed", "action_entropy"}
"""Fields that evaluation cells made before they existed lack: recomputed from their episodes.jsonl
where the records allow (:func:`gapl.evaluation.metrics.recompute_driving`), else n/a."""
SHAPED_METRIC = {"shaped": ("Shaped return (GAPL run's reward)", "shaped_return", 1.0, False)}
"""Table 1 only: each episode's return under the same-seed GAPL run's shaped reward (score cells)."""
ALL_METRICS = {**METRICS, **SHAPED_METRIC}
PRESET_LABELS = {"gapl": "All (GAPL)", "wo_llm": "w/o LLM", "wo_sim": "w/o SIM", "wo_distiller": "w/o Distiller"}


_RECOMPUTED: dict[str, dict[str, Any]] = {}
""":func:`recomputed_driving`'s answers, per cell directory (:func:`clear_recomputed` empties it)."""


def clear_recomputed() -> None:
    """Forget the cached :func:`recomputed_driving` answers (after a cell's ``episodes.jsonl`` changed)."""
    _RECOMPUTED.clear()


def recomputed_driving(cell: Cell) -> dict[str, Any]:
    """Per-seed means of the driving fields (:data:`DRIVING`) and the pooled action histogram of an
    evaluation cell, from its ``episodes.jsonl`` (:func:`gapl.evaluation.metrics.recompute_driving`: exact where the
    records allow, None where not); ``{}`` without the file. Cached per cell directory."""
    key = str(cell.dir)
    if key not in _RECOMPUTED:
        path = cell.dir / "episodes.jsonl"
        if not path.exists():
            _RECOMPUTED[key] = {}
            return _RECOMPUTED[key]
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        for r in rows:
            r.setdefault("seed", cell.meta.get("seed", 0))
        rows = recompute_driving(rows, cell.meta["scenario"], env=cell.config.get("env"))
        seeds = sorted({int(r["seed"]) for r in rows})
        _RECOMPUTED[key] = {
            "per_seed": {str(s): {f: mean_std(r.get(f) for r in rows if int(r["seed"]) == s)["mean"] for f in DRIVING}
                         for s in seeds},
            "actions": action_histogram(rows)}
    return _RECOMPUTED[key]


def per_seed_values(cells: dict[str, Cell], entry: dict[str, Any], field_name: str) -> list[float]:
    """One value per seed: the mean of ``field_name`` over that seed's evaluation episodes
    (``shaped_return``: from the entry's score cells, the evaluation cells have none). A driving field
    (:data:`DRIVING`) that a cell's result lacks comes from :func:`recomputed_driving`; None where that
    cannot say either (shown as n/a)."""
    vals = []
    for k in entry.get("scores", []) if field_name == "shaped_return" else entry["evals"]:
        res = cells[k].result()
        if res is None:
            continue
        for seed, metrics in res["per_seed"].items():
            value = metrics.get(field_name)
            if value is None and field_name in DRIVING:
                value = recomputed_driving(cells[k]).get("per_seed", {}).get(seed, {}).get(field_name)
            vals.append(value)
    return vals


def pooled_actions(cells: dict[str, Cell], entry: dict[str, Any]) -> dict[str, Any] | None:
    """The action histogram pooled over the entry's evaluation cells (their results', else recomputed)."""
    total, names = None, None
    for k in entry["evals"]:
        res = cells[k].result()
        if res is None:
            continue
        hist = res.get("actions") or recomputed_driving(cells[k]).get("actions")
        if not hist or not sum(hist["counts"]):
            continue
        names = hist["names"]
        total = list(hist["counts"]) if total is None else [a + b for a, b in zip(total, hist["counts"])]
    return None if total is None else {"names": names, "counts": total}


def entry_stats(cells: dict[str, Cell], entry: dict[str, Any], metrics: dict | None = None) -> dict[str, Any]:
    """An :func:`gapl.experiments.tables.aggregate` over seeds per metric; ``entropy`` also holds the pooled action
    histogram (``actions``) and its ``modal`` action with that action's share."""
    stats = {m: aggregate(per_seed_values(cells, entry, spec[1])) for m, spec in (metrics or METRICS).items()}
    if "entropy" in stats:
        hist = pooled_actions(cells, entry)
        stats["entropy"]["actions"] = hist
        stats["entropy"]["modal"] = None if hist is None else modal_action(hist["counts"])
        stats["entropy"]["modal_share"] = None if hist is None else max(hist["counts"]) / sum(hist["counts"])
    return stats


def cell_text(stat, metric, best=False) -> str:
    """One table cell: ``mean ± std`` in the metric's scale (entropy: with the modal action), bold if ``best``."""
    text = fmt_mean_std(stat, scale=ALL_METRICS[metric][2])
    if metric == "entropy" and stat.get("modal"):
        text += f" ({stat['modal']} {100 * stat['modal_share']:.0f} %)"
    return f"**{text}**" if best and text != "n/a" else text


def best_in_row(stats_by_col: dict[str, dict[str, Any]], metric: str) -> str | None:
    """The column with the best mean of ``metric`` (None: no direction, nothing to compare, or all equal)."""
    if ALL_METRICS[metric][3] is None:  # neither direction is better (action entropy)
        return None
    vals = {c: s[metric]["mean"] for c, s in stats_by_col.items() if s[metric]["mean"] is not None}
    if not vals or (len(vals) > 1 and len(set(vals.values())) == 1):  # nothing to compare, or all equal
        return None
    pick = min if ALL_METRICS[metric][3] else max
    return pick(vals, key=vals.get)


def build_table1(cfg, cells, entries) -> tuple[str, dict[str, Any]]:
    """Table 1: every method per scenario and metric, the best baseline and Welch's p against it."""
    labels = cfg["method_labels"]
    methods = list(dict.fromkeys(e["method"] for e in entries))
    header = ["Scenario", "Metric", *[labels[m] for m in methods], "best baseline (success, then CR)",
              "p (GAPL vs best)"]
    rows, data = [], {}
    for scenario in dict.fromkeys(e["scenario"] for e in entries):
        es = {e["method"]: e for e in entries if e["scenario"] == scenario}
        stats = {m: entry_stats(cells, e, ALL_METRICS) for m, e in es.items()}
        best = best_baseline(stats, [m for m in methods if m != "gapl"], success_key="success")
        tests = {}
        for metric, (label, _fld, _scale, _low) in ALL_METRICS.items():
            tests[metric] = welch(stats["gapl"][metric]["values"], stats[best][metric]["values"]) if best else \
                {"p": None, "reason": "no baseline"}
            top = best_in_row(stats, metric)
            rows.append([scenario if metric == "cr" else "", label,
                         *[cell_text(stats[m][metric], metric, m == top) for m in methods],
                         labels[best] if best and metric == "cr" else "", fmt_p(tests[metric]["p"])])
        data[scenario] = {"methods": stats, "best_baseline": best, "welch": tests}
    return markdown_table(header, rows, ["l", "l", *["r"] * (len(methods) + 2)]), data


def build_table2(cfg, cells, entries):
    """Table 2: the presets (ablations) per scenario and metric."""
    presets = list(dict.fromkeys(e["preset"] for e in entries))
    header = ["Scenario", "Metric", *[PRESET_LABELS[p] for p in presets]]
    rows, data = [], {}
    for scenario in dict.fromkeys(e["scenario"] for e in entries):
        stats = {e["preset"]: entry_stats(cells, e) for e in entries if e["scenario"] == scenario}
        for metric, (label, *_r) in METRICS.items():
            top = best_in_row(stats, metric)
            rows.append([scenario if metric == "cr" else "", label,
                         *[cell_text(stats[p][metric], metric, p == top) for p in presets]])
        data[scenario] = stats
    return markdown_table(header, rows, ["l", "l", *["r"] * len(presets)]), data


def build_table3(cfg, cells, entries):
    """Table 3: GAPL per warm-up size, beside the paper's ADE/FDE/Reward."""
    header = ["Warm-up samples", "paper's size", "what", *[METRICS[m][0] for m in METRICS],
              "paper ADE", "paper FDE", "paper Reward"]
    rows, data = [], {}
    for e in entries:
        stats = entry_stats(cells, e)
        what = "no grounder (preset wo_sim)" if e["size"] == 0 else "gapl"
        paper = PAPER["table3"].get(e["paper_size"], {})
        ref = [f"{paper[m][0]:.2f} ± {paper[m][1]:.2f}" if m in paper else "—" for m in ("ade", "fde", "reward")]
        rows.append([e["size"], e["paper_size"], what, *[cell_text(stats[m], m) for m in METRICS],
                     *ref])
        data[str(e["size"])] = {"paper_size": e["paper_size"], "what": what, **stats}
    return markdown_table(header, rows), data


def build_fig3(cfg, cells, entries):
    """Fig. 3: GAPL per scenario and rollout length L."""
    header = ["Scenario", "L", *[METRICS[m][0] for m in METRICS]]
    rows, data = [], {}
    for e in entries:
        stats = entry_stats(cells, e)
        rows.append([e["scenario"], e["length"], *[cell_text(stats[m], m) for m in METRICS]])
        data.setdefault(e["scenario"], {})[str(e["length"])] = stats
    return markdown_table(header, rows), data


def final_training_returns(cells, entry) -> dict[str, Any]:
    """Per seed: the env and shaped episode returns of the last training batch that ended episodes."""
    env, shaped = [], []
    for k in entry["trains"]:
        res = cells[k].result()
        rows = [h for h in (res or {}).get("history", []) if h.get("episode_return_env") is not None]
        if rows:
            env.append(rows[-1]["episode_return_env"])
            shaped.append(rows[-1]["episode_return_shaped"])
    return {"train_env_return": aggregate(env), "train_shaped_return": aggregate(shaped)}


def build_appf(cfg, cells, entries):
    """Appendix F: GAPL per weight scheme, with the last training batch's env and shaped returns."""
    header = ["Scenario", "scheme (w_llm, w_gro, w_env)", *[METRICS[m][0] for m in METRICS],
              "last training batch: env return", "shaped return"]
    rows, data = [], {}
    for e in entries:
        stats = {**entry_stats(cells, e), **final_training_returns(cells, e)}
        w = ", ".join(f"{x:g}" for x in e["weights"])
        rows.append([e["scenario"], f"{e['config']} ({w})",
                     *[cell_text(stats[m], m) for m in METRICS],
                     fmt_mean_std(stats["train_env_return"]), fmt_mean_std(stats["train_shaped_return"])])
        data.setdefault(e["scenario"], {})[e["config"]] = {"weights": e["weights"], **stats}
    return markdown_table(header, rows), data


def build_table4(cfg, cells, entries):
    """Table 4: decision time and LLM prompts/calls per step, beside the paper's numbers."""
    labels = cfg["method_labels"]
    header = ["Scenario", "Method", "decision time [ms/step]", "LLM prompts/step", "litellm calls/step (cache misses)",
              "training: litellm calls/step", "paper time [ms]", "paper calls/step", METRICS["cr"][0],
              METRICS["success"][0]]
    rows, data = [], {}
    for e in entries:
        stats = {f: aggregate(per_seed_values(cells, e, f))
                 for f in ("decision_ms", "llm_prompts_per_step", "llm_calls_per_step", "crashed", "success")}
        trains = [cells[k].result() for k in e["trains"] if cells[k].done]
        train_calls = aggregate(r["llm_calls_per_step_train"] for r in trains)
        hits = aggregate(r["llm_cache_hit_rate_train"] for r in trains)
        train_text = "—" if not e["trains"] else fmt_mean_std(train_calls) + (
            f" (cache hits {100 * hits['mean']:.0f} %)" if hits["mean"] is not None else "")
        paper = PAPER["table4"].get(e["scenario"], {}).get(e["method"])
        rows.append([e["scenario"], labels[e["method"]], fmt_mean_std(stats["decision_ms"], digits=1),
                     fmt_mean_std(stats["llm_prompts_per_step"]), fmt_mean_std(stats["llm_calls_per_step"]),
                     train_text,
                     f"{paper[0]:g}" if paper else "—", f"{paper[1]:g}" if paper else "—",
                     cell_text(stats["crashed"], "cr"), cell_text(stats["success"], "success")])
        data.setdefault(e["scenario"], {})[e["method"]] = {**stats, "train_llm_calls_per_step": train_calls,
                                                           "train_llm_cache_hit_rate": hits,
                                                           "paper": list(paper) if paper else None}
    return markdown_table(header, rows, ["l", "l", *["r"] * 8]), data


def build_envsens(cfg, cells, entries):
    """The environment-sensitivity table (:func:`gapl.experiments.env_sensitivity.build_table`: one table per
    metric, rows methods, columns grid cells): each entry's per-seed values from its evaluation cells, the
    configuration a trained method was trained with from its training cells' ``env`` section."""
    from gapl.envs.grid import env_section
    from gapl.experiments.env_sensitivity import build_table

    rows = []
    for e in entries:
        per_seed: dict[str, Any] = {}
        for k in e["evals"]:
            res = cells[k].result()
            if res is not None:
                per_seed.update(res["per_seed"])
        trained = [env_section(cells[k].config["env"]) for k in e["trains"]]
        rows.append({"method": e["method"], "cell": e["cell"], "per_seed": per_seed,
                     "train_env": trained[0] if trained else None})
    cell_order = list({json.dumps(e["cell"], sort_keys=True): e["cell"] for e in entries}.values())
    return build_table(rows, cell_order, list(dict.fromkeys(e["method"] for e in entries)))


# table -> builder(cfg, cells, entries) -> (markdown table, data for results.json)
BUILDERS = {"table1": build_table1, "table2": build_table2, "table3": build_table3, "fig3": build_fig3,
            "appf": build_appf, "table4": build_table4, "envsens": build_envsens}
TITLES = {"table1": "Table 1: comparison with baselines", "table2": "Table 2: ablations",
          "table3": "Table 3: warm-up size", "fig3": "Fig. 3: rollout length L", "appf": "Appendix F: weight schemes",
          "table4": "Table 4: computational overhead",
          "envsens": "Environment sensitivity: lanes count x vehicles density (Appendix A's grid)"}


def paper_comparison(table1: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """Generated agree/disagree lines against the paper's Table 1, with a templated "why" to extend."""
    rows, data = [], {}
    for scenario, d in table1.items():
        gapl = d["methods"]["gapl"]["cr"]
        paper_cr = PAPER["table1"].get(scenario, {}).get("gapl", {}).get("cr", (None,))[0]
        ci = confidence_interval({**gapl, "mean": gapl["mean"] * 100 if gapl["mean"] is not None else None,
                                  "std": gapl["std"] * 100 if gapl["std"] is not None else None})
        if paper_cr is None or ci is None:
            level = "n/a (fewer than 2 seeds)" if ci is None else "n/a"
        else:
            level = "agree" if ci[0] <= paper_cr <= ci[1] else "disagree"
        crs = {m: s["cr"]["mean"] for m, s in d["methods"].items() if s["cr"]["mean"] is not None}
        lowest = min(crs.values()) if crs else None
        gapl_lowest = crs.get("gapl") is not None and crs["gapl"] <= lowest
        p = d["welch"]["cr"]["p"]
        sig = "n/a" if p is None else ("agree" if (p < 0.05 and gapl_lowest) else "disagree")
        ours = _percent(gapl)
        ci_txt = "n/a" if ci is None else f"[{ci[0]:.2f}, {ci[1]:.2f}]"
        success = _percent(d["methods"]["gapl"].get("success"))
        best = d.get("best_baseline")
        best_txt = "—" if best is None else (f"{best}: {_percent(d['methods'][best].get('success'))} / "
                                             f"{_percent(d['methods'][best]['cr'])}")
        rows.append([scenario, ours, ci_txt, f"{paper_cr:.2f}" if paper_cr is not None else "—", level,
                     "yes" if gapl_lowest else "no", "agree" if gapl_lowest else "disagree", sig, success, best_txt])
        data[scenario] = {"gapl_cr_percent": ours, "ci95": ci, "paper_cr_percent": paper_cr, "level": level,
                          "gapl_lowest_cr": gapl_lowest, "ranking": "agree" if gapl_lowest else "disagree",
                          "significance": sig, "gapl_success_percent": success, "best_baseline": best}
    table = markdown_table(["Scenario", "GAPL CR [%] (ours)", "95 % CI (t, over seeds)", "paper GAPL CR [%]",
                            "level: paper inside our CI", "GAPL lowest CR here", "ranking (paper: lowest)",
                            "p < 0.05 vs best baseline (paper: yes)", "GAPL success [%] (ours)",
                            "best baseline: success / CR [%]"], rows)
    return table, data


def _percent(stat: dict[str, Any] | None) -> str:
    """A rate's mean over seeds in percent with two decimals; ``n/a`` without one."""
    if not stat or stat.get("mean") is None:
        return "n/a"
    return f"{100 * stat['mean']:.2f}"

