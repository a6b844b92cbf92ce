"""The four GAPL scenarios as gymnasium and TorchRL envs.

``make_env(scenario, ...)`` returns a TorchRL ``GymWrapper`` around a highway-env env with:

* one action space for all scenarios: ``DiscreteMetaAction`` with lateral *and* longitudinal
  meta-actions, i.e. the 5 actions of :data:`gapl.actions.ACTION_NAMES`;
* a ``Kinematics`` observation of ``N`` vehicles (ego first) x ``FEATURES``: the paper's
  ``N x 4`` features ``(x, y, vx, vy)`` after a leading ``presence`` column (1 for a real
  vehicle, 0 for a padding row). Models use presence as an attention/padding mask, not as an
  input feature, so a padding row is never mistaken for a vehicle sitting on the ego. Each
  scenario keeps highway-env's own normalisation (``absolute`` and ``features_range``), which
  the deep merge below preserves;
* info keys that reach the tensordict, cast to numpy (TorchRL's default info reader fails on
  highway-env's plain Python bools and floats): ``crashed``, ``speed`` [m/s],
  ``ego_acceleration`` [m/s^2], ``ego_steering`` [rad], ``reward_components`` (a vector in
  :data:`REWARD_COMPONENTS` order, 0 where a scenario has no such term, all 0 after a reset); and the scene facts
  the LLM prompt needs but the observation lacks: ``ego_position`` [m, world frame],
  ``ego_heading`` [rad], ``ego_lane`` (index of the ego's lane on its road segment, 0 = leftmost),
  ``lanes_count`` (lanes on that segment), ``can_lane_left`` / ``can_lane_right`` (a lane exists
  on that side).

The highway scenario is based on ``highway-fast-v0`` by default (sim 5 Hz, 20 vehicles):
``highway-v0`` runs at ~5 steps/s on this CPU, too slow to train here. Pass
``highway_base="highway-v0"`` to use the original.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers the envs)
import numpy as np

from gapl.actions import N_ACTIONS
from gapl.config import ConfigError, check_choice, check_float, check_int, deep_merge
from gapl.effects.functions import ego_control

SCENARIOS: dict[str, str] = {
    "highway": "highway-fast-v0",
    "merge": "merge-v0",
    "roundabout": "roundabout-v0",
    "intersection": "intersection-v0",
}
"""Scenario name -> highway-env id."""

HIGHWAY_BASES: tuple[str, ...] = ("highway-fast-v0", "highway-v0")

FEATURES: tuple[str, ...] = ("presence", "x", "y", "vx", "vy")
"""Observation columns. Column 0 is the presence mask; columns 1: are the paper's N x 4 state."""

REWARD_COMPONENTS: tuple[str, ...] = (
    "collision_reward",
    "right_lane_reward",
    "high_speed_reward",
    "on_road_reward",
    "lane_change_reward",
    "merging_speed_reward",
    "arrived_reward",
)
"""Union of the reward terms highway-env reports in ``info["rewards"]`` over the 4 scenarios."""

INFO_KEYS: tuple[str, ...] = (
    "crashed", "speed", "ego_acceleration", "ego_steering", "reward_components",
    "ego_position", "ego_heading", "ego_lane", "lanes_count", "can_lane_left", "can_lane_right",
)

LANES_COUNT_CHOICES = (2, 3, 4)


def _intersection_vehicle_class():
    from highway_env.vehicle.behavior import IDMVehicle

    class IntersectionIDMVehicle(IDMVehicle):
        """IDMVehicle for intersection-v0 only.

        highway-env's IntersectionEnv sets ``DISTANCE_WANTED``, ``COMFORT_ACC_MAX`` and
        ``COMFORT_ACC_MIN`` on the *class* of the other vehicles at every reset, i.e. on
        ``IDMVehicle`` itself, which silently changes every other scenario created later in the same
        process (we measured different merge trajectories after an intersection env existed). This
        subclass takes those writes instead.
        """

    return IntersectionIDMVehicle


IntersectionIDMVehicle = _intersection_vehicle_class()
_LANE_SCENARIOS = ("highway",)  # merge-v0 has a fixed two-lane main road


