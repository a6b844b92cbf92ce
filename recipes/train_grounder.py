"""Train the grounder: ``python recipes/train_grounder.py scenario=intersection``.

Loads a warm-up dataset, splits it by episode, trains with Adam + early stopping, and writes to
``out``: ``grounder.pt`` (checkpoint with config, normalisation and data provenance),
``metrics.json`` (held-out MAE / R^2 / AUROC / Brier per head), ``curves.png`` (train and
validation loss of the four effect dimensions) and TorchRL CSV logs.
"""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

warnings.filterwarnings("ignore", category=DeprecationWarning)


def run(cfg: dict) -> dict:
    import torch
    from torchrl.record.loggers import CSVLogger

    from gapl.envs import FEATURES
    from gapl.grounder import GrounderConfig
    from gapl.grounder_train import (
        TrainConfig, effect_metrics, plot_training_curves, predict, save_grounder, split_by_episode, train_grounder,
    )
    from gapl.io import atomic_write_json
    from gapl.warmup import load_warmup

    data, meta = load_warmup(cfg["data"])
    if meta["config"]["scenario"] != cfg["scenario"]:
        raise ValueError(f"scenario={cfg['scenario']!r} but the dataset at {cfg['data']!r} is {meta['config']['scenario']!r}")
    tcfg = TrainConfig(**cfg["train"])
    data = data.to_tensordict()  # into memory: the warm-up set is small
    obs, eff = data["observation"], data["effects"]
    tr, va = split_by_episode(data["episode"], tcfg.val_fraction, tcfg.seed)
    if cfg.get("limit_samples") is not None:
        tr = tr[: max(1, int(cfg["limit_samples"]) // 5)]
    mcfg = GrounderConfig(n_vehicles=obs.shape[1], n_features=obs.shape[2], **cfg["model"])
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    logger = CSVLogger(exp_name="train", log_dir=str(out / "logs"))
    model, history = train_grounder(obs[tr], eff[tr], obs[va], eff[va], mcfg, tcfg, logger=logger,
                                    progress=cfg.get("progress", True), desc=f"grounder {cfg['scenario']}")
    metrics = effect_metrics(predict(model, obs[va]).numpy(), eff[va].numpy())
    provenance = {
        "scenario": cfg["scenario"],
        "features": list(FEATURES),
        "data": str(Path(cfg["data"]).resolve()),
        "data_identity": meta["identity"],
        "data_states": meta["states"],
        "train_states": len(tr),
        "val_states": len(va),
        "train_config": cfg["train"],
        "epochs_run": history["epochs_run"],
        "best_val_loss": history["best_val"],
        "val_metrics": metrics,
    }
    save_grounder(out / "grounder.pt", model, provenance)
    atomic_write_json(out / "metrics.json", {"val_metrics": metrics, "history": history, **provenance})
    plot_training_curves(history, out / "curves.png", f"grounder ({mcfg.arch}) on {cfg['scenario']}: {len(tr)} train states")
    return provenance


@hydra.main(version_base=None, config_path="config", config_name="grounder")
def main(cfg: DictConfig) -> None:
    from gapl.config import ConfigError

    values = OmegaConf.to_container(cfg, resolve=True)
    try:
        prov = run(values)
    except (ConfigError, FileNotFoundError, ValueError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    m = prov["val_metrics"]
    print(json.dumps({k: {kk: round(vv, 4) for kk, vv in v.items()} for k, v in m.items()}))
    print(f"saved {Path(values['out']) / 'grounder.pt'} ({prov['epochs_run']} epochs, {prov['train_states']} train states)")


if __name__ == "__main__":
    main()
