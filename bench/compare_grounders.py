"""Two groups of grounders on one truth set: agreement and regret with 95 % bootstrap intervals, and their paired
difference.

    python bench/compare_grounders.py --truth artifacts/advice/highway-k8-l10-s1000 \
        --a 'artifacts/grounder/highway-n10-s[0-4]/grounder.pt' --b 'artifacts/grounder/highway-n10-m-s[0-4]/grounder.pt'

Each group is a glob of ``grounder.pt`` files, typically the training seeds of one setting. Per truth state a
group's agreement is the share of its grounders whose psi-best action is psi-best in the truth (the tie rule of
``gapl.evaluation.advice.decision_metrics``), and its regret the mean of ``psi_truth(best) - psi_truth(chosen)``.
psi uses the statistics of the first grounder of ``--a`` (as ``bench/probe_grounder_heads.py``). The bootstrap
resamples the truth states (``--resamples``, seeded), the same resample for both groups, so the interval of the
difference is paired; the regret is a share of the best constant action's regret, recomputed on every resample.
One grounder on 300 states already has a wide regret interval: its few worst choices (a certain crash rated safe,
about 20 psi units each) carry most of it (``docs/advice.md``, "The mirror, and what the grounder cannot see").
``--b`` may name a second truth set (``--truth-b``) with the same states and other observations (e.g. made with the
env knob ``see_behind``).
"""

from __future__ import annotations

import argparse
import glob
import os
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
warnings.filterwarnings("ignore")

import numpy as np  # noqa: E402


def per_state(truth, paths: list[str], mean: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(agreement [S], regret [S])`` of a group of grounders on ``truth``: the means over the group."""
    import torch

    from gapl.evaluation.advice import TIE_ATOL, check_grounder, psi_values
    from gapl.grounder.train import predict

    true_psi = psi_values(truth["effects"].astype(np.float64), mean, std)
    top = true_psi.max(1)
    obs = torch.as_tensor(truth["observation"], dtype=torch.float32)
    agree, regret = [], []
    for path in paths:
        model, _ = check_grounder(path, truth.scenario, int(truth.config["vehicles_count"]))
        chosen = psi_values(predict(model, obs).numpy().astype(np.float64), mean, std).argmax(1)
        r = top - true_psi[np.arange(len(top)), chosen]
        agree.append(r <= TIE_ATOL)
        regret.append(r)
    return np.mean(agree, 0), np.mean(regret, 0)


def interval(x: np.ndarray) -> str:
    lo, hi = np.percentile(x, [2.5, 97.5])
    return f"[{lo:.3f}, {hi:.3f}]"


def main() -> None:
    from gapl.evaluation.advice import check_grounder, load_truth, psi_values

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--truth", required=True, help="truth set directory (recipes/advice_report.py makes one)")
    p.add_argument("--truth-b", default=None, help="truth set of --b (default: --truth); the same states")
    p.add_argument("--a", required=True, help="glob of group A's grounder.pt files")
    p.add_argument("--b", required=True, help="glob of group B's grounder.pt files")
    p.add_argument("--resamples", type=int, default=4000, help="bootstrap resamples of the truth states")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    a = p.parse_args()
    groups = {"A": sorted(glob.glob(a.a)), "B": sorted(glob.glob(a.b))}
    for name, paths in groups.items():
        if not paths:
            raise SystemExit(f"error: --{name.lower()}={getattr(a, name.lower())!r} matches no file")
    truth_a = load_truth(a.truth)
    truth_b = load_truth(a.truth_b) if a.truth_b else truth_a
    if not np.array_equal(truth_a["effects"], truth_b["effects"]):
        raise SystemExit("error: --truth-b has other truth effects than --truth: not the same states")
    ref, _ = check_grounder(groups["A"][0], truth_a.scenario, int(truth_a.config["vehicles_count"]))
    mean, std = ref.target_mean.numpy().astype(np.float64), ref.target_std.numpy().astype(np.float64)
    true_psi = psi_values(truth_a["effects"].astype(np.float64), mean, std)
    constant = true_psi.max(1)[:, None] - true_psi  # [S, 5]: the regret of always choosing each action
    ag_a, rg_a = per_state(truth_a, groups["A"], mean, std)
    ag_b, rg_b = per_state(truth_b, groups["B"], mean, std)
    n = len(ag_a)
    idx = np.random.default_rng(a.seed).integers(0, n, (a.resamples, n))
    const = constant[idx].mean(1).min(-1)
    print(f"truth set {a.truth}: {n} states; A: {len(groups['A'])} grounders ({a.a}); B: {len(groups['B'])} "
          f"grounders ({a.b}); {a.resamples} bootstrap resamples\n")
    print("| metric | A | B | B - A |\n|---|---|---|---|")
    for label, xa, xb, scale in (("agreement", ag_a, ag_b, None), ("regret / constant action's", rg_a, rg_b, const)):
        ra, rb = xa[idx].mean(1), xb[idx].mean(1)
        point = (xa.mean(), xb.mean())
        if scale is not None:
            ra, rb = ra / scale, rb / scale
            point = tuple(v / constant.mean(0).min() for v in point)
        print(f"| {label} | {point[0]:.3f} {interval(ra)} | {point[1]:.3f} {interval(rb)} | "
              f"{point[1] - point[0]:+.3f} {interval(rb - ra)} |")


if __name__ == "__main__":
    main()
