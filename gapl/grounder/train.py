"""Warm-up training and evaluation of the grounder (paper: "Warm-up Pre-training", Table 3).

* :func:`split_by_episode`: held-out episodes, never states of one episode on both sides.
* :func:`train_grounder`: Adam (lr 1e-3, batch 32 states; Appendix A's lr is 1e-4, measured worse
  advice in ``docs/advice.md``), minibatches, early stopping on the
  validation loss, tqdm, an optional TorchRL logger; returns the best model and its history.
  With ``checkpoint=`` it writes its whole training state atomically after every epoch (model,
  optimizer, RNG states, epoch, best-so-far, history) and ``resume=True`` continues from it: a
  killed run loses at most the epoch in flight and ends with the same model as an uninterrupted one.
* :func:`effect_metrics`: per head MAE and R^2, plus AUROC and Brier score for the crash head.
* :func:`save_grounder` / :func:`load_grounder`: a checkpoint carries the model config, its
  normalisation (buffers), the scenario, the observation features and data provenance, and a
  load that does not match what the caller expects fails with a clear error.
* :func:`run`: the whole grounder training run of ``recipes/train_grounder.py`` from its config
  (``recipes/config/grounder.yaml``): validation before any data is read, the checked warm-up data,
  the locked output directory, ``grounder.pt``, ``metrics.json``, ``curves.png`` and the logs.

Damaged files: :func:`load_grounder` and :func:`load_train_state` check every member's zip CRC
(``torch.load`` itself does not: a flipped byte in a tensor loads silently) and turn any read
error (truncated, garbage, not a zip) into :class:`GrounderFileError` naming the file and what to
do. A training state that cannot be read makes ``train_grounder(resume=True)`` start over with a
warning; the recipes retrain a damaged ``grounder.pt`` from the (intact) warm-up data.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import io
import logging
import math
import os
import zipfile
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gapl.config import ConfigError, check_config, check_keys, from_mapping, interpolate, option, to_mapping
from gapl.effects.functions import EFFECT_NAMES
from gapl.envs import SCENARIOS
from gapl.grounder.model import GrounderConfig, build_grounder, grounder_loss
from gapl.io import atomic_write_bytes, package_versions, remove_stale_temps

CHECKPOINT_FORMAT = "gapl-grounder-v1"
TRAIN_STATE_FORMAT = "gapl-grounder-train-state-v1"

log = logging.getLogger("gapl.grounder.model")


class GrounderFileError(ConfigError):
    """A grounder checkpoint or training state cannot be read (truncated, overwritten, not a torch
    file); the message names the file and what to do."""


def _read_torch_file(path: str | os.PathLike, what: str, fix: str) -> Any:
    """``torch.load`` after checking every zip member's CRC; any failure is a :class:`GrounderFileError`."""
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
        if bad is not None:
            raise ValueError(f"member {bad!r} fails its CRC check")
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # BadZipFile, UnpicklingError, EOFError, RuntimeError from the zip reader, ...
        raise GrounderFileError(f"{what} {str(path)!r} cannot be read, it is truncated or damaged "
                                f"({type(err).__name__}: {err}); {fix}") from None


@dataclass(frozen=True)
class TrainConfig:
    """The grounder's training settings (``train:`` of ``recipes/config/grounder.yaml``); checked on
    construction (:func:`gapl.config.check_config`)."""

    lr: float = option(1e-3, "Adam learning rate (the paper's Appendix A: 1e-4; 1e-3 with batch 32 gives better "
                       "advice, docs/advice.md)", min=0.0, max=1.0, min_inclusive=False)
    batch_size: int = option(32, "states per minibatch (x 5 actions; not given in the paper)", min=1)
    max_epochs: int = option(300, "most training epochs", min=1)
    patience: int = option(20, "early stopping: epochs without validation improvement before stopping", min=1)
    val_fraction: float = option(0.2, "fraction of *episodes* held out for validation", min=0.0, max=0.9,
                                 min_inclusive=False)
    seed: int = option(0, "split and initialisation seed", min=0)
    psi_weight: float = option(0.0, "weight of the centred-utility (advice) loss (gapl.grounder.model.grounder_loss); "
                               "0: the paper's effect losses only", min=0.0, max=1e4)

    def __post_init__(self):
        check_config(self)


