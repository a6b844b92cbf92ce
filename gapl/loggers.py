"""Experiment loggers of the training recipes (``logger=csv|tensorboard|wandb|mlflow``), through
``torchrl.record.loggers``; metric names: ``docs/logging.md``.

Every run writes TorchRL's ``CSVLogger`` to ``<run dir>/logs/<exp>/scalars/<metric>.csv`` (one
``step,value`` row per record: the plain record the recipes' resume logic truncates); ``logger``
adds one more logger, all offline, files in the run directory:

=============  ===================================================  =============================
logger         files                                                needs
=============  ===================================================  =============================
csv            ``logs/`` only                                       (always installed)
tensorboard    ``tensorboard/<exp>/events.out.tfevents.*``          ``tensorboard`` (installed by
                                                                    the README set-up command)
wandb          ``wandb/`` (offline run; ``wandb sync`` uploads it)  ``pip install wandb``
mlflow         ``mlruns/`` (a file store; ``mlflow ui               ``pip install mlflow``
               --backend-store-uri <run dir>/mlruns``)
=============  ===================================================  =============================

:func:`check_logger` fails before any work when the chosen package is missing.
"""

from __future__ import annotations

import importlib.util
import math
import os
from pathlib import Path
from typing import Any

from gapl.config import ConfigError, check_choice

LOGGERS: dict[str, str | None] = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}
"""Allowed values of ``logger`` and the package each one needs (None: always there)."""

PPO_METRICS: tuple[str, ...] = (
    "batch", "frames", "frames_per_s", "loss_ppo", "loss_distiller", "episode_return_shaped", "episode_return_env",
    "episodes", "crashes", "collision_rate", "policy_entropy",
    "action_share_LANE_LEFT", "action_share_IDLE", "action_share_LANE_RIGHT", "action_share_FASTER",
    "action_share_SLOWER",
    "llm_calls_per_step", "llm_tokens_per_step", "llm_cost_usd", "llm_cost_usd_per_step", "llm_latency_s_per_step",
    "llm_fallbacks", "llm_budget_fallbacks",
    "eval_success_rate", "eval_collision_rate", "eval_return_env", "eval_return_shaped",
)
"""Metric names ``recipes/gapl_ppo.py`` logs (step: frames; ``docs/logging.md``)."""

GROUNDER_METRICS: tuple[str, ...] = ("train_loss", "val_loss", "val_loss_reward", "val_loss_crash", "val_loss_energy",
                                     "val_loss_comfort")
"""Metric names ``recipes/train_grounder.py`` logs (step: epoch; ``docs/logging.md``)."""


def check_logger(kind: Any) -> str:
    """``kind`` if it is one of :data:`LOGGERS` and its package is installed; else a ``ConfigError``
    naming the field, the allowed values or the install command."""
    check_choice("logger", kind, tuple(LOGGERS))
    package = LOGGERS[kind]
    if package is not None and importlib.util.find_spec(package) is None:
        extra = "" if kind == "tensorboard" else f" (or pip install -e '.[{kind}]')"
        raise ConfigError(f"logger={kind!r} needs the {package!r} package, which is not installed: pip install "
                          f"{package}{extra}; or choose logger=csv (allowed: {', '.join(LOGGERS)})")
    return kind


class RunLogger:
    """The CSV logger plus the chosen one; :meth:`log` writes a dict of scalars at one step (None and
    non-finite values are skipped, so a metric without a value at that step has no row there)."""

    def __init__(self, kind: str, run_dir: str | os.PathLike, exp_name: str = "train"):
        from torchrl.record.loggers import CSVLogger

        check_logger(kind)
        run_dir = Path(run_dir)
        self.kind = kind
        self.loggers: list[Any] = [CSVLogger(exp_name=exp_name, log_dir=str(run_dir / "logs"))]
        if kind == "tensorboard":
            from torchrl.record.loggers import TensorboardLogger

            self.loggers.append(TensorboardLogger(exp_name=exp_name, log_dir=str(run_dir / "tensorboard")))
        elif kind == "wandb":
            from torchrl.record.loggers import WandbLogger

            os.environ["WANDB_MODE"] = "offline"  # no account, no network
            os.environ.setdefault("WANDB_SILENT", "true")
            (run_dir / "wandb").mkdir(parents=True, exist_ok=True)
            self.loggers.append(WandbLogger(exp_name=exp_name, offline=True, save_dir=str(run_dir / "wandb"),
                                            project="gapl", log_env_packages=False))
        elif kind == "mlflow":
            from torchrl.record.loggers import MLFlowLogger

            store = (run_dir / "mlruns").resolve()
            store.mkdir(parents=True, exist_ok=True)
            self.loggers.append(MLFlowLogger(exp_name=exp_name, tracking_uri=store.as_uri()))

    def log(self, metrics: dict[str, Any], step: int) -> None:
        for name, value in metrics.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                continue
            for logger in self.loggers:
                logger.log_scalar(name, float(value), step=int(step))

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        """TorchRL's ``Logger.log_scalar`` (so a :class:`RunLogger` can be passed where one is expected)."""
        self.log({name: value}, 0 if step is None else step)

    def close(self) -> None:
        """Flush and finish the loggers (TensorBoard's writer, the wandb and mlflow runs)."""
        for logger in self.loggers[1:]:
            exp = getattr(logger, "experiment", None)
            if self.kind == "tensorboard" and exp is not None:
                exp.flush()
                exp.close()
            elif self.kind == "wandb" and exp is not None:
                exp.finish()
            elif self.kind == "mlflow":
                import mlflow

                mlflow.end_run()
