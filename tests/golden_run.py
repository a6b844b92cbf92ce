"""Fingerprints of one tiny end-to-end run, read from the files it writes (not from its code).

``tests/decision/test_golden_run.py`` compares them with ``tests/data/golden_run.json``: the same seeds must
give the same warm-up data, grounder weights, first PPO batches and final actor. The run uses
``collector.kind=single`` and ``OMP_NUM_THREADS=1``: one process holds every generator. (``multi_sync`` runs
are reproducible too, since its workers seed their generators from their env seeds:
``tests/experiments/test_learning_curves.py``.)

Two kinds of fingerprint. The warm-up data is simulated in Python and numpy and is hashed (bit for bit on
every machine). What torch trains (grounder, actor, PPO loss module, distiller) is summarised per tensor by
its sum and its sum of absolute values, and the PPO history by its numbers: torch picks CPU kernels by
instruction set (AVX2, AVX-512, ...), so the same code gives weights that differ in the last bits from one
CPU to another (seen: the history's first PPO loss 0.08960291 on one machine, 0.08960295 on an AMD EPYC
with AVX-512). The test compares those with a relative tolerance of 1e-4, far below what a changed seed,
setting or formula moves them. Regenerate the file only for a change that is meant to alter results:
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

import torch

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "golden_run.json"


def command(tmp: Path) -> list[str]:
    return [sys.executable, str(ROOT / "recipes" / "gapl_ppo.py"), "scenario=merge", f"out={tmp / 'run'}",
            "warmup.samples=40", "warmup.workers=1", f"warmup.out={tmp / 'wu'}", f"grounder.out={tmp / 'g'}",
            "grounder.max_epochs=2", "ppo.num_envs=2", "ppo.frames_per_batch=32", "ppo.minibatch=16", "ppo.epochs=1",
            "eval.episodes=1", f"llm.cache_path={tmp / 'c.sqlite'}", "progress=false", "env.vehicles_count=5",
            "ppo.d_model=16", "ppo.total_frames=64", "checkpoint_every=1", "collector.kind=single",
            # the grounder settings the fingerprints were recorded with (the defaults are lr 1e-3, batch 32)
            "grounder.lr=1e-4", "grounder.batch_size=128"]


def _digest(tensors: dict) -> dict[str, str]:
    return {k: hashlib.sha256(v.detach().contiguous().cpu().numpy().tobytes()).hexdigest()[:16]
            for k, v in sorted(tensors.items())}


def _without_key_bias(name: str, value):
    """An attention layer's ``in_proj_bias`` without its middle third, the key bias. Softmax does not change
    when the same number is added to every score of a query, so the key bias gets no gradient in exact
    arithmetic: its gradient is rounding noise (about 1e-12 against 1e-5 for the query and value biases),
    which Adam scales up to steps of the learning rate's size. Those entries then differ from one CPU to
    another by far more than the tolerance (seen: 1e-4 in a sum of 1e-3), while every trained value stays
    within it."""
    if name.endswith("in_proj_bias"):
        third = value.shape[0] // 3
        return torch.cat([value[:third], value[2 * third:]])
    return value


def _summary(tensors: dict) -> dict[str, list[float]]:
    """``{name: [sum, sum of |x|]}`` in float64: robust to last-bit differences, moved by any real change
    (attention key biases left out: :func:`_without_key_bias`)."""
    out = {}
    for k, v in sorted(tensors.items()):
        if v.is_floating_point():
            v = _without_key_bias(k, v.detach().double())
            out[k] = [float(v.sum()), float(v.abs().sum())]
    return out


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
        "grounder": _summary(model),
        "history": [{k: v for k, v in row.items() if k != "frames_per_s"} for row in history],
        "actor": _summary(ckpt["actor"]),
        "loss": _summary(ckpt["loss"]),
        "distiller": _summary(ckpt["distiller"]),
    }


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as d:
        fp = fingerprints(Path(d))
    print(json.dumps(fp, indent=1))
    if "--write" in sys.argv:
        GOLDEN.write_text(json.dumps(fp, indent=1) + "\n")
