"""State abstractions of the LLM prompt compared on one recorded stream of states.

    python bench/bench_abstraction.py [--steps 1500] [--scenarios highway merge roundabout intersection]

For each scenario a random policy (seed 0) drives ``--steps`` decision steps; the exact online data
of every state is recorded once. Each rendering (``bins``, ``sectors`` and a finer-gap variant of
``sectors``) is then applied to the same states and answered by the offline rule-based backend
(``gapl.llm.backends.rule_based_effects``, not a language model) without the cache or litellm in
between, so variants are compared on identical inputs. Reported: distinct prompts after each third
of the stream (a cache would call the LLM once per distinct prompt), the hit rate a cache would
reach within the stream, and the mean absolute error of each effect against the exact rendering's
answer at the same state. ``bench/bench_llm.py`` measures the same renderings through
``LLMEffectTransform`` and the sqlite cache.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import warnings

warnings.filterwarnings("ignore")


def record(scenario: str, steps: int, seed: int = 0):
    """``(observation, scene)`` of ``steps`` random-policy decision steps, and the scenario metadata."""
    import torch

    from gapl.envs import make_env, scenario_metadata
    from gapl.llm.transform import SCENE_KEYS

    meta = scenario_metadata(scenario)
    env = make_env(scenario)
    torch.manual_seed(seed)
    td = env.reset(seed=seed)
    datas = []
    for _ in range(steps):
        datas.append((td["observation"].numpy(), {k: td[k].numpy() for k in SCENE_KEYS}))
        td["action"] = env.action_spec.rand()
        td = env.step(td)
        done = td["next", "done"].item()
        td = env.step_mdp(td)
        if done:
            td = env.reset()
    env.close()
    return meta, datas


def effects(data):
    """``[5, 4]`` effects (reward, crash, energy, discomfort) in a fixed action order."""
    import numpy as np

    from gapl.llm.backends import rule_based_effects

    by_action = {o["Action"]: (o["Reward"], o["Crash"], o["Energy"], -o["Comfort"]) for o in rule_based_effects(data)}
    return np.array([by_action[k] for k in sorted(by_action)])


def compare(meta, states, quantize, thirds: int = 3):
    import numpy as np

    from gapl.llm.prompt import render_online_data

    seen, hits, errs, growth = set(), 0, [], []
    for i, (obs, scene) in enumerate(states):
        exact = render_online_data(obs, scene, meta, 10)
        abstract = render_online_data(obs, scene, meta, 10, quantize=quantize)
        key = json.dumps(abstract, sort_keys=True)
        hits += key in seen
        seen.add(key)
        errs.append(np.abs(effects(abstract) - effects(exact)).mean(0))
        if (i + 1) % max(len(states) // thirds, 1) == 0:
            growth.append(len(seen))
    return growth, hits / len(states), np.mean(errs, 0)


def main():
    from gapl.llm.prompt import SectorAbstraction

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=["highway", "merge", "roundabout", "intersection"])
    p.add_argument("--steps", type=int, default=1500)
    a = p.parse_args()
    finer = dataclasses.replace(SectorAbstraction(), gap_edges=(0.0, 10.0, 20.0, 35.0, 50.0),
                                closing_edges=(1.5, 5.0), closing_reps=(0.0, 3.0, 7.0), ego_position=25.0)
    rows = []
    for s in a.scenarios:
        meta, states = record(s, a.steps)
        for name, quantize in (("bins", "bins"), ("sectors", "sectors"), ("sectors, finer classes", finer)):
            growth, hit, err = compare(meta, states, quantize)
            rows.append((s, name, growth, hit, err))
        print(f"done {s}", flush=True)
    print(f"\nbackend gapl-rules/v1 (rule-based, not a language model); {a.steps} random-policy steps, seed 0\n")
    print("| scenario | rendering | distinct prompts after each third | hit rate | MAE reward | MAE crash | MAE energy | "
          "MAE comfort |\n|---|---|---|---|---|---|---|---|")
    for s, name, growth, hit, err in rows:
        print(f"| {s} | {name} | {' / '.join(map(str, growth))} | {hit:.2f} | " + " | ".join(f"{x:.3f}" for x in err) + " |")

if __name__ == "__main__":
    main()
