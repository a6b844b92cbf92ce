"""Pipeline speed: collector frames/s of the full GAPL stack vs plain PPO, and policy latency.

    python bench/bench_pipeline.py [--scenario highway] [--frames 512] [--num-envs 4]

* frames/s of a TorchRL Collector (ParallelEnv of --num-envs, the Transformer-PPO actor) for
  preset ``wo_distiller`` (plain PPO env) and preset ``gapl`` (LLMEffect + Grounder + Distiller +
  ShapedReward), the latter with a warm LLM cache (the same seeded collection is run once before
  timing, so every LLM answer of the timed run is a cache hit: the paper makes one real call per
  step, here we time the rest of the stack). Same seeds and weights for both; interleaved, best of
  --repeats. Goal: gapl / plain >= 0.8.
* the actor's decision latency at batch 1 (one observation stack [4, N, 5]), 1 thread, median.
  Goal <= 2 ms (the paper reports 125-138 ms per step including its LLM call).
Backend: gapl-rules/v1 (rule-based, not a language model). Grounder: --checkpoint, or a randomly
initialised one of the default size (its cost does not depend on the weights).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
import warnings

warnings.filterwarnings("ignore")


def collect(preset, scenario, ckpt, frames, num_envs, cache, seed=0):
    import torch
    from torchrl.collectors import Collector

    from gapl.grounder_train import load_grounder
    from gapl.llm.evaluator import LLMConfig
    from gapl.pipeline import make_gapl_env
    from gapl.policy import make_actor_critic
    from gapl.utility import Distiller

    torch.manual_seed(seed)
    g, _ = load_grounder(ckpt)
    env = make_gapl_env(scenario, preset=preset, num_envs=num_envs, grounder_checkpoint=ckpt,
                        distiller=Distiller(g.target_mean, g.target_std), llm_config=LLMConfig(cache_path=cache),
                        seed=seed)
    actor, _ = make_actor_critic(env.action_spec, 4, 10, 5)
    collector = Collector(env, actor, frames_per_batch=frames // 4, total_frames=frames,
                          auto_register_policy_transforms=False)
    t = time.perf_counter()
    n = sum(b.numel() for b in collector)
    dt = time.perf_counter() - t
    collector.shutdown()
    return n / dt


def main():
    import torch

    from gapl.envs import FEATURES
    from gapl.grounder import GrounderConfig, build_grounder
    from gapl.grounder_train import save_grounder
    from gapl.policy import make_actor_critic

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="highway")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--frames", type=int, default=512)
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--repeats", type=int, default=2)
    a = p.parse_args()
    tmp = tempfile.mkdtemp()
    ckpt = a.checkpoint
    if ckpt is None:
        ckpt = os.path.join(tmp, "g.pt")
        save_grounder(ckpt, build_grounder(GrounderConfig()), {"scenario": a.scenario, "features": list(FEATURES)})
    cache = os.path.join(tmp, "llm.sqlite")
    collect("gapl", a.scenario, ckpt, a.frames, a.num_envs, cache)  # warm the LLM cache
    plain, full = [], []
    for _ in range(a.repeats):
        plain.append(collect("wo_distiller", a.scenario, ckpt, a.frames, a.num_envs, cache))
        full.append(collect("gapl", a.scenario, ckpt, a.frames, a.num_envs, cache))
    torch.set_num_threads(1)
    actor, _ = make_actor_critic(None, 4, 10, 5)
    from tensordict import TensorDict

    td = TensorDict({"observation_stack": torch.rand(4, 10, 5)}, [])
    with torch.no_grad():
        for _ in range(20):
            actor(td.clone())
        ts = []
        for _ in range(300):
            x = td.clone()
            t = time.perf_counter()
            actor(x)
            ts.append((time.perf_counter() - t) * 1e3)
    print(f"\n| {a.scenario}, {a.frames} frames, {a.num_envs} envs, best of {a.repeats} | frames/s |\n|---|---|")
    print(f"| plain PPO env (preset wo_distiller) | {max(plain):.1f} |")
    print(f"| full GAPL stack, cached LLM answers (preset gapl) | {max(full):.1f} |")
    print(f"| ratio gapl / plain | {max(full) / max(plain):.2f} |")
    print(f"\nall runs: plain {[round(x, 1) for x in plain]}, gapl {[round(x, 1) for x in full]}")
    print(f"\n| actor decision latency, batch 1, 1 thread | median {statistics.median(ts):.3f} ms | "
          f"p90 {sorted(ts)[int(0.9 * len(ts))]:.3f} ms |")


if __name__ == "__main__":
    main()