def split_by_episode(episode: torch.Tensor, val_fraction: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices ``(train, val)``: whole episodes go to one side (a seeded random choice)."""
    episodes = torch.unique(episode)
    if len(episodes) < 2:
        raise ValueError("need at least 2 episodes to split train/validation by episode")
    g = torch.Generator().manual_seed(seed)
    perm = episodes[torch.randperm(len(episodes), generator=g)]
    n_val = min(max(1, round(val_fraction * len(episodes))), len(episodes) - 1)
    val_eps = perm[:n_val]
    is_val = torch.isin(episode, val_eps)
    return torch.nonzero(~is_val).squeeze(-1), torch.nonzero(is_val).squeeze(-1)


def _batches(n: int, size: int, g: torch.Generator | None):
    idx = torch.randperm(n, generator=g) if g is not None else torch.arange(n)
    for i in range(0, n, size):
        yield idx[i : i + size]


@torch.no_grad()
def evaluate_loss(model, obs, effects, batch_size=1024, psi_weight=0.0) -> tuple[float, np.ndarray]:
    model.eval()
    tot, per, n = 0.0, np.zeros(4), 0
    for b in _batches(obs.shape[0], batch_size, None):
        loss, per_dim = grounder_loss(model, obs[b], effects[b], psi_weight)
        tot += float(loss) * len(b)
        per += per_dim.numpy() * len(b)
        n += len(b)
    return tot / n, per / n


def _fingerprint(tensors, model_cfg: GrounderConfig, cfg: TrainConfig) -> str:
    """SHA-256 of the training inputs and configs: a resume must see exactly the same ones."""
    h = hashlib.sha256()
    h.update(repr(sorted(asdict(model_cfg).items())).encode())
    h.update(repr(sorted(asdict(cfg).items())).encode())
    for t in tensors:
        t = t.detach().cpu().contiguous()
        h.update(f"{tuple(t.shape)}{t.dtype}".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def load_train_state(path: str | os.PathLike) -> dict[str, Any]:
    """Read a training state written by :func:`train_grounder` (``checkpoint=``).

    Raises :class:`GrounderFileError` when the file cannot be read and ``ConfigError`` when it is
    not a training state."""
    state = _read_torch_file(path, "grounder training state", "delete it (or set resume=false) to start the "
                             "grounder training over")
    if not isinstance(state, dict) or state.get("format") != TRAIN_STATE_FORMAT:
        raise ConfigError(f"{str(path)!r} is not a grounder training state (format {TRAIN_STATE_FORMAT!r} expected)")
    return state


TRAIN_THREADS = 1
"""torch intra-op threads while :func:`train_grounder` runs (restored afterwards). The grounder's
minibatches are small (32-128 states x 15 tokens x 64 features), so a second thread has little to
split, and when anything else runs on the machine every op waits for the descheduled thread: measured
on this 2-core machine with one other busy process, 0.9 s per epoch on 1 thread against 5-29 s on 2
(8,000-sample highway warm-up, batch 32; ``docs/grounder.md``)."""


@contextlib.contextmanager
def torch_threads(n: int):
    """Run the block with ``torch.set_num_threads(n)``; the previous count is restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train_grounder(
    obs_train: torch.Tensor,
    eff_train: torch.Tensor,
    obs_val: torch.Tensor,
    eff_val: torch.Tensor,
    model_cfg: GrounderConfig,
    cfg: TrainConfig = TrainConfig(),
    logger: Any = None,
    progress: bool = True,
    desc: str = "grounder",
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
):
    """Train on ``(obs_train, eff_train)``; early-stop on ``(obs_val, eff_val)``.

    Args:
        checkpoint: file for the training state, written atomically after every epoch (None: none).
        resume: continue from ``checkpoint`` if it exists. It must have been written for the same
            data and configs (a fingerprint is checked; a mismatch raises ``ConfigError``).

    Returns ``(best model, history)``; history has per-epoch train/val loss per effect dimension.
    Runs on :data:`TRAIN_THREADS` torch threads.
    """
    with torch_threads(TRAIN_THREADS):
        return _train_grounder(obs_train, eff_train, obs_val, eff_val, model_cfg, cfg, logger, progress, desc,
                               checkpoint, resume)


def _train_grounder(obs_train, eff_train, obs_val, eff_val, model_cfg, cfg, logger, progress, desc, checkpoint,
                    resume):
    from tqdm.auto import tqdm

    torch.manual_seed(cfg.seed)
    model = build_grounder(model_cfg)
    flat = eff_train.reshape(-1, eff_train.shape[-1])
    model.set_normalization(flat.mean(0), flat.std(0))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    g = torch.Generator().manual_seed(cfg.seed)
    history: dict[str, list] = {"epoch": [], "train": [], "val": [], "train_dims": [], "val_dims": []}
    best, best_state, since, start, finished = math.inf, copy.deepcopy(model.state_dict()), 0, 0, False
    fingerprint = _fingerprint((obs_train, eff_train, obs_val, eff_val), model_cfg, cfg) if checkpoint else None
    if checkpoint is not None:
        remove_stale_temps(checkpoint)  # left by a kill during a save
    if checkpoint is not None and resume and Path(checkpoint).exists() \
            and (state := _resumable_state(checkpoint)) is not None:
        if state["fingerprint"] != fingerprint:
            raise ConfigError(
                f"resume: the grounder training state {str(checkpoint)!r} was written for other data or another "
                "model/train config; set resume=false to start over, or use another out")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        g.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        best, best_state, since = state["best"], state["best_state"], state["since"]
        history, start, finished = state["history"], state["epoch"] + 1, state["finished"]
    bar = tqdm(range(start, cfg.max_epochs), desc=desc, disable=not progress or finished, dynamic_ncols=True,
               initial=start, total=cfg.max_epochs)
    for epoch in bar:
        if finished:
            break
        model.train()
        tot, per, n = 0.0, np.zeros(4), 0
        for b in _batches(obs_train.shape[0], cfg.batch_size, g):
            loss, per_dim = grounder_loss(model, obs_train[b], eff_train[b], cfg.psi_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(b)
            per += per_dim.detach().numpy() * len(b)
            n += len(b)
        val, val_dims = evaluate_loss(model, obs_val, eff_val, psi_weight=cfg.psi_weight)
        history["epoch"].append(epoch)
        history["train"].append(tot / n)
        history["val"].append(val)
        history["train_dims"].append((per / n).tolist())
        history["val_dims"].append(val_dims.tolist())
        if val < best - 1e-5:
            best, best_state, since = val, copy.deepcopy(model.state_dict()), 0
        else:
            since += 1
        finished = since >= cfg.patience or epoch + 1 >= cfg.max_epochs
        if checkpoint is not None:  # saved before logging: every logged epoch is in the checkpoint
            buf = io.BytesIO()
            torch.save({"format": TRAIN_STATE_FORMAT, "fingerprint": fingerprint, "epoch": epoch,
                        "model": model.state_dict(), "optimizer": opt.state_dict(), "generator": g.get_state(),
                        "torch_rng": torch.get_rng_state(), "best": best, "best_state": best_state, "since": since,
                        "history": history, "finished": finished}, buf)
            atomic_write_bytes(checkpoint, buf.getvalue())
        if logger is not None:
            logger.log_scalar("train_loss", tot / n, step=epoch)
            logger.log_scalar("val_loss", val, step=epoch)
            for name, v in zip(EFFECT_NAMES, val_dims):
                logger.log_scalar(f"val_loss_{name}", float(v), step=epoch)
        bar.set_postfix(train=f"{tot / n:.3f}", val=f"{val:.3f}", best=f"{best:.3f}")
        if finished:
            break
    bar.close()
    model.load_state_dict(best_state)
    model.eval()
    history["best_val"] = best
    history["epochs_run"] = len(history["epoch"])
    return model, history


def _resumable_state(path: str | os.PathLike) -> dict[str, Any] | None:
    """The training state to resume from, or ``None`` (with a warning) when the file cannot be read."""
    try:
        return load_train_state(path)
    except GrounderFileError as err:
        log.warning("%s -- starting the grounder training over", err)
        return None


def plot_training_curves(history: dict, path: str | os.PathLike, title: str) -> None:
    """PNG of the train / validation loss of the four effect dimensions, written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr, va = np.array(history["train_dims"]), np.array(history["val_dims"])
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.2))
    for i, (ax, name) in enumerate(zip(axes, EFFECT_NAMES)):
        ax.plot(history["epoch"], tr[:, i], label="train")
        ax.plot(history["epoch"], va[:, i], label="validation")
        ax.set_title(f"{name} ({'BCE' if name == 'crash' else 'MSE, standardised'})")
        ax.set_xlabel("epoch")
        ax.set_yscale("log")
    axes[0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


# ------------------------------------------------------------------ metrics
def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with tie-averaged ranks); nan if one class only."""
    scores, labels = np.asarray(scores, float), np.asarray(labels, bool)
    n_pos, n_neg = labels.sum(), (~labels).sum()
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(len(scores))
    sorted_scores = scores[order]
    i = 0
    while i < len(scores):  # average ranks over ties
        j = i
        while j + 1 < len(scores) and sorted_scores[j + 1] == sorted_scores[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def effect_metrics(pred: np.ndarray, target: np.ndarray) -> dict[str, dict[str, float]]:
    """Per effect dimension: MAE and R^2 over all (state, action) pairs; crash adds AUROC, Brier."""
    pred = np.asarray(pred, float).reshape(-1, 4)
    target = np.asarray(target, float).reshape(-1, 4)
    out = {}
    for i, name in enumerate(EFFECT_NAMES):
        err = pred[:, i] - target[:, i]
        ss_tot = float(((target[:, i] - target[:, i].mean()) ** 2).sum())
        m = {"mae": float(np.abs(err).mean()), "r2": float(1 - (err**2).sum() / ss_tot) if ss_tot > 0 else float("nan")}
        if name == "crash":
            m["auroc"] = auroc(pred[:, i], target[:, i] > 0.5)
            m["brier"] = float(((pred[:, i] - (target[:, i] > 0.5)) ** 2).mean())
        out[name] = m
    return out


@torch.no_grad()
def predict(model, obs: torch.Tensor, batch_size: int = 2048) -> torch.Tensor:
    model.eval()
    return torch.cat([model(obs[b]) for b in _batches(obs.shape[0], batch_size, None)])


# ------------------------------------------------------------------ checkpoints
def save_grounder(path: str | os.PathLike, model, meta: dict[str, Any]) -> None:
    """Atomically save a grounder checkpoint with its config, normalisation and provenance."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model_config": asdict(model.cfg),
        "state_dict": model.state_dict(),
        "meta": meta,
        "versions": package_versions(),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_grounder(
    path: str | os.PathLike,
    *,
    scenario: str | None = None,
    n_vehicles: int | None = None,
    features: list[str] | tuple[str, ...] | None = None,
):
    """Load a checkpoint; returns ``(model in eval mode, meta)``.

    Raises ``FileNotFoundError`` for a missing file, :class:`GrounderFileError` for a file that
    cannot be read, and ``ConfigError`` when the checkpoint was trained for another scenario,
    another number of vehicles ``N`` or another feature set.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"grounder checkpoint {str(path)!r} does not exist (train one with recipes/train_grounder.py)")
    payload = _read_torch_file(path, "grounder checkpoint", "delete it and train it again (recipes/train_grounder.py, "
                               "or rerun recipes/gapl_ppo.py: it retrains the grounder from the warm-up data)")
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(f"{str(path)!r} is not a gapl grounder checkpoint (format {CHECKPOINT_FORMAT!r} expected)")
    cfg = GrounderConfig(**payload["model_config"])
    meta = payload["meta"]
    if scenario is not None and meta.get("scenario") != scenario:
        raise ConfigError(
            f"grounder {str(path)!r} was trained for scenario={meta.get('scenario')!r}, not {scenario!r}"
        )
    if n_vehicles is not None and cfg.n_vehicles != n_vehicles:
        raise ConfigError(
            f"grounder {str(path)!r} was trained for vehicles_count N={cfg.n_vehicles}, not {n_vehicles}"
        )
    if features is not None and list(meta.get("features", [])) != list(features):
        raise ConfigError(
            f"grounder {str(path)!r} was trained on features {meta.get('features')}, not {list(features)}"
        )
    model = build_grounder(cfg)
    model.load_state_dict(payload["state_dict"])
    model.eval()
    return model, meta


# ------------------------------------------------------------------ the training run (recipes/train_grounder.py)
DATA_SHAPE_FIELDS = ("n_vehicles", "n_features", "lanes", "frame")
""":class:`~gapl.grounder.model.GrounderConfig` fields taken from the dataset, not from the config."""

PLACEHOLDER_FRAME = (0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0)
"""A valid ``GrounderConfig.frame`` for checking a ``model:`` section before the dataset (which sets the real one)
is read."""

MODEL_FIELDS = tuple(f.name for f in dataclasses.fields(GrounderConfig) if f.name not in DATA_SHAPE_FIELDS)
"""The keys of a ``model:`` section: the :class:`~gapl.grounder.model.GrounderConfig` fields a config sets."""

SCHEMA_NAME = "grounder_schema"
"""Hydra ``ConfigStore`` name of :class:`GrounderRunConfig`'s defaults (``recipes/config/grounder.yaml``)."""


def model_defaults() -> dict[str, Any]:
    """The ``model:`` section's defaults: :class:`~gapl.grounder.model.GrounderConfig`'s, without the data's shape."""
    return {k: v for k, v in asdict(GrounderConfig()).items() if k in MODEL_FIELDS}


@dataclass(frozen=True)
class GrounderRunConfig:
    """:func:`run`'s config (``recipes/train_grounder.py``): the data, the model, the training, the output."""

    data: str = option("artifacts/warmup/${scenario}", "warm-up dataset folder (meta.json + data/; recipes/warmup.py)")
    scenario: str = option("highway", "the scenario; must match the dataset's", choices=SCENARIOS)
    out: str = option("artifacts/grounder/${scenario}", "output directory: grounder.pt, curves.png, metrics.json, logs")
    limit_samples: int | None = option(None, "train on the first M (state, action) samples of the training split "
                                       "(null: all)", min=1)
    model: dict = option(default_factory=model_defaults, doc="gapl.grounder.model.GrounderConfig without the data's "
                         f"shape: {', '.join(MODEL_FIELDS)} (arch: transformer | mlp, the baseline; ego_relative: also "
                         "feed each vehicle's features minus the ego's; mirror: average crash, energy and comfort over "
                         "the state and its left-right mirror, highway only; approach: closest-approach features per "
                         "action and vehicle, gapl.grounder.approach)")
    train: TrainConfig = field(default_factory=TrainConfig)
    progress: bool = option(True, "progress bar")
    resume: bool = option(False, "continue from out/train_state.pt (written after every epoch)")
    logger: str = option("csv", "csv | tensorboard | wandb | mlflow (offline; out/logs CSV always; docs/logging.md)")

    def to_dict(self) -> dict[str, Any]:
        """The plain nested dict."""
        return to_mapping(self)

    def resolved(self) -> GrounderRunConfig:
        """``${...}`` in ``data`` and ``out`` replaced by the config's values."""
        return dataclasses.replace(self, data=interpolate(self, self.data), out=interpolate(self, self.out))

    def model_config(self, n_vehicles: int = GrounderConfig.n_vehicles,
                     n_features: int = GrounderConfig.n_features, lanes: int = 3,
                     frame: tuple = PLACEHOLDER_FRAME) -> GrounderConfig:
        """The model's :class:`~gapl.grounder.model.GrounderConfig` for data of that shape (checks ``model:``;
        ``lanes``: the dataset's lanes_count, used by ``model.mirror``; ``frame``: the dataset's
        :class:`~gapl.grounder.approach.ObservationFrame` as a tuple, used by ``model.approach``)."""
        try:
            return GrounderConfig(n_vehicles=n_vehicles, n_features=n_features,
                                  lanes=lanes if self.model.get("mirror") else 0,
                                  frame=frame if self.model.get("approach") else (), **self.model)
        except (ConfigError, ValueError) as err:
            raise ConfigError(f"model.{err}") from None

    def check(self) -> None:
        """``model:`` as a GrounderConfig and the logger's package (before any data is read)."""
        from gapl.loggers import check_logger

        check_keys("model", self.model, MODEL_FIELDS)
        self.model_config()  # shape fields get their defaults here; the dataset sets them later
        check_mirror(self.model.get("mirror", False), self.scenario, "model.mirror")
        check_logger(self.logger)  # a missing optional package stops here, before any data is read


MIRROR_SCENARIOS = ("highway",)
"""Scenarios whose road is left-right symmetric (a straight road of equal lanes; ``GrounderConfig.mirror``)."""


def check_mirror(mirror: bool, scenario: str, field: str, given: str = "true") -> None:
    """``mirror`` applies to :data:`MIRROR_SCENARIOS` only (``ConfigError`` naming ``field`` and the value
    ``given``)."""
    if mirror and scenario not in MIRROR_SCENARIOS:
        raise ConfigError(f"{field}={given} applies to scenarios {list(MIRROR_SCENARIOS)} (a left-right symmetric "
                          f"road), not scenario={scenario!r}")


def dataset_lanes(meta: Mapping[str, Any], field: str) -> int:
    """The warm-up dataset's one ``lanes_count`` (``ConfigError`` naming ``field`` for a grid over the lanes)."""
    grid = (meta.get("config", {}).get("env") or {}).get("grid") or {}
    if "lanes_count" in grid:
        raise ConfigError(f"{field}=true needs a dataset of one lanes_count; this one varies it over its env.grid "
                          f"{grid['lanes_count']}")
    return int(meta["env_config"]["lanes_count"])


def dataset_frame(meta: Mapping[str, Any], field: str) -> tuple[float, ...]:
    """The warm-up dataset's :class:`~gapl.grounder.approach.ObservationFrame` as a tuple (``ConfigError`` naming
    ``field`` for a dataset over an env grid, whose observation ranges differ between its envs)."""
    from gapl.grounder.approach import observation_frame

    grid = (meta.get("config", {}).get("env") or {}).get("grid") or {}
    if grid:
        raise ConfigError(f"{field}=true needs a dataset of one env configuration; this one varies {sorted(grid)} "
                          "over its env.grid")
    return observation_frame(meta["env_id"], meta["env_config"]).as_tuple()


def validate(cfg: GrounderRunConfig | Mapping[str, Any]) -> GrounderRunConfig:
    """The checked config of :func:`run` (:func:`gapl.config.from_mapping` of a plain dict, missing keys: the
    defaults). Raises ``ConfigError`` naming the field and the allowed values (a missing optional logger
    package included)."""
    if isinstance(cfg, GrounderRunConfig):
        return check_config(cfg.resolved())
    raw = dict(cfg)
    if isinstance(raw.get("train"), Mapping):
        raw["train"] = in_section("train", lambda: from_mapping(TrainConfig, raw["train"], prefix="train"))
    return check_config(from_mapping(GrounderRunConfig, raw).resolved())


def in_section(name: str, build):
    """``build()``, with the section ``name`` put in front of a field name its own checks report without it
    (a config class that checks itself on construction)."""
    try:
        return build()
    except ConfigError as err:
        text = str(err)
        raise ConfigError(text if text.startswith(name) else f"{name}.{text}") from None


def run(cfg: GrounderRunConfig | Mapping[str, Any]) -> dict[str, Any]:
    """Trains a grounder on the warm-up dataset ``cfg.data`` and returns its provenance.

    ``cfg``: a :class:`GrounderRunConfig` or the plain nested dict Hydra composes from
    ``recipes/config/grounder.yaml``. Writes to ``cfg.out`` (locked while the run writes):
    ``grounder.pt`` (:func:`save_grounder`, always written anew), ``metrics.json`` (held-out MAE /
    R^2 / AUROC / Brier per head), ``curves.png``, ``train_state.pt`` after every epoch
    (``resume=True`` continues from it) and the logs of :class:`gapl.loggers.RunLogger`.
    """
    from gapl.effects.warmup import load_warmup
    from gapl.locks import DirLock

    cfg = validate(cfg)  # before any data is read
    data, meta = load_warmup(cfg.data)  # verified against its checksums; a finished dataset needs no lock
    if meta["config"]["scenario"] != cfg.scenario:
        raise ValueError(f"scenario={cfg.scenario!r} but the dataset at {cfg.data!r} is {meta['config']['scenario']!r}")
    with DirLock(cfg.out, what="grounder directory (out=)"):
        return _train_and_save(cfg, data, meta)


def _train_and_save(cfg: GrounderRunConfig, data, meta) -> dict[str, Any]:
    from gapl.envs import FEATURES
    from gapl.io import atomic_write_json
    from gapl.loggers import RunLogger

    tcfg = cfg.train
    data = data.to_tensordict()  # into memory: the warm-up set is small
    obs, eff = data["observation"], data["effects"]
    tr, va = split_by_episode(data["episode"], tcfg.val_fraction, tcfg.seed)
    if cfg.limit_samples is not None:
        tr = tr[: max(1, int(cfg.limit_samples) // 5)]
    mcfg = cfg.model_config(n_vehicles=obs.shape[1], n_features=obs.shape[2],
                            lanes=dataset_lanes(meta, "model.mirror") if cfg.model.get("mirror") else 0,
                            frame=dataset_frame(meta, "model.approach") if cfg.model.get("approach") else ())
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    logger = RunLogger(cfg.logger, out)  # logs/ (CSV) + the chosen one (docs/logging.md)
    try:
        model, history = train_grounder(obs[tr], eff[tr], obs[va], eff[va], mcfg, tcfg, logger=logger,
                                        progress=cfg.progress, desc=f"grounder {cfg.scenario}",
                                        checkpoint=out / "train_state.pt", resume=cfg.resume)
    finally:
        logger.close()
    metrics = effect_metrics(predict(model, obs[va]).numpy(), eff[va].numpy())
    provenance = {
        "scenario": cfg.scenario,
        "features": list(FEATURES),
        "data": str(Path(cfg.data).resolve()),
        "data_identity": meta["identity"],
        "data_states": meta["states"],
        "train_states": len(tr),
        "val_states": len(va),
        "train_config": to_mapping(tcfg),
        "epochs_run": history["epochs_run"],
        "best_val_loss": history["best_val"],
        "val_metrics": metrics,
    }
    save_grounder(out / "grounder.pt", model, provenance)
    atomic_write_json(out / "metrics.json", {"val_metrics": metrics, "history": history, **provenance})
    plot_training_curves(history, out / "curves.png", f"grounder ({mcfg.arch}) on {cfg.scenario}: {len(tr)} train states")
    return provenance


def register_schema() -> None:
    """Register :data:`SCHEMA_NAME` (the defaults of :class:`GrounderRunConfig`) in Hydra's ``ConfigStore``."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node=GrounderRunConfig().to_dict())


register_schema()
