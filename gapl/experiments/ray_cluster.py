"""Ray for the paper's cells: where they run (:class:`ClusterConfig`, :func:`connect`) and how long a
plan takes on a cluster (:func:`cluster_estimate`). The main job's ``collector.backend=ray``
(:class:`gapl.decision.pipeline.TrainingCollection`) connects through the same :func:`connect`, its
messages naming ``collector.address``.

With no ``cluster.address``, :func:`connect` starts an embedded Ray on this machine (``workers``
CPUs, no dashboard, everything on loopback) and stops it at the end; ``cluster.address=auto``,
``ray://host:port`` or ``host:port`` joins a running cluster instead. Before it connects it checks
that a Ray cluster answers at that address within ``cluster.connect_timeout_s`` (a TCP probe, then
``ray.init`` in a throw-away process), so a wrong or unreachable address is a
:class:`~gapl.config.ConfigError` naming ``cluster.address`` before any cell runs.

Cells read and write their directories by the driver's relative paths (``runs``, ``artifacts``,
``llm.cache_path``): every node of a cluster needs them at the same place (a shared filesystem
mounted at the driver's working directory) and the same Python environment.

Example:
    >>> from gapl.experiments.ray_cluster import ClusterConfig
    >>> ClusterConfig.from_dict({"address": "10.0.0.5:6379"}).address
    '10.0.0.5:6379'
"""

from __future__ import annotations

import contextlib
import heapq
import json
import os
import re
import socket
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from gapl.config import ConfigError, from_mapping, option

ADDRESS_FORMS = ("null (embedded Ray on this machine)", "auto", "ray://host:port", "host:port")
"""The forms ``cluster.address`` takes (the error message lists them)."""
_HOST_PORT = re.compile(r"^(?P<host>[A-Za-z0-9._-]+|\[[0-9A-Fa-f:]+\]):(?P<port>[0-9]{1,5})$")


@dataclass(frozen=True)
class ClusterConfig:
    """Where the cells run (the ``cluster`` section of :class:`gapl.experiments.plan.PaperTablesConfig`)."""

    address: str | None = option(None, "null: an embedded Ray on this machine with `workers` CPUs, started "
                                       "and stopped by the job; `auto` (the cluster `ray start` made on this "
                                       "machine, or RAY_ADDRESS), `ray://host:port` (Ray Client) or `host:port` "
                                       "(the head node's GCS): join that running cluster")
    dashboard: bool = option(False, "start the Ray dashboard with the embedded Ray (needs ray[default]); "
                                    "a joined cluster keeps its own setting")
    connect_timeout_s: float = option(30.0, "seconds a cluster at `address` has to answer before the job "
                                            "stops with an error naming cluster.address", min=1.0, max=600.0)
    nodes: int = option(1, "machines of the cluster the dry run estimates the wall time on", min=1, max=10_000)
    cpus_per_node: int | None = option(None, "cores per machine of that estimate (null: this machine's)",
                                       min=1, max=4096)

    @classmethod
    def from_dict(cls, values: dict[str, Any] | None) -> ClusterConfig:
        """The checked config of the YAML's ``cluster`` section (missing keys: the defaults above)."""
        return from_mapping(cls, values or {}, prefix="cluster")

    def check(self) -> None:
        if self.address is not None:
            address_target(self.address)

    @property
    def embedded(self) -> bool:
        return self.address is None

    @property
    def estimate_cpus_per_node(self) -> int:
        return self.cpus_per_node or os.cpu_count() or 1


def address_target(address: str, field: str = "cluster.address") -> tuple[str, str | None, int | None]:
    """``(form, host, port)`` of a Ray address (the config field ``field``): form ``auto``, ``client``
    or ``gcs``."""
    if address == "auto":
        return "auto", None, None
    rest, form = (address[len("ray://"):], "client") if address.startswith("ray://") else (address, "gcs")
    m = _HOST_PORT.match(rest)
    if not m or not 0 < int(m["port"]) < 65536:
        raise ConfigError(f"{field}={address!r} is not a Ray address; allowed values: "
                          f"{list(ADDRESS_FORMS)}")
    return form, m["host"].strip("[]"), int(m["port"])


_PROBE = """
import json, sys, ray
ray.init(address=sys.argv[1], log_to_driver=False, logging_level="ERROR")
nodes = [n for n in ray.nodes() if n.get("Alive")]
print("GAPL_PROBE " + json.dumps({"nodes": len(nodes), "cpus": [n["Resources"].get("CPU", 0) for n in nodes]}))
"""


