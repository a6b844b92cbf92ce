"""Reliability of the warm-up and grounder artifacts (issue 13, items 2, 3, 9, 10): damaged
memmaps, metadata and chunks; damaged grounder checkpoints and training states; a second writer of
an artifact directory; signals to the warm-up's main process. Real files, real processes, real
signals. docs/reliability.md lists what each test injects.

Every test that injects faults adds them to ``fault_counts.FAULTS`` (class -> [injected, survived, data lost]);
with ``GAPL_FAULT_REPORT=<file>`` the totals are added to that JSON file (as tests/test_reliability.py does).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from fault_counts import count

from gapl.decision import train as decision_train
from gapl.effects.warmup import WarmupConfig, WarmupDataError, chunk_path, generate_warmup, load_warmup
from gapl.grounder import train as grounder_train
from gapl.locks import DirLock, LockedError

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(scenario="merge", horizon=2, vehicles_count=5, max_episode_steps=4, seed=5, workers=1)
SAMPLES = 50  # 10 states: 3 episodes of at most 4 steps


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A finished tiny warm-up dataset (copied, never modified) and its arrays."""
    out = tmp_path_factory.mktemp("ref") / "wu"
    generate_warmup(WarmupConfig(samples=SAMPLES, out=str(out), **TINY), progress=False)
    data, meta = load_warmup(out)
    return out, {k: data[k].numpy().copy() for k in data.keys()}, meta


def _copy(reference, tmp_path) -> tuple[Path, WarmupConfig]:
    out = tmp_path / "wu"
    shutil.copytree(reference[0], out)
    return out, WarmupConfig(samples=SAMPLES, out=str(out), **TINY)


def _same_as_reference(out: Path, reference) -> None:
    data, _ = load_warmup(out)
    for key, ref in reference[1].items():
        np.testing.assert_array_equal(data[key].numpy(), ref, err_msg=key)


