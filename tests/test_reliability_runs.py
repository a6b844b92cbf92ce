"""Reliability of the main job's run directory (``recipes/gapl_ppo.py out=``): one writer at a time,
resume only of the same config, a checkpoint/history/log triple that a kill cannot split, clear
errors for damaged files and for an unwritable or full ``out=``, bounds of the PPO budget.

Faults are injected into real processes: a second real run, ``kill -9`` (the process kills itself
at an exact point through a wrapper that patches ``gapl.io.atomic_write_bytes`` or the CSV logger),
truncated and garbage files, ``ENOSPC``/``EROFS`` raised by the real ``fsync`` of an atomic write.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from gapl.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "gapl_ppo.py"
FPB = 8  # frames per batch of every run below

# Runs recipes/gapl_ppo.py with a fault injected at an exact point (GAPL_TEST_FAULT):
#   kill_history_rows:N   SIGKILL itself when history.json is about to be written with N rows
#   kill_csv_step:S       SIGKILL itself when the CSV logger writes loss_ppo at step S
#   <errno>:<file>:<k>    the k-th atomic write of <file> fails in its real fsync with OSError(<errno>)
WRAPPER = r"""
import errno, json, os, runpy, signal, sys
import gapl.io as gio

spec = os.environ.get("GAPL_TEST_FAULT", "").split(":")
orig = gio.atomic_write_bytes
seen = {}

def patched(path, data):
    name = os.path.basename(str(path))
    seen[name] = seen.get(name, 0) + 1
    if spec[0] == "kill_history_rows" and name == "history.json" and len(json.loads(data)) == int(spec[1]):
        os.kill(os.getpid(), signal.SIGKILL)
    if spec[0] in ("ENOSPC", "EROFS") and name == spec[1] and seen[name] == int(spec[2]):
        code = getattr(errno, spec[0])
        real_fsync = gio.os.fsync
        def failing_fsync(fd):
            raise OSError(code, os.strerror(code))
        gio.os.fsync = failing_fsync
        try:
            return orig(path, data)
        finally:
            gio.os.fsync = real_fsync
    return orig(path, data)

gio.atomic_write_bytes = patched
if spec[0] == "kill_csv_step":
    from torchrl.record.loggers.csv import CSVExperiment
    real_add = CSVExperiment.add_scalar
    def add_scalar(self, name, value, global_step=None):
        if name == "loss_ppo" and global_step == int(spec[1]):
            os.kill(os.getpid(), signal.SIGKILL)
        return real_add(self, name, value, global_step)
    CSVExperiment.add_scalar = add_scalar
sys.argv = [sys.argv[1]] + sys.argv[2:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def overrides(out: Path, stages: Path, *extra: str) -> list[str]:
    """The tiny run's overrides; ``extra`` ones replace those of the same key."""
    base = [f"out={out}", "scenario=merge", "preset=wo_distiller", "warmup.samples=40", "warmup.workers=1",
            "warmup.horizon=4", f"warmup.out={stages / 'wu'}", f"grounder.out={stages / 'g'}", "grounder.max_epochs=2",
            "ppo.num_envs=1", f"ppo.frames_per_batch={FPB}", "ppo.minibatch=8", "ppo.epochs=1", "eval.episodes=0",
            f"llm.cache_path={stages / 'cache.sqlite'}", "progress=false", "env.vehicles_count=5", "ppo.d_model=16"]
    merged = dict(o.split("=", 1) for o in base)
    merged.update(o.split("=", 1) for o in extra)
    return [f"{k}={v}" for k, v in merged.items()]


def job(out: Path, stages: Path, *extra: str, wrapped: bool = False) -> list[str]:
    """The command of a tiny run; ``wrapped``: through :data:`WRAPPER` (faults from ``GAPL_TEST_FAULT``)."""
    head = [sys.executable, "-c", WRAPPER, str(RECIPE)] if wrapped else [sys.executable, str(RECIPE)]
    return [*head, *overrides(out, stages, *extra)]


def run_job(cmd: list[str], fault: str | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, GAPL_TEST_FAULT=fault or "")
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)


