"""GAPL: Grounded Action-effect Policy Learning, as a TorchRL pipeline.

Paper section -> subpackage (each subpackage's docstring lists its modules):

==========================================  =====================================================
Preliminary: meta-actions, effects G        :mod:`gapl.actions`, :mod:`gapl.effects.functions`
Experimental Settings (scenarios, App. A)   :mod:`gapl.envs` (exact fast simulator: :mod:`gapl.envs.fast_sim`)
LLM-based Effect Evaluator (App. B prompt)  :mod:`gapl.llm` (transform: :mod:`gapl.llm.transform`)
Simulation-based Effect Grounder            :mod:`gapl.effects` (rollouts o^SIM, warm-up set),
                                            :mod:`gapl.grounder` (model, training, transform)
Effect-Aware Decision Maker                 :mod:`gapl.decision` (psi, distiller, shaped reward,
                                            policy, presets)
Joint Training (PPO + distiller)            :mod:`gapl.decision` (typed config, pipeline, the training
                                            loop :mod:`gapl.decision.train`)
Experiments (Tables 1-3, Fig. 3, App. F,    :mod:`gapl.evaluation` (metrics, planners, evaluation runs,
App. A environment grid)                    advice benchmark), :mod:`gapl.experiments` (the paper-tables
                                            job on Ray, statistics, learning curves, env sensitivity)
==========================================  =====================================================

All transforms in one import: :mod:`gapl.transforms`. Infrastructure: :mod:`gapl.config` (typed
configs, errors and checks), :mod:`gapl.cli` (the recipes' command-line wrapper), :mod:`gapl.io` (atomic files), :mod:`gapl.locks`, :mod:`gapl.runs` (a run's checkpoint),
:mod:`gapl.loggers`, :mod:`gapl.video`. Old flat module paths still import (:mod:`gapl._moved`).
"""

from gapl import _moved

_moved.install()

__version__ = "0.1.0"