def scenario_config(
    scenario: str,
    *,
    vehicles_count: int = 10,
    lanes_count: int | None = None,
    vehicles_density: float | None = None,
    simulation_frequency: int | None = None,
    policy_frequency: int | None = None,
    duration: float | None = None,
    highway_base: str = "highway-fast-v0",
    overrides: dict[str, Any] | None = None,
    fast_sim: bool = True,
    see_behind: bool = False,
) -> tuple[str, dict[str, Any]]:
    """Validate the knobs and return ``(env_id, full highway-env config)``.

    Args:
        scenario: one of :data:`SCENARIOS`.
        vehicles_count: ``N``, observed vehicles including the ego (>= 2).
        lanes_count: highway only; the paper uses {2, 3, 4}. ``None`` keeps highway-fast's 3.
            (merge-v0 has a fixed two-lane main road plus the merging lane.)
        vehicles_density: highway only; the paper uses {2, 3}. ``None`` keeps highway-env's 1.
        simulation_frequency: simulator steps per second [Hz]; ``None`` keeps the env default
            (highway-fast 5, others 15).
        policy_frequency: decisions per second [Hz]; ``None`` keeps 1.
        duration: episode length [s] (highway, roundabout, intersection; merge ends at the road end).
        highway_base: ``highway-fast-v0`` (default) or ``highway-v0``.
        overrides: any further highway-env config, deep-merged last.
        fast_sim: build the env from :mod:`gapl.envs.fast_sim`'s exact fast twins (``True``) or from
            stock highway-env (``False``); the same simulation bit for bit, so it does not change the
            config returned here (:func:`make_gym_env` uses it).
        see_behind: also observe the vehicles more than two car lengths behind the ego (highway-env's
            ``KinematicObservation(see_behind=...)``; its default, ``False``, drops them, so a car closing in
            from behind in the target lane of a lane change is not in the observation).
    """
    check_choice("scenario", scenario, SCENARIOS)
    if not isinstance(fast_sim, bool):
        raise ConfigError(f"fast_sim={fast_sim!r} must be a boolean; allowed values: [True, False]")
    if not isinstance(see_behind, bool):
        raise ConfigError(f"see_behind={see_behind!r} must be a boolean; allowed values: [True, False]")
    check_int("vehicles_count", vehicles_count, min_value=2, max_value=50)
    env_id = SCENARIOS[scenario]
    if scenario == "highway":
        env_id = check_choice("highway_base", highway_base, HIGHWAY_BASES)
    delta: dict[str, Any] = {
        "observation": {
            "type": "Kinematics",
            "vehicles_count": vehicles_count,
            "features": list(FEATURES),
            "normalize": True,
            "order": "sorted",
            "see_behind": see_behind,
        },
        "action": {"type": "DiscreteMetaAction", "lateral": True, "longitudinal": True},
    }
    if scenario == "intersection":
        delta["other_vehicles_type"] = f"{__name__}.IntersectionIDMVehicle"
    if lanes_count is not None:
        if scenario not in _LANE_SCENARIOS:
            raise ValueError(f"lanes_count applies to scenarios {list(_LANE_SCENARIOS)}, not {scenario!r}")
        check_choice("lanes_count", lanes_count, LANES_COUNT_CHOICES)
        delta["lanes_count"] = lanes_count
    if vehicles_density is not None:
        if scenario != "highway":
            raise ValueError(f"vehicles_density applies to scenario 'highway', not {scenario!r}")
        delta["vehicles_density"] = check_float("vehicles_density", vehicles_density, min_value=0.0, max_value=5.0,
                                                min_inclusive=False)
    if simulation_frequency is not None:
        delta["simulation_frequency"] = check_int("simulation_frequency", simulation_frequency, min_value=1, max_value=100)
    if policy_frequency is not None:
        delta["policy_frequency"] = check_int("policy_frequency", policy_frequency, min_value=1, max_value=30)
    if duration is not None:
        if scenario == "merge":
            raise ValueError("duration does not apply to scenario 'merge' (it ends at the end of the road)")
        delta["duration"] = check_float("duration", duration, min_value=0.0, max_value=3600.0, min_inclusive=False)
    env_cls = gym.spec(env_id).entry_point
    if isinstance(env_cls, str):
        module, name = env_cls.split(":")
        env_cls = getattr(__import__(module, fromlist=[name]), name)
    config = deep_merge(env_cls.default_config(), delta)
    config = deep_merge(config, overrides)
    sim_hz, pol_hz = config["simulation_frequency"], config["policy_frequency"]
    if sim_hz % pol_hz:
        raise ValueError(
            f"simulation_frequency={sim_hz} must be a multiple of policy_frequency={pol_hz}"
        )
    return env_id, config