def load_recipe():
    from gapl.decision import train

    return train


def compose(out: Path, stages: Path, *extra: str) -> dict:
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        cfg = hydra_compose("gapl_ppo", overrides=overrides(out, stages, *extra))
    return OmegaConf.to_container(cfg, resolve=True)


def csv_steps(out: Path, name: str = "frames") -> list[int]:
    path = out / "logs" / "train" / "scalars" / f"{name}.csv"
    return [int(float(line.split(",")[0])) for line in path.read_text().splitlines() if line.strip()]


def frames_of(rows: list[dict]) -> list[int]:
    return [r["frames"] for r in rows]


@pytest.fixture(scope="module")
def stages(tmp_path_factory):
    """Warm-up data shared by every run below (the recipe reuses it)."""
    return tmp_path_factory.mktemp("stages")


@pytest.fixture(scope="module")
def recipe():
    return load_recipe()


@pytest.fixture(scope="module")
def base_run(tmp_path_factory, stages):
    """A finished real run: 3 batches of 8 frames, a checkpoint after each."""
    out = tmp_path_factory.mktemp("base") / "run"
    res = run_job(job(out, stages, "ppo.total_frames=24", "checkpoint_every=1"))
    assert res.returncode == 0, res.stderr[-3000:]
    return out


@pytest.fixture
def run_copy(base_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(base_run, out)
    return out


# ======================================================================== 3. one run per out=
def test_second_run_on_the_same_out_is_refused_naming_the_holder(stages, tmp_path):
    """Two real processes on one out=: the second exits 2 naming the first (its pid) and writes
    nothing; the first's files stay its own; after kill -9 of the first the lock is gone."""
    out = tmp_path / "run"
    first = subprocess.Popen(job(out, stages, "ppo.total_frames=100000", "checkpoint_every=1"), cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.time() + 300
        while not (out / "checkpoint.pt").exists():
            assert first.poll() is None, first.stderr.read().decode()[-3000:]
            assert time.time() < deadline, "the first run wrote no checkpoint in 300 s"
            time.sleep(0.05)
        second = run_job(job(out, stages, "ppo.total_frames=16", "checkpoint_every=1", "ppo.lr=0.001"))
        assert second.returncode == 2, second.stderr[-3000:]
        assert f"error: run directory (out=) {out} is in use by another process (pid {first.pid} on " in second.stderr
        assert "gapl_ppo.py" in second.stderr  # the holder's command line
        assert first.poll() is None  # the first run goes on
        assert not (out / "summary.json").exists()
        state = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)
        assert state["config"]["ppo"]["lr"] == 3e-4 and state["config"]["ppo"]["total_frames"] == 100000
        steps = csv_steps(out)
        assert steps == list(range(FPB, FPB * len(steps) + 1, FPB))  # one writer: no interleaved rows
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait()
    # the kernel dropped the lock with its holder: a resume takes the directory over
    done = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)["frames"]
    res = run_job(job(out, stages, f"ppo.total_frames={done + FPB}", "checkpoint_every=1", "resume=true"))
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads((out / "summary.json").read_text())["frames"] == done + FPB


# ======================================================================== 4. resume checks the config
@pytest.mark.parametrize("change,shown", [
    (["scenario=highway"], ["scenario: 'merge' -> 'highway'"]),
    (["preset=gapl"], ["preset: 'wo_distiller' -> 'gapl'"]),
    (["ppo.d_model=32"], ["ppo.d_model: 16 -> 32"]),
    (["ppo.lr=0.001", "decision.alpha=0.5", "env.vehicles_count=6"],
     ["decision.alpha: 0.9 -> 0.5", "env.vehicles_count: 5 -> 6", "ppo.lr: 0.0003 -> 0.001"]),
    (["decision.advice_credit=step"], ["decision.advice_credit: 'return' -> 'step'"]),
])
def test_resume_refuses_a_checkpoint_of_another_config(recipe, run_copy, stages, tmp_path, change, shown):
    before = (run_copy / "checkpoint.pt").read_bytes()
    cfg = compose(run_copy, stages, "ppo.total_frames=32", "checkpoint_every=1", "resume=true", *change,
                  f"warmup.out={tmp_path / 'wu-new'}")
    with pytest.raises(ConfigError, match="resume=true: .*checkpoint.pt was written with another config") as err:
        recipe.run(cfg)
    for text in shown:
        assert text in str(err.value)
    assert str(err.value).count(" -> ") == 1 + len(shown)  # "checkpoint -> now", then only the differing keys
    assert not (tmp_path / "wu-new").exists()  # refused before any work
    assert (run_copy / "checkpoint.pt").read_bytes() == before


