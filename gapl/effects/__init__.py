"""Action effects and their simulator estimates (paper: "Preliminary", effect functions G, and
"Simulation-based Effect Grounder", the stochastic rollouts that label the warm-up set).

* :mod:`gapl.effects.functions`  the effect functions G: reward, crash, energy, comfort of a step
* :mod:`gapl.effects.rollouts`   o^SIM: K perturbed rollouts of L steps per action from a live state
* :mod:`gapl.effects.warmup`     the warm-up dataset (states + rollout targets), parallel, resumable
"""

from gapl._moved import forward_names

# ``from gapl.effects import step_effects``: gapl.effects.functions' names on the package
__getattr__ = forward_names(__name__, "gapl.effects.functions")
