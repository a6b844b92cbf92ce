"""What every recipe's command line does around its library entry point.

A recipe is ``@hydra.main`` + :func:`run_command` + printing: the Hydra config is resolved to a plain
dict, the library function runs, and a user error (:data:`USER_ERRORS`) is ``error: <message>`` on
stderr with exit status 2, before or instead of any long work.
"""

from __future__ import annotations

import os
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


def exit_after_interrupt(rc: int, message: str = "") -> None:
    """End the process now with status ``rc`` after a Ctrl-C or SIGTERM that the library already handled.

    Call it once the interrupt has propagated out of the library call, so its ``finally`` blocks ran
    (worker processes stopped, directory locks released, files closed). ``message`` (if any) goes to
    stderr, both streams are flushed, then ``os._exit(rc)`` skips the interpreter's normal shutdown.
    That shutdown joins the manager thread of every ``concurrent.futures.ProcessPoolExecutor``
    (``concurrent.futures.process._python_exit``) with no timeout. If a worker was terminated while it
    wrote a result, that thread can block on a partial message for good and the interrupted job never
    exits. Nothing is left to save at that point, so skipping the join loses nothing.
    """
    if message:
        print(message, file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)
