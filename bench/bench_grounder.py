"""Grounder speed, measured in one run.

    python bench/bench_grounder.py [--checkpoint artifacts/grounder/intersection/grounder.pt] [--frames 400]

1. Forward latency of one pass over 4 envs x 5 actions (batch of 4 observations), torch.no_grad,
   1 and 2 intra-op threads; median and p90 over --iters calls. Paper: 13 ms on an A10; goal <= 2 ms.
   Also the same weights with and without ``mirror`` (``GrounderConfig.mirror``: the state and its mirror in one
   pass); the collector uses the checkpoint as it is.
2. Collector frames/s on one env with and without GrounderTransform (random policy, same seeds),
   runs interleaved A/B/A/B..., best of --repeats each. Goal: <= 5 % slower with the transform.

Without --checkpoint the default-size model is randomly initialised: its cost does not depend on
the weights.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import tempfile
import time
import warnings

warnings.filterwarnings("ignore")


def latency(model, obs, iters, threads):
    import torch

    torch.set_num_threads(threads)
    with torch.no_grad():
        for _ in range(20):
            model(obs)
        ts = []
        for _ in range(iters):
            t = time.perf_counter()
            model(obs)
            ts.append((time.perf_counter() - t) * 1e3)
    ts.sort()
    return statistics.median(ts), ts[int(0.9 * len(ts))]


def collector_fps(scenario, checkpoint, frames, with_grounder):
    import torch
    from torchrl.collectors import Collector
    from torchrl.envs import TransformedEnv

    from gapl.envs import make_env
    from gapl.transforms import GrounderTransform

    torch.set_num_threads(1)
    env = make_env(scenario, seed=0)
    if with_grounder:
        env = TransformedEnv(env, GrounderTransform(checkpoint))
    collector = Collector(env, policy=None, frames_per_batch=frames // 4, total_frames=frames,
                          auto_register_policy_transforms=False)
    torch.manual_seed(0)
    t = time.perf_counter()
    n = sum(b.numel() for b in collector)
    dt = time.perf_counter() - t
    collector.shutdown()
    return n / dt


def main():
    import torch

    from gapl.envs import FEATURES
    from gapl.grounder.model import GrounderConfig, build_grounder
    from gapl.grounder.train import load_grounder, save_grounder

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--scenario", default="highway")
    p.add_argument("--frames", type=int, default=400)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--iters", type=int, default=500)
    a = p.parse_args()
    if a.checkpoint:
        model, meta = load_grounder(a.checkpoint)
        scenario = meta["scenario"]
        ckpt = a.checkpoint
    else:
        model = build_grounder(GrounderConfig())
        scenario = a.scenario
        ckpt = os.path.join(tempfile.mkdtemp(), "grounder.pt")
        save_grounder(ckpt, model, {"scenario": scenario, "features": list(FEATURES)})
    obs = torch.rand(4, model.cfg.n_vehicles, model.cfg.n_features)
    obs[..., 0] = 1.0
    n_params = sum(p.numel() for p in model.parameters())
    print(f"grounder {model.cfg.arch}, d_model {model.cfg.d_model}, {model.cfg.n_layers} layers, {n_params} parameters")
    print("\n| forward, 4 envs x 5 actions | median ms | p90 ms |\n|---|---|---|")
    views = {}
    for mirror in (False, True):  # the same weights, one view or the state and its mirror
        m = build_grounder(dataclasses.replace(model.cfg, mirror=mirror, lanes=(model.cfg.lanes or 3) if mirror else 0))
        m.load_state_dict(model.state_dict())
        views["mirror, " if mirror else ""] = m.eval()
    for threads in (1, 2):
        for name, m in views.items():
            med, p90 = latency(m, obs, a.iters, threads)
            print(f"| {name}{threads} thread(s) | {med:.3f} | {p90:.3f} |")
    plain, grounded = [], []
    for _ in range(a.repeats):
        plain.append(collector_fps(scenario, ckpt, a.frames, False))
        grounded.append(collector_fps(scenario, ckpt, a.frames, True))
    bp, bg = max(plain), max(grounded)
    print(f"\n| collector on {scenario}, {a.frames} frames, best of {a.repeats} | frames/s |\n|---|---|")
    print(f"| env | {bp:.1f} |\n| env + GrounderTransform | {bg:.1f} |\n| slowdown | {100 * (1 - bg / bp):.1f} % |")
    print(f"\nall runs (plain): {[round(x, 1) for x in plain]}\nall runs (grounded): {[round(x, 1) for x in grounded]}")


if __name__ == "__main__":
    main()
