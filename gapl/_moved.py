"""Import aliases for the module paths of the flat layout before the 0.2 package layout
(``gapl.utility`` -> ``gapl.decision.utility``, ...), so code written against them keeps working.

Each old path resolves to the new module itself (the same objects) with a ``DeprecationWarning``
naming the new path. Installed by ``gapl/__init__.py``; the table is the one list of the moves.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

MOVED = {
    "gapl.grounder_train": "gapl.grounder.train",
    "gapl.rollouts": "gapl.effects.rollouts",
    "gapl.warmup": "gapl.effects.warmup",
    "gapl.utility": "gapl.decision.utility",
    "gapl.policy": "gapl.decision.policy",
    "gapl.pipeline": "gapl.decision.pipeline",
    "gapl.metrics": "gapl.evaluation.metrics",
    "gapl.planners": "gapl.evaluation.planners",
    "gapl.shaped_return": "gapl.evaluation.shaped_return",
    "gapl.advice": "gapl.evaluation.advice",
    "gapl.tables": "gapl.experiments.tables",
    "gapl.curves": "gapl.experiments.curves",
}
"""Old module path -> new module path. ``gapl.grounder`` and ``gapl.effects`` are packages now
and forward the old module's names themselves."""


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, target: str):
        self.target = target

    def create_module(self, spec):
        return importlib.import_module(self.target)

    def exec_module(self, module):
        pass


class MovedModuleFinder(importlib.abc.MetaPathFinder):
    """Resolves an old path of :data:`MOVED` to its new module."""

    def find_spec(self, fullname, path=None, target=None):
        new = MOVED.get(fullname)
        if new is None:
            return None
        warnings.warn(f"{fullname} moved to {new}; import it from there", DeprecationWarning, stacklevel=2)
        return importlib.util.spec_from_loader(fullname, _AliasLoader(new))


def forward_names(package: str, module: str):
    """A module ``__getattr__`` (PEP 562) for ``package`` that serves the names of ``module``: a package
    that replaced a flat module of the same name keeps ``from <package> import <name>`` working."""

    def __getattr__(name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        try:
            return getattr(importlib.import_module(module), name)
        except AttributeError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None

    return __getattr__


def install() -> None:
    if not any(isinstance(f, MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.append(MovedModuleFinder())
