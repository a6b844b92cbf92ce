"""The run directory of the main job (``recipes/gapl_ppo.py``): reading its checkpoint and history with clear errors.

A run directory (``out=``) holds ``checkpoint.pt`` (the training state, the run's config and its
history: one row per PPO batch up to the checkpoint), ``history.json`` (a readable copy of that
history, rewritten after every checkpoint and on resume) and ``logs/`` (TorchRL CSV logs, one
``<step>,<value>`` row per batch, the step being the frame count). With ``eval.every_frames`` > 0
the checkpoint also holds the learning ``curve`` (one row per evaluation point up to the checkpoint)
and ``curve.csv`` is rewritten from it on resume (:mod:`gapl.experiments.curves`).

Every reader of a run's checkpoint (the resume of the main job, ``gapl.evaluation.planners``,
``gapl.evaluation.shaped_return``, ``gapl.evaluation.evaluate``) goes through :func:`load_run_checkpoint`
(or :class:`RunCheckpoint`, which wraps it and reads the stored config as a
:class:`gapl.decision.config.TrainRunConfig`), so a truncated or garbage file is a :class:`DamagedFileError`
(a ``ConfigError``: recipes print ``error: ...`` and exit with code 2) naming the file and what to do,
never a raw unpickling error.

Example:
    >>> from gapl.runs import load_run_checkpoint
    >>> state = load_run_checkpoint("runs/gapl_ppo/highway-gapl-s0/checkpoint.pt",
    ...                             fix="retrain with recipes/gapl_ppo.py")  # doctest: +SKIP
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from gapl.config import ConfigError, flatten_keys

CHECKPOINT_NAME = "checkpoint.pt"
HISTORY_NAME = "history.json"

RESUME_FIX = ("delete it (or run with resume=false) to train from scratch, or restore it from a copy")
"""What to do about a damaged checkpoint that ``resume=true`` should continue from."""

EVAL_FIX = "restore it from a copy, or train the run again with recipes/gapl_ppo.py"
"""What to do about a damaged checkpoint given to an evaluation (``checkpoint=``, ``shaped_from=``)."""

RESUME_KEYS = ("scenario", "preset", "seed", "env", "warmup.samples", "warmup.horizon", "warmup.num_rollouts",
               "decision", "ppo")
"""Config keys (a key names itself and everything under it) that a resumed run must share with the
checkpoint's run: what defines the env, the data, the reward and the model."""

RESUME_KEYS_GROUNDER = ("grounder.max_epochs", "grounder.patience", "grounder.lr", "grounder.batch_size")
"""Also compared for the presets with a grounder (``Preset.uses_grounder``: ``gapl``, ``wo_llm``)."""

RESUME_KEYS_LLM = ("llm.model", "llm.temperature", "llm.n_samples", "llm.quantize")
"""Also compared for the presets with an LLM (``Preset.uses_llm``: ``gapl``, ``wo_sim``)."""

RESUME_KEYS_CURVE = ("eval.every_frames", "eval.curve_episodes")
"""Also compared when either run takes learning-curve points (``eval.every_frames`` > 0; a config
without the key took none): the points of a resumed run continue those in its checkpoint."""

RESUME_FREE = ("ppo.total_frames",)
"""Keys under :data:`RESUME_KEYS` that may change on resume (a larger budget continues the run)."""


class DamagedFileError(ConfigError):
    """A run's file exists but cannot be read. The message names the file and what to do."""


def error_reason(err: BaseException) -> str:
    """``"<ExceptionType>: <message>"`` on one line, at most ~160 characters of message."""
    text = " ".join(str(err).split())
    if len(text) > 160:
        text = text[:157] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def load_run_checkpoint(path: str | os.PathLike, *, fix: str) -> dict[str, Any]:
    """The state dict of a ``recipes/gapl_ppo.py`` ``checkpoint.pt`` (loaded on the CPU).

    Args:
        path: the checkpoint; it must exist (callers name a missing file in their own terms).
        fix: what the user should do about a damaged file, e.g. :data:`RESUME_FIX`.

    Raises:
        DamagedFileError: the file cannot be unpickled (truncated, garbage, a failed copy) or does
            not hold a dict with the run's ``config``.
    """
    import torch

    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise
    except Exception as err:  # UnpicklingError, EOFError, RuntimeError (zip reader), ...
        raise DamagedFileError(f"{path} is damaged ({error_reason(err)}): {fix}") from None
    if not isinstance(state, dict) or not isinstance(state.get("config"), dict):
        raise DamagedFileError(f"{path} is not a recipes/gapl_ppo.py checkpoint (no dict with its 'config'): {fix}")
    return state


