"""Simulation-based Effect Grounder GRO_phi (paper: "Simulation-based Effect Grounder", Appendix A).

* :mod:`gapl.grounder.model`      the multi-head Transformer: state x action -> 4 effects, its config
* :mod:`gapl.grounder.train`      training on the warm-up set, checkpoint files, effect metrics, the
                                  training run of ``recipes/train_grounder.py``
* :mod:`gapl.grounder.report`     accuracy against the warm-up size, Table 3 (``recipes/grounder_report.py``)
* :mod:`gapl.grounder.transform`  :class:`~gapl.grounder.transform.GrounderTransform` (o^GRO per step)
"""


def __getattr__(name: str):  # ``from gapl.grounder import build_grounder`` (the names of the former flat module)
    import importlib

    if name.startswith("__"):
        raise AttributeError(name)
    try:
        return getattr(importlib.import_module("gapl.grounder.model"), name)
    except AttributeError:
        raise AttributeError(f"module 'gapl.grounder' has no attribute {name!r}") from None
