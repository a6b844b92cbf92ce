"""Simulation-based Effect Grounder GRO_phi (paper: "Simulation-based Effect Grounder", Appendix A).

* :mod:`gapl.grounder.model`      the multi-head Transformer: state x action -> 4 effects, its config
* :mod:`gapl.grounder.approach`   optional closest-approach features of the observation (``model.approach``)
* :mod:`gapl.grounder.train`      training on the warm-up set, checkpoint files, effect metrics, the
                                  training run of ``recipes/train_grounder.py``
* :mod:`gapl.grounder.report`     accuracy against the warm-up size, Table 3 (``recipes/grounder_report.py``)
* :mod:`gapl.grounder.transform`  :class:`~gapl.grounder.transform.GrounderTransform` (o^GRO per step)
"""

from gapl._moved import forward_names

# ``from gapl.grounder import build_grounder`` (the names of the former flat module)
__getattr__ = forward_names(__name__, "gapl.grounder.model")