def read_history(path: str | os.PathLike, *, fix: str) -> list[dict[str, Any]]:
    """The rows of a run's ``history.json``; :class:`DamagedFileError` naming the file if it is not a
    JSON list of objects."""
    path = Path(path)
    try:
        rows = json.loads(path.read_text())
    except (UnicodeDecodeError, ValueError) as err:
        raise DamagedFileError(f"{path} is damaged ({error_reason(err)}): {fix}") from None
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise DamagedFileError(f"{path} is damaged (not a list of batch rows): {fix}")
    return rows


_MISSING = object()


def resume_keys(preset: str) -> tuple[str, ...]:
    """The keys :func:`config_differences` compares for a run of ``preset``."""
    from gapl.decision.pipeline import PRESETS

    keys, spec = RESUME_KEYS, PRESETS.get(preset)
    if spec is not None and spec.uses_grounder:
        keys += RESUME_KEYS_GROUNDER
    if spec is not None and spec.uses_llm:
        keys += RESUME_KEYS_LLM
    return keys


def config_differences(stored: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """``["<key>: <old> -> <new>", ...]`` for every key of :func:`resume_keys` (of both runs' presets)
    whose value differs between the checkpoint's config and the current one (``(not set)`` where
    a config lacks it); :data:`RESUME_FREE` keys are ignored."""
    keys = set(resume_keys(stored.get("preset", ""))) | set(resume_keys(current.get("preset", "")))
    old, new = flatten_keys(stored), flatten_keys(current)
    if old.get("eval.every_frames", 0) or new.get("eval.every_frames", 0):
        keys |= set(RESUME_KEYS_CURVE)

    def selected(key: str) -> bool:
        return key not in RESUME_FREE and any(key == k or key.startswith(k + ".") for k in keys)

    diffs = []
    for key in sorted(k for k in set(old) | set(new) if selected(k)):
        a, b = old.get(key, _MISSING), new.get(key, _MISSING)
        if a != b:
            show = lambda v: "(not set)" if v is _MISSING else repr(v)  # noqa: E731
            diffs.append(f"{key}: {show(a)} -> {show(b)}")
    return diffs


def truncate_csv_logs(directory: str | os.PathLike, max_step: int) -> int:
    """Drop the rows of every ``<directory>/**/*.csv`` log whose step (first column) is above
    ``max_step``, or that cannot be read (a line cut by a kill). Rewritten atomically; returns how
    many rows were dropped. Used on resume (``max_step`` = the checkpoint's frames) so that the
    batches after the checkpoint, which the resumed run trains again, are not logged twice."""
    from gapl.io import atomic_write_bytes

    dropped = 0
    for path in sorted(Path(directory).rglob("*.csv")):
        lines = path.read_text(errors="replace").splitlines(keepends=True)
        keep = []
        for line in lines:
            try:
                ok = line.endswith("\n") and float(line.split(",", 1)[0]) <= max_step
            except ValueError:
                ok = False
            if ok:
                keep.append(line)
        if len(keep) != len(lines):
            dropped += len(lines) - len(keep)
            atomic_write_bytes(path, "".join(keep).encode())
    return dropped


class RunCheckpoint:
    """A run's ``checkpoint.pt``, read once by :func:`load_run_checkpoint`: the one reader of a run's
    checkpoint and its stored config.

    Attributes:
        path: the file.
        state: the whole state dict (``loss``, ``actor``, ``distiller``, ``reward_norm``, ``optim``,
            ``torch_rng``, ``batch``, ``frames``, ``config``, ``history``, ``llm_budget``, ``curve``).

    Example:
        >>> ck = RunCheckpoint.load("runs/gapl_ppo/highway-gapl-s0/checkpoint.pt", fix=EVAL_FIX)  # doctest: +SKIP
        >>> ck.config.preset_spec.uses_llm, ck.frames  # doctest: +SKIP
        (True, 4096)
    """

    def __init__(self, path: str | os.PathLike, state: dict[str, Any]):
        self.path, self.state = Path(path), state

    @classmethod
    def load(cls, path: str | os.PathLike, *, fix: str) -> RunCheckpoint:
        """:func:`load_run_checkpoint` of ``path`` (``DamagedFileError`` naming it and ``fix``)."""
        return cls(path, load_run_checkpoint(path, fix=fix))

    @property
    def raw_config(self) -> dict[str, Any]:
        """The config dict as the run stored it."""
        return self.state["config"]

    @property
    def config(self):
        """The stored config as a :class:`gapl.decision.config.TrainRunConfig` (read as written:
        :meth:`~gapl.decision.config.TrainRunConfig.from_stored`)."""
        from gapl.decision.config import TrainRunConfig

        return TrainRunConfig.from_stored(self.raw_config)

    @property
    def batch(self) -> int:
        return self.state["batch"]

    @property
    def frames(self) -> int:
        return self.state["frames"]

    def missing(self, keys) -> list[str]:
        """The ``keys`` the state lacks (e.g. :data:`gapl.decision.train.RESUME_STATE_KEYS`)."""
        return [k for k in keys if k not in self.state]
