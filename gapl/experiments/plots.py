"""The PNGs of the paper's tables: training curves, Appendix F's curves, Fig. 3 and the case study."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from gapl.experiments.plan import Cell
from gapl.experiments.results import METRICS, PRESET_LABELS
from gapl.io import atomic_write_bytes


def _pyplot():
    """``matplotlib.pyplot`` on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _savefig(fig, path: Path) -> None:
    """``fig`` as a PNG at ``path`` (written atomically), then closed."""
    plt = _pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _mean_curve(cells, train_keys, key_fn):
    """Mean over seeds of ``key_fn(history row)`` at each frame count present in every seed's history."""
    series = []
    for k in train_keys:
        res = cells[k].result()
        if res is None:
            continue
        pts = {h["frames"]: key_fn(h) for h in res.get("history", []) if key_fn(h) is not None}
        series.append(pts)
    if not series:
        return [], []
    frames = sorted(set.intersection(*[set(s) for s in series]))
    return frames, [float(np.mean([s[f] for s in series])) for f in frames]


def _crash_fraction(h):
    """Crashed episodes / episodes of one training batch (None when it ended none)."""
    return h["crashes"] / h["episodes"] if h.get("episodes") else None


def plot_training_curves(cfg, cells, tables, out: Path) -> list[str]:
    """Per scenario: env episode return and crash fraction vs frames of every preset trained at the defaults."""
    plt = _pyplot()
    written = []
    groups: dict[str, dict[str, list[str]]] = {}
    for t in ("table1", "table2"):
        for e in tables[t]:
            if e["trains"]:
                preset = cells[e["trains"][0]].meta["preset"]
                groups.setdefault(e["scenario"], {}).setdefault(preset, list(e["trains"]))
    for scenario, presets in groups.items():
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        drawn = False
        for preset, keys in presets.items():
            for ax, fn in zip(axes, (lambda h: h.get("episode_return_env"), _crash_fraction)):
                x, y = _mean_curve(cells, keys, fn)
                if x:
                    ax.plot(x, y, "o-", ms=3, label=f"{PRESET_LABELS[preset]} ({len(keys)} seeds)")
                    drawn = True
        if not drawn:
            plt.close(fig)
            continue
        axes[0].set_ylabel("episode env return (training batches)")
        axes[1].set_ylabel("crashed episodes / episodes")
        for ax in axes:
            ax.set_xlabel("frames")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"training curves, {scenario} (mean over seeds)", fontsize=10)
        fig.tight_layout()
        path = out / f"training_curves_{scenario}.png"
        _savefig(fig, path)
        written.append(path.name)
    return written


def plot_appf_curves(cfg, cells, entries, out: Path) -> list[str]:
    """Appendix F: shaped and env episode return vs frames per weight scheme and scenario."""
    plt = _pyplot()
    scenarios = list(dict.fromkeys(e["scenario"] for e in entries))
    if not scenarios:
        return []
    fig, axes = plt.subplots(2, len(scenarios), figsize=(4.6 * len(scenarios), 6.4), squeeze=False)
    colours = {"red": "tab:red", "green": "tab:green", "yellow": "goldenrod", "blue": "tab:blue"}
    drawn = False
    for j, s in enumerate(scenarios):
        for e in (e for e in entries if e["scenario"] == s):
            for i, key in enumerate(("episode_return_shaped", "episode_return_env")):
                x, y = _mean_curve(cells, e["trains"], lambda h, key=key: h.get(key))
                if x:
                    axes[i][j].plot(x, y, "o-", ms=3, color=colours.get(e["config"]),
                                    label=f"{e['config']} {tuple(e['weights'])}")
                    drawn = True
        axes[0][j].set_title(s, fontsize=10)
        axes[0][j].set_ylabel("shaped episode return")
        axes[1][j].set_ylabel("env episode return")
        for i in range(2):
            axes[i][j].set_xlabel("frames")
            axes[i][j].grid(alpha=0.3)
        axes[0][j].legend(fontsize=7)
    if not drawn:
        plt.close(fig)
        return []
    fig.suptitle("Appendix F: training curves under the four weight schemes (mean over seeds)", fontsize=10)
    fig.tight_layout()
    _savefig(fig, out / "appf_training_curves.png")
    return ["appf_training_curves.png"]


