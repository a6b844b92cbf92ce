"""What decides the greedy grounder's closed loop: its advice at an episode's first decision, against the simulator.

    pip install -e '.[probe]'   # scikit-learn, for --fit-states
    python bench/probe_first_decision.py --scenario roundabout --grounder main=artifacts/grounder/roundabout-n10/grounder.pt \\
        --episodes 16 --steps 3 --truth-rollouts 4
    python bench/probe_first_decision.py --scenario roundabout --grounder main=artifacts/grounder/roundabout-n10/grounder.pt \\
        --episodes 0 --fit-states 1000 --fit-rollouts 4 --learning-curve

Two measurements, both on tuning episodes (not the held-out evaluation seeds from 10,000 on):

* **Closed loop** (``--episodes``, ``--steps``): the first grounder of ``--grounder`` drives ``--episodes``
  episodes of ``recipes/evaluate.py seeds=[0]`` greedily (argmax of its psi, as ``planner=greedy`` does). At each
  of the first ``--steps`` decisions the grounder's effects and psi and the simulator's (``--truth-rollouts`` K
  perturbed rollouts per action, L = 10, the paper's repeat reading; psi with the grounder's statistics) are
  printed: which action each rates best, ``psi(IDLE) - psi(SLOWER)``, the crash probabilities of IDLE, SLOWER and
  FASTER and the rollout rewards of IDLE and SLOWER.
* **Can the first decision be predicted?** (``--fit-states`` S): the first states of S episodes of env seed
  base 7 (``recipes/evaluate.py seeds=[7]``), IDLE's crash probability from ``--fit-rollouts`` rollouts each, then
  (a) each grounder's predicted crash probability of IDLE there, and (b) a gradient-boosted tree model fitted to
  those states in 5-fold cross-validation on the observation, and on the observation plus the destinations of the
  vehicles in observation rows 1-4 (hidden from the observation): R^2 and the AUC of telling "IDLE crashes in most
  rollouts" apart. With 2 or more rollouts per state, how much of the crash the state decides (split-half
  correlation of the per-state crash rates; the share of the variance that lies between states).
* **More first states** (``--learning-curve``): the tree models and a Transformer of the grounder's default size
  trained on IDLE's crash alone, fitted to the first M of the S states and scored on the last fifth.

Results: ``docs/advice.md``, sections "The first decision on the roundabout" and "... on the intersection".
"""

from __future__ import annotations

import argparse
import os
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
warnings.filterwarnings("ignore")

import numpy as np  # noqa: E402

from gapl.actions import ACTION_NAMES  # noqa: E402

IDLE, FASTER, SLOWER = ACTION_NAMES.index("IDLE"), ACTION_NAMES.index("FASTER"), ACTION_NAMES.index("SLOWER")
REWARD, CRASH = 0, 1  # gapl.effects.functions.EFFECT_NAMES order


def closed_loop(env, grounder, episodes: int, steps: int, rollouts: int) -> list[tuple]:
    """``(episode, step, grounder effects [5, 4], grounder psi [5], truth effects, truth psi)`` of the first
    ``steps`` decisions of ``episodes`` greedy episodes of env seed base 0."""
    from gapl.effects.rollouts import RolloutConfig, simulate_effects
    from gapl.evaluation.evaluate import episode_seeds

    cfg = RolloutConfig(horizon=10, num_rollouts=rollouts)
    rows = []
    for episode in range(episodes):
        env_seed, _ = episode_seeds(0, episode)
        obs, _ = env.reset(seed=int(env_seed))
        for step in range(steps):
            g_eff = grounder.effects(obs)
            g_psi = grounder.psi(g_eff)
            t_eff = simulate_effects(env, None, cfg, seed=1000 * episode + step)[0]
            rows.append((episode, step, g_eff, g_psi, t_eff, grounder.psi(t_eff)))
            obs, _, terminated, truncated, _ = env.step(int(np.argmax(g_psi)))
            if terminated or truncated:
                break
    return rows


