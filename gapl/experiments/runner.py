"""Running the cells of the paper's tables: :func:`run_cell` (one cell in a fresh process) and
:func:`execute` (the process pool: ``workers`` cells at a time, dependencies first).

:func:`run_cell` takes a cell's picklable spec (:meth:`gapl.experiments.plan.Cell.spec`) and writes
``<dir>/result.json`` atomically; :func:`execute` is the only code that knows how cells are
scheduled, so another scheduler replaces it alone.
"""

from __future__ import annotations

import concurrent.futures as cf
import datetime as _dt
import json
import os
import time
import warnings
from pathlib import Path
from typing import Any

from gapl.experiments.plan import Cell
from gapl.io import atomic_write_bytes, atomic_write_json


def _init_cell_process(threads: int) -> None:
    """A pool process's start: ``threads`` torch/OMP threads, warnings off (env worker processes too)."""
    os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ["PYTHONWARNINGS"] = "ignore::DeprecationWarning,ignore::FutureWarning"  # env worker processes too
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(threads)


def seed_chunks(src: str, dst: str) -> int:
    """Copy the finished warm-up episodes of a smaller dataset into a larger one (same identity)."""
    src_p, dst_p = Path(src), Path(dst)
    if (dst_p / "meta.json").exists() or not (src_p / "warmup_config.json").exists():
        return 0
    ident = json.loads((src_p / "warmup_config.json").read_text())
    if (dst_p / "warmup_config.json").exists() and json.loads((dst_p / "warmup_config.json").read_text()) != ident:
        return 0
    n = 0
    for chunk in sorted((src_p / "chunks").glob("ep*.npz")):
        target = dst_p / "chunks" / chunk.name
        if not target.exists():
            atomic_write_bytes(target, chunk.read_bytes())
            n += 1
    return n


def run_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one cell in this (fresh) process; writes ``<dir>/result.json`` atomically and returns it."""
    from gapl.decision import train
    from gapl.evaluation import evaluate, shaped_return
    from gapl.locks import DirLock

    out = Path(spec["dir"])
    # its own lock file: a training cell's train.run locks the same directory as its run directory
    lock = DirLock(out, what=f"cell {spec['key']}", name=".cell.lock").acquire()
    atomic_write_json(out / "cell.json", {"key": spec["key"], "config": spec["config"], "command": spec["command"]})
    t0 = time.time()
    cfg = json.loads(json.dumps(spec["config"]))
    if spec["kind"] == "artifact":
        seeded = seed_chunks(spec["meta"]["seed_chunks_from"], cfg["warmup"]["out"]) \
            if spec["meta"].get("seed_chunks_from") else 0
        data, meta = train.stage_warmup(cfg)
        ckpt = train.stage_grounder(cfg, data, meta)
        result = {"warmup": cfg["warmup"]["out"], "grounder": str(ckpt), "states": meta["states"],
                  "chunks_reused": seeded}
    elif spec["kind"] == "train":
        result = train.run(cfg)
        result["history"] = json.loads((out / "history.json").read_text()) if (out / "history.json").exists() else []
        result["checkpoint"] = str(out / "checkpoint.pt")
    else:
        summary = evaluate.run(cfg) if spec["kind"] == "eval" else shaped_return.run(cfg)
        result = {k: summary[k] for k in ("planner", "scenario", "n_episodes", "seeds", "collision_rate",
                                          "success_rate", "per_seed", "across_seeds", "ci95", "actions",
                                          "collision_free", "provenance")}
    record = {"key": spec["key"], "kind": spec["kind"], "meta": spec["meta"], "command": spec["command"],
              "wall_s": round(time.time() - t0, 1), "finished": _dt.datetime.now().isoformat(timespec="seconds"),
              "result": result}
    atomic_write_json(out / "result.json", record)
    lock.release()
    return {"key": spec["key"], "wall_s": record["wall_s"]}


def execute(cells: dict[str, Cell], keys: list[str], cfg: dict[str, Any], log) -> dict[str, Any]:
    """Run the unfinished ``keys`` (dependencies first), ``workers`` at a time, each in a fresh process."""
    import multiprocessing as mp

    todo = [k for k in keys if not cells[k].done]
    skipped = len(keys) - len(todo)
    failed: dict[str, str] = {}
    finished: list[str] = []
    if not todo:
        return {"ran": 0, "skipped": skipped, "failed": failed}
    threads = 1 if cfg["workers"] > 1 else 2
    t0 = time.time()
    with cf.ProcessPoolExecutor(cfg["workers"], mp_context=mp.get_context("spawn"), max_tasks_per_child=1,
                                initializer=_init_cell_process, initargs=(threads,)) as pool:
        running: dict[cf.Future, str] = {}
        pending = list(todo)
        while pending or running:
            for k in list(pending):
                if len(running) >= cfg["workers"]:
                    break
                deps = cells[k].deps
                if any(d in failed for d in deps):
                    failed[k] = "a cell it needs failed"
                    pending.remove(k)
                elif all(cells[d].done for d in deps):
                    running[pool.submit(run_cell, cells[k].spec())] = k
                    pending.remove(k)
            if not running:
                break
            done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                k = running.pop(fut)
                try:
                    res = fut.result()
                    finished.append(k)
                    left = sum(cells[x].estimate_s for x in (*pending, *running.values()))
                    log(f"[{len(finished) + skipped}/{len(keys)}] {k}: {res['wall_s']:.0f} s (elapsed "
                        f"{(time.time() - t0) / 60:.1f} min; left: ~{left / 60:.0f} min of estimated single-cell time)",
                        flush=True)
                except Exception as err:  # keep the other cells going; report at the end
                    failed[k] = f"{type(err).__name__}: {err}"
                    log(f"FAILED {k}: {failed[k]}")
    for k in pending:
        failed.setdefault(k, "not run")
    return {"ran": len(finished), "skipped": skipped, "failed": failed, "wall_s": round(time.time() - t0, 1)}