class GAPLInfoWrapper(gym.Wrapper):
    """Replace highway-env's info with a fixed set of numpy-typed keys (see :data:`INFO_KEYS`)."""

    def __init__(self, env: gym.Env, scenario: str):
        super().__init__(env)
        self.scenario = scenario

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        core = self.env.unwrapped
        vehicle = core.vehicle
        acc, steer = ego_control(vehicle)
        rewards = info.get("rewards", {})
        lane_index = vehicle.lane_index
        try:
            lanes = len(core.road.network.graph[lane_index[0]][lane_index[1]])
        except (KeyError, TypeError):
            lanes = 1
        lane = int(lane_index[2]) if lane_index is not None else 0
        return {
            "ego_position": np.asarray(vehicle.position, dtype=np.float32),
            "ego_heading": np.asarray(vehicle.heading, dtype=np.float32),
            "ego_lane": np.asarray(lane, dtype=np.int64),
            "lanes_count": np.asarray(lanes, dtype=np.int64),
            "can_lane_left": np.asarray(lane > 0),
            "can_lane_right": np.asarray(lane < lanes - 1),
            "crashed": np.asarray(bool(info.get("crashed", vehicle.crashed))),
            "speed": np.asarray(info.get("speed", vehicle.speed), dtype=np.float32),
            "ego_acceleration": np.asarray(acc, dtype=np.float32),
            "ego_steering": np.asarray(steer, dtype=np.float32),
            "reward_components": np.asarray(
                [float(rewards.get(k, 0.0)) for k in REWARD_COMPONENTS], dtype=np.float32
            ),
        }

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        # highway-env fills the reset info's reward terms for a random ``action_space.sample()`` whose
        # RNG ``reset(seed=)`` does not seed (and no action was taken): report zeros instead
        info = {k: v for k, v in info.items() if k != "rewards"}
        return obs, self._info(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(int(action))
        return obs, float(reward), bool(terminated), bool(truncated), self._info(info)


def make_gym_env(scenario: str, *, fast_sim: bool = True, grid: Any = None, **knobs: Any) -> GAPLInfoWrapper:
    """A gymnasium env for ``scenario`` with GAPL's action set, observation and info keys.

    ``fast_sim=True`` builds highway-env's env class with :mod:`gapl.envs.fast_sim`'s exact fast
    paths (same observations, rewards and states bit for bit; refused with ``FastSimUnavailable`` if
    the installed highway-env is not the checked one); ``False`` builds stock highway-env.
    ``grid`` (``{knob: [values]}`` or a :class:`gapl.envs.grid.EnvGrid`): a
    :class:`gapl.envs.grid.GridEnvWrapper` that draws one cell of knob values per reset.
    """
    env_id, config = scenario_config(scenario, fast_sim=fast_sim, **knobs)
    if grid is not None:
        from gapl.envs.grid import EnvGrid

        grid = EnvGrid.from_mapping(grid, scenario, vehicles_count=config["observation"]["vehicles_count"],
                                    knobs={k: v for k, v in knobs.items() if k != "vehicles_count"})
    if fast_sim:
        from gapl.envs.fast_sim import fast_env_id

        env_id = fast_env_id(env_id)
    env = gym.make(env_id, config=config)
    if env.unwrapped.action_space.n != N_ACTIONS:  # configured on reset; check after one
        env.reset(seed=0)
    if grid is not None:
        from gapl.envs.grid import GridEnvWrapper

        return GridEnvWrapper(env, scenario, grid)
    return GAPLInfoWrapper(env, scenario)


def info_spec():
    """TorchRL specs of :data:`INFO_KEYS` (torch imports stay lazy: warm-up workers never load them)."""
    import torch
    from torchrl.data import Composite, Unbounded

    return Composite(
        crashed=Unbounded((), dtype=torch.bool),
        speed=Unbounded((), dtype=torch.float32),
        ego_acceleration=Unbounded((), dtype=torch.float32),
        ego_steering=Unbounded((), dtype=torch.float32),
        reward_components=Unbounded((len(REWARD_COMPONENTS),), dtype=torch.float32),
        ego_position=Unbounded((2,), dtype=torch.float32),
        ego_heading=Unbounded((), dtype=torch.float32),
        ego_lane=Unbounded((), dtype=torch.int64),
        lanes_count=Unbounded((), dtype=torch.int64),
        can_lane_left=Unbounded((), dtype=torch.bool),
        can_lane_right=Unbounded((), dtype=torch.bool),
        shape=(),
    )


def make_env(scenario: str, *, seed: int | None = None, device: str = "cpu", **knobs: Any):
    """A TorchRL env for ``scenario`` (see the module docstring; knobs: :func:`scenario_config`).

    The env is picklable through ``functools.partial(make_env, scenario, ...)``, which is what
    ``ParallelEnv`` and multi-process collectors need.
    """
    from torchrl.envs import GymWrapper
    from torchrl.envs.gym_like import default_info_dict_reader

    genv = make_gym_env(scenario, **knobs)
    env = GymWrapper(genv, categorical_action_encoding=True, device=device)
    keys, spec = list(INFO_KEYS), info_spec()
    if knobs.get("grid") is not None:  # the drawn cell (gapl.envs.grid.GRID_INFO_KEYS)
        from gapl.envs.grid import GRID_INFO_KEYS, grid_info_spec

        keys, spec = keys + list(GRID_INFO_KEYS), grid_info_spec(spec)
    env.set_info_dict_reader(default_info_dict_reader(keys, spec=spec))
    if seed is not None:
        env.set_seed(seed)
    return env


def observation_ranges(scenario: str, config: dict[str, Any]) -> dict[str, list[float]]:
    """The ``[min, max]`` that each normalised observation feature maps to ``[-1, 1]`` (metres, m/s).

    Roundabout and intersection set them in their config; highway and merge use highway-env's
    defaults, computed from the number of lanes beside the ego (as ``KinematicObservation`` does).
    """
    from highway_env.road.lane import AbstractLane
    from highway_env.vehicle.kinematics import Vehicle

    ranges = config["observation"].get("features_range")
    if ranges:
        return {k: [float(v[0]), float(v[1])] for k, v in ranges.items()}
    lanes = config.get("lanes_count", 2) if scenario == "highway" else 2
    width = AbstractLane.DEFAULT_WIDTH * lanes
    return {
        "x": [-5.0 * Vehicle.MAX_SPEED, 5.0 * Vehicle.MAX_SPEED],
        "y": [-width, width],
        "vx": [-2.0 * Vehicle.MAX_SPEED, 2.0 * Vehicle.MAX_SPEED],
        "vy": [-2.0 * Vehicle.MAX_SPEED, 2.0 * Vehicle.MAX_SPEED],
    }


def scenario_metadata(scenario: str, **knobs: Any) -> dict[str, Any]:
    """Static facts about a configured scenario that renderers need (JSON-serialisable)."""
    env_id, config = scenario_config(scenario, **knobs)
    return {
        "scenario": scenario,
        "env_id": env_id,
        "features": list(FEATURES),
        "features_range": observation_ranges(scenario, config),
        "absolute": bool(config["observation"].get("absolute", False)),
        "target_speeds": [float(v) for v in config["action"].get("target_speeds", [20.0, 25.0, 30.0])],
        "policy_frequency": int(config["policy_frequency"]),
        "lanes_count": int(config.get("lanes_count", 2 if scenario == "merge" else 1)),
        "reward_speed_range": [float(v) for v in config.get("reward_speed_range", [20, 30])],
    }


def highway_core(env: Any):
    """The bare highway-env ``AbstractEnv`` inside a TorchRL env, a gym wrapper or itself."""
    seen = 0
    while seen < 16:
        seen += 1
        if hasattr(env, "road") and hasattr(env, "vehicle") and hasattr(env, "config"):
            return env
        if hasattr(env, "base_env"):  # TransformedEnv
            env = env.base_env
        elif hasattr(env, "_env"):  # GymWrapper
            env = env._env
        elif hasattr(env, "unwrapped") and env.unwrapped is not env:
            env = env.unwrapped
        else:
            break
    raise TypeError(f"cannot find a highway-env env inside {type(env).__name__}")
