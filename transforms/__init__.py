"""Top-level entry point for the GAPL transforms: a re-export of :mod:`gapl.transforms` (each
transform lives in its paper module's package). Importable from the repository root
(``import transforms``); installed code imports ``gapl.transforms``."""

from gapl.transforms import *  # noqa: F403
from gapl.transforms import __all__  # noqa: F401
