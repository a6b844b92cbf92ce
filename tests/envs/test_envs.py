import functools

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from gapl.actions import ACTION_NAMES
from gapl.config import ConfigError
from gapl.envs import FEATURES, INFO_KEYS, REWARD_COMPONENTS, SCENARIOS, highway_core, make_env

ALL = list(SCENARIOS)


@pytest.mark.parametrize("scenario", ALL)
def test_specs_actions_and_info(scenario):
    env = make_env(scenario, seed=0, vehicles_count=6)
    check_env_specs(env)
    core = highway_core(env)
    assert env.action_spec.n == 5
    assert tuple(core.action_type.actions[i] for i in range(5)) == ACTION_NAMES
    td = env.rollout(3, break_when_any_done=False)
    assert td["observation"].shape == (3, 6, len(FEATURES))
    assert td["observation"][:, 0, 0].eq(1).all()  # ego present, first row
    for key in INFO_KEYS:
        assert ("next", key) in td.keys(True)
    assert td["next", "crashed"].dtype == torch.bool
    assert td["next", "reward_components"].shape == (3, len(REWARD_COMPONENTS))
    assert td["next", "speed"].abs().sum() > 0
    env.close()


def test_intersection_keeps_its_target_speeds_and_gets_five_actions():
    core = highway_core(make_env("intersection", seed=0))
    assert list(core.config["action"]["target_speeds"]) == [0, 4.5, 9]
    assert core.config["action"]["lateral"] is True
    assert core.action_space.n == 5


def test_knobs_take_effect():
    core = highway_core(make_env("highway", seed=0, lanes_count=2, vehicles_density=2.0, duration=7,
                                 simulation_frequency=10))
    assert len(core.road.network.graph["0"]["1"]) == 2
    assert core.config["vehicles_density"] == 2.0
    assert core.config["duration"] == 7 and core.config["simulation_frequency"] == 10
    core4 = highway_core(make_env("highway", seed=0, lanes_count=4))
    assert len(core4.road.network.graph["0"]["1"]) == 4
    assert core.config["observation"]["features"] == list(FEATURES)


@pytest.mark.parametrize("fast_sim", [True, False])
def test_see_behind_adds_the_vehicles_behind_the_ego(fast_sim):
    """highway-env's default observation drops every vehicle more than two car lengths behind the ego
    (in its lane coordinate); ``see_behind=True`` keeps them, and the stock and fast envs agree."""
    from gapl.envs import make_gym_env

    obs = {}
    for see_behind in (False, True):
        env = make_gym_env("highway", fast_sim=fast_sim, see_behind=see_behind)
        o, _ = env.reset(seed=3)
        for _ in range(8):  # FASTER: the ego overtakes, traffic falls behind
            o, *_ = env.step(3)
        core = env.unwrapped
        assert core.config["observation"]["see_behind"] is see_behind
        behind = [v for v in core.road.vehicles if v is not core.vehicle and core.vehicle.lane_distance_to(v) < -10.0
                  and ((v.position - core.vehicle.position) ** 2).sum() ** 0.5 < core.PERCEPTION_DISTANCE]
        assert behind  # the scene has such vehicles either way
        obs[see_behind] = o
    from highway_env.vehicle.kinematics import Vehicle

    x_limit = -2 * Vehicle.LENGTH / (5 * Vehicle.MAX_SPEED)  # -2 lengths in highway-env's normalised relative x
    present = obs[False][1:, 0] > 0.5
    assert (obs[False][1:, 1][present] >= x_limit - 1e-6).all()
    present = obs[True][1:, 0] > 0.5
    assert (obs[True][1:, 1][present] < x_limit).sum() >= 1
    assert not (obs[True] == obs[False]).all()


def test_intersection_does_not_change_other_scenarios_idm_parameters():
    from highway_env.vehicle.behavior import IDMVehicle

    before = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)
    env = make_env("intersection", seed=0)
    env.rollout(2)
    core = highway_core(env)
    assert (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN) == before
    others = [v for v in core.road.vehicles if v is not core.vehicle]
    assert others and all(type(v).DISTANCE_WANTED == 7 for v in others)  # intersection still gets its values


def test_highway_uses_fast_base_by_default():
    assert SCENARIOS["highway"] == "highway-fast-v0"
    assert highway_core(make_env("highway")).config["simulation_frequency"] == 5


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(scenario="parking"), r"scenario='parking'.*allowed values: \['highway', 'merge', 'roundabout', 'intersection'\]"),
        (dict(scenario="highway", lanes_count=7), r"lanes_count=7.*allowed values: \[2, 3, 4\]"),
        (dict(scenario="roundabout", lanes_count=3), r"lanes_count applies to scenarios \['highway'\]"),
        (dict(scenario="highway", vehicles_count=1), r"vehicles_count=1"),
        (dict(scenario="highway", highway_base="highway-v9"), r"highway_base.*highway-fast-v0"),
        (dict(scenario="merge", see_behind="yes"), r"see_behind='yes' must be a boolean; allowed values: \[True, False\]"),
    ],
)
def test_bad_config(kwargs, match):
    with pytest.raises((ConfigError, ValueError), match=match):
        make_env(**kwargs)


def test_parallel_env_and_multiprocess_collector():
    from torchrl.collectors import Collector
    from torchrl.envs import ParallelEnv

    create = functools.partial(make_env, "merge", vehicles_count=5)
    penv = ParallelEnv(2, create, use_buffers=False)
    try:
        td = penv.rollout(4, break_when_any_done=False)
        assert td.batch_size == (2, 4)
        assert td["next", "crashed"].shape == (2, 4)
    finally:
        penv.close()

    collector = Collector(
        [create, create], policy=None, backend="process", frames_per_batch=16, total_frames=32,
        auto_register_policy_transforms=False,
    )
    try:
        batches = [b for b in collector]
    finally:
        collector.shutdown()
    assert sum(b.numel() for b in batches) == 32
    assert ("next", "reward_components") in batches[0].keys(True)