def _flip_member_byte(path: Path, member: str) -> None:
    """Flip one byte inside the stored data of a zip member (its CRC no longer matches)."""
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(member)
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26: info.header_offset + 30])
    start = info.header_offset + 30 + name_len + extra_len
    raw[start + info.compress_size // 2] ^= 0xFF
    path.write_bytes(bytes(raw))


# =============================================================== item 2 / 10: damaged warm-up dataset
DAMAGE = {
    "truncated memmap": ("data/effects.memmap", lambda p: os.truncate(p, 100)),
    "memmap overwritten with 0xFF": ("data/effects.memmap", lambda p: p.write_bytes(b"\xff" * p.stat().st_size)),
    "index memmap overwritten with 0xFF": ("data/episode.memmap", lambda p: p.write_bytes(b"\xff" * p.stat().st_size)),
    "memmap deleted": ("data/observation.memmap", lambda p: p.unlink()),
    "tensordict metadata garbage": ("data/meta.json", lambda p: p.write_bytes(b"\x00garbage{")),
    "meta.json truncated": ("meta.json", lambda p: p.write_bytes(p.read_bytes()[:57])),
    "meta.json garbage": ("meta.json", lambda p: p.write_bytes(os.urandom(300))),
}
MESSAGES = {
    "truncated memmap": r"effects\.memmap has 100 bytes, 800 expected \(truncated or overwritten\)",
    "memmap overwritten with 0xFF": r"effects\.memmap does not match its SHA-256",
    "index memmap overwritten with 0xFF": r"episode\.memmap does not match its SHA-256",
    "memmap deleted": r"observation\.memmap is missing",
    "tensordict metadata garbage": r"data/meta\.json (has \d+ bytes|does not match its SHA-256)",
    "meta.json truncated": r"warm-up metadata .*meta\.json cannot be read",
    "meta.json garbage": r"warm-up metadata .*meta\.json cannot be read",
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damaged_warmup_data_is_refused_then_rebuilt_from_the_chunks(damage, reference, tmp_path, caplog):
    out, cfg = _copy(reference, tmp_path)
    name, hurt = DAMAGE[damage]
    hurt(out / name)
    before = {p: p.stat().st_size for p in (out / "data").glob("*")}
    with pytest.raises(WarmupDataError, match=MESSAGES[damage]) as err:
        load_warmup(out)
    assert "rebuilds the dataset from the episode chunks" in str(err.value)
    assert {p: p.stat().st_size for p in (out / "data").glob("*")} == before  # the load did not "repair" anything
    chunks = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("ep*.npz")}
    with caplog.at_level(logging.WARNING, logger="gapl.effects.warmup"):
        generate_warmup(cfg, progress=False)
    assert "rebuilding the dataset from the chunks" in caplog.text
    _same_as_reference(out, reference)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["states_resumed_from_chunks"] >= meta["states"] and meta["chunks_redone_this_run"] == 0
    assert {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("ep*.npz")} == chunks  # no episode rerun
    count("warm-up data: damaged memmap / metadata", 1, 1, lost=0)


def test_warmup_recipe_rebuilds_and_train_grounder_names_the_damaged_file(reference, tmp_path):
    out, _ = _copy(reference, tmp_path)
    os.truncate(out / "data" / "effects.memmap", 100)
    res = subprocess.run([sys.executable, str(ROOT / "recipes" / "train_grounder.py"), f"data={out}", "scenario=merge",
                          f"out={tmp_path / 'g'}", "progress=false"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 2, res.stderr[-2000:]
    assert f"error: warm-up data file {out / 'data' / 'effects.memmap'} has 100 bytes, 800 expected" in res.stderr
    assert "Traceback" not in res.stderr and not (tmp_path / "g").exists()
    args = [f"{k}={v}" for k, v in TINY.items()] + [f"samples={SAMPLES}", f"out={out}", "progress=false"]
    res = subprocess.run([sys.executable, str(ROOT / "recipes" / "warmup.py"), *args], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "effects.memmap has 100 bytes, 800 expected (truncated or overwritten): rebuilding the dataset from the " \
           "chunks" in res.stdout + res.stderr
    _same_as_reference(out, reference)
    count("warm-up data: damaged memmap / metadata", 1, 1, lost=0)


def test_dataset_without_checksums_loads_after_a_size_check_and_is_upgraded(reference, tmp_path, caplog):
    out, cfg = _copy(reference, tmp_path)
    meta = json.loads((out / "meta.json").read_text())
    meta["format"] = "gapl-warmup-v1"
    del meta["files"]
    (out / "meta.json").write_text(json.dumps(meta))  # as written before the checksums existed
    with caplog.at_level(logging.WARNING, logger="gapl.effects.warmup"):
        _same_as_reference(out, reference)
    assert "written without checksums" in caplog.text
    os.truncate(out / "data" / "observation.memmap", 64)
    with pytest.raises(WarmupDataError, match=r"observation\.memmap has 64 bytes, 1000 expected"):
        load_warmup(out)
    generate_warmup(cfg, progress=False)  # the writer re-assembles it from the chunks, with checksums
    assert json.loads((out / "meta.json").read_text())["format"] == "gapl-warmup-v2"
    _same_as_reference(out, reference)
    count("warm-up data: damaged memmap / metadata", 1, 1, lost=0)


CHUNK_DAMAGE = {
    "bad CRC in a data member": lambda p: _flip_member_byte(p, "effects.npy"),
    "bad CRC in the step member": lambda p: _flip_member_byte(p, "step.npy"),
    "truncated": lambda p: p.write_bytes(p.read_bytes()[:700]),
    "garbage": lambda p: p.write_bytes(os.urandom(2000)),
}


@pytest.mark.parametrize("damage", sorted(CHUNK_DAMAGE))
def test_damaged_chunk_is_generated_again(damage, reference, tmp_path, caplog):
    out, cfg = _copy(reference, tmp_path)
    shutil.rmtree(out / "data")  # the dataset is assembled again from the chunks (as after a kill before assembly)
    (out / "meta.json").unlink()
    CHUNK_DAMAGE[damage](chunk_path(out, 1))
    with caplog.at_level(logging.WARNING, logger="gapl.effects.warmup"):
        generate_warmup(cfg, progress=False)
    assert f"warm-up chunk {chunk_path(out, 1)} is damaged" in caplog.text
    _same_as_reference(out, reference)  # the episode depends on (seed, episode) only: the same data again
    assert json.loads((out / "meta.json").read_text())["chunks_redone_this_run"] == 1
    generate_warmup(cfg, progress=False)  # and the next run reuses it
    count("warm-up chunk: bad CRC / truncated / garbage", 1, 1, lost=0)


def test_unreadable_warmup_config_record_is_refused_by_name(reference, tmp_path):
    out, cfg = _copy(reference, tmp_path)
    (out / "meta.json").unlink()
    (out / "warmup_config.json").write_text('{"horizon": 2, "sce')
    with pytest.raises(WarmupDataError, match=r"warmup_config\.json cannot be read .*; delete the directory"):
        generate_warmup(cfg, progress=False)
    count("warm-up config record: garbage", 1, 1, lost=0)


# =============================================================== item 10: damaged grounder artifacts
def _grounder_cfg(data: Path, out: Path, **train) -> dict:
    return {"data": str(data), "scenario": "merge", "out": str(out), "limit_samples": None, "progress": False,
            "resume": False,
            "model": {"arch": "transformer", "d_model": 16, "n_heads": 2, "n_layers": 1, "dropout": 0.0},
            "train": {"lr": 1e-3, "batch_size": 4, "max_epochs": 3, "patience": 3, "val_fraction": 0.3, "seed": 0,
                      **train}}


@pytest.fixture(scope="module")
def trained(reference, tmp_path_factory):
    """A grounder trained by recipes/train_grounder.py (copied, never modified) and its weights."""
    from gapl.grounder.train import load_grounder

    out = tmp_path_factory.mktemp("grounder") / "g"
    grounder_train.run(_grounder_cfg(reference[0], out))
    model, _ = load_grounder(out / "grounder.pt")
    return out, {k: v.clone() for k, v in model.state_dict().items()}


def _same_weights(path: Path, trained) -> None:
    from gapl.grounder.train import load_grounder

    model, _ = load_grounder(path)
    for (name, a), b in zip(model.state_dict().items(), trained[1].values()):
        assert torch.equal(a, b), name


TORCH_DAMAGE = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]),
    "garbage": lambda p: p.write_bytes(os.urandom(4000)),
    "empty": lambda p: p.write_bytes(b""),
    "flipped byte in a tensor": lambda p: _flip_member_byte(p, _largest_member(p)),
}


def _largest_member(path: Path) -> str:
    with zipfile.ZipFile(path) as z:
        return max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size).filename


