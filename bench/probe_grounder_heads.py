"""Which of the grounder's heads limit its advice, and do more seeds or less noisy targets help: on a truth set.

    python bench/probe_grounder_heads.py --truth artifacts/advice/merge-k8-l10-s1000 \\
        --grounder s0=artifacts/grounder/merge-n10/grounder.pt --grounder s1=artifacts/grounder/merge-n10-s1/grounder.pt \\
        --average

Every source is scored as ``recipes/advice_report.py`` scores it (``gapl.evaluation.advice.score_source``, the tie
rule), with the psi statistics of the first ``--grounder`` (``target_mean`` / ``target_std``, the main job's
reading when that is the main job's grounder):

* **Each grounder** and, with ``--average``, the mean of all their effects (an ensemble that averages the members'
  effects in simulator units, the crash head's probabilities included): argmax-psi agreement overall and per
  behaviour policy, regret as a share of the best constant action's, crash Brier score and ECE, and how often each
  action is chosen.
* **Head swaps**: the first grounder's effects (the average's with ``--average``) with one or more of the four
  effect dimensions replaced by the truth's. Agreement near the K = 1 ceiling once a dimension is the truth's says
  that dimension's errors are what the advice lacks.
* **Disagreements** of the first grounder: the most frequent (truth's best, chosen) pairs and
  ``psi(best) - psi(chosen)`` split into its four terms (reward, -20 crash, -0.3 energy, -0.2 comfort, the
  standardised effects), the truth's against the grounder's, with the crash probabilities of both actions.
* **Sharpened crash probabilities** (a diagnostic on the truth set itself, not a setting to tune there): the first
  grounder's crash probability raised to the power 1.5, 2, 3 and 4 (small probabilities fall, large ones stay),
  which trades false alarms for missed crashes.
* **Crash head per action** (the first grounder): AUC of telling "crashes in most of the truth's rollouts" apart,
  the mean truth and predicted crash probability, and on the actions the truth never saw crash, the mean
  prediction and the share of false alarms (a prediction above 0.2, i.e. a psi penalty of 4 units or more).

Results: ``docs/advice.md``, "What limits the advice: heads, seeds and targets".
"""

from __future__ import annotations

import argparse
import itertools
import os
import warnings
from collections import Counter

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
warnings.filterwarnings("ignore")

import numpy as np  # noqa: E402

from gapl.actions import ACTION_NAMES  # noqa: E402
from gapl.effects.functions import EFFECT_NAMES  # noqa: E402

SHORT = {"LANE_LEFT": "LL", "IDLE": "ID", "LANE_RIGHT": "LR", "FASTER": "FA", "SLOWER": "SL"}


def row(label: str, result: dict) -> str:
    o = result["overall"]
    per = " / ".join(f"{100 * b['agreement']:.1f}" for b in result["by_policy"].values())
    chosen = " ".join(f"{SHORT[name]} {share:.2f}" for name, share in o["chosen_share"].items())
    return (f"| {label} | {100 * o['agreement']:.1f} % | {per} | {o['regret']:.3f} | "
            f"{o['regret'] / o['regret_constant']:.2f} | {o['crash']['brier']:.4f} | {o['crash']['ece']:.3f} | {chosen} |")


