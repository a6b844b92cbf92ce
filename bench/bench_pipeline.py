"""Pipeline speed: PPO training frames/s of recipes/gapl_ppo.py per collector.kind, plain PPO vs the GAPL stack.

    python bench/bench_pipeline.py [--scenarios highway merge roundabout intersection] [--frames 768]

For each scenario, the main job's training loop (``gapl.decision.train.train``: collection + GAE + the PPO /
distiller update, checkpoints) runs with the yaml defaults (4 envs, 256 frames per batch, 4 epochs,
minibatch 128) for preset ``wo_distiller`` (plain PPO) and ``gapl`` (LLM stage + grounder + distiller
+ shaped reward), each with ``collector.kind=single`` (one Collector over ParallelEnv, the whole
stack in the main process) and ``collector.kind=multi_sync`` (the default), interleaved in one run.
Training frames/s is measured from the end of the first batch to the end of the last (steady state:
the worker start-up and the first batch are left out; the start-up is printed apart).
The LLM backend is gapl-rules/v1 (rule-based, not a language model) with a fresh cache per run, so
every state is evaluated (a cache miss and one in-process litellm call, or a hit where a state repeats).
The grounder is randomly initialised at the default size (its cost does not depend on the weights).
Goals (issue 15): multi_sync plain >= 1.7x single plain, multi_sync gapl >= 0.85x multi_sync plain.
Also the actor's decision latency at batch 1 (one observation stack [4, N, 5]), 1 thread, median.

    python bench/bench_pipeline.py --ratio-repeats R [--scenarios highway] [--frames 768]

instead runs plain PPO and GAPL under ``multi_sync`` alternately R times per scenario and prints the
GAPL / plain ratio of each pair and their median (one pair's ratio moves with the machine's load;
``--gapl-effects batch step``: one GAPL run per ``collector.effects`` value in each round;
``--frozen-policy``: ``ppo.lr=0``, the initial policy in every run), and
the steady-state CPU time per frame of the main process and its workers (``/proc``): plain CPU / GAPL CPU
is the ratio a CPU-bound run would reach with both cores kept busy. On a shared VM the CPU time per frame
moves too (docs/benchmarks.md), so read medians over pairs either way.

    python bench/bench_pipeline.py --ray [--scenarios highway] [--presets wo_distiller gapl]

instead compares ``collector.backend=ray`` (TorchRL's RayCollector on an embedded Ray, 2 actors and
1 actor) with the local ``multi_sync`` collector (2 workers); goals (issue 18): ray 2 actors >= 0.9x
local, >= 1.7x ray 1 actor.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
import warnings
from pathlib import Path

warnings.filterwarnings("ignore")
ROOT = Path(__file__).resolve().parents[1]


def _cpu_seconds() -> float:
    """CPU time (user + system) of this process and of its live ``multiprocessing`` children (the
    ``multi_sync`` workers), from ``/proc``; a child that has gone counts 0."""
    import multiprocessing

    tick = os.sysconf("SC_CLK_TCK")
    total = time.process_time()
    for child in multiprocessing.active_children():
        try:
            fields = Path(f"/proc/{child.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime (fields 14 and 15 of stat)
    return total


class _Clock:
    """A ``gapl.decision.train.train`` logger that notes when each batch ends (wall clock and CPU time)."""

    def __init__(self):
        self.marks: list[tuple[int, float, float]] = []
        self.episodes = 0  # episodes that ended in the steady-state batches (after the first)

    def log(self, row, step):
        if self.marks:
            self.episodes += int(row["episodes"])
        self.marks.append((int(step), time.perf_counter(), _cpu_seconds()))

    def close(self):
        pass


def _recipe():
    from gapl.decision import train

    return train


def train_fps(recipe, scenario: str, preset: str, kind: str, frames: int, tmp: Path, ckpt: Path,
              *collector: str) -> tuple[float, float, float, int]:
    """(steady-state training frames/s, seconds from the start to the end of the first batch, steady-state
    CPU ms per frame of the main process and its local workers, episodes ended in the steady-state batches);
    ``collector``: more overrides (``collector.*``, e.g. ``collector.backend=ray``, whose actors' CPU time is
    not counted, or any other key of the recipe's config)."""
    import torch
    from omegaconf import OmegaConf

    from gapl.config import load_recipe_config

    base = load_recipe_config(ROOT / "recipes" / "config" / "gapl_ppo.yaml")  # schema defaults + the YAML
    base.pop("hydra", None)
    run = tmp / "-".join([scenario, preset, kind, *(c.split(".", 1)[-1] for c in collector)])
    cfg = OmegaConf.to_container(OmegaConf.merge(base, OmegaConf.from_dotlist([
        f"scenario={scenario}", f"preset={preset}", f"collector.kind={kind}", f"ppo.total_frames={frames}",
        f"out={run}", "progress=false", f"llm.cache_path={run / 'llm.sqlite'}", f"checkpoint_every={10**6}",
        *collector])), resolve=True)
    cfg = recipe.validate(cfg)
    run.mkdir(parents=True)
    clock = _Clock()
    t0 = time.perf_counter()
    recipe.train(cfg, ckpt, (torch.zeros(4), torch.ones(4)), run, logger=clock)
    (f0, t1, c1), (f1, t2, c2) = clock.marks[0], clock.marks[-1]
    return (f1 - f0) / (t2 - t1), t1 - t0, 1e3 * (c2 - c1) / (f1 - f0), clock.episodes


def main():
    import torch

    from gapl.decision.policy import make_actor_critic

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=["highway", "merge", "roundabout", "intersection"])
    p.add_argument("--frames", type=int, default=768, help="training frames per run (3 batches of 256)")
    p.add_argument("--ray", action="store_true", help="instead: collector.backend=ray with 1 and 2 actors against "
                   "the local multi_sync collector (2 workers), for --presets")
    p.add_argument("--presets", nargs="+", default=["wo_distiller", "gapl"], help="with --ray")
    p.add_argument("--ratio-repeats", type=int, default=0, metavar="R",
                   help="instead: R alternating multi_sync runs of plain PPO and GAPL per scenario, and the "
                        "GAPL / plain ratio of each pair with their median")
    p.add_argument("--frozen-policy", action="store_true",
                   help="with --ratio-repeats: ppo.lr=0 ppo.distiller_lr=0, so every run drives the initial policy and "
                        "the envs reset about as often in every run (the episode counts are printed; the sampled "
                        "actions still differ between presets)")
    p.add_argument("--gapl-effects", nargs="+", default=["auto"], choices=["auto", "batch", "step"],
                   help="with --ratio-repeats: the GAPL runs' collector.effects (one GAPL run per value and round)")
    a = p.parse_args()
    if a.ray:
        return ray_table(a)
    if a.ratio_repeats:
        return ratio_table(a)
    tmp = Path(tempfile.mkdtemp(prefix="bench-pipeline-"))
    recipe = _recipe()
    rows = []
    for scenario in a.scenarios:
        ckpt = _grounder(tmp, scenario)
        r = {}
        for preset in ("wo_distiller", "gapl"):
            for kind in ("single", "multi_sync"):
                r[preset, kind] = train_fps(recipe, scenario, preset, kind, a.frames, tmp, ckpt)
                print(f"{scenario} {preset} {kind}: {r[preset, kind][0]:.1f} frames/s "
                      f"(start-up + first batch {r[preset, kind][1]:.1f} s)", flush=True)
        rows.append((scenario, r))
    print(_setup_line(a.frames, ""))
    print("| scenario | plain, single | plain, multi_sync | speed-up | GAPL, single | GAPL, multi_sync | speed-up "
          "| GAPL / plain (multi_sync) |\n|---|---|---|---|---|---|---|---|")
    for scenario, r in rows:
        ps, pm = r["wo_distiller", "single"][0], r["wo_distiller", "multi_sync"][0]
        gs, gm = r["gapl", "single"][0], r["gapl", "multi_sync"][0]
        print(f"| {scenario} | {ps:.1f} | {pm:.1f} | {pm / ps:.2f}x | {gs:.1f} | {gm:.1f} | {gm / gs:.2f}x | "
              f"{gm / pm:.2f} |")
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
    print(f"\n| actor decision latency, batch 1, 1 thread | median {statistics.median(ts):.3f} ms | "
          f"p90 {sorted(ts)[int(0.9 * len(ts))]:.3f} ms |")


