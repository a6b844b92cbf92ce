"""Env and rollout throughput, per scenario, measured in one run.

    python bench/bench_env.py [--steps 300] [--states 8] [--horizon 10] [--scenarios highway merge ...]
    python bench/bench_env.py --fast-sim [--steps 300] [--repeats 3]   # stock vs fast simulator only

--fast-sim table: raw gymnasium steps/s of stock highway-env (``make_gym_env(fast_sim=False)``) and
of gapl.envs.fast_sim's bit-identical twins (``fast_sim=True``), the same seeded random actions and
reset seeds, best of --repeats alternating runs; ratio = fast / stock (goal >= 2 on highway and
roundabout, >= 1.6 on merge and intersection).

Default table (all envs built with the default fast_sim=True):

Columns:
  gym steps/s      raw gymnasium env (same config), uniform random actions
  torchrl steps/s  gapl.envs.make_env (GymWrapper + info reader), the same actions and reset seeds,
                   so both step through identical episodes; ratio = torchrl / gym (goal >= 0.9).
                   Best of --repeats alternating runs of each.
  rollout 1w       o^SIM samples/s (one sample = one (state, action) effect vector), 1 process
  bound            gym steps/s / (L * K): samples/s if every rollout ran L full steps at raw speed
  1w/bound         goal >= 0.8. Rollouts stop at a crash, so they often run fewer than L steps:
  sim steps/s      decision steps actually simulated per second inside rollouts (vs gym steps/s:
                   the clones skip observations, so this can exceed the raw env)
  rollout 2w       samples/s with 2 processes on the same states (wall clock); 2w/1w goal >= 1.6
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
warnings.filterwarnings("ignore")


def _actions(n, seed=0):
    import numpy as np

    return np.random.default_rng(seed).integers(5, size=n)


def bench_gym(scenario, steps, fast_sim=True):
    import gymnasium as gym

    from gapl.envs import scenario_config
    from gapl.envs.fast_sim import fast_env_id

    env_id, cfg = scenario_config(scenario)
    env = gym.make(fast_env_id(env_id) if fast_sim else env_id, config=cfg)
    episode = 0
    env.reset(seed=episode)
    acts = _actions(steps)
    t = time.perf_counter()
    for a in acts:
        _, _, term, trunc, _ = env.step(int(a))
        if term or trunc:
            episode += 1
            env.reset(seed=episode)
    return steps / (time.perf_counter() - t)


def bench_torchrl(scenario, steps):
    import torch

    from gapl.envs import make_env

    env = make_env(scenario)
    episode = 0
    td = env.reset(seed=episode)
    acts = _actions(steps)
    t = time.perf_counter()
    for a in acts:
        td["action"] = torch.tensor(int(a))
        td = env.step(td)
        done = td["next", "done"].item()
        td = env.step_mdp(td)
        if done:
            episode += 1
            td = env.reset(seed=episode)
    return steps / (time.perf_counter() - t)


def _states(scenario, n, seed):
    """Visit n non-terminal states with random actions; yield the gym env at each."""
    from gapl.envs import make_gym_env

    env = make_gym_env(scenario)
    env.reset(seed=seed)
    acts = iter(_actions(10 * n + 100, seed))
    for _ in range(n):
        yield env
        _, _, term, trunc, _ = env.step(int(next(acts)))
        if term or trunc:
            env.reset()


def bench_rollouts(scenario, n_states, horizon, seed=0, barrier=None):
    from gapl.effects.rollouts import RolloutConfig, simulate_effects

    cfg = RolloutConfig(horizon=horizon)
    states = _states(scenario, n_states, seed)
    env = next(states)
    if barrier is not None:
        barrier.wait()
    samples, elapsed, stats = 0, 0.0, {"steps": 0}
    while True:
        t0 = time.perf_counter()
        simulate_effects(env, None, cfg, seed=samples, stats=stats)
        elapsed += time.perf_counter() - t0  # only rollout time, not the visiting steps
        samples += 5
        try:
            env = next(states)
        except StopIteration:
            break
    return samples, elapsed, stats["steps"]


_BARRIER = None


def _init(b):
    global _BARRIER
    _BARRIER = b
    warnings.filterwarnings("ignore")


def _worker_b(args):
    return bench_rollouts(*args, barrier=_BARRIER)


def bench_rollouts_parallel(scenario, n_states, horizon, workers):
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(workers)
    with ctx.Pool(workers, initializer=_init, initargs=(barrier,)) as pool:
        res = pool.map(_worker_b, [(scenario, n_states, horizon, 0) for _ in range(workers)])
    samples = sum(r[0] for r in res)
    # each worker's rollout-only time; the slowest bounds the wall clock of the parallel batch
    return samples / max(r[1] for r in res)


def bench_fast_sim(scenarios, steps, repeats):
    """Stock vs fast gym steps/s per scenario (best of alternating runs); prints a markdown table."""
    goals = {"highway": 2.0, "roundabout": 2.0, "merge": 1.6, "intersection": 1.6}
    rows = []
    for s in scenarios:
        stock = fast = 0.0
        for _ in range(repeats):
            stock = max(stock, bench_gym(s, steps, fast_sim=False))
            fast = max(fast, bench_gym(s, steps, fast_sim=True))
        rows.append((s, stock, fast, fast / stock, goals.get(s)))
        print(f"done {s}", flush=True)
    print(f"\n{steps} env steps, best of {repeats} alternating runs, 1-min load average at the end: {os.getloadavg()[0]:.1f} (2 cores)\n")
    print("| scenario | stock steps/s | fast steps/s | fast / stock | goal |")
    print("|---|---|---|---|---|")
    for s, stock, fast, ratio, goal in rows:
        print(f"| {s} | {stock:.1f} | {fast:.1f} | {ratio:.2f} | {f'>= {goal:.1f}' if goal else '-'} |")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=["highway", "merge", "roundabout", "intersection"])
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--states", type=int, default=12)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--fast-sim", action="store_true", help="only the stock vs fast simulator table")
    a = p.parse_args()
    if a.fast_sim:
        bench_fast_sim(a.scenarios, a.steps, a.repeats)
        return
    rows = []
    for s in a.scenarios:
        gym_sps = trl_sps = 0.0
        for _ in range(a.repeats):  # alternate, keep the best of each: the machine is noisy
            gym_sps = max(gym_sps, bench_gym(s, a.steps))
            trl_sps = max(trl_sps, bench_torchrl(s, a.steps))
        n1, t1, steps1 = bench_rollouts(s, a.states, a.horizon)
        r1 = n1 / t1
        r2 = bench_rollouts_parallel(s, a.states, a.horizon, 2)
        bound = gym_sps / a.horizon
        rows.append((s, gym_sps, trl_sps, trl_sps / gym_sps, r1, bound, r1 / bound, steps1 / t1, r2, r2 / r1))
        print(f"done {s}", flush=True)
    head = ("scenario", "gym steps/s", "torchrl steps/s", "ratio", "rollout 1w", "bound", "1w/bound",
            "sim steps/s", "rollout 2w", "2w/1w")
    print(f"\nL = {a.horizon}, K = 1, {a.steps} env steps, {a.states} states x 5 actions per worker\n")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print(f"| {r[0]} | {r[1]:.1f} | {r[2]:.1f} | {r[3]:.2f} | {r[4]:.2f} | {r[5]:.2f} | {r[6]:.2f} | "
              f"{r[7]:.1f} | {r[8]:.2f} | {r[9]:.2f} |")


if __name__ == "__main__":
    main()
