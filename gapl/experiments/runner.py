"""Running the cells of the paper's tables: :func:`run_cell` (one cell in a Ray worker process) and
:func:`execute` (every unfinished cell as a Ray task, dependencies first).

:func:`run_cell` takes a cell's picklable spec (:meth:`gapl.experiments.plan.Cell.spec`) and writes
``<dir>/result.json`` atomically; :func:`execute` is the only code that knows how cells are
scheduled. Each cell is one Ray task that declares the CPUs it uses (:func:`cell_cpus`) and takes the
tasks of the cells it needs as arguments, so Ray starts it after them; where Ray runs (embedded or a
cluster): :mod:`gapl.experiments.ray_cluster`. A worker process runs up to :data:`CELLS_PER_WORKER`
cells one after another, so the imports (torch, torchrl, highway-env, litellm: seconds) are paid once
per worker rather than once per cell; every cell sets its threads at its start and seeds what it
draws from its own config, so its result does not depend on the cells its worker ran before.
A task whose worker dies is retried (``retries`` times), and the retry resumes: finished cells are
reused and training cells run with ``resume=true`` (from their last checkpoint).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import socket
import time
import uuid
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gapl.io import atomic_write_bytes, atomic_write_json

if TYPE_CHECKING:  # a cell's worker process imports this module before it sets its threads: no torch here
    from gapl.experiments.plan import Cell


def _init_cell_process(threads: int) -> None:
    """A cell process's start: ``threads`` torch/OMP threads, warnings off (env worker processes too)."""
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
    """Run one cell in this process; writes ``<dir>/result.json`` atomically and returns it. The cell's
    lock is released when it ends, also when it raises (the process may run more cells)."""
    from gapl.locks import DirLock

    out = Path(spec["dir"])
    # its own lock file: a training cell's train.run locks the same directory as its run directory
    with DirLock(out, what=f"cell {spec['key']}", name=".cell.lock"):
        return _run_cell_locked(spec, out)


def _run_cell_locked(spec: dict[str, Any], out: Path) -> dict[str, Any]:
    from gapl.decision import train
    from gapl.evaluation import evaluate, shaped_return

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
    return {"key": spec["key"], "wall_s": record["wall_s"]}


def cell_cpus(cell: Cell, threads: int) -> int:
    """The CPUs a cell's Ray task declares: an artifact its warm-up worker processes
    (``warmup.workers``), a training run its torch threads or its env worker processes, whichever is more
    (:meth:`gapl.decision.pipeline.CollectorConfig.processes`: ``collector.kind=multi_sync`` with 4 envs
    steps them in 2 processes while the main process waits, and updates while they wait), an evaluation or
    a score one."""
    if cell.kind == "artifact":
        return max(1, int(cell.config["warmup"]["workers"]))
    if cell.kind != "train":
        return 1
    from gapl.config import from_mapping
    from gapl.decision.pipeline import CollectorConfig

    collector = from_mapping(CollectorConfig, cell.config["collector"], "collector")
    return max(threads, collector.processes(int(cell.config["ppo"]["num_envs"])))


def cell_threads(workers: int) -> int:
    """Torch/OMP threads of every cell process: 1 when cells run side by side (``workers > 1``), else 2."""
    return 1 if workers > 1 else 2


CELLS_PER_WORKER = 16
"""Cells one Ray worker process runs (``max_calls``) before Ray replaces it with a fresh one: the
imports are paid once per worker, and what a long plan's worker may accumulate (memory) is bounded."""

WORKER_FILE = "worker.json"
"""``<cell dir>/worker.json``: the process running the cell's task (pid, host, node IP, the driver run
and attempt number, start time), written when the task starts."""


def _mark_worker(cell_dir: str, run_id: str) -> None:
    """Write ``<cell_dir>/worker.json``; the attempt counts the tasks of this driver run (``run_id``)."""
    import ray

    path = Path(cell_dir) / WORKER_FILE
    try:
        prev = json.loads(path.read_text())
    except (OSError, ValueError):
        prev = {}
    attempt = prev.get("attempt", 0) + 1 if prev.get("run") == run_id else 1
    atomic_write_json(path, {"run": run_id, "attempt": attempt, "pid": os.getpid(), "host": socket.gethostname(),
                             "node_ip": ray.util.get_node_ip_address(),
                             "started": _dt.datetime.now().isoformat(timespec="seconds")})


def _cell_task(spec: dict[str, Any], threads: int, cwd: str, run_id: str, *needed: Any) -> dict[str, Any]:
    """One cell as a Ray task (``needed``: the results of the cells it needs, passed so that Ray runs it
    after them); in the driver's working directory, ``threads`` torch threads."""
    os.chdir(cwd)
    _init_cell_process(threads)
    _mark_worker(spec["dir"], run_id)
    return run_cell(spec)


