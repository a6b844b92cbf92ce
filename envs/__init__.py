"""GAPL scenarios as TorchRL envs (installed as ``gapl.envs``)."""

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
