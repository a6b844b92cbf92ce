"""Experiment loggers (gapl.loggers): csv and tensorboard records with the documented metric names;
a missing optional logger package is a clear error before any work."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from gapl.config import ConfigError
from gapl.loggers import GROUNDER_METRICS, LOGGERS, PPO_METRICS, RunLogger, check_logger

ROOT = Path(__file__).resolve().parents[1]


def csv_rows(run: Path, name: str) -> list[tuple[float, float]]:
    path = run / "logs" / "train" / "scalars" / f"{name}.csv"
    return [tuple(float(x) for x in line.split(",")) for line in path.read_text().splitlines() if line.strip()]


def tb_scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted((run / "tensorboard").rglob("events.out.tfevents.*"))
    assert files, "no TensorBoard event file"
    out: dict[str, list[tuple[int, float]]] = {}
    for f in files:
        acc = EventAccumulator(str(f))
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            out.setdefault(tag, []).extend((e.step, e.value) for e in acc.Scalars(tag))
    return out


def test_csv_and_tensorboard_write_the_documented_names(tmp_path):
    values = {name: float(i) + 0.5 for i, name in enumerate(PPO_METRICS)}
    values["loss_distiller"] = None  # no value at this step: no row
    logger = RunLogger("tensorboard", tmp_path)
    logger.log(values, step=32)
    logger.log({"frames": 64, "loss_ppo": 0.25}, step=64)
    logger.close()
    assert csv_rows(tmp_path, "frames") == [(32, values["frames"]), (64, 64.0)]
    assert csv_rows(tmp_path, "llm_cost_usd") == [(32, values["llm_cost_usd"])]
    assert not (tmp_path / "logs" / "train" / "scalars" / "loss_distiller.csv").exists()
    tb = tb_scalars(tmp_path)  # the event file parses back
    assert set(tb) == set(PPO_METRICS) - {"loss_distiller"}
    assert tb["loss_ppo"] == [(32, pytest.approx(values["loss_ppo"])), (64, 0.25)]
    assert tb["llm_calls_per_step"] == [(32, pytest.approx(values["llm_calls_per_step"]))]


def test_grounder_training_logs_its_documented_names(tmp_path):
    from gapl.grounder.model import GrounderConfig
    from gapl.grounder.train import TrainConfig, train_grounder

    g = torch.Generator().manual_seed(0)
    obs, eff = torch.rand(12, 3, 9, generator=g), torch.rand(12, 5, 4, generator=g)
    logger = RunLogger("tensorboard", tmp_path)
    train_grounder(obs[:8], eff[:8], obs[8:], eff[8:], GrounderConfig(n_vehicles=3, n_features=9, d_model=16),
                   TrainConfig(max_epochs=2, patience=5, batch_size=4), logger=logger, progress=False)
    logger.close()
    assert set(tb_scalars(tmp_path)) == set(GROUNDER_METRICS)
    assert [s for s, _ in csv_rows(tmp_path, "val_loss")] == [0, 1]


@pytest.mark.parametrize("kind", ["wandb", "mlflow"])
def test_missing_optional_logger_is_a_clear_error(monkeypatch, kind):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == kind else real(name, *a))
    with pytest.raises(ConfigError, match=rf"logger='{kind}' needs the '{kind}' package.*pip install {kind}"):
        check_logger(kind)


def test_unknown_logger_names_the_allowed_values():
    with pytest.raises(ConfigError, match="logger='neptune'") as info:
        check_logger("neptune")
    assert all(k in str(info.value) for k in LOGGERS)


@pytest.mark.skipif(importlib.util.find_spec("wandb") is not None, reason="wandb is installed here")
def test_recipe_with_a_missing_logger_stops_before_any_work(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "recipes" / "train_grounder.py"), "logger=wandb",
                          f"data={tmp_path / 'missing'}", f"out={tmp_path / 'g'}", "progress=false"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "logger='wandb' needs the 'wandb' package" in res.stderr
    assert not (tmp_path / "g").exists()
