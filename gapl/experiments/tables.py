"""Statistics and markdown writing for the paper's tables (``recipes/paper_tables.py``).

Pure functions on per-seed values: every number in a table is ``mean ± std`` over seeds, where
each seed's value is the mean over that seed's evaluation episodes (the paper: "averaged over
five independent runs"), and ``std`` is the **sample** standard deviation (ddof = 1).

* :func:`aggregate`: mean, std, n of per-seed values (std ``None`` for fewer than 2 values);
* :func:`welch`: Welch's unequal-variance t-test (``scipy.stats.ttest_ind(equal_var=False)``),
  two-sided; ``n/a`` (p ``None``, with the reason) when a side has fewer than 2 values or both
  stds are 0;
* :func:`best_baseline`: the baseline with the highest success rate, ties broken by the lowest
  collision rate, then the highest return (the paper tests GAPL against "the best baseline");
* :func:`confidence_interval`: the t interval used to say whether a paper number agrees with ours;
  :func:`wilson_interval`: Wilson's score interval of a rate from counts;
* :func:`fmt_mean_std`, :func:`fmt_p`, :func:`markdown_table`: text.

:data:`PAPER` quotes the GAPL paper's numbers (``../shared/reference/gapl-paper.tex``) so the
report can put them beside ours; nothing here is a result of ours.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

Stat = dict[str, Any]
"""``{"mean": float | None, "std": float | None, "n": int, "values": list[float]}``."""


def aggregate(values: Iterable[float | None]) -> Stat:
    """Mean and sample std (ddof = 1) of the finite, non-None ``values``.

    ``std`` is ``None`` for one value (undefined, not 0) and ``mean`` is ``None`` for none.
    """
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    if not v:
        return {"mean": None, "std": None, "n": 0, "values": []}
    arr = np.asarray(v, dtype=np.float64)
    return {"mean": float(arr.mean()), "std": float(arr.std(ddof=1)) if arr.size > 1 else None, "n": int(arr.size),
            "values": v}


def welch(a: Sequence[float], b: Sequence[float]) -> dict[str, Any]:
    """Two-sided Welch's t-test of ``a`` against ``b``.

    Returns ``{"p", "t", "df", "reason"}``; ``p``/``t``/``df`` are ``None`` and ``reason`` says
    why when the test is not defined: fewer than 2 values on a side, or both samples constant.
    """
    from scipy import stats

    a = [float(x) for x in a if x is not None and math.isfinite(float(x))]
    b = [float(x) for x in b if x is not None and math.isfinite(float(x))]
    if len(a) < 2 or len(b) < 2:
        return {"p": None, "t": None, "df": None, "reason": f"n < 2 (n = {len(a)} vs {len(b)})"}
    va, vb = np.var(a, ddof=1), np.var(b, ddof=1)
    if va == 0.0 and vb == 0.0:
        return {"p": None, "t": None, "df": None, "reason": "std 0 on both sides"}
    res = stats.ttest_ind(a, b, equal_var=False)
    se2 = va / len(a) + vb / len(b)
    df = se2**2 / ((va / len(a)) ** 2 / (len(a) - 1) + (vb / len(b)) ** 2 / (len(b) - 1))
    return {"p": float(res.pvalue), "t": float(res.statistic), "df": float(df), "reason": None}


def best_baseline(stats: Mapping[str, Mapping[str, Stat]], candidates: Iterable[str], *,
                  rate_key: str = "cr", return_key: str = "reward", success_key: str | None = "success") -> str | None:
    """The candidate with the highest mean ``success_key``; equal success: the lowest mean ``rate_key``;
    then the highest mean ``return_key``.

    ``stats[name][metric]`` is an :func:`aggregate`; candidates without a rate are skipped, and a
    missing success or return counts as worst (results without a success field: all missing,
    so the collision rate decides). Ties that remain keep the order of ``candidates``.
    """
    best, best_key = None, None
    for name in candidates:
        s = stats.get(name)
        if not s or s.get(rate_key, {}).get("mean") is None:
            continue
        ret = s.get(return_key, {}).get("mean")
        succ = s.get(success_key, {}).get("mean") if success_key else None
        key = (-(succ if succ is not None else -math.inf), s[rate_key]["mean"], -(ret if ret is not None else -math.inf))
        if best_key is None or key < best_key:
            best, best_key = name, key
    return best


def confidence_interval(stat: Stat, level: float = 0.95) -> tuple[float, float] | None:
    """Student-t interval ``mean ± t_{(1+level)/2, n-1} std / sqrt(n)``; ``None`` for n < 2."""
    from scipy import stats

    if stat["n"] < 2 or stat["std"] is None:
        return None
    half = float(stats.t.ppf(0.5 + level / 2, stat["n"] - 1)) * stat["std"] / math.sqrt(stat["n"])
    return stat["mean"] - half, stat["mean"] + half


def wilson_interval(successes: int, n: int, level: float = 0.95) -> tuple[float, float] | None:
    """Wilson's score interval of a rate ``successes / n`` (stays inside [0, 1] and is not empty at 0 or
    ``n``, unlike the t interval of 0/1 values); ``None`` for ``n = 0``."""
    from scipy import stats

    if n <= 0:
        return None
    if not 0 <= successes <= n:
        raise ValueError(f"successes={successes} must lie in [0, n={n}]")
    z = float(stats.norm.ppf(0.5 + level / 2))
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


# ------------------------------------------------------------------------------------------- text


def fmt_mean_std(stat: Stat | None, digits: int = 2, scale: float = 1.0) -> str:
    """``"m ± s"`` with ``digits`` decimals (values times ``scale``); ``"m (n=1)"``; ``"n/a"``."""
    if not stat or stat.get("mean") is None:
        return "n/a"
    m = stat["mean"] * scale
    if stat.get("std") is None:
        return f"{m:.{digits}f} (n={stat['n']})"
    return f"{m:.{digits}f} ± {stat['std'] * scale:.{digits}f}"


def fmt_p(p: float | None) -> str:
    """A p-value the way the paper prints it (``1.13e-3``); ``n/a`` when undefined."""
    if p is None or not math.isfinite(p):
        return "n/a"
    if p >= 0.01:
        return f"{p:.3f}"
    mant, exp = f"{p:.2e}".split("e")
    return f"{mant}e{int(exp)}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]], align: Sequence[str] | None = None) -> str:
    """A GitHub markdown table; ``align`` per column: ``"l"``, ``"r"`` or ``"c"`` (default: first l, rest r)."""
    n = len(header)
    for i, row in enumerate(rows):
        if len(row) != n:
            raise ValueError(f"row {i} has {len(row)} cells, the header has {n}")
    align = list(align) if align is not None else ["l"] + ["r"] * (n - 1)
    rule = {"l": ":---", "r": "---:", "c": ":---:"}
    lines = ["| " + " | ".join(str(h) for h in header) + " |",
             "|" + "|".join(rule[a] for a in align) + "|"]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


# ------------------------------------------------------------------------------ the paper's numbers

# Table 1 (mean ± std over five runs; CR in %), only the methods with a counterpart here
# (docs/baselines.md); Reward is the paper's shaped reward, ours is the env return.
_T1 = {
    "highway": {"saycan": {"cr": (9.36, 1.24), "ade": (10.52, 2.31), "fde": (15.23, 3.02), "reward": (6.28, 1.81)},
                "reflexion": {"cr": (8.89, 1.11), "ade": (9.63, 2.07), "fde": (13.45, 2.73), "reward": (6.93, 2.07)},
                "rollout": {"cr": (3.94, 0.29), "ade": (8.57, 1.93), "fde": (11.52, 2.85), "reward": (11.57, 2.09)},
                "world_model": {"cr": (3.11, 0.32), "ade": (7.04, 1.51), "fde": (9.61, 2.33), "reward": (13.61, 2.32)},
                "gapl": {"cr": (2.18, 0.11), "ade": (6.04, 0.89), "fde": (6.45, 1.04), "reward": (16.78, 1.61)}},
    "merge": {"saycan": {"cr": (9.52, 1.21), "ade": (9.18, 1.82), "fde": (13.52, 2.66), "reward": (3.34, 0.96)},
              "reflexion": {"cr": (9.13, 1.17), "ade": (8.79, 1.50), "fde": (12.97, 2.15), "reward": (3.79, 1.18)},
              "rollout": {"cr": (4.57, 0.59), "ade": (8.08, 1.45), "fde": (11.55, 2.28), "reward": (5.59, 0.81)},
              "world_model": {"cr": (3.58, 0.52), "ade": (7.22, 1.13), "fde": (9.35, 1.82), "reward": (6.68, 0.72)},
              "gapl": {"cr": (2.72, 0.38), "ade": (6.65, 1.01), "fde": (7.86, 1.10), "reward": (7.55, 0.68)}},
    "roundabout": {"saycan": {"cr": (10.59, 1.18), "ade": (11.27, 2.61), "fde": (15.99, 3.42), "reward": (2.78, 1.28)},
                   "reflexion": {"cr": (10.27, 1.17), "ade": (10.64, 2.23), "fde": (14.71, 3.07),
                                 "reward": (3.14, 1.22)},
                   "rollout": {"cr": (6.32, 0.62), "ade": (9.34, 2.17), "fde": (12.26, 2.92), "reward": (5.02, 0.64)},
                   "world_model": {"cr": (5.38, 0.52), "ade": (7.95, 1.88), "fde": (10.19, 2.34),
                                   "reward": (6.27, 0.45)},
                   "gapl": {"cr": (4.74, 0.41), "ade": (7.22, 1.04), "fde": (9.13, 1.06), "reward": (6.84, 0.41)}},
    "intersection": {"saycan": {"cr": (11.76, 1.62), "ade": (16.83, 4.25), "fde": (20.13, 4.71),
                                "reward": (2.03, 0.91)},
                     "reflexion": {"cr": (11.25, 1.57), "ade": (14.72, 3.65), "fde": (18.37, 3.85),
                                   "reward": (2.46, 0.76)},
                     "rollout": {"cr": (7.03, 0.89), "ade": (13.01, 2.62), "fde": (16.09, 3.44),
                                 "reward": (4.03, 0.62)},
                     "world_model": {"cr": (5.79, 0.88), "ade": (10.65, 2.23), "fde": (13.53, 3.07),
                                     "reward": (5.17, 0.52)},
                     "gapl": {"cr": (5.18, 0.72), "ade": (9.52, 0.98), "fde": (11.23, 1.01), "reward": (6.33, 0.46)}},
}

PAPER: dict[str, Any] = {
    "source": "../shared/reference/gapl-paper.tex",
    "table1": _T1,
    "table1_pvalue_against": "world_model",  # the paper's best baseline, LLMCWM
    # Table 2 (ADE, FDE, Reward; the paper gives no CR here)
    "table2": {
        "highway": {"wo_llm": {"ade": (7.63, 2.11), "fde": (8.14, 2.30), "reward": (13.99, 1.73)},
                    "wo_sim": {"ade": (9.10, 2.58), "fde": (9.98, 2.79), "reward": (10.84, 1.99)},
                    "wo_distiller": {"ade": (6.42, 1.93), "fde": (6.81, 2.15), "reward": (15.80, 1.69)}},
        "merge": {"wo_llm": {"ade": (8.24, 1.51), "fde": (10.33, 2.37), "reward": (5.61, 0.72)},
                  "wo_sim": {"ade": (9.23, 1.70), "fde": (12.08, 2.59), "reward": (4.56, 0.78)},
                  "wo_distiller": {"ade": (7.22, 1.29), "fde": (9.01, 2.21), "reward": (6.22, 0.70)}},
        "roundabout": {"wo_llm": {"ade": (9.12, 0.24), "fde": (11.50, 1.27), "reward": (5.04, 0.18)},
                       "wo_sim": {"ade": (10.04, 0.39), "fde": (13.52, 1.31), "reward": (4.29, 0.21)},
                       "wo_distiller": {"ade": (8.50, 0.12), "fde": (10.15, 1.19), "reward": (6.11, 0.17)}},
        "intersection": {"wo_llm": {"ade": (11.41, 1.36), "fde": (13.56, 2.39), "reward": (4.93, 0.31)},
                         "wo_sim": {"ade": (13.26, 1.49), "fde": (14.88, 2.50), "reward": (3.14, 0.36)},
                         "wo_distiller": {"ade": (10.14, 1.30), "fde": (12.82, 2.15), "reward": (6.21, 0.29)}},
    },
    # Table 3 (intersection; warm-up samples -> ADE, FDE, Reward)
    "table3": {0: {"ade": (13.88, 1.47), "fde": (14.85, 2.31), "reward": (3.11, 0.41)},
               8000: {"ade": (12.41, 1.39), "fde": (14.31, 2.22), "reward": (4.03, 0.36)},
               12000: {"ade": (11.01, 1.33), "fde": (13.92, 2.14), "reward": (4.54, 0.31)},
               18000: {"ade": (10.85, 1.27), "fde": (13.45, 2.10), "reward": (5.67, 0.29)},
               24000: {"ade": (9.52, 0.98), "fde": (11.23, 1.01), "reward": (6.33, 0.46)}},
    # Table 4 / Appendix E: time per decision step [ms] and LLM API calls per step, GPT-4.1-nano,
    # NVIDIA A10 GPU; Cartographer has no counterpart here.
    "table4_machine": "NVIDIA A10 GPU, GPT-4.1-nano (paper, Appendix E)",
    "table4": {"roundabout": {"saycan": (756, 6.2), "reflexion": (1124, 9.4), "rollout": (612, 5.1),
                              "world_model": (823, 6.9), "gapl": (125, 1.0)},
               "intersection": {"saycan": (893, 7.4), "reflexion": (1387, 11.6), "rollout": (743, 6.2),
                                "world_model": (967, 8.1), "gapl": (138, 1.0)}},
    # Appendix F: (w_llm, w_gro, w_env) as the paper reports them. This is the paper's data, so it is written
    # out here, not derived from the code; the code's default shaped-reward weights
    # (gapl.decision.utility.SHAPED_REWARD_WEIGHTS) are the best entry, "blue" (tests/experiments/test_tables.py checks it).
    "appf": {"red": (0.3, 0.1, 0.6), "green": (0.5, 0.2, 0.3), "yellow": (0.2, 0.6, 0.2), "blue": (0.3, 0.6, 0.1)},
    "appf_best": "blue",
}
