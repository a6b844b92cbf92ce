"""GAPL: Grounded Action-effect Policy Learning, as a TorchRL pipeline.

Where each paper component lives:

* action table ............ :mod:`gapl.actions`
* scenarios (envs) ........ :mod:`gapl.envs` (folder ``envs/``)
* effect functions G ...... :mod:`gapl.effects`
* simulator rollouts o^SIM  :mod:`gapl.rollouts`
* warm-up dataset ......... :mod:`gapl.warmup`
* grounder GRO_phi ........ :mod:`gapl.grounder`, :mod:`gapl.grounder_train`
* LLM Effect Evaluator .... :mod:`gapl.llm`
* utility psi, distiller .. :mod:`gapl.utility`; policy :mod:`gapl.policy`; stack :mod:`gapl.pipeline`
* transforms .............. :mod:`gapl.transforms` (folder ``transforms/``)
* evaluation .............. :mod:`gapl.metrics`, :mod:`gapl.planners`, :mod:`gapl.shaped_return`
* advice benchmark ........ :mod:`gapl.advice` (the effects of the 5 actions against simulator truth)
* experiments ............. :mod:`gapl.tables`, :mod:`gapl.curves` (learning curves)
* infrastructure .......... :mod:`gapl.io`, :mod:`gapl.locks`, :mod:`gapl.runs`, :mod:`gapl.loggers`,
  :mod:`gapl.video`, :mod:`gapl.envs.fast_sim` (the exact fast simulator)
"""

__version__ = "0.1.0"