def probe(cluster: ClusterConfig, prefix: str = "cluster") -> dict[str, Any]:
    """Check that a Ray cluster answers at ``cluster.address`` within ``cluster.connect_timeout_s``:
    ``{"nodes": n, "cpus": [per alive node]}``; else :class:`ConfigError` naming ``<prefix>.address``
    (``prefix``: the config section the two fields are read from)."""
    form, host, port = address_target(cluster.address, f"{prefix}.address")
    where = f"{prefix}.address={cluster.address!r}"
    if host is not None:
        try:
            with socket.create_connection((host, port), timeout=min(5.0, cluster.connect_timeout_s)):
                pass
        except OSError as err:
            raise ConfigError(f"{where}: nothing answers at {host}:{port} ({type(err).__name__}: {err}); start "
                              f"the cluster (`ray start --head`) or give its head's address; allowed values: "
                              f"{list(ADDRESS_FORMS)}") from None
    try:
        res = subprocess.run([sys.executable, "-c", _PROBE, cluster.address], capture_output=True, text=True,
                             timeout=cluster.connect_timeout_s)
    except subprocess.TimeoutExpired:
        raise ConfigError(f"{where}: no Ray cluster answered within {prefix}.connect_timeout_s="
                          f"{cluster.connect_timeout_s:g} s (is it a Ray head's address? with token "
                          "authentication, RAY_AUTH_MODE=token and the cluster's token must be set)") from None
    line = next((ln for ln in res.stdout.splitlines() if ln.startswith("GAPL_PROBE ")), None)
    if res.returncode != 0 or line is None:
        tail = [ln for ln in res.stderr.strip().splitlines() if ln.strip()][-1:] or ["no output"]
        raise ConfigError(f"{where}: could not join a Ray cluster there ({tail[0].strip()[:300]})")
    return json.loads(line[len("GAPL_PROBE "):])


@contextlib.contextmanager
def connect(cluster: ClusterConfig, workers: int, prefix: str = "cluster") -> Iterator[dict[str, Any]]:
    """Ray for the cells, shut down on exit: embedded (``workers`` CPUs) or the cluster at
    ``cluster.address`` (:func:`probe` first; its errors name ``<prefix>.address``). Yields
    ``{"address", "nodes", "max_node_cpus", "cpus"}``."""
    if not cluster.embedded:
        probe(cluster, prefix)
    import ray

    if cluster.embedded:
        # one node on 127.0.0.1, no interface IP. Ray reads this switch once, when ray_constants is imported:
        # the processes ray.init starts read the environment variable, this process (which imported ray
        # already) the module's constant, so both are set for the call only (left in os.environ, the variable
        # would make a later `ray start` of a worker node refuse to join). `_node_ip_address="127.0.0.1"` is not
        # enough: Ray replaces it with the interface address (measured, ray 2.60).
        from ray._private import ray_constants

        key = ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR
        ours = key not in os.environ  # a user's own setting is kept
        saved = ray_constants.ENABLE_RAY_CLUSTER
        if ours:
            os.environ[key] = "0"
            ray_constants.ENABLE_RAY_CLUSTER = False
        try:
            ctx = ray.init(address="local", num_cpus=workers, include_dashboard=cluster.dashboard,
                           log_to_driver=False, logging_level="ERROR")
        finally:
            ray_constants.ENABLE_RAY_CLUSTER = saved
            if ours:
                del os.environ[key]
    else:
        ctx = ray.init(address=cluster.address, log_to_driver=False, logging_level="ERROR")
    try:
        cpus = [n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n.get("Alive")]
        yield {"address": getattr(ctx, "address_info", {}).get("gcs_address") or cluster.address or "embedded",
               "nodes": len(cpus), "max_node_cpus": max(cpus, default=0.0), "cpus": sum(cpus)}
    finally:
        ray.shutdown()


def cluster_estimate(durations: dict[str, float], deps: dict[str, tuple[str, ...]], cpus: dict[str, int],
                     nodes: int, cpus_per_node: int) -> dict[str, float]:
    """Wall seconds of a cell DAG on ``nodes`` machines of ``cpus_per_node`` cores: list scheduling,
    longest remaining path first; a cell holds ``cpus[k]`` cores (at most ``cpus_per_node``) of one
    machine for ``durations[k]`` seconds and starts when the cells it needs (among ``durations``) are
    done. Returns ``{"wall_s", "critical_path_s"}`` (the critical path bounds any cluster's wall)."""
    keys = list(durations)
    children: dict[str, list[str]] = {k: [] for k in keys}
    waiting = {k: 0 for k in keys}
    for k in keys:
        for d in deps.get(k, ()):
            if d in durations:
                children[d].append(k)
                waiting[k] += 1
    tail: dict[str, float] = {}  # longest path from the start of k to the end of the plan

    def path(k: str) -> float:
        if k not in tail:
            tail[k] = durations[k] + max((path(c) for c in children[k]), default=0.0)
        return tail[k]

    for k in keys:
        path(k)
    free = [cpus_per_node] * nodes
    ready = [(-tail[k], k) for k in keys if waiting[k] == 0]
    heapq.heapify(ready)
    running: list[tuple[float, str, int, int]] = []  # (end, key, node, cpus)
    now = wall = 0.0
    while ready or running:
        blocked = []
        while ready:
            prio, k = heapq.heappop(ready)
            need = max(1, min(cpus.get(k, 1), cpus_per_node))
            node = max(range(nodes), key=lambda i: free[i])
            if free[node] >= need:
                free[node] -= need
                heapq.heappush(running, (now + durations[k], k, node, need))
            else:
                blocked.append((prio, k))
        for item in blocked:
            heapq.heappush(ready, item)
        if not running:
            break
        now, k, node, need = heapq.heappop(running)
        free[node] += need
        wall = max(wall, now)
        for c in children[k]:
            waiting[c] -= 1
            if waiting[c] == 0:
                heapq.heappush(ready, (-tail[c], c))
    return {"wall_s": wall, "critical_path_s": max(tail.values(), default=0.0)}
