"""Shared fixtures of the grounder tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def train_tiny_highway(tmp_path):
    """``train(model) -> (model, meta, out)``: a tiny two-lane highway warm-up, then ``recipes/train_grounder.py``'s
    run with the ``model:`` section given (d_model 16, 2 epochs), loaded back from its checkpoint."""
    from gapl.effects.warmup import WarmupConfig, generate_warmup
    from gapl.grounder.train import load_grounder, run

    data = tmp_path / "w"
    generate_warmup(WarmupConfig(scenario="highway", samples=40, horizon=2, workers=1, out=str(data),
                                 env={"lanes_count": 2}), progress=False)

    def train(model: dict):
        out = tmp_path / "g"
        run({"scenario": "highway", "data": str(data), "out": str(out), "model": {**model, "d_model": 16},
             "train": {"max_epochs": 2, "patience": 2, "batch_size": 4}, "progress": False})
        return (*load_grounder(out / "grounder.pt", scenario="highway"), out)

    return train
