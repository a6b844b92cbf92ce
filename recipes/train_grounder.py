"""Train the grounder: ``python recipes/train_grounder.py scenario=intersection``.

Loads a warm-up dataset, splits it by episode, trains with Adam + early stopping, and writes to
``out``: ``grounder.pt`` (checkpoint with config, normalisation and data provenance),
``metrics.json`` (held-out MAE / R^2 / AUROC / Brier per head), ``curves.png`` (train and
validation loss of the four effect dimensions) and TorchRL CSV logs.

The whole training state is written atomically to ``out/train_state.pt`` after every epoch; after
a kill, rerun with ``resume=true`` to continue from the last finished epoch (the result is the
same model an uninterrupted run gives). A ``train_state.pt`` that cannot be read (truncated,
overwritten) is reported and the training starts over; ``grounder.pt`` is always written anew from
the training result, so a damaged one is replaced. The config is validated before any data is
read, the warm-up data is checked against its checksums (``gapl.effects.warmup.load_warmup``), and ``out``
is locked while the run writes there (a second run on it stops with an error naming the holder).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import warnings
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

warnings.filterwarnings("ignore", category=DeprecationWarning)

TOP_LEVEL_KEYS = ("data", "scenario", "out", "limit_samples", "model", "train", "progress", "resume", "logger")
DATA_SHAPE_FIELDS = ("n_vehicles", "n_features")  # taken from the dataset, not from the config


def validate(cfg: dict):
    """Check the whole recipe config; returns ``(TrainConfig, model kwargs)``. Raises ``ConfigError``
    naming the field and the allowed values."""
    from gapl.config import ConfigError, check_choice, check_int, check_keys
    from gapl.envs import SCENARIOS
    from gapl.grounder.model import GrounderConfig
    from gapl.grounder.train import TrainConfig

    check_keys("grounder config", cfg, TOP_LEVEL_KEYS)
    check_choice("scenario", cfg.get("scenario"), SCENARIOS)
    for key in ("data", "out"):
        if not isinstance(cfg.get(key), str) or not cfg[key]:
            raise ConfigError(f"{key}={cfg.get(key)!r} must be a non-empty path")
    if cfg.get("limit_samples") is not None:
        check_int("limit_samples", cfg["limit_samples"], min_value=1)
    check_choice("progress", cfg.get("progress", True), (True, False))
    check_choice("resume", cfg.get("resume", False), (True, False))
    from gapl.loggers import check_logger

    check_logger(cfg.get("logger", "csv"))  # a missing optional package stops here, before any data is read
    sections = {"model": [f.name for f in dataclasses.fields(GrounderConfig) if f.name not in DATA_SHAPE_FIELDS],
                "train": [f.name for f in dataclasses.fields(TrainConfig)]}
    for section, allowed in sections.items():
        if not isinstance(cfg.get(section), dict):
            raise ConfigError(f"{section}={cfg.get(section)!r} must be a mapping with keys {sorted(allowed)}")
        check_keys(section, cfg[section], allowed)
    try:
        tcfg = TrainConfig(**cfg["train"])
    except (ConfigError, ValueError) as err:
        raise ConfigError(f"train.{err}") from None
    try:
        GrounderConfig(**cfg["model"])  # shape fields get their defaults here; the dataset sets them later
    except (ConfigError, ValueError) as err:
        raise ConfigError(f"model.{err}") from None
    return tcfg, dict(cfg["model"])


def run(cfg: dict) -> dict:
    tcfg, model_kwargs = validate(cfg)  # before any data is read

    from gapl.locks import DirLock
    from gapl.effects.warmup import load_warmup

    data, meta = load_warmup(cfg["data"])  # verified against its checksums; a finished dataset needs no lock
    if meta["config"]["scenario"] != cfg["scenario"]:
        raise ValueError(f"scenario={cfg['scenario']!r} but the dataset at {cfg['data']!r} is {meta['config']['scenario']!r}")
    with DirLock(cfg["out"], what="grounder directory (out=)"):
        return _train_and_save(cfg, tcfg, model_kwargs, data, meta)


def _train_and_save(cfg: dict, tcfg, model_kwargs: dict, data, meta) -> dict:
    from gapl.envs import FEATURES
    from gapl.grounder.model import GrounderConfig
    from gapl.grounder.train import effect_metrics, plot_training_curves, predict, save_grounder, split_by_episode, \
        train_grounder
    from gapl.io import atomic_write_json

    data = data.to_tensordict()  # into memory: the warm-up set is small
    obs, eff = data["observation"], data["effects"]
    tr, va = split_by_episode(data["episode"], tcfg.val_fraction, tcfg.seed)
    if cfg.get("limit_samples") is not None:
        tr = tr[: max(1, int(cfg["limit_samples"]) // 5)]
    mcfg = GrounderConfig(n_vehicles=obs.shape[1], n_features=obs.shape[2], **model_kwargs)
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    from gapl.loggers import RunLogger

    logger = RunLogger(cfg.get("logger", "csv"), out)  # logs/ (CSV) + the chosen one (docs/logging.md)
    try:
        model, history = train_grounder(obs[tr], eff[tr], obs[va], eff[va], mcfg, tcfg, logger=logger,
                                        progress=cfg.get("progress", True), desc=f"grounder {cfg['scenario']}",
                                        checkpoint=out / "train_state.pt", resume=cfg.get("resume", False))
    finally:
        logger.close()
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
