"""Cells at a time: wall time of recipes/paper_tables.py with workers=1 vs workers=2, same plan.

    python bench/bench_paper_tables.py [--frames 1024] [--episodes 4] [--samples 200] [--repeats 1]

Both runs use a fresh runs/artifacts/out directory each (nothing is reused) and the same small plan:
Table 1 on merge with GAPL, plain PPO, IDM/MOBIL and random, 1 seed; training with the recipe's
4 envs (``ppo.num_envs``, as in the small budget), ``--frames`` frames, ``--samples`` warm-up samples
(10 vehicles), ``--episodes`` evaluation episodes, and every evaluation scored for its shaped return.
That is 1 artifact + 2 training + 4 evaluation + 4 score cells. The order of the two configurations
alternates over ``--repeats``. The printed ratio is what ``estimate.parallel_speedup`` in
``recipes/config/paper_tables.yaml`` assumes (1.4). Machine-dependent: the 2 cores here. The pool it
measures: :func:`gapl.experiments.runner.execute`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_plan(workers: int, root: Path, args) -> dict:
    b = "budgets.tiny"
    cmd = [sys.executable, str(ROOT / "recipes" / "paper_tables.py"), "budget=tiny", "tables=[table1]",
           f"workers={workers}", f"runs={root / 'runs'}", f"artifacts={root / 'art'}", f"out={root / 'out'}",
           f"llm.cache_path={root / 'c.sqlite'}", "progress=false",
           f"{b}.frames={args.frames}", f"{b}.frames_per_batch=256", f"{b}.num_envs=4",
           f"{b}.eval_episodes={args.episodes}", f"{b}.eval_max_steps=null", f"{b}.warmup_samples={args.samples}",
           f"{b}.vehicles_count=10", f"{b}.grounder.max_epochs=20", f"{b}.train_overrides={{}}",
           f"{b}.table1.methods=[gapl,ppo,idm_mobil,random]", f"{b}.table1.scenarios=[merge]",
           f"{b}.table4.scenarios=[merge]"]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"workers={workers} failed:\n{res.stdout[-2000:]}\n{res.stderr[-3000:]}")
    results = json.loads((root / "out" / "results.json").read_text())
    cells = {k: json.loads((Path(c["dir"]) / "result.json").read_text()) for k, c in results["cells"].items()
             if c["done"]}
    by_kind: dict[str, float] = {}
    for rec in cells.values():
        by_kind[rec["kind"]] = by_kind.get(rec["kind"], 0.0) + rec["wall_s"]
    return {"wall_s": wall, "cells": len(cells), "cell_s": sum(by_kind.values()), "by_kind": by_kind}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1024)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()
    rows = []
    for r in range(args.repeats):
        for workers in ((1, 2) if r % 2 == 0 else (2, 1)):
            with tempfile.TemporaryDirectory() as d:
                m = run_plan(workers, Path(d), args)
            rows.append((workers, m))
            print(f"workers={workers}: {m['wall_s']:.0f} s wall, {m['cells']} cells, {m['cell_s']:.0f} s of cell time "
                  f"({', '.join(f'{k} {v:.0f} s' for k, v in sorted(m['by_kind'].items()))})", flush=True)
    best = {w: min(m["wall_s"] for ww, m in rows if ww == w) for w in (1, 2)}
    print()
    print("| workers | wall [s] (best of repeats) | cells | sum of cell wall times [s] |")
    print("|---:|---:|---:|---:|")
    for w in (1, 2):
        m = min((m for ww, m in rows if ww == w), key=lambda m: m["wall_s"])
        print(f"| {w} | {best[w]:.0f} | {m['cells']} | {m['cell_s']:.0f} |")
    print(f"\nspeed-up of workers=2 over workers=1 (wall, same plan, same run): {best[1] / best[2]:.2f}x")


if __name__ == "__main__":
    main()
