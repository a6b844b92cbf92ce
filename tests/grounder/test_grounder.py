import functools

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from gapl.config import ConfigError
from gapl.envs import FEATURES, make_env
from gapl.grounder.model import GrounderConfig, build_grounder
from gapl.grounder.train import (
    TrainConfig,
    auroc,
    effect_metrics,
    evaluate_loss,
    load_grounder,
    save_grounder,
    split_by_episode,
    train_grounder,
)
from gapl.transforms import GRO_EFFECTS_KEY, GrounderTransform

N = 5


def synthetic(n_states, seed):
    """Effects that are a known function of the state and the action."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n_states, N, len(FEATURES), generator=g) * 2 - 1
    obs[..., 0] = 1.0
    a = torch.arange(5).float()
    x, vx, vy = obs[:, 0, 1:2], obs[:, 0, 3:4], obs[:, 0, 4:5]
    reward = 3 * x + 0.5 * a - vx
    crash = ((vy + 0.2 * (a - 2)) > 0.3).float()
    energy = 2 * vx**2 + 0.3 * a
    comfort = (obs[:, 1, 1:2] - obs[:, 0, 1:2]).abs() + 0.1 * a
    return obs, torch.stack([reward, crash, energy, comfort], -1)


@pytest.mark.parametrize("arch", ["transformer", "mlp"])
def test_shapes_one_pass_all_actions(arch):
    model = build_grounder(GrounderConfig(arch=arch, n_vehicles=N, d_model=16, n_heads=2))
    out = model(torch.rand(3, 2, N, len(FEATURES)))
    assert out.shape == (3, 2, 5, 4)
    assert ((out[..., 1] >= 0) & (out[..., 1] <= 1)).all()
    with pytest.raises(ValueError, match=r"\[\.\.\., 5, 5\]"):
        model(torch.rand(2, N + 1, len(FEATURES)))


def test_padding_rows_do_not_change_prediction():
    model = build_grounder(GrounderConfig(n_vehicles=N, d_model=16, n_heads=2))
    obs = torch.rand(1, N, len(FEATURES))
    obs[:, :, 0] = 1
    obs[:, 3:, 0] = 0  # two absent vehicles
    other = obs.clone()
    other[:, 3:, 1:] = torch.rand(1, 2, 4)  # garbage in padding rows
    torch.testing.assert_close(model(obs), model(other))


def test_training_on_known_function_lowers_loss():
    obs, eff = synthetic(600, 0)
    vobs, veff = synthetic(200, 1)
    cfg = GrounderConfig(n_vehicles=N, d_model=32, n_heads=2, n_layers=1)
    torch.manual_seed(0)
    untrained = build_grounder(cfg)
    flat = eff.reshape(-1, 4)
    untrained.set_normalization(flat.mean(0), flat.std(0))
    before, _ = evaluate_loss(untrained, vobs, veff)
    model, hist = train_grounder(obs, eff, vobs, veff, cfg, TrainConfig(lr=2e-3, max_epochs=40, patience=40),
                                 progress=False)
    assert hist["best_val"] < 0.4 * before
    m = effect_metrics(model(vobs).detach().numpy(), veff.numpy())
    assert m["reward"]["r2"] > 0.8 and m["crash"]["auroc"] > 0.85


def test_split_by_episode_never_shares_an_episode():
    episode = torch.tensor([0, 0, 1, 1, 1, 2, 3, 3, 4, 4])
    tr, va = split_by_episode(episode, 0.4, seed=0)
    assert set(episode[tr].tolist()).isdisjoint(episode[va].tolist())
    assert len(tr) + len(va) == len(episode)
    assert len(set(episode[va].tolist())) == 2


def test_metrics_known_answers():
    assert auroc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == 0.75
    assert auroc(np.array([0.5, 0.5]), np.array([0, 1])) == 0.5
    target = np.zeros((2, 1, 4))
    target[1, 0] = [2.0, 1.0, 2.0, 2.0]
    pred = np.zeros((2, 1, 4))
    pred[:, 0, 0] = [0.0, 1.0]
    pred[:, 0, 1] = [0.2, 0.6]
    m = effect_metrics(pred, target)
    assert m["reward"]["mae"] == 0.5
    assert m["reward"]["r2"] == pytest.approx(1 - 1 / 2)  # SSE 1, SST 2
    assert m["crash"]["brier"] == pytest.approx((0.04 + 0.16) / 2)
    assert m["crash"]["auroc"] == 1.0


@pytest.fixture
def checkpoint(tmp_path):
    torch.manual_seed(0)
    model = build_grounder(GrounderConfig(n_vehicles=N, d_model=16, n_heads=2))
    model.set_normalization(torch.tensor([1.0, 0.0, 5.0, 2.0]), torch.tensor([2.0, 1.0, 3.0, 1.5]))
    path = tmp_path / "grounder.pt"
    save_grounder(path, model, {"scenario": "merge", "features": list(FEATURES)})
    return path, model


def test_checkpoint_round_trip_identical(checkpoint):
    path, model = checkpoint
    loaded, meta = load_grounder(path, scenario="merge", n_vehicles=N, features=FEATURES)
    obs = torch.rand(7, N, len(FEATURES))
    torch.testing.assert_close(loaded(obs), model(obs), rtol=0, atol=0)
    torch.testing.assert_close(loaded.target_std, model.target_std)
    assert meta["scenario"] == "merge"


def test_checkpoint_mismatch_errors(checkpoint, tmp_path):
    path, _ = checkpoint
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_grounder(tmp_path / "nope.pt")
    with pytest.raises(ConfigError, match=r"scenario='merge', not 'highway'"):
        load_grounder(path, scenario="highway")
    with pytest.raises(ConfigError, match=r"N=5, not 10"):
        load_grounder(path, n_vehicles=10)
    with pytest.raises(ConfigError, match="features"):
        load_grounder(path, features=["x", "y", "vx", "vy"])
    bogus = tmp_path / "bogus.pt"
    torch.save({"hello": 1}, bogus)
    with pytest.raises(ConfigError, match="not a gapl grounder checkpoint"):
        load_grounder(bogus)
    with pytest.raises(ConfigError, match="N=5, not 10"):
        GrounderTransform(path, n_vehicles=10)


def _grounded_env(path, scenario="merge"):
    return TransformedEnv(make_env(scenario, vehicles_count=N), GrounderTransform(path, scenario="merge"))


def test_transform_specs_reset_and_step(checkpoint):
    path, model = checkpoint
    env = _grounded_env(path)
    check_env_specs(env)
    td = env.reset()
    assert td[GRO_EFFECTS_KEY].shape == (5, 4)
    torch.testing.assert_close(td[GRO_EFFECTS_KEY], model(td["observation"]))
    roll = env.rollout(3)
    assert roll["next", *GRO_EFFECTS_KEY].shape == (roll.shape[0], 5, 4)
    assert not any(p.requires_grad for p in env.transform.parameters())


def test_transform_in_parallel_env_and_collector(checkpoint):
    from torchrl.collectors import Collector
    from torchrl.envs import ParallelEnv

    path, model = checkpoint
    penv = TransformedEnv(ParallelEnv(2, functools.partial(make_env, "merge", vehicles_count=N), use_buffers=False),
                          GrounderTransform(path))
    try:
        check_env_specs(penv)
        td = penv.rollout(3, break_when_any_done=False)
        assert td[GRO_EFFECTS_KEY].shape == (2, 3, 5, 4)
        torch.testing.assert_close(td[GRO_EFFECTS_KEY], model(td["observation"]))
    finally:
        penv.close()
    collector = Collector(functools.partial(_grounded_env, path), policy=None, frames_per_batch=8, total_frames=16,
                          auto_register_policy_transforms=False)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch["next", *GRO_EFFECTS_KEY].shape == (8, 5, 4)