def observed_destinations(env, obs: np.ndarray, rows: int = 4) -> list[str]:
    """The destinations (last node of the route) of the vehicles in observation rows ``1 .. rows``, in the
    observation's order ("" for an empty row). highway-env's ``road.vehicles`` is in creation order (the
    intersection puts the ego last), so each row is matched to the vehicle at its position."""
    core = env.unwrapped
    others = [v for v in core.road.vehicles if v is not core.vehicle]
    scale = np.array(core.config["observation"]["features_range"]["x"][1], float)
    out = []
    for row in obs[1 : rows + 1]:
        if row[0] < 0.5 or not others:
            out.append("")
            continue
        v = min(others, key=lambda v: float(np.linalg.norm(v.position - row[1:3] * scale)))
        out.append(v.route[-1][1] if getattr(v, "route", None) else "")
    return out


def first_states(env, states: int, rollouts: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(observations [S, N, F], the destinations of the vehicles in observation rows 1-4, one-hot
    [S, 4 x destinations], IDLE's crash in each of ``rollouts`` independent rollouts [S, rollouts])`` of the first
    states of ``states`` episodes of env seed base 7."""
    from gapl.effects.rollouts import RolloutConfig, simulate_effects
    from gapl.evaluation.evaluate import episode_seeds

    cfg = RolloutConfig(horizon=10, num_rollouts=1)
    obs_all, ends, crash = [], [], []
    for episode in range(states):
        env_seed, _ = episode_seeds(7, episode)
        obs, _ = env.reset(seed=int(env_seed))
        ends.append(observed_destinations(env, obs))
        obs_all.append(np.asarray(obs, np.float32))
        seeds = np.random.SeedSequence(episode).generate_state(rollouts)
        crash.append([simulate_effects(env, [IDLE], cfg, seed=int(s))[0][0, CRASH] for s in seeds])
    names = sorted({e for row in ends for e in row if e})
    dest = np.array([[float(row[i] == n) for i in range(4) for n in names] for row in ends])
    return np.array(obs_all), dest, np.array(crash)


def reliability(crash: np.ndarray) -> str:
    """How much of IDLE's crash is decided by the state: split-half correlation of the per-state crash rates
    (first half of the rollouts against the second), the states that never / always crash, and the share of a
    single rollout's variance that lies between states (the rest is the rollouts' own noise)."""
    k = crash.shape[1]
    p = crash.mean(1)
    noise = crash.var(1, ddof=1).mean() / k
    between = max(p.var(ddof=1) - noise, 0.0) / max(p.mean() * (1 - p.mean()), 1e-12)
    half = np.corrcoef(crash[:, : k // 2].mean(1), crash[:, k // 2 :].mean(1))[0, 1]
    return (f"split-half correlation {half:.2f}; never crashes in {np.mean(p == 0):.0%} of the states, always in "
            f"{np.mean(p == 1):.0%}; share of a rollout's variance between states {between:.2f}")


def transformer_fit(obs: np.ndarray, crash: np.ndarray, train: np.ndarray, seed: int = 0):
    """A grounder Transformer of the default size trained on IDLE's crash alone (BCE, Adam 3e-4, batch 32, early
    stopping on a fifth of ``train``): a predict function."""
    import copy

    import torch

    from gapl.grounder.model import GrounderConfig, build_grounder

    torch.manual_seed(seed)
    x, y = torch.as_tensor(obs), torch.as_tensor(crash, dtype=torch.float32)
    idx = torch.as_tensor(train)[torch.randperm(len(train))]
    val, fit = idx[: len(idx) // 5], idx[len(idx) // 5 :]
    model = build_grounder(GrounderConfig(n_vehicles=obs.shape[1], n_features=obs.shape[2]))
    opt = torch.optim.Adam(model.parameters(), lr=3e-4)

    def loss(b):
        return torch.nn.functional.binary_cross_entropy_with_logits(model.raw(x[b])[:, IDLE, CRASH], y[b])

    best, state, since = float("inf"), None, 0
    for _ in range(300):
        model.train()
        for b in fit[torch.randperm(len(fit))].split(32):
            opt.zero_grad()
            loss(b).backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            v = float(loss(val))
        best, state, since = (v, copy.deepcopy(model.state_dict()), 0) if v < best - 1e-5 else (best, state, since + 1)
        if since >= 40:
            break
    model.load_state_dict(state)
    model.eval()

    def predict(q):
        with torch.no_grad():
            return torch.sigmoid(model.raw(torch.as_tensor(q))[:, IDLE, CRASH]).numpy()

    return predict


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="roundabout", choices=["highway", "merge", "roundabout", "intersection"])
    ap.add_argument("--grounder", action="append", required=True, help="label=grounder.pt (repeatable; the first "
                    "drives the closed loop)")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--truth-rollouts", type=int, default=4)
    ap.add_argument("--fit-states", type=int, default=0, help="S > 0: the first-state prediction test on S states")
    ap.add_argument("--fit-rollouts", type=int, default=2, help="IDLE rollouts per first state (2 or more: also "
                    "how much of the crash the state decides)")
    ap.add_argument("--learning-curve", action="store_true", help="also fit the tree model and a crash-only "
                    "Transformer to growing numbers of first states, scored on the last fifth")
    ap.add_argument("--go-threshold", type=float, default=0.06, help="the crash probability below which psi prefers "
                    "IDLE to SLOWER at the first decision (the closed loop's psi margin / w_P; printed per source)")
    args = ap.parse_args()

    import torch

    from gapl.envs import make_gym_env
    from gapl.evaluation.planners import _Grounder

    torch.set_num_threads(1)
    grounders = {}
    for item in args.grounder:
        label, _, path = item.partition("=")
        grounders[label] = _Grounder(path, args.scenario, 10)
    env = make_gym_env(args.scenario, vehicles_count=10)
    label = next(iter(grounders))
    if args.episodes:
        rows = closed_loop(env, grounders[label], args.episodes, args.steps, args.truth_rollouts)
        print(f"## {args.scenario}: greedy `{label}`, first {args.steps} decisions of {args.episodes} episodes "
              f"(seed 0), simulator K = {args.truth_rollouts}\n")
        print("| episode | step | grounder's best | simulator's best | psi(IDLE) - psi(SLOWER): grounder / simulator "
              "| crash IDLE / SLOWER / FASTER: grounder | simulator | reward IDLE / SLOWER: grounder | simulator |")
        print("|---:|---:|---|---|---|---|---|---|---|")
        for ep, t, ge, gp, te, tp in rows:
            print(f"| {ep} | {t} | {ACTION_NAMES[int(np.argmax(gp))]} | {ACTION_NAMES[int(np.argmax(tp))]} | "
                  f"{gp[IDLE] - gp[SLOWER]:+.2f} / {tp[IDLE] - tp[SLOWER]:+.2f} | "
                  f"{ge[IDLE, CRASH]:.2f} / {ge[SLOWER, CRASH]:.2f} / {ge[FASTER, CRASH]:.2f} | "
                  f"{te[IDLE, CRASH]:.2f} / {te[SLOWER, CRASH]:.2f} / {te[FASTER, CRASH]:.2f} | "
                  f"{ge[IDLE, REWARD]:.2f} / {ge[SLOWER, REWARD]:.2f} | {te[IDLE, REWARD]:.2f} / {te[SLOWER, REWARD]:.2f} |")
        for step in range(args.steps):
            sel = [r for r in rows if r[1] == step]
            if not sel:
                continue
            gp, tp = np.array([r[3] for r in sel]), np.array([r[5] for r in sel])
            ge, te = np.array([r[2] for r in sel]), np.array([r[4] for r in sel])
            safe = te[:, IDLE, CRASH] == 0
            print(f"\nstep {step} ({len(sel)} states): grounder's best SLOWER in {np.mean(gp.argmax(1) == SLOWER):.0%}, "
                  f"the simulator's in {np.mean(tp.argmax(1) == SLOWER):.0%}; crash(IDLE) grounder "
                  f"{ge[:, IDLE, CRASH].min():.2f}-{ge[:, IDLE, CRASH].max():.2f} (mean {ge[:, IDLE, CRASH].mean():.3f}), "
                  f"simulator mean {te[:, IDLE, CRASH].mean():.3f}, 0 in {safe.mean():.0%} of the states; where IDLE "
                  f"never crashes, simulator psi(IDLE) - psi(SLOWER) = {np.mean(tp[safe, IDLE] - tp[safe, SLOWER]) if safe.any() else float('nan'):+.2f}")
    if args.fit_states:
        from sklearn.ensemble import GradientBoostingRegressor
        from sklearn.metrics import r2_score, roc_auc_score
        from sklearn.model_selection import cross_val_predict

        obs, dest, outcomes = first_states(env, args.fit_states, args.fit_rollouts)
        crash = outcomes.mean(1)
        mostly_crashes = (crash > 0.5).astype(int)

        def go(p):
            below = p < args.go_threshold
            return f"{below.mean():.0%} / {below[crash == 0].mean():.0%}"

        print(f"\n## first states of {args.fit_states} episodes (env seed base 7), IDLE's crash probability from "
              f"{args.fit_rollouts} rollouts: mean {crash.mean():.3f}, above 0.5 in {mostly_crashes.mean():.0%}")
        if args.fit_rollouts >= 2:
            print(f"\nIs it the state or the rollouts' noise? {reliability(outcomes)}")
        print(f"\n| source | predicted crash(IDLE): min - max | R^2 | AUC (crash > 0.5) | below {args.go_threshold} "
              "(all / where IDLE never crashes) |\n|---|---|---:|---:|---|")
        for name, g in grounders.items():
            p = np.array([g.effects(o)[IDLE, CRASH] for o in obs])
            print(f"| grounder `{name}` | {p.min():.3f} - {p.max():.3f} | {r2_score(crash, p):+.3f} | "
                  f"{roc_auc_score(mostly_crashes, p):.3f} | {go(p)} |")
        flat = obs[:, :, 1:].reshape(len(obs), -1)

        def tree():
            return GradientBoostingRegressor(n_estimators=200, max_depth=3, learning_rate=0.05, subsample=0.8,
                                             random_state=0)

        for name, x in (("tree model, 5-fold CV: the observation", flat),
                        ("tree model, 5-fold CV: + destinations of observation rows 1-4", np.hstack([flat, dest]))):
            p = cross_val_predict(tree(), x, crash, cv=5)
            print(f"| {name} | {p.min():.3f} - {p.max():.3f} | {r2_score(crash, p):+.3f} | "
                  f"{roc_auc_score(mostly_crashes, p):.3f} | {go(p)} |")
        if args.learning_curve:
            test = np.arange(len(crash) - len(crash) // 5, len(crash))  # the last fifth, never fitted
            print(f"\nMore first states: fitted to the first M, scored on the last {len(test)}\n\n"
                  "| M | tree, observation: R^2 / AUC | tree, + destinations: R^2 / AUC | "
                  "Transformer (IDLE's crash only), observation: R^2 / AUC |\n|---:|---|---|---|")
            sizes = sorted({m for m in (200, 500, 1000, 2000) if m < test[0]} | {int(test[0])})
            for m in sizes:
                cells = []
                for x in (flat, np.hstack([flat, dest])):
                    p = tree().fit(x[:m], crash[:m]).predict(x[test])
                    cells.append(f"{r2_score(crash[test], p):+.3f} / {roc_auc_score(mostly_crashes[test], p):.3f}")
                p = transformer_fit(obs, crash, np.arange(m))(obs[test])
                cells.append(f"{r2_score(crash[test], p):+.3f} / {roc_auc_score(mostly_crashes[test], p):.3f}")
                print(f"| {m} | " + " | ".join(cells) + " |", flush=True)
    env.close()


if __name__ == "__main__":
    main()
