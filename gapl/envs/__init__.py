"""The four scenarios as TorchRL envs (paper: "Experimental Settings"; Appendix A, environment configuration).

* :mod:`gapl.envs.scenarios`  highway-env configs, observation features, :func:`make_env` (a TorchRL ``GymWrapper``)
* :mod:`gapl.envs.fast_sim`   the exact fast simulator (``env.fast_sim=true``, bit-identical to stock)
* :mod:`gapl.envs.grid`       env configurations: shifts between them (evaluation), a per-episode knob grid
"""

from gapl.envs.scenarios import (
    FEATURES,
    INFO_KEYS,
    REWARD_COMPONENTS,
    SCENARIOS,
    GAPLInfoWrapper,
    highway_core,
    make_env,
    make_gym_env,
    observation_ranges,
    scenario_config,
    scenario_metadata,
)

__all__ = [
    "FEATURES",
    "INFO_KEYS",
    "REWARD_COMPONENTS",
    "SCENARIOS",
    "GAPLInfoWrapper",
    "highway_core",
    "make_env",
    "make_gym_env",
    "observation_ranges",
    "scenario_config",
    "scenario_metadata",
]
