"""The grounder's closest-approach features (``model.approach``, ``gapl.grounder.approach``): known answers on
hand-made scenes, the mirror's action swap, the observation ranges of real envs, and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gapl.config import ConfigError
from gapl.grounder.approach import (
    ACCELERATION,
    CAR_SIZE,
    HORIZONS,
    ObservationFrame,
    approach_features,
    observation_frame,
)
from gapl.grounder.model import MIRROR_ACTIONS, GrounderConfig, build_grounder, mirror_observation

RELATIVE = ObservationFrame(absolute=False, x=200.0, y=12.0, vx=80.0, vy=80.0, speed_min=20.0, speed_max=30.0)
ABSOLUTE = ObservationFrame(absolute=True, x=100.0, y=100.0, vx=20.0, vy=20.0, speed_min=0.0, speed_max=9.0)
LL, IDLE, LR, FASTER, SLOWER = range(5)


def _obs(frame: ObservationFrame, rows: list[tuple[float, float, float, float]], n: int = 4) -> torch.Tensor:
    """One observation of ``n`` rows from physical (x, y, vx, vy) rows (the rest padding)."""
    obs = torch.zeros(1, n, 5)
    scale = torch.tensor([frame.x, frame.y, frame.vx, frame.vy])
    for i, row in enumerate(rows):
        obs[0, i, 0] = 1.0
        obs[0, i, 1:] = torch.tensor(row) / scale
    return obs


def test_a_vehicle_ahead_at_the_same_speed():
    """20 m ahead at the ego's speed (relative frame): IDLE keeps 4 car lengths at every time, braking only opens
    the gap (its minimum is the gap now), accelerating closes it."""
    obs = _obs(RELATIVE, [(0.0, 4.0, 25.0, 0.0), (20.0, 0.0, 0.0, 0.0)])
    per_action, per_vehicle = approach_features(obs, RELATIVE)
    gap = math.log1p(20.0 / CAR_SIZE[0])
    np.testing.assert_allclose(per_action[0, IDLE, :len(HORIZONS)], gap, rtol=1e-5)
    np.testing.assert_allclose(per_action[0, SLOWER, :len(HORIZONS)], gap, rtol=1e-5)
    assert per_action[0, FASTER, -2] < gap - 0.5  # 5 m/s faster for 10 s closes the 20 m gap
    # 1 s of acceleration at ACCELERATION: the gap shrinks by a t^2 / 2 (t = 1 s is on the grid)
    expected_1s = math.log1p((20.0 - ACCELERATION / 2) / CAR_SIZE[0])
    assert per_action[0, FASTER, 0].item() == pytest.approx(expected_1s, rel=1e-5)
    np.testing.assert_allclose(per_vehicle[0, 1], gap, rtol=1e-5)  # the vehicle's own minima under IDLE
    np.testing.assert_array_equal(per_vehicle[0, 0], 0.0)  # the ego's row
    np.testing.assert_array_equal(per_vehicle[0, 2:], 0.0)  # padding


def test_a_crossing_vehicle_meets_the_ego_only_if_it_keeps_its_speed():
    """World frame: the ego at the origin at 10 m/s along x, a vehicle 50 m ahead and 50 m to the side at 10 m/s
    towards the ego's path: under IDLE they meet at t = 5 s (distance 0, closest approach at 5 / 10 of the
    horizon), not within 4 s; under SLOWER (to 0 m/s) the ego stops 10 m on and they never come close."""
    obs = _obs(ABSOLUTE, [(0.0, 0.0, 10.0, 0.0), (50.0, -50.0, 0.0, 10.0)])
    per_action, _ = approach_features(obs, ABSOLUTE)
    assert per_action[0, IDLE, 3].item() == pytest.approx(0.0, abs=1e-5)  # within 10 s
    assert per_action[0, IDLE, 4].item() == pytest.approx(0.5)
    # within 4 s: at t = 4 the vehicle is 10 m ahead (2 car lengths) and 10 m to the side (5 car widths)
    assert per_action[0, IDLE, 2].item() == pytest.approx(math.log1p(math.hypot(2.0, 5.0)), rel=1e-5)
    # SLOWER: the ego brakes at ACCELERATION to 0 (2 s, 10 m) and the vehicle crosses 40 m ahead
    assert per_action[0, SLOWER, 3].item() == pytest.approx(math.log1p(40.0 / CAR_SIZE[0]), rel=1e-5)


def test_a_lane_change_moves_the_ego_beside_a_vehicle_in_the_next_lane():
    """A vehicle level with the ego one lane to the left at the same speed: after the left lane change (2 s) the
    ego is where that vehicle is (distance 0); IDLE and the right lane change never come closer than the lane."""
    obs = _obs(RELATIVE, [(0.0, 4.0, 25.0, 0.0), (0.0, -4.0, 0.0, 0.0)])
    per_action, _ = approach_features(obs, RELATIVE)
    lane = math.log1p(4.0 / CAR_SIZE[1])
    assert per_action[0, LL, 1].item() == pytest.approx(0.0, abs=1e-5)
    assert per_action[0, IDLE, 3].item() == pytest.approx(lane, rel=1e-5)
    assert per_action[0, LR, 3].item() == pytest.approx(lane, rel=1e-5)


def test_padding_rows_are_ignored():
    scene = [(0.0, 4.0, 25.0, 0.0), (30.0, 0.0, -3.0, 0.0)]
    alone = approach_features(_obs(RELATIVE, scene, n=2), RELATIVE)
    padded = approach_features(_obs(RELATIVE, scene, n=5), RELATIVE)
    torch.testing.assert_close(alone[0], padded[0])
    torch.testing.assert_close(alone[1], padded[1][:, :2])


def test_the_mirror_swaps_the_lane_changes():
    """Features of a mirrored highway scene are those of the scene with LANE_LEFT and LANE_RIGHT swapped."""
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(64, 6, 5, generator=g) * 2 - 1
    obs[..., 0] = (torch.rand(64, 6, generator=g) > 0.3).float()
    obs[:, 0, 0] = 1.0
    obs[:, 0, 2] = torch.randint(0, 3, (64,), generator=g) / 3
    obs[:, 0, 3] = 0.25 + 0.1 * torch.rand(64, generator=g)  # the ego drives forward
    a, v = approach_features(obs, RELATIVE)
    am, vm = approach_features(mirror_observation(obs, 3), RELATIVE)
    torch.testing.assert_close(am[:, list(MIRROR_ACTIONS)], a, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(vm, v, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize(("scenario", "knobs", "expected"), [
    ("highway", {"lanes_count": 4}, (False, 200.0, 16.0, 80.0, 80.0, 20.0, 30.0)),
    ("intersection", {}, (True, 100.0, 100.0, 20.0, 20.0, 0.0, 9.0)),
])
def test_observation_frame_of_real_envs(scenario, knobs, expected):
    """The ranges highway-env normalises with, and the target speeds of the scenario's meta-actions."""
    from gapl.envs import scenario_config

    env_id, config = scenario_config(scenario, **knobs)
    frame = observation_frame(env_id, config)
    assert astuple_of(frame) == expected