def test_resume_of_a_checkpoint_written_before_advice_credit_reads_it_as_return(recipe, run_copy, stages):
    """A checkpoint whose config has no decision.advice_credit (runs before the option) trained with the paper's
    credit: resuming it with the default continues, with step it is refused."""
    path = run_copy / "checkpoint.pt"
    state = torch.load(path, map_location="cpu", weights_only=False)
    del state["config"]["decision"]["advice_credit"]
    del state["config"]["grounder"]["mirror"]  # also before grounder.mirror: auto on this scenario reads the same
    del state["config"]["grounder"]["approach"]  # and before grounder.approach: its grounder had none
    torch.save(state, path)
    with pytest.raises(ConfigError, match="decision.advice_credit: 'return' -> 'step'"):
        recipe.run(compose(run_copy, stages, "ppo.total_frames=32", "resume=true", "decision.advice_credit=step"))
    recipe.run(compose(run_copy, stages, "ppo.total_frames=32", "checkpoint_every=1", "resume=true"))
    assert json.loads((run_copy / "summary.json").read_text())["frames"] == 32


def test_resume_of_another_model_size_exits_2_and_a_larger_budget_continues(run_copy, stages):
    res = run_job(job(run_copy, stages, "ppo.total_frames=32", "checkpoint_every=1", "resume=true", "ppo.d_model=32"))
    assert res.returncode == 2, res.stderr[-3000:]
    assert "error: resume=true: " in res.stderr and "ppo.d_model: 16 -> 32" in res.stderr
    assert "Traceback" not in res.stderr
    # ppo.total_frames may change: the run continues
    res = run_job(job(run_copy, stages, "ppo.total_frames=32", "checkpoint_every=1", "resume=true"))
    assert res.returncode == 0, res.stderr[-3000:]
    assert frames_of(json.loads((run_copy / "history.json").read_text())) == [8, 16, 24, 32]
    assert csv_steps(run_copy) == [8, 16, 24, 32]


def test_resume_with_nothing_to_resume_says_so(recipe, stages, tmp_path, caplog):
    out = tmp_path / "empty"
    with caplog.at_level("WARNING", logger="gapl.gapl_ppo"):
        summary = recipe.run(compose(out, stages, "ppo.total_frames=8", "resume=true"))
    assert summary["frames"] == 8
    assert f"resume=true: nothing to resume, {out / 'checkpoint.pt'} does not exist; training from scratch" \
        in caplog.text


