"""What every recipe's command line does around its library entry point.

A recipe is ``@hydra.main`` + :func:`run_command` + printing: the Hydra config is resolved to a plain
dict, the library function runs, and a user error (:data:`USER_ERRORS`) is ``error: <message>`` on
stderr with exit status 2, before or instead of any long work.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Callable
from typing import Any

from gapl.config import ConfigError

USER_ERRORS: tuple[type[BaseException], ...] = (ConfigError, FileNotFoundError, TypeError)
"""Errors a user fixes with another override or file (ConfigError names the field and the allowed values)."""


def quiet_warnings() -> None:
    """Hide the deprecation and future warnings of the dependencies (torchrl, highway-env, litellm)."""
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.filterwarnings("ignore", category=FutureWarning)


def command_line(script: str) -> str:
    """The command as typed (``python recipes/<script> <overrides>``), for reports."""
    return f"python recipes/{script} {' '.join(sys.argv[1:])}".strip()


def run_command(cfg: Any, run: Callable[..., Any], *args: Any,
                errors: tuple[type[BaseException], ...] = USER_ERRORS) -> tuple[dict, Any]:
    """``run(values, *args)`` on the resolved config ``values``; returns ``(values, result)``.

    Args:
        cfg: the ``DictConfig`` that ``hydra.main`` passes.
        run: the library entry point (e.g. :func:`gapl.decision.train.run`).
        *args: further positional arguments of ``run`` (e.g. the command line for a report).
        errors: exception types that are user errors: ``error: ...`` on stderr and exit status 2.
    """
    from omegaconf import OmegaConf

    values = OmegaConf.to_container(cfg, resolve=True)
    try:
        return values, run(values, *args)
    except errors as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
