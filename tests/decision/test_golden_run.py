"""The same seeds give the same warm-up data, grounder, PPO batches and weights as the recorded run
(``tests/golden_run.py``): a refactor that moves code must not change results."""

import json

import pytest
from golden_run import GOLDEN, fingerprints

TRAINED = ("grounder", "actor", "loss", "distiller")


def test_tiny_run_matches_recorded_fingerprints(tmp_path):
    recorded = json.loads(GOLDEN.read_text())
    now = fingerprints(tmp_path)
    assert now["warmup"] == recorded["warmup"], f"the warm-up data differs from {GOLDEN}"  # bit for bit
    # torch's results differ in the last bits between CPUs (tests/golden_run.py): compared with a tolerance
    assert len(now["history"]) == len(recorded["history"])
    for mine, theirs in zip(now["history"], recorded["history"], strict=True):
        assert mine.keys() == theirs.keys()
        for key, value in theirs.items():
            assert mine[key] == pytest.approx(value, rel=1e-4, abs=1e-6), f"history {key} differs from {GOLDEN}"
    for part in TRAINED:
        assert now[part].keys() == recorded[part].keys(), f"{part}: other tensors than in {GOLDEN}"
        for name, value in recorded[part].items():
            assert now[part][name] == pytest.approx(value, rel=1e-4, abs=1e-5), f"{part} {name} differs from {GOLDEN}"