def test_kills_between_checkpoint_history_and_log_lose_no_row_and_log_no_step_twice(stages, tmp_path):
    """kill -9 (1) after a batch was logged but before its checkpoint, (2) between checkpoint.pt and
    history.json; each resume continues from the checkpoint: no history row lost, no CSV step twice."""
    out = tmp_path / "run"
    cmd = job(out, stages, "ppo.total_frames=48", "checkpoint_every=2", wrapped=True)
    res = run_job(cmd, fault="kill_csv_step:24")  # batch 3 logged, last checkpoint: batch 2
    assert res.returncode == -signal.SIGKILL, res.stderr[-3000:]
    assert torch.load(out / "checkpoint.pt", weights_only=False)["frames"] == 16
    assert 24 in csv_steps(out, "batch")  # the killed run had logged past its checkpoint
    res = run_job(cmd + ["resume=true"], fault="kill_history_rows:4")  # checkpoint 4 written, history.json not
    assert res.returncode == -signal.SIGKILL, res.stderr[-3000:]
    state = torch.load(out / "checkpoint.pt", weights_only=False)
    assert state["frames"] == 32 and frames_of(state["history"]) == [8, 16, 24, 32]
    assert len(json.loads((out / "history.json").read_text())) < 4  # the pair on disk is split ...
    res = run_job(cmd + ["resume=true"])
    assert res.returncode == 0, res.stderr[-3000:]
    expected = list(range(FPB, 49, FPB))
    assert frames_of(json.loads((out / "history.json").read_text())) == expected  # ... and made whole again
    assert frames_of(torch.load(out / "checkpoint.pt", weights_only=False)["history"]) == expected
    assert [r["batch"] for r in json.loads((out / "history.json").read_text())] == [1, 2, 3, 4, 5, 6]
    for name in ("frames", "batch", "loss_ppo"):
        assert csv_steps(out, name) == expected, name  # each step once


# ======================================================================== 10. damaged checkpoint / history
def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "garbage":
        path.write_bytes(os.urandom(len(data)))
    else:
        path.write_bytes(b"")


@pytest.mark.parametrize("how", ["truncated", "garbage", "empty"])
def test_damaged_checkpoint_is_named_with_what_to_do(recipe, run_copy, stages, tmp_path, how):
    from gapl.evaluation.planners import load_policy_checkpoint
    from gapl.evaluation.shaped_return import ShapedReturnScorer
    from gapl.runs import DamagedFileError

    ckpt = run_copy / "checkpoint.pt"
    _damage(ckpt, how)
    damaged = ckpt.read_bytes()
    cfg = compose(run_copy, stages, "ppo.total_frames=32", "resume=true", f"warmup.out={tmp_path / 'wu-new'}")
    name = re.escape(str(ckpt))
    with pytest.raises(DamagedFileError, match=rf"{name} is damaged \(.*\): delete it \(or run with resume=false\) "
                                               r"to train from scratch, or restore it from a copy"):
        recipe.run(cfg)
    assert ckpt.read_bytes() == damaged and not (tmp_path / "wu-new").exists()  # left as it was, no work done
    for load in (load_policy_checkpoint, ShapedReturnScorer):
        with pytest.raises(DamagedFileError, match=rf"{name} is damaged \(.*\): restore it from a copy, or train"):
            load(ckpt)


