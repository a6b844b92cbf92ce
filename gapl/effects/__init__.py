"""Action effects and their simulator estimates (paper: "Preliminary", effect functions G, and
"Simulation-based Effect Grounder", the stochastic rollouts that label the warm-up set).

* :mod:`gapl.effects.functions`  the effect functions G: reward, crash, energy, comfort of a step
* :mod:`gapl.effects.rollouts`   o^SIM: K perturbed rollouts of L steps per action from a live state
* :mod:`gapl.effects.warmup`     the warm-up dataset (states + rollout targets), parallel, resumable
"""


def __getattr__(name: str):  # ``from gapl.effects import step_effects``: gapl.effects.functions' names on the package
    import importlib

    if name.startswith("__"):
        raise AttributeError(name)
    try:
        return getattr(importlib.import_module("gapl.effects.functions"), name)
    except AttributeError:
        raise AttributeError(f"module 'gapl.effects' has no attribute {name!r}") from None