def main() -> None:
    from gapl.decision.utility import UTILITY_WEIGHTS
    from gapl.evaluation.advice import grounder_effects, load_truth, psi_values, score_source, simulator_effects
    from gapl.grounder.train import auroc

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--truth", required=True, help="truth set directory (recipes/advice_report.py makes one)")
    p.add_argument("--grounder", action="append", required=True, metavar="LABEL=PATH",
                   help="a grounder.pt to score (repeatable); the first one's statistics standardise psi")
    p.add_argument("--average", action="store_true", help="also score the mean of all the grounders' effects")
    a = p.parse_args()
    pairs = [g.split("=", 1) if "=" in g else (os.path.basename(os.path.dirname(g)), g) for g in a.grounder]

    truth = load_truth(a.truth)
    preds = {}
    for label, path in pairs:
        preds[label], model = grounder_effects(path, truth)
        if len(preds) == 1:
            mean, std = model.target_mean.double().numpy(), model.target_std.double().numpy()
    policies = " / ".join(truth.policies)
    print(f"truth set {a.truth}: {truth.states} states ({policies}); psi statistics of {pairs[0][0]}\n")
    print(f"| source | agreement | per policy ({policies}) | regret | regret / constant action's | crash Brier | "
          "crash ECE | chosen (LL, ID, LR, FA, SL) |\n|---|---:|---:|---:|---:|---:|---:|---|")
    print(row("simulator, K = 1 (the noise ceiling)", score_source(simulator_effects(truth), truth, mean, std)))
    for label, pred in preds.items():
        print(row(label, score_source(pred, truth, mean, std)))
    base_label, base = pairs[0][0], preds[pairs[0][0]]
    if a.average and len(preds) > 1:
        base_label, base = f"mean of {len(preds)}", np.mean(list(preds.values()), 0)
        print(row(base_label, score_source(base, truth, mean, std)))

    effects = truth["effects"].astype(np.float64)
    print(f"\nHead swaps: {base_label} with the truth's values in the named dimensions\n")
    print("| truth's dimensions | agreement | regret / constant action's |\n|---|---:|---:|")
    for r in range(1, 4):
        for dims in itertools.combinations(range(len(EFFECT_NAMES)), r):
            q = base.copy()
            q[..., list(dims)] = effects[..., list(dims)]
            o = score_source(q, truth, mean, std)["overall"]
            print(f"| {', '.join(EFFECT_NAMES[d] for d in dims)} | {100 * o['agreement']:.1f} % | "
                  f"{o['regret'] / o['regret_constant']:.2f} |")

    first = preds[pairs[0][0]]
    pp, tp = psi_values(first, mean, std), psi_values(effects, mean, std)
    s = np.arange(truth.states)
    chosen, best = pp.argmax(1), tp.argmax(1)
    bad = np.nonzero(tp.max(1) - tp[s, chosen] > 1e-6)[0]
    pairs_count = Counter((ACTION_NAMES[best[i]], ACTION_NAMES[chosen[i]]) for i in bad).most_common(6)
    print(f"\nDisagreements of {pairs[0][0]}: {len(bad)} of {truth.states} states; most frequent (truth's best -> "
          f"chosen): {', '.join(f'{b} -> {c} ({n})' for (b, c), n in pairs_count)}\n")
    w_p, w_e, w_c = UTILITY_WEIGHTS
    w = np.array([1 / std[0], -w_p, -w_e / std[2], -w_c / std[3]])  # psi's weight on each raw effect
    d_true = (effects[bad, best[bad]] - effects[bad, chosen[bad]]) * w
    d_pred = (first[bad, best[bad]] - first[bad, chosen[bad]]) * w
    print("| psi(best) - psi(chosen), mean over the disagreements | " + " | ".join(EFFECT_NAMES) + " |\n|---|"
          + "---:|" * len(EFFECT_NAMES))
    print("| truth | " + " | ".join(f"{x:.3f}" for x in d_true.mean(0)) + " |")
    print(f"| {pairs[0][0]} | " + " | ".join(f"{x:.3f}" for x in d_pred.mean(0)) + " |")
    print("| median absolute error | " + " | ".join(f"{x:.3f}" for x in np.median(np.abs(d_pred - d_true), 0)) + " |")
    flips = np.mean(d_pred[:, 1] - d_true[:, 1] < -d_true.sum(1))
    safe = effects[bad, best[bad], 1] == 0
    print(f"\nThe crash term's error alone reverses the truth's order in {100 * flips:.0f} % of the disagreements. "
          f"Crash probability, truth's best / chosen: truth {effects[bad, best[bad], 1].mean():.3f} / "
          f"{effects[bad, chosen[bad], 1].mean():.3f}, {pairs[0][0]} {first[bad, best[bad], 1].mean():.3f} / "
          f"{first[bad, chosen[bad], 1].mean():.3f}; the truth's best never crashes in {100 * safe.mean():.0f} % of "
          f"them, where {pairs[0][0]} gives it {first[bad, best[bad], 1][safe].mean():.3f} on average.")

    print(f"\nCrash head of {pairs[0][0]} per action\n\n| action | AUC (truth > 0.5) | truth mean | predicted mean | "
          "predicted where the truth never crashes | false alarms there (> 0.2) |\n|---|---:|---:|---:|---:|---:|")
    q, pc = effects[..., 1], first[..., 1]
    for act, name in enumerate(ACTION_NAMES):
        never = q[:, act] == 0
        print(f"| {name} | {auroc(pc[:, act], q[:, act] > 0.5):.3f} | {q[:, act].mean():.3f} | {pc[:, act].mean():.3f} | "
              f"{pc[never, act].mean():.3f} ({never.sum()} states) | {100 * np.mean(pc[never, act] > 0.2):.0f} % |")

    print(f"\nSharpened crash probabilities of {pairs[0][0]} (p ** power)\n\n| power | agreement | regret / constant "
          "action's | SLOWER chosen |\n|---|---:|---:|---:|")
    for power in (1, 1.5, 2, 3, 4):
        q = first.copy()
        q[..., 1] = q[..., 1] ** power
        o = score_source(q, truth, mean, std)["overall"]
        print(f"| {power} | {100 * o['agreement']:.1f} % | {o['regret'] / o['regret_constant']:.2f} | "
              f"{100 * o['chosen_share']['SLOWER']:.0f} % |")


if __name__ == "__main__":
    main()
