"""Does a trained policy follow its grounder's advice, and how much does the advice separate the actions?

    python bench/probe_policy_advice.py --scenario highway --grounder artifacts/grounder/highway-n10/grounder.pt \\
        --checkpoint default=runs/gapl_ppo/highway-gapl-s0/checkpoint.pt [--checkpoint step=...] --episodes 8

Each checkpoint (``recipes/gapl_ppo.py``) drives ``--episodes`` episodes deterministically (argmax of its logits, as
``recipes/evaluate.py planner=ppo`` does) from ``recipes/evaluate.py seeds=[<--seed>]``'s env seeds (default 0: tuning
episodes, not the held-out evaluation seeds from 10,000 on). At every state it records the policy's action
probabilities and the grounder's psi of the 5 actions (the grounder checkpoint's warm-up statistics, as the shaped
reward uses them), and prints, over the states the policy visits:

* the policy's argmax shares and mean probabilities, and the grounder's argmax shares;
* the mean of ``psi(a) - mean_b psi(b)`` per action: what ``decision.utility_baseline=actions`` pays for each;
* the grounder's regret ``psi(best) - psi(a)`` of always choosing each action and of the policy's argmax;
* the grounder's margins: ``psi(best) - psi(second best)`` and ``psi(best) - psi(worst)`` (median over states);
* how often the policy's argmax is the grounder's, and the mean within-state Spearman correlation of the policy's
  probabilities with psi;
* with ``--truth-rollouts K``, the same for the simulator's own psi on those states (K perturbed rollouts per
  action, ``gapl.effects.rollouts.simulate_effects``; ``--continuation`` as the grounder's warm-up), so the
  grounder's advice can be told from the utility's;
* with ``--llm``, the same for the LLM Effect Evaluator's psi, ``psi(o^LLM)`` with the grounder's statistics (what
  ``preset=wo_sim`` pays; the checkpoint's own LLM config, prompt and horizon), and how
  often its argmax is the grounder's and the simulator's.

Results: ``docs/advice.md``, section "What the advice says on the states a policy visits".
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


def probe(checkpoint: str, grounder: str, scenario: str, seed: int, episodes: int, truth_rollouts: int = 0,
          continuation: str = "repeat", llm: bool = False) -> dict:
    """The per-state policy probabilities and grounder psi of ``episodes`` deterministic episodes of ``checkpoint``,
    with ``truth_rollouts`` K > 0 the simulator's psi (the mean effects of K perturbed rollouts per action,
    L = 10, ``continuation`` after the first step) and with ``llm`` the LLM's psi, both with the grounder's psi
    statistics."""
    import torch
    from tensordict import TensorDict

    from gapl.envs import make_gym_env
    from gapl.evaluation.evaluate import episode_seeds
    from gapl.evaluation.planners import _Grounder, _LLMEffects, load_policy_checkpoint

    logits, cfg = load_policy_checkpoint(checkpoint)
    if cfg["scenario"] != scenario:
        raise SystemExit(f"error: --checkpoint {checkpoint} was trained on {cfg['scenario']!r}, not {scenario!r}")
    n = int(cfg["env"]["vehicles_count"])
    g = _Grounder(grounder, scenario, n)
    env = make_gym_env(scenario, vehicles_count=n, **(cfg["env"].get("knobs") or {}))
    seq = int(cfg["ppo"]["seq_len"])
    probs, psis, truth, llm_psis, returns = [], [], [], [], []
    evaluator = None
    if llm:
        from gapl.llm.evaluator import LLMConfig

        evaluator = _LLMEffects(scenario, LLMConfig(**cfg["llm"]), int(cfg["warmup"]["horizon"]),
                                cfg["env"].get("knobs") or {})
    if truth_rollouts:
        from gapl.effects.rollouts import RolloutConfig, simulate_effects

        rollout = RolloutConfig(horizon=10, num_rollouts=truth_rollouts, continuation=continuation)
    for episode in range(episodes):
        env_seed, _ = episode_seeds(seed, episode)
        obs, info = env.reset(seed=int(env_seed))
        frames, done, ret = [np.asarray(obs, np.float32)] * seq, False, 0.0
        while not done:
            with torch.no_grad():
                lg = logits(TensorDict({"observation_stack": torch.as_tensor(np.stack(frames)).unsqueeze(0)},
                                       batch_size=[1]))["logits"][0]
            probs.append(torch.softmax(lg, -1).numpy())
            psis.append(g.psi(g.effects(obs)))
            if truth_rollouts:
                truth.append(g.psi(simulate_effects(env, None, rollout, seed=len(truth))[0]))
            if evaluator is not None:
                llm_psis.append(g.psi(evaluator.effects(obs, info)[0]))
            obs, r, terminated, truncated, info = env.step(int(lg.argmax()))
            ret += float(r)
            done = terminated or truncated
            frames = [*frames[1:], np.asarray(obs, np.float32)]
        returns.append(ret)
    env.close()
    return {"probs": np.array(probs), "psi": np.array(psis), "truth": np.array(truth) if truth else None,
            "llm": np.array(llm_psis) if llm_psis else None, "returns": returns}


def summary(p: np.ndarray, s: np.ndarray) -> dict:
    """The printed statistics of policy probabilities ``p [S, 5]`` and psi ``s [S, 5]``."""
    from scipy.stats import spearmanr

    ordered = np.sort(s, axis=1)
    rho = [spearmanr(p[i], s[i]).correlation for i in range(len(p))]
    return {
        "states": len(p),
        "policy_argmax": np.bincount(p.argmax(1), minlength=5) / len(p),
        "policy_mean_prob": p.mean(0),
        "grounder_argmax": np.bincount(s.argmax(1), minlength=5) / len(p),
        "advantage": (s - s.mean(1, keepdims=True)).mean(0),
        "regret_constant": (s.max(1, keepdims=True) - s).mean(0),
        "regret_policy": float((s.max(1) - s[np.arange(len(s)), p.argmax(1)]).mean()),
        "margin_second": float(np.median(ordered[:, -1] - ordered[:, -2])),
        "margin_worst": float(np.median(ordered[:, -1] - ordered[:, 0])),
        "agreement": float((p.argmax(1) == s.argmax(1)).mean()),
        "spearman": float(np.nanmean(rho)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--grounder", required=True, help="grounder.pt whose psi is compared (the runs' own)")
    ap.add_argument("--checkpoint", action="append", required=True, help="label=path of a recipes/gapl_ppo.py "
                    "checkpoint.pt (repeatable)")
    ap.add_argument("--seed", type=int, default=0, help="recipes/evaluate.py seeds=[SEED] env seeds (default 0)")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--truth-rollouts", type=int, default=0, help="K > 0: also the simulator's psi of K rollouts "
                    "per action at every visited state (slow: 5 K L simulated steps per state)")
    ap.add_argument("--continuation", default="repeat", help="the truth rollouts' reading after the first step "
                    "(gapl.effects.rollouts.CONTINUATIONS; the grounder's warm-up reading)")
    ap.add_argument("--llm", action="store_true", help="also the LLM Effect Evaluator's psi at every visited state "
                    "(the checkpoint's LLM config)")
    args = ap.parse_args()
    names = [a.removeprefix("LANE_") for a in ACTION_NAMES]

    def row(values, digits=2):
        return " ".join(f"{n}={v:.{digits}f}" for n, v in zip(names, values))

    for item in args.checkpoint:
        label, _, path = item.partition("=")
        if not path:
            raise SystemExit(f"error: --checkpoint {item!r} must be label=path")
        out = probe(path, args.grounder, args.scenario, args.seed, args.episodes, args.truth_rollouts,
                    args.continuation, args.llm)
        st = summary(out["probs"], out["psi"])
        print(f"== {label} ({path}): {args.episodes} episodes of seed {args.seed}, {st['states']} states, env return "
              f"{np.mean(out['returns']):.2f}")
        print(f"  policy argmax share     {row(st['policy_argmax'])}")
        print(f"  policy mean probability {row(st['policy_mean_prob'])}")
        print(f"  grounder argmax share   {row(st['grounder_argmax'])}")
        print(f"  psi(a) - mean_b psi(b)  {row(st['advantage'])}")
        print(f"  regret of always a      {row(st['regret_constant'])}; of the policy's argmax "
              f"{st['regret_policy']:.2f} (psi units, the grounder's psi)")
        print(f"  grounder margin (median): best - second {st['margin_second']:.3f}, best - worst "
              f"{st['margin_worst']:.2f}")
        print(f"  policy argmax = grounder argmax in {100 * st['agreement']:.1f} % of the states; mean within-state "
              f"Spearman(policy probability, psi) {st['spearman']:.2f}")
        if out["truth"] is not None:
            t = out["truth"]
            tt = summary(out["probs"], t)
            print(f"  simulator (K = {args.truth_rollouts}, {args.continuation}) on the same states:")
            print(f"    argmax share          {row(tt['grounder_argmax'])}")
            print(f"    psi(a) - mean_b psi(b) {row(tt['advantage'])}")
            print(f"    regret of always a    {row(tt['regret_constant'])}; of the policy's argmax "
                  f"{tt['regret_policy']:.2f}")
            print(f"    grounder argmax = simulator argmax in "
                  f"{100 * float((out['psi'].argmax(1) == t.argmax(1)).mean()):.1f} % of the states")
        if out["llm"] is not None:
            m = out["llm"]
            lt = summary(out["probs"], m)
            print("  LLM Effect Evaluator (psi(o^LLM), the grounder's statistics) on the same states:")
            print(f"    argmax share          {row(lt['grounder_argmax'])}")
            print(f"    psi(a) - mean_b psi(b) {row(lt['advantage'])}")
            print(f"    regret of always a    {row(lt['regret_constant'])}; of the policy's argmax "
                  f"{lt['regret_policy']:.2f}")
            print(f"    LLM argmax = grounder argmax in {100 * float((m.argmax(1) == out['psi'].argmax(1)).mean()):.1f} %"
                  f" of the states; = policy argmax in {100 * lt['agreement']:.1f} %"
                  + ("" if out["truth"] is None else
                     f"; = simulator argmax in {100 * float((m.argmax(1) == out['truth'].argmax(1)).mean()):.1f} %"))
            if out["truth"] is not None:
                t = out["truth"]
                rl = float((t.max(1) - t[np.arange(len(t)), m.argmax(1)]).mean())
                rg = float((t.max(1) - t[np.arange(len(t)), out["psi"].argmax(1)]).mean())
                print(f"    simulator regret of following the LLM's argmax {rl:.2f}, the grounder's {rg:.2f}")


if __name__ == "__main__":
    main()
