"""gapl.experiments.runner and ray_cluster: the paper's cells as Ray tasks, and the main job's
``collector.backend=ray`` on the same cluster (real Ray, no mocks).

The cluster tests start a real two-node Ray cluster on loopback addresses (two ``ray start --block``
processes with one CPU each, token authentication, a free port), run a tiny plan through
``cluster.address=...`` while killing the worker process of its training cell, and compare every
cell's result with the same plan run on the embedded Ray. The cluster is ended by stopping the two
``ray start`` processes this test started (their process groups), not with ``ray stop``, which
stops every Ray process of the user on the machine.
"""

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
import torch

from gapl.config import ConfigError
from gapl.experiments import ray_cluster
from gapl.experiments.ray_cluster import ClusterConfig, cluster_estimate

ROOT = Path(__file__).resolve().parents[2]
RAY = str(Path(sys.executable).with_name("ray"))
TINY_PLAN = ("budget=tiny", "tables=[table1]", "budgets.tiny.table1.methods=[gapl,idm_mobil]", "workers=2")
"""6 cells: the artifact, one GAPL training run, the evaluations of GAPL and IDM/MOBIL, their shaped-return scores."""


def cli(root: Path, *extra: str) -> list[str]:
    return [sys.executable, str(ROOT / "recipes" / "paper_tables.py"), *TINY_PLAN, f"runs={root / 'runs'}",
            f"artifacts={root / 'art'}", f"out={root / 'out'}", f"llm.cache_path={root / 'c.sqlite'}",
            "progress=false", *extra]


# ------------------------------------------------------------------------------ config, estimate


@pytest.mark.parametrize("values,match", [
    ({"address": "nonsense"}, "cluster.address='nonsense' is not a Ray address; allowed values: "),
    ({"address": "ray://host"}, "cluster.address='ray://host' is not a Ray address"),
    ({"address": "h:99999"}, "cluster.address='h:99999' is not a Ray address"),
    ({"nodes": 0}, "cluster.nodes=0"),
    ({"dashboard": "yes"}, "cluster.dashboard='yes' is not allowed"),
    ({"adress": "auto"}, "cluster has no key 'adress'|allowed keys"),
])
def test_cluster_config_errors_name_the_field(values, match):
    with pytest.raises(ConfigError, match=match):
        ClusterConfig.from_dict(values)


def test_cluster_config_addresses_and_defaults():
    assert ClusterConfig.from_dict(None) == ClusterConfig() and ClusterConfig().embedded
    assert ray_cluster.address_target("auto") == ("auto", None, None)
    assert ray_cluster.address_target("ray://10.0.0.5:10001") == ("client", "10.0.0.5", 10001)
    assert ray_cluster.address_target("head.local:6379") == ("gcs", "head.local", 6379)
    assert ClusterConfig.from_dict({"cpus_per_node": 8}).estimate_cpus_per_node == 8


def test_cluster_estimate_is_list_scheduling_with_the_critical_path():
    # a -> b -> d, a -> c; e independent. Durations 10, 20, 5, 10, 30; one CPU each
    dur = {"a": 10.0, "b": 20.0, "c": 5.0, "d": 10.0, "e": 30.0}
    deps = {"b": ("a",), "c": ("a",), "d": ("b",)}
    one = {k: 1 for k in dur}
    assert cluster_estimate(dur, deps, one, 1, 1) == {"wall_s": 75.0, "critical_path_s": 40.0}  # serial
    # two machines: e beside the chain a-b-d, c fills the gap: the critical path (a, b, d) is the wall
    assert cluster_estimate(dur, deps, one, 2, 1)["wall_s"] == 40.0
    # a cell declaring 2 CPUs holds a whole 2-core machine; more CPUs than a machine has: capped
    assert cluster_estimate({"x": 5.0, "y": 5.0}, {}, {"x": 2, "y": 2}, 1, 2)["wall_s"] == 10.0
    assert cluster_estimate({"x": 5.0, "y": 5.0}, {}, {"x": 8, "y": 1}, 2, 2)["wall_s"] == 5.0


