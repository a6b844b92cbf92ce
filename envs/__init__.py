"""Top-level entry point for the scenarios: a re-export of :mod:`gapl.envs` (the code lives in
``gapl/envs/``). Importable from the repository root (``import envs``); installed code imports
``gapl.envs``."""

from gapl.envs import *  # noqa: F403
from gapl.envs import __all__  # noqa: F401