def _failure(err: BaseException, retries: int) -> str:
    """What the report says about a failed task."""
    import ray.exceptions as rex

    if isinstance(err, rex.RayTaskError):
        cause = err.cause if isinstance(err.cause, BaseException) else err
        return f"{type(cause).__name__}: {cause}"
    if isinstance(err, (rex.WorkerCrashedError, rex.NodeDiedError, rex.ObjectLostError)):
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        return f"its worker died ({retries} retries used): {type(err).__name__}: {first}"
    return f"{type(err).__name__}: {err}"


def execute(cells: dict[str, Cell], keys: list[str], cfg: dict[str, Any], log) -> dict[str, Any]:
    """Run the unfinished ``keys`` as Ray tasks (dependencies first), up to :data:`CELLS_PER_WORKER` per worker process.

    Where: :func:`gapl.experiments.ray_cluster.connect` (``cluster.address``; embedded with ``workers``
    CPUs by default). A cell whose worker dies is retried up to ``retries`` times; a cell that raises is
    not retried, the cells that need it are not run ("a cell it needs failed"), independent cells go on.
    One tqdm bar (``progress``) counts the cells, its postfix the running, finished and failed ones.
    Ctrl-C cancels the unfinished tasks, stops Ray and re-raises ``KeyboardInterrupt``; finished cells
    keep their ``result.json`` and are reused by a rerun. Returns ``{ran, skipped, failed, wall_s}``
    (``failed``: cell -> why).
    """
    from tqdm import tqdm

    from gapl.experiments.ray_cluster import ClusterConfig, connect

    todo = [k for k in keys if not cells[k].done]
    skipped = len(keys) - len(todo)
    if not todo:
        return {"ran": 0, "skipped": skipped, "failed": {}, "wall_s": 0.0}
    cluster = ClusterConfig.from_dict(cfg.get("cluster"))
    retries = cfg.get("retries", 2)
    threads = cell_threads(cfg["workers"])
    run_id = uuid.uuid4().hex
    env = {"OMP_NUM_THREADS": str(threads),
           "LITELLM_LOCAL_MODEL_COST_MAP": os.environ.get("LITELLM_LOCAL_MODEL_COST_MAP", "True"),
           "PYTHONWARNINGS": "ignore::DeprecationWarning,ignore::FutureWarning"}
    t0 = time.time()
    finished: list[str] = []
    errors: dict[str, str] = {}
    say = tqdm.write if cfg["progress"] else log
    with connect(cluster, cfg["workers"]) as info:
        import ray

        bar = tqdm(total=len(todo), desc="cells", unit="cell", disable=not cfg["progress"], dynamic_ncols=True)

        task = ray.remote(max_calls=CELLS_PER_WORKER)(_cell_task)
        refs: dict[str, Any] = {}
        for k in todo:  # dependencies first (plan.needed's order)
            needed = [refs[d] for d in cells[k].deps if d in refs]
            cpus = min(cell_cpus(cells[k], threads), max(1, int(info["max_node_cpus"])))
            refs[k] = task.options(num_cpus=cpus, max_retries=retries, retry_exceptions=False, name=k,
                                   runtime_env={"env_vars": env}).remote(cells[k].spec(), threads, os.getcwd(),
                                                                         run_id, *needed)
        key_of = {ref: k for k, ref in refs.items()}
        pending = set(refs.values())
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    pending.discard(ref)
                    k = key_of[ref]
                    try:
                        res = ray.get(ref)
                    except Exception as err:  # noqa: BLE001 - the report says why
                        errors[k] = _failure(err, retries)
                        if not any(d in errors for d in cells[k].deps):
                            say(f"FAILED {k}: {errors[k]}")
                        continue
                    finished.append(k)
                    left = sum(cells[key_of[r]].estimate_s for r in pending)
                    say(f"[{len(finished) + skipped}/{len(keys)}] {k}: {res['wall_s']:.0f} s (elapsed "
                        f"{(time.time() - t0) / 60:.1f} min; left: ~{left / 60:.0f} min of estimated single-cell "
                        "time)")
                bar.n = len(finished) + len(errors)
                bar.set_postfix(running=_running(cells, key_of, pending, run_id, finished), finished=len(finished),
                                failed=len(errors), refresh=True)
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            bar.close()
            say(f"interrupted: {len(finished)} cells finished in this run, {len(pending)} cancelled; finished "
                "cells are kept and a rerun reuses them")
            raise
        finally:
            bar.close()
    failed = {}
    for k in todo:  # in dependency order: a cell failed because a cell it needs failed, or for its own reason
        if k in errors:
            failed[k] = "a cell it needs failed" if any(d in failed for d in cells[k].deps) else errors[k]
    return {"ran": len(finished), "skipped": skipped, "failed": failed, "wall_s": round(time.time() - t0, 1)}


def _running(cells: dict[str, Cell], key_of: dict, pending: set, run_id: str, finished: list[str]) -> int:
    """Cells whose task has started in this driver run (``worker.json``) and not ended."""
    done = set(finished)
    n = 0
    for ref in pending:
        c = cells[key_of[ref]]
        if not all(d in done or cells[d].done for d in c.deps):
            continue
        try:
            n += json.loads((c.dir / WORKER_FILE).read_text()).get("run") == run_id
        except (OSError, ValueError):
            pass
    return n
