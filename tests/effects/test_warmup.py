import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import recipe_calls

from gapl.config import ConfigError
from gapl.effects.warmup import WarmupConfig, generate_warmup, load_warmup

ROOT = Path(__file__).resolve().parents[2]
TINY = dict(scenario="merge", horizon=2, vehicles_count=5, max_episode_steps=4, seed=7)


def test_write_and_load_exact_counts(tmp_path):
    cfg = WarmupConfig(samples=23, workers=1, out=str(tmp_path / "w"), **TINY)  # ceil(23/5) = 5 states
    generate_warmup(cfg, progress=False)
    data, meta = load_warmup(cfg.out)
    assert data.batch_size == (5,)
    assert meta["states"] == 5 and meta["samples"] == 25
    assert data["observation"].shape == (5, 5, 5)
    assert data["effects"].shape == (5, 5, 4) and data["effects_std"].shape == (5, 5, 4)
    assert np.isfinite(data["effects"].numpy()).all()
    pairs = list(zip(data["episode"].tolist(), data["step"].tolist()))
    assert len(set(pairs)) == len(pairs)
    assert pairs[:4] == [(0, 0), (0, 1), (0, 2), (0, 3)]  # episode 0 capped at 4 steps
    assert meta["versions"]["torchrl"].startswith("0.15")
    # a second call reuses the dataset instead of recomputing it
    mtime = os.path.getmtime(Path(cfg.out) / "meta.json")
    generate_warmup(cfg, progress=False)
    assert os.path.getmtime(Path(cfg.out) / "meta.json") == mtime


def test_same_data_for_one_or_two_workers(tmp_path):
    one = WarmupConfig(samples=30, workers=1, out=str(tmp_path / "one"), **TINY)
    two = WarmupConfig(samples=30, workers=2, out=str(tmp_path / "two"), **TINY)
    generate_warmup(one, progress=False)
    generate_warmup(two, progress=False)
    a, _ = load_warmup(one.out)
    b, _ = load_warmup(two.out)
    for key in ("observation", "effects", "episode", "step"):
        np.testing.assert_array_equal(a[key].numpy(), b[key].numpy())


def test_other_config_in_same_out_is_refused(tmp_path):
    generate_warmup(WarmupConfig(samples=5, workers=1, out=str(tmp_path / "w"), **TINY), progress=False)
    other = dict(TINY, horizon=3)
    with pytest.raises(ConfigError, match=r"another config.*horizon"):
        generate_warmup(WarmupConfig(samples=5, workers=1, out=str(tmp_path / "w"), **other), progress=False)


def test_kill_and_resume(tmp_path):
    out = tmp_path / "killed"
    args = [sys.executable, str(ROOT / "recipes" / "warmup.py"), "scenario=merge", "horizon=2", "vehicles_count=5",
            "max_episode_steps=3", "seed=7", "samples=60", "workers=2", f"out={out}", "progress=false"]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / "chunks").glob("ep*.npz")):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # kill -9 the recipe and its workers
    proc.wait()
    chunks_before = sorted(p.name for p in (out / "chunks").glob("ep*.npz"))
    assert chunks_before, "no chunk was written before the kill"
    assert not (out / "meta.json").exists()
    for chunk in (out / "chunks").glob("ep*.npz"):  # a partial write is never left as a chunk (only as a temp file)
        with np.load(chunk) as z:
            assert z["effects"].shape[0] == z["step"].shape[0] > 0
    res = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert not list((out / "chunks").glob(".*.tmp"))  # the resume removed any temp file the kill left
    data, meta = load_warmup(out)
    assert meta["states"] == 12 and data.batch_size == (12,)
    assert meta["states_resumed_from_chunks"] >= 1
    pairs = list(zip(data["episode"].tolist(), data["step"].tolist()))
    assert len(set(pairs)) == len(pairs)
    # identical to an uninterrupted run
    ref = WarmupConfig(samples=60, workers=1, out=str(tmp_path / "ref"), scenario="merge", horizon=2,
                       vehicles_count=5, max_episode_steps=3, seed=7)
    generate_warmup(ref, progress=False)
    r, _ = load_warmup(ref.out)
    np.testing.assert_array_equal(r["effects"].numpy(), data["effects"].numpy())
    np.testing.assert_array_equal(r["observation"].numpy(), data["observation"].numpy())


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(scenario="city"), r"scenario='city'.*allowed values"),
        (dict(horizon=0), r"horizon=0.*allowed values"),
        (dict(samples=0), r"samples=0"),
        (dict(env={"lanes_count": 7}), r"lanes_count=7.*\[2, 3, 4\]"),
        (dict(env={"lanes": 3}), r"env: unknown key\(s\) \['lanes'\]"),
    ],
)
def test_bad_warmup_config(kwargs, match, tmp_path):
    with pytest.raises((ConfigError, ValueError), match=match):
        WarmupConfig(out=str(tmp_path), **kwargs)


def test_recipe_rejects_bad_override_before_work(tmp_path):
    from hydra.errors import ConfigCompositionException

    from gapl.effects import warmup

    # in this process: the recipe's composed config (recipe_calls) through gapl.effects.warmup.run, whose
    # ConfigError recipes/warmup.py prints as "error: ..." with exit status 2
    with pytest.raises(ConfigError) as err:
        warmup.run(recipe_calls.values("warmup", "horizon=0", f"out={tmp_path / 'x'}"))
    assert "horizon=0" in str(err.value) and "allowed values" in str(err.value)
    assert not (tmp_path / "x").exists()
    with pytest.raises(ConfigCompositionException, match="horizn"):  # hydra's struct check, before the recipe runs
        recipe_calls.compose("warmup", "horizn=3")
    # forced past hydra's struct check: the recipe names the allowed keys (the command line, end to end)
    res = subprocess.run([sys.executable, str(ROOT / "recipes" / "warmup.py"), "+horizn=3", f"out={tmp_path / 'x'}"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "warm-up config: unknown key(s) ['horizn']; allowed keys: ['behaviour', 'common_seeds', 'continuation', 'driver', 'driver_grounder', 'env'" in res.stderr
    assert not (tmp_path / "x").exists()


def test_the_continuation_is_part_of_a_datasets_identity_only_off_the_paper_reading():
    from gapl.effects.warmup import WarmupConfig
    from gapl.evaluation.advice import TruthConfig

    paper = WarmupConfig(scenario="merge", samples=10, out="/tmp/x")
    assert "continuation" not in paper.identity()  # datasets made before the option keep their identity
    assert paper.rollout_config().continuation == "repeat"
    driven = WarmupConfig(scenario="merge", samples=10, out="/tmp/x", continuation="idm_mobil")
    assert driven.identity()["continuation"] == "idm_mobil" and driven.identity() != paper.identity()
    assert driven.rollout_config().continuation == "idm_mobil"
    assert "continuation" not in TruthConfig().base_identity()
    assert TruthConfig(continuation="idm_mobil").rollout_config().continuation == "idm_mobil"
    with pytest.raises(ConfigError, match=r"continuation.*allowed"):
        WarmupConfig(scenario="merge", samples=10, out="/tmp/x", continuation="idle")
    with pytest.raises(ConfigError, match=r"truth\.continuation"):
        TruthConfig(continuation="idle")