def test_dry_run_prints_the_cluster_estimate(tmp_path):
    res = subprocess.run(cli(tmp_path, "dry_run=true", "cluster.nodes=4", "cluster.cpus_per_node=8"), cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    first = res.stdout.splitlines()[0]
    assert "min wall with workers=2); on a cluster of cluster.nodes=4 machines x cluster.cpus_per_node=8 cores: ~" \
        in first and "critical path" in first
    assert not (tmp_path / "runs").exists()


# ---------------------------------------------------------------------------- wrong addresses


def free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


EMBEDDED_ADDRESSES = """
import json, os, ray  # imported before connect, as the runner does: Ray reads its loopback switch at import
from ray._private import ray_constants
from gapl.experiments.ray_cluster import ClusterConfig, connect

@ray.remote(num_cpus=1)
def where():
    return ray.util.get_node_ip_address()

with connect(ClusterConfig(), workers=1) as info:
    print(json.dumps({"gcs": info["address"], "nodes": [n["NodeManagerAddress"] for n in ray.nodes()],
                      "task": ray.get(where.remote()), "cpus": info["cpus"],
                      "left_set": ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR in os.environ,
                      "constant": ray_constants.ENABLE_RAY_CLUSTER}))
"""


def test_the_embedded_ray_stays_on_loopback_even_when_ray_was_imported_first():
    """The embedded Ray's GCS, raylet and workers are on 127.0.0.1, not the machine's interface address."""
    res = subprocess.run([sys.executable, "-c", EMBEDDED_ADDRESSES], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["gcs"].startswith("127.0.0.1:") and out["nodes"] == ["127.0.0.1"], out
    assert out["task"] == "127.0.0.1" and out["cpus"] == 1.0, out
    # the switch is set for ray.init only: a later `ray start` of a worker node from this process could still join
    assert out["left_set"] is False and out["constant"] is True, out


def test_an_unreachable_address_fails_fast_naming_cluster_address(tmp_path):
    t0 = time.time()
    res = subprocess.run(cli(tmp_path, f"cluster.address=127.0.0.2:{free_port('127.0.0.2')}"), cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "error: cluster.address='127.0.0.2:" in res.stderr, res.stderr[-2000:]
    assert "nothing answers at 127.0.0.2:" in res.stderr and time.time() - t0 < 60
    assert not (tmp_path / "runs").exists()


def test_a_port_that_is_not_ray_fails_within_the_timeout(tmp_path):
    """A listener that accepts and never answers: the join gives up after cluster.connect_timeout_s."""
    srv = socket.socket()
    srv.bind(("127.0.0.2", 0))
    srv.listen(16)
    conns = []
    stop = threading.Event()

    def accept():
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                conns.append(srv.accept()[0])
            except OSError:
                pass

    th = threading.Thread(target=accept, daemon=True)
    th.start()
    try:
        t0 = time.time()
        res = subprocess.run(cli(tmp_path, f"cluster.address=127.0.0.2:{srv.getsockname()[1]}",
                                 "cluster.connect_timeout_s=5"), cwd=ROOT, capture_output=True, text=True, timeout=120)
        took = time.time() - t0
    finally:
        stop.set()
        th.join()
        for c in conns:
            c.close()
        srv.close()
    assert res.returncode == 2, res.stderr[-2000:]
    assert "error: cluster.address='127.0.0.2:" in res.stderr and "cluster.connect_timeout_s=5" in res.stderr, \
        res.stderr[-2000:]
    assert took < 45 and not (tmp_path / "runs").exists()


# ------------------------------------------------------------------------- the two-node cluster


@pytest.fixture(scope="module")
def two_node_cluster():
    """A head (127.0.0.2) and a worker node (127.0.0.3), one CPU each, token authentication; started
    once for this module's cluster tests (the subprocesses they start get its ``env``)."""
    env = dict(os.environ, RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=secrets.token_hex(32), RAY_USAGE_STATS_ENABLED="0")
    env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)  # "0" (an embedded Ray's setting) refuses a second node
    port = free_port("127.0.0.2")
    temp = tempfile.mkdtemp(prefix="rayt", dir="/tmp")  # short: Ray's socket paths live under it
    logs = Path(temp)
    procs: list[subprocess.Popen] = []

    def start(args, name):
        log = open(logs / f"{name}.log", "w")
        procs.append(subprocess.Popen([RAY, "start", "--block", "--disable-usage-stats", "--num-cpus=1", *args],
                                      env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True))

    address = f"127.0.0.2:{port}"
    try:
        start(["--head", "--node-ip-address=127.0.0.2", f"--port={port}", "--include-dashboard=false",
               f"--temp-dir={temp}"], "head")
        deadline = time.time() + 90
        while True:
            try:
                socket.create_connection(("127.0.0.2", port), timeout=1).close()
                break
            except OSError:
                assert time.time() < deadline and procs[0].poll() is None, (logs / "head.log").read_text()[-3000:]
                time.sleep(0.5)
        start([f"--address={address}", "--node-ip-address=127.0.0.3"], "worker")
        cfg = ClusterConfig(address=address, connect_timeout_s=60)
        os.environ.update({k: env[k] for k in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN")})  # for probe's subprocess
        try:
            while ray_cluster.probe(cfg)["nodes"] < 2:
                assert time.time() < deadline and procs[1].poll() is None, (logs / "worker.log").read_text()[-3000:]
                time.sleep(1.0)
        finally:
            for k in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN"):
                os.environ.pop(k, None)
        yield address, env
    finally:
        for p in reversed(procs):  # the ray start process and everything it started (its session)
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=30)
        shutil.rmtree(temp, ignore_errors=True)


TIMING = ("frames_per_s", "decision_ms", "stage_seconds", "llm_latency_s_per_step_train")


def comparable(value, root: str):
    """A cell result with its root directory replaced and its timings dropped."""
    if isinstance(value, dict):
        return {k.replace(root, "<root>"): comparable(v, root) for k, v in value.items() if k not in TIMING}
    if isinstance(value, list):
        return [comparable(v, root) for v in value]
    return value.replace(root, "<root>") if isinstance(value, str) else value


def results(root: Path) -> dict[str, dict]:
    out = {}
    for path in sorted((root / "runs").rglob("result.json")):
        rec = json.loads(path.read_text())
        out[rec["key"]] = comparable(rec["result"], str(root))
    return out


def test_cells_on_a_two_node_cluster_survive_a_killed_worker_and_equal_the_embedded_run(tmp_path,
                                                                                        two_node_cluster):
    address, env = two_node_cluster
    emb, clu = tmp_path / "embedded", tmp_path / "cluster"
    plain = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    embedded = subprocess.Popen(cli(emb), cwd=ROOT, env=plain, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
    cluster = subprocess.Popen(cli(clu, f"cluster.address={address}"), cwd=ROOT, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        # kill the training cell's worker process as soon as its task has started
        train_dir = clu / "runs" / "train" / "merge" / "gapl-w60-L10-wt0.3_0.6_0.1-s0"
        deadline = time.time() + 300
        while not (train_dir / "worker.json").exists():
            assert cluster.poll() is None and time.time() < deadline, cluster.communicate()[1][-3000:]
            time.sleep(0.05)
        first = json.loads((train_dir / "worker.json").read_text())
        os.kill(first["pid"], signal.SIGKILL)
        # generous bounds: both plans share the cores with the cluster's two raylets (and, in CI, the other test
        # worker), so on a loaded 2-core machine the embedded plan can need several minutes after the cluster's
        out, err = cluster.communicate(timeout=900)
        assert cluster.returncode == 0, out[-2000:] + err[-3000:]
        e_out, e_err = embedded.communicate(timeout=900)
        assert embedded.returncode == 0, e_out[-2000:] + e_err[-3000:]
    finally:
        for p in (embedded, cluster):
            if p.poll() is None:
                p.kill()
                p.communicate()
    again = json.loads((train_dir / "worker.json").read_text())
    assert again["run"] == first["run"] and again["attempt"] == 2 and again["pid"] != first["pid"]
    assert "6 cells run, 0 skipped" in out
    run = json.loads((clu / "out" / "results.json").read_text())["run"]
    assert run["ran"] == 6 and run["failed"] == {}
    # tasks ran on both nodes
    nodes = {json.loads(p.read_text())["node_ip"] for p in (clu / "runs").rglob("worker.json")}
    assert nodes == {"127.0.0.2", "127.0.0.3"}, nodes
    # the same results as the embedded run, cell by cell: equal where the cell does not depend on a
    # training run (a tiny training run is not reproducible across processes here: two embedded runs of
    # this plan differ in the first batch's episodes); those cells have the same fields and sizes
    a, b = results(emb), results(clu)
    assert sorted(a) == sorted(b) and len(a) == 6
    trained = {k for k in a if k.startswith("train/")}
    trained |= {k for k in a if "gapl-" in k}  # the trained policy's evaluation and every score
    trained |= {k for k in a if k.startswith("score/")}
    assert a.keys() - trained == {"artifact/merge-n5-L10-w60-e2p10", "eval/merge/idm_mobil-s0"}
    for key in a:
        if key in trained:
            assert a[key].keys() == b[key].keys(), key
        else:
            assert a[key] == b[key], key
    assert a["train/merge/gapl-w60-L10-wt0.3_0.6_0.1-s0"]["frames"] == b["train/merge/gapl-w60-L10-wt0.3_0.6_0.1-s0"][
        "frames"] == 64
    wa = torch.load(emb / train_dir.relative_to(clu) / "checkpoint.pt", weights_only=False)["actor"]
    wb = torch.load(train_dir / "checkpoint.pt", weights_only=False)["actor"]
    assert {k: v.shape for k, v in wa.items()} == {k: v.shape for k, v in wb.items()}


def tiny_training(root: Path, *extra: str) -> list[str]:
    """The tiny main job of tests/decision/test_collector.py with ``collector.backend=ray`` (2 actors of 1 env each)."""
    from decision.test_collector import _tiny

    return _tiny(root, "collector.backend=ray", "ppo.total_frames=64", "checkpoint_every=1", *extra)


def test_training_with_the_ray_collector_on_a_two_node_cluster(tmp_path, two_node_cluster):
    """``collector.backend=ray`` on the cluster: its 2 one-CPU actors need both nodes (one CPU each), and
    the run gives the frames asked, every LLM state counted once and a loadable checkpoint."""
    from torchrl.data import Categorical

    from gapl.decision.policy import make_actor_critic

    address, env = two_node_cluster
    res = subprocess.run(tiny_training(tmp_path, f"collector.address={address}"), cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert summary["frames"] == 64 and [h["frames"] for h in history] == [32, 64]
    llm = summary["llm_train"]  # collector.effects=auto is batch: the 64 root states, evaluated in the main process
    assert llm["steps"] == 64 and llm["calls"] == llm["cache_misses"]
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["frames"] == 64 and state["batch"] == 2
    actor, _ = make_actor_critic(Categorical(5), 4, 5, 5, d_model=16)
    actor(__import__("tensordict").TensorDict({"observation_stack": torch.zeros(4, 5, 5)}, []))
    actor.load_state_dict(state["actor"])


def test_an_unreachable_collector_address_fails_fast_naming_it(tmp_path):
    t0 = time.time()
    res = subprocess.run(tiny_training(tmp_path, f"collector.address=127.0.0.2:{free_port('127.0.0.2')}"), cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    took = time.time() - t0
    assert res.returncode == 2 and "collector.address='127.0.0.2:" in res.stderr and "nothing answers" in res.stderr
    assert took < 45 and not (tmp_path / "wu").exists()  # before the warm-up


def test_ctrl_c_cancels_the_cells_stops_ray_and_keeps_the_finished_ones(tmp_path):
    """SIGINT to the job's process group (a terminal's Ctrl-C): exit 130 within seconds, the finished
    artifact cell kept, and a rerun plans only the rest."""
    proc = subprocess.Popen(cli(tmp_path, "progress=true"), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        started = tmp_path / "runs" / "train" / "merge" / "gapl-w60-L10-wt0.3_0.6_0.1-s0" / "worker.json"
        deadline = time.time() + 300
        while not started.exists():
            assert proc.poll() is None and time.time() < deadline, proc.communicate()[1][-3000:]
            time.sleep(0.2)
        t0 = time.time()
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 130 and time.time() - t0 < 60, err[-3000:]
    assert "interrupted: " in out and "finished cells are kept" in out and "cells:" in err  # the bar
    assert (tmp_path / "runs" / "cells" / "artifact" / "merge-n5-L10-w60-e2p10" / "result.json").exists()
    assert not (started.parent / "result.json").exists()
    # the artifact cell, and whichever independent cell (IDM/MOBIL's evaluation) finished before the signal
    finished = len(list((tmp_path / "runs").rglob("result.json")))
    assert 1 <= finished <= 2
    res = subprocess.run(cli(tmp_path, "dry_run=true"), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and f": 6 cells, {6 - finished} to run" in res.stdout.splitlines()[0], res.stdout[-2000:]
    assert "  done artifact/merge-n5-L10-w60-e2p10" in res.stdout