def plot_fig3(cfg, data: dict[str, Any], out: Path) -> list[str]:
    """Fig. 3: collision rate and env return vs rollout length L (``data``: Fig. 3's table data)."""
    plt = _pyplot()
    if not data:
        return []
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for scenario, by_len in data.items():
        ls = sorted(int(x) for x in by_len)
        for ax, metric in zip(axes, ("cr", "reward")):
            m = [by_len[str(L)][metric]["mean"] for L in ls]
            if any(v is None for v in m):
                continue
            sd = [by_len[str(L)][metric]["std"] or 0.0 for L in ls]
            scale = METRICS[metric][2]
            ax.errorbar(ls, [v * scale for v in m], yerr=[v * scale for v in sd], marker="o", capsize=3,
                        label=scenario)
    axes[0].set_ylabel("collision rate [%]")
    axes[1].set_ylabel("env return")
    for ax in axes:
        ax.set_xlabel("rollout length L")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Fig. 3: GAPL vs rollout length L (mean ± std over seeds)", fontsize=10)
    fig.tight_layout()
    _savefig(fig, out / "fig3_rollout_length.png")
    return ["fig3_rollout_length.png"]


def _first_episode(cell: Cell) -> dict[str, Any] | None:
    """The first record of an evaluation cell's ``episodes.jsonl`` (None without one)."""
    path = cell.dir / "episodes.jsonl"
    if not path.exists():
        return None
    with path.open() as f:
        line = f.readline()
    return json.loads(line) if line.strip() else None


def plot_case_study(cfg, cells, table1_entries, out: Path) -> list[str]:
    """Fig. 4-like: executed vs target trajectory of one episode (first seed, episode 0) per method,
    with the positions at T = 1, 2, 3 s marked; all methods start from the same state."""
    plt = _pyplot()
    labels = cfg["method_labels"]
    t1_scen = list(dict.fromkeys(e["scenario"] for e in table1_entries))
    scenarios = [s for s in cfg["case_study"]["scenarios"] if s in t1_scen] or t1_scen[:1]
    methods = [m for m in cfg["case_study"]["methods"] if any(e["method"] == m for e in table1_entries)]
    if not scenarios or not methods:
        return []
    fig, axes = plt.subplots(len(scenarios), len(methods), figsize=(3.8 * len(methods), 3.8 * len(scenarios)),
                             squeeze=False)
    drawn = False
    for i, s in enumerate(scenarios):
        for j, m in enumerate(methods):
            ax = axes[i][j]
            entry = next(e for e in table1_entries if e["scenario"] == s and e["method"] == m)
            rec = _first_episode(cells[entry["evals"][0]])
            ax.set_title(f"{s}: {labels[m]}", fontsize=9)
            if rec is None:
                ax.text(0.5, 0.5, "not evaluated yet", ha="center", transform=ax.transAxes)
                continue
            traj, tgt = np.asarray(rec["trajectory"]), np.asarray(rec["target"])
            ax.plot(tgt[:, 0], tgt[:, 1], "-", color="k", lw=1.2, label="target")
            ax.plot(traj[:, 0], traj[:, 1], "-", color="tab:red", lw=1.5, label="executed")
            for t in (1, 2, 3):
                if t < len(traj):
                    ax.plot(*traj[t], "o", color="tab:red", ms=5)
                    ax.plot(*tgt[t], "o", color="k", ms=4, mfc="none")
                    ax.annotate(f"T={t}s", traj[t], fontsize=7, xytext=(3, 3), textcoords="offset points")
            ax.plot(*traj[0], "s", color="tab:blue", ms=6, label="start")
            end = "collision" if rec["crashed"] else "no collision"
            ax.set_xlabel(f"x [m]   (ADE {rec['ade']:.1f} m, FDE {rec['fde']:.1f} m, {rec['steps']} steps, {end})",
                          fontsize=8)
            ax.invert_yaxis()
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
            drawn = True
    if not drawn:
        plt.close(fig)
        return []
    axes[0][0].legend(fontsize=7)
    fig.suptitle("Case study (Fig. 4-like): seed 0, episode 0, identical initial state per scenario", fontsize=10)
    fig.tight_layout()
    _savefig(fig, out / "case_study.png")
    return ["case_study.png"]

