"""Do the simulator's effects separate the actions? psi-best action per state with K rollouts per action.

    python bench/bench_action_separation.py [--scenario highway] [--samples 600] [--rollouts 6]
        [--reference artifacts/paper/warmup/highway-n10-L10-w2400]
        [--grounder artifacts/paper/grounder/highway-n10-L10-w2400-e300p20/grounder.pt ...]

Question (docs/paper_tables.md): the small-budget GAPL policies pick one action everywhere, the
action the grounder's psi ranks first in every warm-up state. Is that the grounder smoothing over
noisy K = 1 targets, or is that action psi-best in (almost) every state anyway?

A warm-up set is generated with K = ``--rollouts`` stochastic rollouts per (state, action)
(``gapl.effects.warmup``, random policy, seed 0, L = 10, both cores) into a temporary directory. psi uses
the normalisation statistics of ``--reference`` (the K = 1 warm-up set the grounder was trained
on). Its episodes are seeded like the reference's, so the first states coincide; states are
matched on (episode, step) and on the observation. Printed per action: the share of states where
it is psi-best with K rollouts, with the reference's K = 1 targets at the same states, and by the
grounder; then how often K = 1 and the grounder agree with the K-rollout argmax, and the psi
margin between the best and the second-best action.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings

warnings.filterwarnings("ignore")


def main() -> None:
    import numpy as np
    import torch

    from gapl.actions import ACTION_NAMES
    from gapl.decision.utility import psi
    from gapl.effects.warmup import WarmupConfig, generate_warmup, load_warmup
    from gapl.grounder.train import load_grounder, predict

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="highway")
    ap.add_argument("--samples", type=int, default=600)
    ap.add_argument("--rollouts", type=int, default=6)
    ap.add_argument("--vehicles", type=int, default=10)
    ap.add_argument("--reference", default=None, help="K = 1 warm-up set (default: the small budget's)")
    ap.add_argument("--grounder", nargs="+", default=None,
                    help="grounder.pt files trained on --reference (default: the small budget's)")
    ap.add_argument("--data", default=None, help="keep the K-rollout warm-up set here (reused when it exists)")
    args = ap.parse_args()
    ref_dir = args.reference or f"artifacts/paper/warmup/{args.scenario}-n{args.vehicles}-L10-w2400"
    g_paths = args.grounder or [f"artifacts/paper/grounder/{args.scenario}-n{args.vehicles}-L10-w2400-e300p20/grounder.pt"]
    ref, _ = load_warmup(ref_dir)
    flat = torch.as_tensor(ref["effects"].numpy()).reshape(-1, 4)
    mean, std = flat.mean(0), flat.std(0).clamp_min(1e-6)

    with tempfile.TemporaryDirectory() as tmp:
        d = args.data or tmp
        cfg = WarmupConfig(scenario=args.scenario, samples=args.samples, horizon=10, num_rollouts=args.rollouts,
                           vehicles_count=args.vehicles, workers=2, seed=0, out=d)
        t0 = time.time()
        generate_warmup(cfg, progress=False)  # resumes (a no-op when --data holds the finished set)
        wall = time.time() - t0
        data, _ = load_warmup(d)
        data = data.clone()
    eff_k = torch.as_tensor(data["effects"].numpy())
    u_k = psi(eff_k, mean, std)  # [S, 5]
    best_k = u_k.argmax(-1)
    top2 = u_k.topk(2, dim=-1).values
    margin = (top2[:, 0] - top2[:, 1]).numpy()

    # the same states in the reference (K = 1): matched on (episode, step), checked on the observation
    index = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(ref["episode"].tolist(), ref["step"].tolist()))}
    pairs = []
    for i, (e, s) in enumerate(zip(data["episode"].tolist(), data["step"].tolist())):
        j = index.get((int(e), int(s)))
        if j is not None and torch.allclose(ref["observation"][j], data["observation"][i], atol=1e-5):
            pairs.append((i, j))
    ii = torch.tensor([p[0] for p in pairs], dtype=torch.long)
    jj = torch.tensor([p[1] for p in pairs], dtype=torch.long)
    best_1 = psi(torch.as_tensor(ref["effects"].numpy())[jj], mean, std).argmax(-1)
    best_g = []
    for g_path in g_paths:
        model, _ = load_grounder(g_path, scenario=args.scenario, n_vehicles=args.vehicles)
        with torch.no_grad():
            best_g.append(psi(predict(model, torch.as_tensor(data["observation"].numpy())), mean, std).argmax(-1))

    n = len(best_k)
    print(f"{args.scenario}: {n} states, K = {args.rollouts} rollouts per action, L = 10 "
          f"(generated in {wall:.0f} s on 2 workers); {len(pairs)} states matched in {ref_dir} (K = 1)")
    print()
    print("grounders: " + "; ".join(f"g{i + 1} = {p}" for i, p in enumerate(g_paths)))
    print()
    print(f"| action | psi-best, K = {args.rollouts} | psi-best, K = 1 (same states) | "
          + " | ".join(f"psi-best by g{i + 1}" for i in range(len(g_paths))) + " | mean crash prob., K rollouts |")
    print("|:---|---:|---:|" + "---:|" * len(g_paths) + "---:|")
    for a, name in enumerate(ACTION_NAMES):
        share_k = float((best_k == a).float().mean())
        share_1 = float((best_1 == a).float().mean()) if len(pairs) else float("nan")
        share_g = " | ".join(f"{100 * float((b == a).float().mean()):.1f} %" for b in best_g)
        crash = float(eff_k[:, a, 1].mean())
        print(f"| {name} | {100 * share_k:.1f} % | {100 * share_1:.1f} % | {share_g} | {crash:.3f} |")
    print()
    if len(pairs):
        agree_1 = float((best_1 == best_k[ii]).float().mean())
        print(f"K = 1 argmax = K = {args.rollouts} argmax on {100 * agree_1:.1f} % of the matched states")
    for i, b in enumerate(best_g):
        print(f"g{i + 1} argmax = K = {args.rollouts} argmax on {100 * float((b == best_k).float().mean()):.1f} % "
              "of the states")
    print(f"psi margin best - second best (K = {args.rollouts}): median {np.median(margin):.2f}, "
          f"10th percentile {np.percentile(margin, 10):.2f}, 90th {np.percentile(margin, 90):.2f}")


if __name__ == "__main__":
    main()