def test_damaged_checkpoint_given_to_evaluate_exits_2(run_copy, tmp_path):
    _damage(run_copy / "checkpoint.pt", "truncated")
    res = subprocess.run([sys.executable, str(ROOT / "recipes" / "evaluate.py"), "planner=ppo", "scenario=merge",
                          f"checkpoint={run_copy / 'checkpoint.pt'}", "episodes=1", "workers=1", "progress=false",
                          "env.vehicles_count=5", f"out={tmp_path / 'eval'}", "llm.cache_path=null"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2, res.stderr[-3000:]
    assert f"error: {run_copy / 'checkpoint.pt'} is damaged (" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.parametrize("how", ["truncated", "garbage"])
def test_damaged_history_is_rebuilt_from_the_checkpoint(recipe, run_copy, stages, how):
    _damage(run_copy / "history.json", how)
    summary = recipe.run(compose(run_copy, stages, "ppo.total_frames=32", "checkpoint_every=1", "resume=true"))
    assert summary["frames"] == 32
    assert frames_of(json.loads((run_copy / "history.json").read_text())) == [8, 16, 24, 32]


def test_checkpoint_without_history_and_a_damaged_history_json_is_named(recipe, run_copy, stages):
    state = torch.load(run_copy / "checkpoint.pt", weights_only=False)
    del state["history"]  # a checkpoint written before the history moved into it
    torch.save(state, run_copy / "checkpoint.pt")
    (run_copy / "history.json").write_text('[{"batch": 1, "frames": 8}, {"batch": 2, "fra')
    name = re.escape(str(run_copy / "history.json"))
    with pytest.raises(ConfigError, match=rf"{name} is damaged \(JSONDecodeError: .*\): delete it to resume with no "
                                          "history rows before batch 3, or restore it"):
        recipe.run(compose(run_copy, stages, "ppo.total_frames=32", "resume=true"))
    # a whole history.json of such a checkpoint is cut to its batches
    (run_copy / "history.json").write_text(json.dumps([{"batch": b, "frames": 8 * b} for b in (1, 2, 3, 4)]))
    summary = recipe.run(compose(run_copy, stages, "ppo.total_frames=32", "resume=true"))
    assert summary["frames"] == 32
    assert frames_of(json.loads((run_copy / "history.json").read_text())) == [8, 16, 24, 32]


# ======================================================================== 11. unwritable or full out=
def test_out_that_is_a_file_exits_2(stages, tmp_path):
    out = tmp_path / "a_file"
    out.write_text("mine\n")
    res = run_job(job(out, stages, "ppo.total_frames=8"))
    assert res.returncode == 2, res.stderr[-3000:]
    assert f"error: out='{out}' is a file, not a directory" in res.stderr and "Traceback" not in res.stderr
    assert out.read_text() == "mine\n"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a chmod 0555 directory; "
                                               "test_full_or_read_only_disk_exits_2_and_keeps_the_checkpoint covers it")
def test_read_only_out_exits_2(stages, tmp_path):
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    try:
        res = run_job(job(out, stages, "ppo.total_frames=8"))
    finally:
        out.chmod(0o755)
    assert res.returncode == 2, res.stderr[-3000:]
    assert f"error: out='{out}' cannot be used as the run directory (EACCES" in res.stderr


@pytest.mark.parametrize("fault,file,message", [
    ("ENOSPC:checkpoint.pt:2", "checkpoint.pt", "ENOSPC: No space left on device"),
    ("EROFS:history.json:1", "history.json", "EROFS: Read-only file system"),
    ("ENOSPC:summary.json:1", "summary.json", "ENOSPC: No space left on device"),
])
def test_full_or_read_only_disk_exits_2_and_keeps_the_checkpoint(stages, tmp_path, fault, file, message):
    out = tmp_path / "run"
    res = run_job(job(out, stages, "ppo.total_frames=24", "checkpoint_every=1", wrapped=True), fault=fault)
    assert res.returncode == 2, res.stderr[-3000:]
    assert f"error: cannot write {out / file} ({message}): free disk space" in res.stderr
    assert "Traceback" not in res.stderr
    assert not list(out.glob(".*.tmp"))  # the failed write left no temp file
    if file == "checkpoint.pt":  # the first checkpoint is intact and resumes
        state = torch.load(out / "checkpoint.pt", weights_only=False)
        assert state["batch"] == 1 and frames_of(state["history"]) == [8]
        res = run_job(job(out, stages, "ppo.total_frames=24", "checkpoint_every=1", "resume=true"))
        assert res.returncode == 0, res.stderr[-3000:]
        assert frames_of(json.loads((out / "history.json").read_text())) == [8, 16, 24]


# ======================================================================== 12. bounds of the PPO budget
@pytest.mark.parametrize("override,match", [
    ("ppo.num_envs=65", r"ppo.num_envs=65 is out of range; allowed values: integers in \[1, 64\]"),
    ("ppo.total_frames=1000000001", r"ppo.total_frames=1000000001 is out of range; allowed values: integers in "
                                    r"\[1, 1000000000\]"),
])
def test_ppo_budget_has_upper_bounds(recipe, stages, tmp_path, override, match):
    with pytest.raises(ConfigError, match=match):
        recipe.validate(compose(tmp_path / "run", stages, override))
    recipe.validate(compose(tmp_path / "run", stages, "ppo.num_envs=64", "ppo.frames_per_batch=256",
                            "ppo.total_frames=1000000000"))  # the bounds themselves are allowed
