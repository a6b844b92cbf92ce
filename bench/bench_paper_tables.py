"""Cells at a time on Ray: wall time of recipes/paper_tables.py with workers=1 vs workers=2 (the
embedded Ray's CPUs), same plan, and Ray's overhead per cell.

    python bench/bench_paper_tables.py [--frames 1024] [--frames-per-batch 256] [--num-envs 4]
        [--episodes 4] [--samples 200] [--vehicles 10] [--grounder-epochs 20] [--repeats 1] [--noop-tasks 8]
        [--scenarios merge [highway ...]]

Both runs use a fresh runs/artifacts/out directory each (nothing is reused) and the same plan:
Table 1 on ``--scenarios`` (default: merge) with GAPL, plain PPO, IDM/MOBIL and random, 1 seed; training with ``--num-envs``
envs, ``--frames`` frames, ``--samples`` warm-up samples of ``--vehicles`` vehicles, ``--episodes``
evaluation episodes, and every evaluation scored for its shaped return. That is, per scenario, 1 artifact
+ 2 training + 4 evaluation + 4 score cells (one scenario: a chain of artifact, GAPL training, evaluation and
score cells that two workers cannot shorten; more scenarios give the workers independent chains). The order of the two configurations alternates over
``--repeats``. The printed ratio is what ``estimate.parallel_speedup``
(:class:`gapl.experiments.plan.EstimateConfig`) assumes. Machine-dependent: the 2 cores here.

Ray's overhead per cell, two ways: (a) in the workers=1 run, the time :func:`gapl.experiments.runner.execute`
spent beyond the sum of the cells' own wall times (``result.json``'s ``wall_s``), per cell: Ray's start
and stop, the worker processes' start and imports (gapl, torch; a worker runs up to
``gapl.experiments.runner.CELLS_PER_WORKER`` cells), scheduling; (b) Ray alone: ``--noop-tasks``
chained no-op tasks on an embedded Ray, per task, with the cells' options (``max_calls=CELLS_PER_WORKER``,
the cells' ``runtime_env``) and with ``max_calls=1`` (a fresh worker process per task).

Busy cores: the machine's mean number of busy CPUs over each run (``/proc/stat``, all processes, Linux only;
other jobs on the machine count too). ``workers=1``'s figure bounds the speed-up a second worker can give:
at most ``cores / busy`` (training cells with ``multi_sync`` envs already run processes on both cores).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cpu_times() -> tuple[float, float] | None:
    """(busy, total) jiffies of all CPUs from ``/proc/stat``, or None where there is none."""
    try:
        fields = [float(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)  # idle + iowait
    return sum(fields) - idle, sum(fields)


def busy_cores(start: tuple[float, float] | None, end: tuple[float, float] | None) -> float:
    """Mean busy CPUs between two :func:`cpu_times` readings (NaN without ``/proc/stat``)."""
    if start is None or end is None or end[1] <= start[1]:
        return float("nan")
    return (end[0] - start[0]) / (end[1] - start[1]) * (os.cpu_count() or 1)


def run_plan(workers: int, root: Path, args) -> dict:
    b = "budgets.tiny"
    cmd = [sys.executable, str(ROOT / "recipes" / "paper_tables.py"), "budget=tiny", "tables=[table1]",
           f"workers={workers}", f"runs={root / 'runs'}", f"artifacts={root / 'art'}", f"out={root / 'out'}",
           f"llm.cache_path={root / 'c.sqlite'}", "progress=false",
           f"{b}.frames={args.frames}", f"{b}.frames_per_batch={args.frames_per_batch}", f"{b}.num_envs={args.num_envs}",
           f"{b}.eval_episodes={args.episodes}", f"{b}.eval_max_steps=null", f"{b}.warmup_samples={args.samples}",
           f"{b}.vehicles_count={args.vehicles}", f"{b}.grounder.max_epochs={args.grounder_epochs}",
           f"{b}.train_overrides={{}}", f"{b}.table1.methods=[gapl,ppo,idm_mobil,random]",
           f"{b}.table1.scenarios=[{','.join(args.scenarios)}]", f"{b}.table4.scenarios=[{args.scenarios[0]}]"]
    t0, c0 = time.perf_counter(), cpu_times()
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall, busy = time.perf_counter() - t0, busy_cores(c0, cpu_times())
    if res.returncode != 0:
        raise SystemExit(f"workers={workers} failed:\n{res.stdout[-2000:]}\n{res.stderr[-3000:]}")
    results = json.loads((root / "out" / "results.json").read_text())
    cells = {k: json.loads((Path(c["dir"]) / "result.json").read_text()) for k, c in results["cells"].items()
             if c["done"]}
    by_kind: dict[str, float] = {}
    for rec in cells.values():
        by_kind[rec["kind"]] = by_kind.get(rec["kind"], 0.0) + rec["wall_s"]
    return {"wall_s": wall, "execute_s": results["run"].get("execute_wall_s", 0.0), "cells": len(cells),
            "cell_s": sum(by_kind.values()), "by_kind": by_kind, "busy_cores": busy}


def noop(*_needed):
    return time.time()


def ray_task_overhead(n: int) -> dict:
    """Seconds per chained no-op task with the cells' ``max_calls`` and with a fresh worker process per
    task, and Ray's start and stop."""
    import ray

    from gapl.experiments.runner import CELLS_PER_WORKER

    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    start = time.perf_counter() - t0
    per_task = {}
    for name, calls in (("runner", CELLS_PER_WORKER), ("fresh", 1)):
        task = ray.remote(max_calls=calls)(noop).options(num_cpus=1,
                                                          runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
        ray.get(task.remote())  # the runtime env's first setup
        t0 = time.perf_counter()
        ref = None
        for _ in range(n):
            ref = task.remote(*([ref] if ref is not None else []))
        ray.get(ref)
        per_task[name] = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    ray.shutdown()
    return {"start_s": start, "per_task_s": per_task["runner"], "fresh_per_task_s": per_task["fresh"],
            "stop_s": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1024)
    ap.add_argument("--frames-per-batch", type=int, default=256)
    ap.add_argument("--num-envs", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--vehicles", type=int, default=10)
    ap.add_argument("--grounder-epochs", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--noop-tasks", type=int, default=8)
    ap.add_argument("--scenarios", nargs="+", default=["merge"], choices=["highway", "merge", "roundabout", "intersection"],
                    help="Table 1's scenarios (one artifact and two training cells each)")
    args = ap.parse_args()
    rows = []
    for r in range(args.repeats):
        for workers in ((1, 2) if r % 2 == 0 else (2, 1)):
            with tempfile.TemporaryDirectory() as d:
                m = run_plan(workers, Path(d), args)
            rows.append((workers, m))
            print(f"workers={workers}: {m['wall_s']:.0f} s wall ({m['execute_s']:.0f} s running cells), "
                  f"{m['busy_cores']:.2f} busy cores, {m['cells']} "
                  f"cells, {m['cell_s']:.0f} s of cell time "
                  f"({', '.join(f'{k} {v:.0f} s' for k, v in sorted(m['by_kind'].items()))})", flush=True)
    best = {w: min((m for ww, m in rows if ww == w), key=lambda m: m["wall_s"]) for w in (1, 2)}
    print()
    print("| workers | wall [s] (best of repeats) | running cells [s] | busy cores | cells | sum of cell wall times [s] |")
    print("|---:|---:|---:|---:|---:|---:|")
    for w in (1, 2):
        m = best[w]
        print(f"| {w} | {m['wall_s']:.0f} | {m['execute_s']:.0f} | {m['busy_cores']:.2f} | {m['cells']} | "
              f"{m['cell_s']:.0f} |")
    print(f"\nspeed-up of workers=2 over workers=1 (wall, same plan, same run): "
          f"{best[1]['wall_s'] / best[2]['wall_s']:.2f}x (running cells only: "
          f"{best[1]['execute_s'] / best[2]['execute_s']:.2f}x)")
    one = best[1]
    print(f"bound on that speed-up from workers=1's busy cores: {(os.cpu_count() or 1) / one['busy_cores']:.2f}x "
          f"({os.cpu_count()} cores)")
    print(f"overhead per cell, workers=1 (running cells - sum of cell times) / cells: "
          f"{(one['execute_s'] - one['cell_s']) / one['cells']:.2f} s")
    ov = ray_task_overhead(args.noop_tasks)
    print(f"Ray alone: {ov['per_task_s']:.3f} s per chained no-op task with the cells' options, "
          f"{ov['fresh_per_task_s']:.2f} s in a fresh worker process each; embedded Ray start {ov['start_s']:.1f} s, "
          f"stop {ov['stop_s']:.1f} s")


if __name__ == "__main__":
    main()
