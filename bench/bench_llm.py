"""LLM stage cost: calls per decision step, cache hit rate and the state abstractions' estimate error.

    python bench/bench_llm.py [--steps 600] [--scenarios highway merge roundabout intersection]
                              [--renderings exact bins sectors]

For each scenario a random policy drives ``--steps`` decision steps through ``LLMEffectTransform``
with a fresh cache, once per rendering: exact, ``bins`` (``llm.quantize=bins``) and ``sectors``
(``llm.quantize=sectors``); the exact answers at the same states give each abstraction's error
(mean absolute difference per effect dimension, and how often the best action by LLM reward
changes). Backend: the offline rule-based estimator ``gapl-rules/v1`` (not a language model).
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings

warnings.filterwarnings("ignore")


def run(scenario: str, steps: int, quantize, seed: int = 0):
    import numpy as np
    import torch
    from torchrl.envs import TransformedEnv

    from gapl.envs import make_env
    from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator
    from gapl.llm.prompt import render_online_data
    from gapl.llm.transform import SCENE_KEYS
    from gapl.transforms import LLM_EFFECTS_KEY, LLMEffectTransform

    cache = tempfile.mkdtemp()
    tr = LLMEffectTransform(scenario, LLMConfig(cache_path=f"{cache}/c.sqlite", quantize=quantize))
    exact = LLMEffectEvaluator(LLMConfig(cache_path=None))
    env = TransformedEnv(make_env(scenario), tr)
    torch.manual_seed(seed)
    td = env.reset(seed=seed)
    errs, flips = [], 0
    t = time.perf_counter()
    for _ in range(steps):
        if quantize:
            d = render_online_data(td["observation"].numpy(), {k: td[k].numpy() for k in SCENE_KEYS}, tr.metadata,
                                   tr.horizon)
            ref = exact.evaluate([d], tr.horizon)[0][0]
            got = td[LLM_EFFECTS_KEY].numpy()
            errs.append(np.abs(got - ref))
            flips += int(got[:, 0].argmax() != ref[:, 0].argmax())
        td["action"] = env.action_spec.rand()
        td = env.step(td)
        done = td["next", "done"].item()
        td = env.step_mdp(td)
        if done:
            td = env.reset()
    dt = time.perf_counter() - t
    c = tr.counters.as_dict()
    err = np.mean(np.stack(errs), axis=(0, 1)) if errs else None
    return c, err, flips / steps if quantize else None, dt


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=["highway", "merge", "roundabout", "intersection"])
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--renderings", nargs="+", default=["exact", "bins", "sectors"], choices=["exact", "bins", "sectors"])
    a = p.parse_args()
    rows = []
    for s in a.scenarios:
        for r in a.renderings:
            c, err, flips, _ = run(s, a.steps, False if r == "exact" else r)
            rows.append((s, r, c, err, flips))
        print(f"done {s}", flush=True)
    print(f"\nbackend gapl-rules/v1 (rule-based, not a language model); {a.steps} random-policy steps per run\n")
    print("| scenario | rendering | calls/step | cache hit rate | ms/call | MAE reward | MAE crash | MAE energy | "
          "MAE comfort | best action changed |\n|---|---|---|---|---|---|---|---|---|---|")
    for s, r, c, err, flips in rows:
        errs = " | ".join(f"{x:.3f}" for x in err) if err is not None else "- | - | - | -"
        print(f"| {s} | {r} | {c['calls_per_step']:.3f} | {c['cache_hit_rate']:.3f} | "
              f"{1e3 * c['mean_call_latency_s']:.1f} | {errs} | {'-' if flips is None else f'{100 * flips:.1f} %'} |")

if __name__ == "__main__":
    main()
