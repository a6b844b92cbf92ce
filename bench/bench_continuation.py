"""What each rollout continuation pays for each action, measured on the same states in one run.

    python bench/bench_continuation.py --scenario highway --states 40
    python bench/bench_continuation.py --scenario intersection --states 30 --rollouts 4

States: every third decision step of episodes reset with seeds 5000, 5001, ... (no warm-up, truth set
or evaluation uses them), driven by IDM/MOBIL with 20 % random actions in even episodes and by
uniform random actions in odd ones. For each state and each continuation
(:data:`gapl.effects.rollouts.CONTINUATIONS`: ``repeat`` the action for all L steps, the paper; take
it once and let ``idm_mobil`` drive on; or take it once and brake, ``slower``), K perturbed rollouts of
each of the 5 actions (:func:`gapl.effects.rollouts.simulate_effects`, the same seed per state for every
reading).

Printed per continuation and action: the mean crash probability, the mean discounted reward, the
mean of ``psi(a) - mean_b psi(b)`` over the states (what the shaped reward with
``decision.utility_baseline=actions`` pays for the action under perfect advice; psi standardised with
the statistics of that continuation's own effects) and the share of states where the action is psi-best.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
warnings.filterwarnings("ignore")


def main() -> None:
    import numpy as np
    import torch

    from gapl.actions import ACTION_NAMES
    from gapl.decision.utility import psi
    from gapl.effects.rollouts import CONTINUATIONS, RolloutConfig, simulate_effects
    from gapl.envs import SCENARIOS, make_gym_env
    from gapl.evaluation.planners import IDMMobilPlanner

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="highway", choices=list(SCENARIOS))
    ap.add_argument("--states", type=int, default=40)
    ap.add_argument("--rollouts", type=int, default=4, help="K per (state, action)")
    ap.add_argument("--horizon", type=int, default=10, help="L")
    args = ap.parse_args()

    env = make_gym_env(args.scenario, vehicles_count=10)
    driver, rng = IDMMobilPlanner(), np.random.default_rng(0)
    effects = {c: [] for c in CONTINUATIONS}
    t0, episode, states = time.time(), 0, 0
    while states < args.states:
        obs, _ = env.reset(seed=5000 + episode)
        episode += 1
        for step in range(40):
            if step % 3 == 0:
                for c in CONTINUATIONS:
                    cfg = RolloutConfig(horizon=args.horizon, num_rollouts=args.rollouts, continuation=c)
                    effects[c].append(simulate_effects(env, None, cfg, seed=states)[0])
                states += 1
            driven = episode % 2 == 0 and rng.random() > 0.2
            action = driver.act(env, obs, {}) if driven else int(rng.integers(len(ACTION_NAMES)))
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated or states >= args.states:
                break
    print(f"{args.scenario}: {states} states from {episode} episodes, K = {args.rollouts}, L = {args.horizon}, "
          f"{time.time() - t0:.0f} s")
    print(f"{'continuation':<12} {'':<22}" + "".join(f"{a:>11}" for a in ACTION_NAMES))
    for c, rows in effects.items():
        e = torch.tensor(np.array(rows), dtype=torch.float32)  # [S, 5, 4]
        flat = e.reshape(-1, 4)
        p = psi(e, flat.mean(0), flat.std(0).clamp_min(1e-6))
        lines = {
            "crash probability": e[..., 1].mean(0),
            "reward (discounted)": e[..., 0].mean(0),
            "psi(a) - mean psi": (p - p.mean(-1, keepdim=True)).mean(0),
            "psi-best share": torch.bincount(p.argmax(-1), minlength=len(ACTION_NAMES)) / len(p),
        }
        for name, values in lines.items():
            print(f"{c:<12} {name:<22}" + "".join(f"{float(v):>11.2f}" for v in values))


if __name__ == "__main__":
    main()