def _setup_line(frames: int, collector: str) -> str:
    """The line under a table: the runs' sizes and the load average when they ended."""
    load = os.getloadavg()
    return (f"\n{frames} training frames per run, {collector}4 envs, 256 frames per batch; load average at the end "
            f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1/5/15 min) on {os.cpu_count()} cores\n")


def _grounder(tmp: Path, scenario: str) -> Path:
    """A randomly initialised grounder checkpoint of the default size for ``scenario``."""
    from gapl.envs import FEATURES
    from gapl.grounder.model import GrounderConfig, build_grounder
    from gapl.grounder.train import save_grounder

    ckpt = tmp / f"g-{scenario}.pt"
    save_grounder(ckpt, build_grounder(GrounderConfig()), {"scenario": scenario, "features": list(FEATURES)})
    return ckpt


def ratio_table(a) -> None:
    """Issue 15's GAPL / plain ratio under ``multi_sync``, on a noisy machine: ``--ratio-repeats`` rounds of
    runs (plain PPO, then GAPL with each ``--gapl-effects``, the order rotated every round), the ratio of each
    GAPL run to its round's plain run, and the median ratio."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-ratio-"))
    recipe = _recipe()
    frozen = ("ppo.lr=0", "ppo.distiller_lr=0") if a.frozen_policy else ()
    variants = [("plain", "wo_distiller", frozen)] + [
        (f"GAPL, effects={e}", "gapl", (*frozen, f"collector.effects={e}")) for e in a.gapl_effects]
    rows = []
    for scenario in a.scenarios:
        ckpt = _grounder(tmp, scenario)
        fps, cpu, eps = ({v[0]: [] for v in variants} for _ in range(3))
        for rep in range(a.ratio_repeats):
            order = variants[rep % len(variants):] + variants[:rep % len(variants)]
            for name, preset, overrides in order:
                f, _, ms, episodes = train_fps(recipe, scenario, preset, "multi_sync", a.frames, tmp / f"r{rep}",
                                               ckpt, *overrides)
                fps[name].append(f)
                cpu[name].append(ms)
                eps[name].append(episodes)
            print(f"{scenario} round {rep + 1}: " + ", ".join(
                f"{n} {fps[n][-1]:.1f} frames/s ({cpu[n][-1]:.2f} CPU ms/frame, {eps[n][-1]} episodes)"
                for n, _, _ in variants)
                + "; GAPL / plain " + ", ".join(f"{fps[n][-1] / fps['plain'][-1]:.3f}" for n, _, _ in variants[1:]),
                flush=True)
        rows.append((scenario, fps, cpu))
    print(_setup_line(a.frames, "multi_sync (2 workers), " + ("frozen policy (ppo.lr=0), " if frozen else "")))
    print("| scenario | runs | rounds | frames/s (median) | GAPL / plain per round | median ratio | CPU ms per frame "
          "(median) |\n|---|---|---|---|---|---|---|")
    for scenario, fps, cpu in rows:
        for name, _, _ in variants:
            ratios = [g / p for p, g in zip(fps["plain"], fps[name], strict=True)]
            ratio = "" if name == "plain" else f"{', '.join(f'{r:.2f}' for r in ratios)} | **{statistics.median(ratios):.2f}**"
            print(f"| {scenario} | {name} | {len(fps[name])} | {statistics.median(fps[name]):.1f} | "
                  f"{ratio or ' | '} | {statistics.median(cpu[name]):.2f} |")


def ray_table(a) -> None:
    """Issue 18's training table: frames/s of ``collector.backend=ray`` (2 actors, 1 actor) and of the
    local ``multi_sync`` collector (2 workers), interleaved per scenario and preset (Ray start-up
    and the first batch left out, as above)."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-ray-collector-"))
    recipe = _recipe()
    setups = {"local multi_sync, 2 workers": ("collector.workers=2",),
              "ray, 2 actors": ("collector.backend=ray", "collector.workers=2"),
              "ray, 1 actor": ("collector.backend=ray", "collector.workers=1")}
    rows = []
    for scenario in a.scenarios:
        ckpt = _grounder(tmp, scenario)
        for preset in a.presets:
            r = {}
            for name, overrides in setups.items():
                r[name] = train_fps(recipe, scenario, preset, "multi_sync", a.frames, tmp, ckpt, *overrides)
                print(f"{scenario} {preset} {name}: {r[name][0]:.1f} frames/s (start-up + first batch "
                      f"{r[name][1]:.1f} s)", flush=True)
            rows.append((scenario, preset, r))
    print(_setup_line(a.frames, ""))
    print("| scenario | preset | local multi_sync, 2 workers | ray, 2 actors | ray, 1 actor | ray 2 / local | "
          "ray 2 / ray 1 | start-up + 1st batch (local / ray 2) |\n|---|---|---|---|---|---|---|---|")
    for scenario, preset, r in rows:
        lo, r2, r1 = (r[k][0] for k in setups)
        print(f"| {scenario} | {preset} | {lo:.1f} | {r2:.1f} | {r1:.1f} | {r2 / lo:.2f}x | {r2 / r1:.2f}x | "
              f"{r['local multi_sync, 2 workers'][1]:.1f} s / {r['ray, 2 actors'][1]:.1f} s |")


if __name__ == "__main__":
    main()
