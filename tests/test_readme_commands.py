"""Every ``python recipes/<recipe>.py <overrides>`` command that README.md shows composes and passes the
recipe's checks: the recipe exists, Hydra accepts its overrides against the recipe's schema (an unknown
key or a malformed override fails here) and the library's ``validate`` accepts the values (a value out
of range or of the wrong type fails; a file that does not exist here is allowed). Composed in this process with Hydra's compose API,
as ``python recipes/<recipe>.py <overrides> --cfg job`` would, without running the job. Commands with a
``...`` placeholder are skipped; a ``<placeholder>`` becomes a plain word (the values are not files here)."""

import importlib
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VALIDATE = {"gapl_ppo": "gapl.decision.train"}
"""Recipes whose ``validate`` is not in their schema's module (:data:`gapl.config.RECIPE_SCHEMAS`)."""
COMMAND = re.compile(r"python (recipes/(\w+)\.py)([^`]*)")


def readme_commands() -> list[tuple[str, list[str]]]:
    text = (ROOT / "README.md").read_text()
    found = []
    for span in re.findall(r"`([^`]*python recipes/[^`]*)`", text, flags=re.S):
        for m in COMMAND.finditer(" ".join(span.split())):
            args = m.group(3).split("&&")[0].strip()
            if "..." in args:
                continue
            args = re.sub(r"<([^>]*)>", lambda p: "placeholder-" + re.sub(r"\W", "", p.group(1)), args)
            found.append((m.group(2), shlex.split(args)))
    return found


def test_readme_shows_recipe_commands():
    names = {name for name, _ in readme_commands()}
    assert {"gapl_ppo", "evaluate", "paper_tables", "learning_curves", "advice_report"} <= names


@pytest.mark.parametrize("recipe,overrides", readme_commands(),
                         ids=[f"{n}:{' '.join(o) or 'defaults'}" for n, o in readme_commands()])
def test_readme_command_composes(recipe, overrides):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from gapl.config import RECIPE_SCHEMAS

    assert (ROOT / "recipes" / f"{recipe}.py").is_file()
    schema = f"{recipe}_schema"
    if schema in RECIPE_SCHEMAS:
        importlib.import_module(RECIPE_SCHEMAS[schema])  # registers the typed schema with Hydra
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        cfg = compose(config_name=recipe, overrides=overrides)
    values = OmegaConf.to_container(cfg, resolve=True)
    for override in overrides:  # each override reached the composed config
        key, value = override.lstrip("+").split("=", 1)
        node = values
        for part in key.split("."):
            node = node[part]
        assert node is not None, override
    module = importlib.import_module(VALIDATE.get(recipe, RECIPE_SCHEMAS.get(schema, "")))
    if hasattr(module, "validate"):
        try:
            module.validate(values)
        except FileNotFoundError:  # README's checkpoints and data are made by earlier commands
            pass
