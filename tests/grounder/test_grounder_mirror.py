"""The grounder's left-right mirror (``model.mirror``, highway): the mirrored observation is highway-env's
observation of the mirrored scene, the model is symmetric by construction, and bad input is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from gapl.actions import N_ACTIONS
from gapl.config import ConfigError
from gapl.grounder.model import MIRROR_ACTIONS, GrounderConfig, build_grounder, grounder_loss, mirror_observation


@pytest.mark.parametrize("lanes", [2, 3, 4])
def test_mirror_observation_is_the_observation_of_the_mirrored_scene(lanes):
    """Mirror every vehicle of a real highway scene about the road's centre line (y -> 4 (L - 1) - y, heading ->
    -heading, lane k -> L - 1 - k) and observe it again: the result is ``mirror_observation`` of the first one."""
    from gapl.envs import make_gym_env

    env = make_gym_env("highway", lanes_count=lanes, vehicles_count=8)
    env.reset(seed=lanes)
    for a in (0, 3, 2, 3, 1):  # lane changes: some vehicles have lateral speed
        env.step(a)
    core = env.unwrapped
    before = core.observation_type.observe()
    width = 4.0
    for v in core.road.vehicles:
        v.position = np.array([v.position[0], width * (lanes - 1) - v.position[1]])
        v.heading = -v.heading
        f, t, k = v.lane_index
        v.lane_index = (f, t, lanes - 1 - k)
        v.lane = core.road.network.get_lane(v.lane_index)
    after = core.observation_type.observe()
    expect = mirror_observation(torch.as_tensor(before), lanes).numpy()
    np.testing.assert_allclose(after, expect, atol=1e-5)
    assert np.abs(before[:, 2]).max() > 0  # the scene has lateral offsets to mirror
    np.testing.assert_array_equal(mirror_observation(torch.as_tensor(expect), lanes).numpy(), before)  # involution


def test_a_mirror_model_is_symmetric_in_crash_energy_and_comfort_only():
    torch.manual_seed(0)
    cfg = GrounderConfig(n_vehicles=4, d_model=16, n_heads=2, mirror=True, lanes=3)
    model = build_grounder(cfg)
    model.set_normalization(torch.tensor([1.0, 0.3, 2.0, 0.5]), torch.tensor([2.0, 0.4, 3.0, 1.5]))
    obs = torch.rand(6, 4, 5)
    obs[..., 0] = 1.0
    with torch.no_grad():
        a = model(obs)
        b = model(mirror_observation(obs, 3))[:, list(MIRROR_ACTIONS)]
    torch.testing.assert_close(a[..., 1:], b[..., 1:], rtol=1e-5, atol=1e-5)
    assert not torch.allclose(a[..., 0], b[..., 0])  # the reward (highway pays the right lane) is the state's own
    assert ((a[..., 1] > 0) & (a[..., 1] < 1)).all()
    # the crash logit is the mean of the two views' logits; the reward is the plain view's
    plain = build_grounder(GrounderConfig(n_vehicles=4, d_model=16, n_heads=2))
    plain.load_state_dict(model.state_dict())
    plain.eval()
    with torch.no_grad():
        p, q = plain(obs), plain(mirror_observation(obs, 3))[:, list(MIRROR_ACTIONS)]
    torch.testing.assert_close(torch.logit(a[..., 1]), (torch.logit(p[..., 1]) + torch.logit(q[..., 1])) / 2,
                               rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(a[..., 0], p[..., 0])
    torch.testing.assert_close(a[..., 2:], (p[..., 2:] + q[..., 2:]) / 2, rtol=1e-5, atol=1e-5)
    assert model(torch.rand(2, 3, 4, 5)).shape == (2, 3, N_ACTIONS, 4)
    loss, per_dim = grounder_loss(model, obs, a.detach())
    assert torch.isfinite(loss) and per_dim.shape == (4,)


def test_mirror_needs_lanes():
    with pytest.raises(ValueError, match="mirror=True needs the road's lanes"):
        GrounderConfig(mirror=True)
    with pytest.raises(ConfigError, match="mirror="):
        GrounderConfig(mirror="yes", lanes=3)


def test_mirror_is_refused_where_the_road_is_not_symmetric(tmp_path):
    from gapl.grounder.train import dataset_lanes, validate

    with pytest.raises(ConfigError, match=r"model.mirror=true applies to scenarios \['highway'\].*'merge'"):
        validate({"scenario": "merge", "model": {"mirror": True}, "out": str(tmp_path)})
    validate({"scenario": "highway", "model": {"mirror": True}, "out": str(tmp_path)})
    meta = {"config": {"env": {"grid": {"lanes_count": [2, 4]}}}, "env_config": {"lanes_count": 3}}
    with pytest.raises(ConfigError, match="model.mirror=true needs a dataset of one lanes_count"):
        dataset_lanes(meta, "model.mirror")
    assert dataset_lanes({"config": {"env": {}}, "env_config": {"lanes_count": 4}}, "model.mirror") == 4


def test_train_grounder_with_mirror_round_trips(train_tiny_highway):
    """A tiny warm-up, then ``recipes/train_grounder.py model.mirror=true``'s run: the checkpoint carries mirror
    and the dataset's lanes, and reloads to the same predictions."""
    from gapl.grounder.train import load_grounder, predict

    model, meta, out = train_tiny_highway({"mirror": True})
    assert model.cfg.mirror and model.cfg.lanes == 2
    obs = torch.rand(3, 10, 5)
    obs[..., 0] = 1.0
    again, _ = load_grounder(out / "grounder.pt")
    torch.testing.assert_close(predict(model, obs), predict(again, obs))
    assert json.loads((out / "metrics.json").read_text())["scenario"] == "highway"