@pytest.mark.parametrize("damage", sorted(TORCH_DAMAGE))
def test_damaged_grounder_checkpoint_is_named_then_retrained(damage, reference, trained, tmp_path, caplog):
    from gapl.grounder.train import GrounderFileError, load_grounder

    out = tmp_path / "g"
    shutil.copytree(trained[0], out)
    TORCH_DAMAGE[damage](out / "grounder.pt")
    with pytest.raises(GrounderFileError, match=rf"grounder checkpoint '{out / 'grounder.pt'}' cannot be read, it is "
                                                r"truncated or damaged .*delete it and train it again"):
        load_grounder(out / "grounder.pt")
    # recipes/train_grounder.py writes grounder.pt anew (resume=true: from the finished training state, no epoch rerun)
    grounder_train.run(dict(_grounder_cfg(reference[0], out), resume=True))
    _same_weights(out / "grounder.pt", trained)
    # the main job's stage: a damaged grounder.pt is retrained from the (intact) warm-up data
    TORCH_DAMAGE[damage](out / "grounder.pt")
    data, meta = load_warmup(reference[0])
    cfg = {"scenario": "merge", "env": {"vehicles_count": 5}, "progress": False, "resume": False,
           "grounder": {"out": str(out), "lr": 1e-3, "max_epochs": 2, "patience": 2}}
    with caplog.at_level(logging.WARNING):
        ckpt = decision_train.stage_grounder(cfg, data, meta)
    assert "retraining it from the warm-up data" in caplog.text and str(out / "grounder.pt") in caplog.text
    _, new_meta = load_grounder(ckpt, scenario="merge", n_vehicles=5)
    assert new_meta["data_identity"] == meta["identity"]
    count("grounder.pt: truncated / garbage / empty / bad CRC", 1, 1, lost=0)


@pytest.mark.parametrize("damage", sorted(TORCH_DAMAGE))
def test_damaged_training_state_starts_the_training_over(damage, reference, trained, tmp_path, caplog):
    from gapl.grounder.train import GrounderFileError, load_train_state

    out = tmp_path / "g"
    shutil.copytree(trained[0], out)
    TORCH_DAMAGE[damage](out / "train_state.pt")
    with pytest.raises(GrounderFileError, match=rf"grounder training state '{out / 'train_state.pt'}' cannot be read"):
        load_train_state(out / "train_state.pt")
    with caplog.at_level(logging.WARNING, logger="gapl.grounder.model"):
        prov = grounder_train.run(dict(_grounder_cfg(reference[0], out), resume=True))
    assert "starting the grounder training over" in caplog.text
    assert prov["epochs_run"] == 3 and load_train_state(out / "train_state.pt")["finished"]
    _same_weights(out / "grounder.pt", trained)  # training from scratch is deterministic: the same model
    count("train_state.pt: truncated / garbage / empty / bad CRC", 1, 1, lost=0)


# =============================================================== item 3: one writer per artifact directory
HOLDER = """
import sys, time
from gapl.locks import DirLock
locks = [DirLock(d).acquire() for d in sys.argv[1:]]
print("locked", flush=True)
time.sleep(120)
"""


