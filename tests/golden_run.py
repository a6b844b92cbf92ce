"""Fingerprints of one tiny end-to-end run, read from the files it writes (not from its code).

``tests/decision/test_golden_run.py`` compares them with ``tests/data/golden_run.json``, recorded with the
code before the package layout of 2026-12 moved modules: the same seeds must give the same warm-up
data, grounder weights, first PPO batches and final actor. The run uses ``collector.kind=single`` and ``OMP_NUM_THREADS=1``:
with ``multi_sync`` the first batch is identical run to run but later ones depend on which worker
delivers first. Regenerate the file only for a change that is meant to alter results:
``python tests/golden_run.py --write``.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "golden_run.json"


def command(tmp: Path) -> list[str]:
    return [sys.executable, str(ROOT / "recipes" / "gapl_ppo.py"), "scenario=merge", f"out={tmp / 'run'}",
            "warmup.samples=40", "warmup.workers=1", f"warmup.out={tmp / 'wu'}", f"grounder.out={tmp / 'g'}",
            "grounder.max_epochs=2", "ppo.num_envs=2", "ppo.frames_per_batch=32", "ppo.minibatch=16", "ppo.epochs=1",
            "eval.episodes=1", f"llm.cache_path={tmp / 'c.sqlite'}", "progress=false", "env.vehicles_count=5",
            "ppo.d_model=16", "ppo.total_frames=64", "checkpoint_every=1", "collector.kind=single"]


def _digest(tensors: dict) -> dict[str, str]:
    return {k: hashlib.sha256(v.detach().contiguous().cpu().numpy().tobytes()).hexdigest()[:16]
            for k, v in sorted(tensors.items())}


def fingerprints(tmp: Path) -> dict:
    import torch
    from tensordict import TensorDict

    res = subprocess.run(command(tmp), cwd=ROOT, capture_output=True, text=True, timeout=900,
                         env={**os.environ, "LITELLM_LOCAL_MODEL_COST_MAP": "True", "OMP_NUM_THREADS": "1"})
    if res.returncode != 0:
        raise RuntimeError(res.stderr[-3000:])
    data = TensorDict.load_memmap(tmp / "wu" / "data")
    grounder = torch.load(tmp / "g" / "grounder.pt", weights_only=False)
    ckpt = torch.load(tmp / "run" / "checkpoint.pt", weights_only=False)
    history = json.loads((tmp / "run" / "history.json").read_text())
    model = grounder["state_dict"]
    return {
        "warmup": _digest({"/".join(k) if isinstance(k, tuple) else k: v
                           for k, v in data.items(include_nested=True, leaves_only=True)}),
        "grounder": _digest(model),
        "history": [{k: v for k, v in row.items() if k != "frames_per_s"} for row in history],
        "actor": _digest(ckpt["actor"]),
        "loss": _digest(ckpt["loss"]),
        "distiller": _digest(ckpt["distiller"]),
    }


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as d:
        fp = fingerprints(Path(d))
    print(json.dumps(fp, indent=1))
    if "--write" in sys.argv:
        GOLDEN.write_text(json.dumps(fp, indent=1) + "\n")
