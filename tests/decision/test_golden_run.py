"""The same seeds give the same warm-up data, grounder, PPO batches and weights as the recorded run
(``tests/golden_run.py``): a refactor that moves code must not change results."""

import json

from golden_run import GOLDEN, fingerprints


def test_tiny_run_matches_recorded_fingerprints(tmp_path):
    recorded = json.loads(GOLDEN.read_text())
    now = fingerprints(tmp_path)
    for part in ("warmup", "grounder", "history", "actor", "loss", "distiller"):
        assert now[part] == recorded[part], f"{part} differs from {GOLDEN}"