@pytest.fixture
def holder():
    procs = []

    def start(*dirs: Path) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-c", HOLDER, *map(str, dirs)], stdout=subprocess.PIPE, text=True)
        procs.append(proc)
        assert proc.stdout.readline().strip() == "locked"
        return proc

    yield start
    for proc in procs:
        proc.kill()
        proc.wait()


def test_second_writer_of_an_artifact_directory_gets_locked_error(reference, holder, tmp_path):
    finished, _ = _copy(reference, tmp_path)
    unfinished, g_new = tmp_path / "wu2", tmp_path / "g_new"
    proc = holder(finished, unfinished, g_new)
    who = rf"in use by another process \(pid {proc.pid} on .*\); wait for it to finish or stop it"
    with pytest.raises(LockedError, match=rf"warm-up directory \(out=\) {unfinished} is {who}"):
        generate_warmup(WarmupConfig(samples=SAMPLES, out=str(unfinished), **TINY), progress=False)
    assert not list(unfinished.glob("chunks/*")) and not (unfinished / "warmup_config.json").exists()
    # a finished dataset is read without the lock
    generate_warmup(WarmupConfig(samples=SAMPLES, out=str(finished), **TINY), progress=False)
    data, meta = load_warmup(finished)
    with pytest.raises(LockedError, match=rf"grounder directory \(out=\) {g_new} is {who}"):
        grounder_train.run(_grounder_cfg(finished, g_new))
    assert not (g_new / "train_state.pt").exists()
    cfg = {"scenario": "merge", "env": {"vehicles_count": 5}, "progress": False, "resume": False,
           "grounder": {"out": str(g_new), "lr": 1e-3, "max_epochs": 2, "patience": 2}}
    with pytest.raises(LockedError, match=rf"grounder directory \(grounder.out=\) {g_new} is {who}"):
        decision_train.stage_grounder(cfg, data, meta)
    assert not (g_new / "grounder.pt").exists()
    # a finished grounder of this data and config is read without the lock
    cfg["grounder"]["out"] = str(tmp_path / "g_done")
    first = decision_train.stage_grounder(cfg, data, meta)
    mtime = first.stat().st_mtime_ns
    holder(tmp_path / "g_done")
    assert decision_train.stage_grounder(cfg, data, meta) == first and first.stat().st_mtime_ns == mtime
    count("second writer of an artifact directory", 3, 3, lost=0)


# =============================================================== item 9: signals to the warm-up's main process
def _children(pid: int) -> dict[int, str]:
    """Live (non-zombie) processes whose parent is ``pid``, from /proc: ``{pid: command line}``."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        state, ppid = stat[stat.rindex(")") + 2:].split()[:2]
        if int(ppid) == pid and state != "Z":
            found[int(entry)] = cmd
    return found


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"  # a zombie has ended (it only waits to be reaped)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc; PR_SET_PDEATHSIG is Linux only")
@pytest.mark.parametrize("sig,rc", [(signal.SIGTERM, 143), (signal.SIGINT, 130), (signal.SIGKILL, -signal.SIGKILL)],
                         ids=["SIGTERM", "SIGINT", "SIGKILL"])
def test_warmup_workers_end_with_their_parent(sig, rc, tmp_path):
    out = tmp_path / "wu"
    args = [sys.executable, str(ROOT / "recipes" / "warmup.py"), "scenario=merge", "horizon=2", "vehicles_count=5",
            "max_episode_steps=40", "seed=1", "samples=100000", "workers=2", f"out={out}", "progress=false"]
    proc = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.time() + 180
        while True:  # both workers started and busy (the first episode is finished)
            kids = _children(proc.pid)
            workers = [p for p, cmd in kids.items() if "spawn_main" in cmd]
            if len(workers) == 2 and list(out.glob("chunks/ep*.npz")):
                break
            assert proc.poll() is None, proc.stderr.read()[-2000:]
            assert time.time() < deadline, f"the workers did not start: {kids}"
            time.sleep(0.05)
        with pytest.raises(LockedError, match=rf"pid {proc.pid} "):  # while it runs, it holds the directory's lock
            DirLock(out).acquire()
        os.kill(proc.pid, sig)  # the main process only, as `kill <pid>` does
        assert proc.wait(timeout=30) == rc
        deadline = time.time() + 5
        while [p for p in kids if _alive(p)] and time.time() < deadline:
            time.sleep(0.05)
        left = {p: kids[p] for p in kids if _alive(p)}
        assert not left, f"{sig.name}: processes outlived the warm-up's main process: {left}"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # whatever is left of the group, if the test failed
        except ProcessLookupError:
            pass
        proc.wait()
    assert list(out.glob("chunks/ep*.npz"))  # the finished episodes are kept: a rerun resumes from them
    count(f"signal to the warm-up main process ({sig.name})", 1, 1, lost=0)
