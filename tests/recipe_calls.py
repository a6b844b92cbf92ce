"""A recipe's command line, in this process, for the error-path tests: the config that ``@hydra.main`` composes
from ``recipes/config/<recipe>.yaml`` with the same overrides, and :func:`gapl.cli.run_command` over the library
entry point the recipe calls. A bad value then costs no fresh interpreter (~5 s of torch / torchrl /
highway-env / litellm imports); each recipe's test file keeps one such case as a real subprocess, so the
command line itself (exit status 2, ``error: ...`` on stderr) stays tested end to end."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = ROOT / "recipes" / "config"


def compose(recipe: str, *overrides: str):
    """``recipes/config/<recipe>.yaml`` composed by Hydra with the command-line ``overrides``, as the recipe's
    ``@hydra.main`` gets it (a ``DictConfig``; the schemas of its ``defaults:`` list registered first, as the
    recipe's import of its library module does). A bad override Hydra itself refuses raises here."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from omegaconf import OmegaConf

    from gapl.config import RECIPE_SCHEMAS

    for entry in OmegaConf.load(CONFIG_DIR / f"{recipe}.yaml").get("defaults", []):
        if entry in RECIPE_SCHEMAS:
            importlib.import_module(RECIPE_SCHEMAS[entry])
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return hydra_compose(recipe, overrides=list(overrides))


def values(recipe: str, *overrides: str) -> dict:
    """The resolved plain dict a recipe passes to its library function (``OmegaConf.to_container(cfg, resolve=True)``)."""
    from omegaconf import OmegaConf

    return OmegaConf.to_container(compose(recipe, *overrides), resolve=True)


def exit_2_stderr(capsys, recipe: str, run: Callable[..., Any], *overrides: str, args: tuple = (), **kw) -> str:
    """``gapl.cli.run_command(compose(recipe, *overrides), run, *args, **kw)``, the body of a ``run_command``
    recipe, must end with exit status 2; returns what it wrote to stderr (``error: ...``)."""
    from gapl.cli import run_command

    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        run_command(compose(recipe, *overrides), run, *args, **kw)
    err = capsys.readouterr().err
    assert stop.value.code == 2, err[-2000:]
    return err