def astuple_of(frame: ObservationFrame) -> tuple:
    return (frame.absolute, frame.x, frame.y, frame.vx, frame.vy, frame.speed_min, frame.speed_max)


def test_bad_frames_and_configs_are_refused():
    with pytest.raises(ValueError, match="7 numbers"):
        GrounderConfig(approach=True)
    with pytest.raises(ValueError, match="ObservationFrame.x=0.0 must be > 0"):
        GrounderConfig(approach=True, frame=(0, 0, 1, 1, 1, 0, 1))
    with pytest.raises(ValueError, match="speed_min"):
        ObservationFrame(True, 1, 1, 1, 1, speed_min=5, speed_max=1)
    with pytest.raises(ValueError, match="approach=True needs arch='transformer'"):
        GrounderConfig(arch="mlp", approach=True, frame=RELATIVE.as_tuple())
    with pytest.raises(ConfigError, match="approach="):
        GrounderConfig(approach="yes", frame=RELATIVE.as_tuple())


def test_the_model_reads_the_features():
    """The features reach the output: with the per-action and per-vehicle feature weights zeroed, the same
    observation gives other effects, and the output keeps its shape."""
    torch.manual_seed(0)
    model = build_grounder(GrounderConfig(n_vehicles=4, approach=True, frame=ABSOLUTE.as_tuple(), d_model=16)).eval()
    obs = _obs(ABSOLUTE, [(0.0, 0.0, 10.0, 0.0), (50.0, -50.0, 0.0, 10.0)])
    with torch.no_grad():
        before = model(obs)
        model.action_in.weight.zero_()
        without_action = model(obs)
        model.vehicle_in.weight[:, -4:].zero_()  # the last 4 inputs of a vehicle token are its features
        without_both = model(obs)
    assert before.shape == (1, 5, 4)
    assert not torch.allclose(before, without_action)
    assert not torch.allclose(without_action, without_both)


def test_train_grounder_with_approach_round_trips(train_tiny_highway):
    """A tiny warm-up, then ``recipes/train_grounder.py model.approach=true``'s run: the checkpoint carries the
    dataset's observation frame and reloads to the same predictions; an env grid is refused."""
    from gapl.grounder.train import dataset_frame, load_grounder, predict

    model, _, out = train_tiny_highway({"approach": True})
    assert model.cfg.approach and model.cfg.frame == (0.0, 200.0, 8.0, 80.0, 80.0, 20.0, 30.0)
    obs = torch.rand(3, 10, 5)
    obs[..., 0] = 1.0
    again, _ = load_grounder(out / "grounder.pt")
    torch.testing.assert_close(predict(model, obs), predict(again, obs))
    with pytest.raises(ConfigError, match="model.approach=true needs a dataset of one env configuration"):
        dataset_frame({"config": {"env": {"grid": {"lanes_count": [2, 4]}}}}, "model.approach")
