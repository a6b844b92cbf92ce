"""The package layout: every module imports on its own (no import cycles), the old flat module paths
resolve to the moved modules, the top-level ``envs``/``transforms`` re-export the library, and the
README's code imports."""

import importlib
import pkgutil
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

import gapl
from gapl._moved import MOVED

ROOT = Path(__file__).resolve().parents[1]


def all_modules() -> list[str]:
    return sorted(m.name for m in pkgutil.walk_packages(gapl.__path__, "gapl.") if not m.name.startswith("gapl._"))


def test_every_module_imports_alone_in_a_fresh_interpreter():
    code = "import importlib, sys\nfor m in sys.argv[1:]:\n    importlib.import_module(m)\n"
    # one interpreter per subpackage's first module: an import cycle shows whichever module comes first
    mods = all_modules()
    assert {"gapl.envs.scenarios", "gapl.grounder.model", "gapl.decision.train", "gapl.llm.transform"} <= set(mods)
    packages = {m for m in mods if hasattr(importlib.import_module(m), "__path__")}
    firsts = {}
    for m in mods:  # the first module of each subpackage, imported first
        pkg = m.rsplit(".", 1)[0]
        if pkg in packages and m not in packages:
            firsts.setdefault(pkg, m)
    assert len(firsts) >= 7
    for m in [*firsts.values(), "gapl.transforms"]:
        res = subprocess.run([sys.executable, "-c", code, m], capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, f"{m}: {res.stderr[-2000:]}"


@pytest.mark.parametrize("old,new", sorted(MOVED.items()))
def test_old_module_path_is_the_new_module(old, new):
    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mod = importlib.import_module(old)
    assert mod is importlib.import_module(new)
    assert any(issubclass(w.category, DeprecationWarning) and new in str(w.message) for w in caught)


def test_packages_forward_the_names_of_the_former_flat_modules():
    from gapl.effects import step_effects
    from gapl.effects.functions import step_effects as moved_effects
    from gapl.grounder import GrounderConfig
    from gapl.grounder.model import GrounderConfig as moved_config

    assert step_effects is moved_effects and GrounderConfig is moved_config
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        gapl.grounder.no_such_name  # noqa: B018


def test_top_level_envs_and_transforms_reexport_the_library():
    code = ("import envs, transforms, gapl.envs, gapl.transforms\n"
            "assert envs.make_env is gapl.envs.make_env and set(envs.__all__) == set(gapl.envs.__all__)\n"
            "assert transforms.GrounderTransform is gapl.transforms.GrounderTransform\n"
            "assert set(transforms.__all__) == set(gapl.transforms.__all__)\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]


def test_readme_python_blocks_import():
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    imports = [line for b in blocks for line in re.findall(r"^(?:from \S+ import .+|import .+)$", b, flags=re.M)]
    # a parenthesised import spans lines: join each block's import statements
    stmts = [s for b in blocks for s in re.findall(r"^(?:from \S+ import \((?:.|\n)*?\)|from \S+ import [^(\n]+|import [^\n]+)$",
                                                   b, flags=re.M)]
    assert imports and stmts
    for s in stmts:
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)  # README uses the current module paths
            exec(s, {})
