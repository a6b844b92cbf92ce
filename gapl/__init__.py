"""GAPL: Grounded Action-effect Policy Learning, as a TorchRL pipeline.

Where each paper component lives:

* action table ............ :mod:`gapl.actions`
* scenarios (envs) ........ :mod:`gapl.envs` (folder ``envs/``)
* effect functions G ...... :mod:`gapl.effects`
* simulator rollouts o^SIM  :mod:`gapl.rollouts`
* warm-up dataset ......... :mod:`gapl.warmup`
* transforms .............. :mod:`gapl.transforms` (folder ``transforms/``)
"""

__version__ = "0.1.0"
