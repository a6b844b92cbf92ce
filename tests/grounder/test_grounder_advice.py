"""The grounder's advice options: the centred-utility loss, ego-relative features, common rollout
seeds and the mixed warm-up behaviour."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gapl.actions import N_ACTIONS
from gapl.config import ConfigError
from gapl.decision.utility import psi
from gapl.grounder.model import GrounderConfig, build_grounder, grounder_loss, psi_standardized
from gapl.grounder.train import TrainConfig, train_grounder


def test_psi_standardized_equals_psi_of_the_denormalised_effects():
    torch.manual_seed(0)
    model = build_grounder(GrounderConfig(n_vehicles=4, d_model=16, n_heads=2))
    model.set_normalization(torch.tensor([1.0, 0.3, 2.0, 0.5]), torch.tensor([2.0, 0.4, 3.0, 1.5]))
    obs = torch.rand(7, 4, 5)
    with torch.no_grad():
        z = model.raw(obs)
        effects = model(obs)
    a = psi_standardized(z, torch.sigmoid(z[..., 1]))
    b = psi(effects, model.target_mean, model.target_std)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_centred_utility_loss_ignores_a_per_state_offset_and_sees_a_wrong_ranking():
    """Adding the same reward to all 5 actions of a state leaves the advice term at 0; swapping two
    actions' crash outcomes does not."""
    torch.manual_seed(0)
    model = build_grounder(GrounderConfig(n_vehicles=3, d_model=16, n_heads=2))
    obs = torch.rand(4, 3, 5)
    with torch.no_grad():
        pred = model(obs)
    base, _ = grounder_loss(model, obs, pred, psi_weight=0.0)
    shifted = pred.clone()
    shifted[..., 0] += torch.arange(4.0)[:, None]  # a different offset per state, the same for its actions
    with torch.no_grad():
        l0, per0 = grounder_loss(model, obs, shifted, psi_weight=0.0)
        l1, per1 = grounder_loss(model, obs, shifted, psi_weight=100.0)
    torch.testing.assert_close(l0, l1)  # the offset costs the reward head, not the advice term
    assert float(per0[0]) > 0
    swapped = pred.clone()
    swapped[:, 0, 1], swapped[:, 4, 1] = 1.0, 0.0  # LANE_LEFT crashes, SLOWER does not
    with torch.no_grad():
        s0, _ = grounder_loss(model, obs, swapped, psi_weight=0.0)
        s1, _ = grounder_loss(model, obs, swapped, psi_weight=100.0)
    assert float(s1 - s0) > 0.01
    assert float(base.detach()) >= 0


def test_psi_weight_is_validated():
    with pytest.raises(ConfigError, match="psi_weight"):
        TrainConfig(psi_weight=-1.0)


def _synthetic(n_states: int, seed: int):
    """States whose psi-best action is known: the ego's lateral position y in {-1, 0, 1} decides it
    (y = -1: LANE_RIGHT pays, y = 1: LANE_LEFT pays, y = 0: IDLE pays), and a lane change towards
    the road edge crashes. The other rows are distractors."""
    g = torch.Generator().manual_seed(seed)
    n = 4
    obs = torch.zeros(n_states, n, 5)
    obs[..., 0] = 1.0
    obs[..., 1:] = torch.rand(n_states, n, 4, generator=g) * 0.2 - 0.1
    y = torch.randint(-1, 2, (n_states,), generator=g)
    obs[:, 0, 2] = y.float()
    best = torch.tensor([2, 1, 0])[y + 1]  # LANE_RIGHT, IDLE, LANE_LEFT
    eff = torch.zeros(n_states, N_ACTIONS, 4)
    eff[..., 0] = 1.0 + torch.rand(n_states, N_ACTIONS, generator=g) * 0.1
    eff[torch.arange(n_states), best, 0] += 1.0
    eff[y == -1, 0, 1] = 1.0  # LANE_LEFT off the left edge
    eff[y == 1, 2, 1] = 1.0  # LANE_RIGHT off the right edge
    eff[..., 2] = 0.5  # energy and comfort equal for every action
    return obs, eff, best


def test_a_grounder_learns_a_state_dependent_best_action():
    obs, eff, _ = _synthetic(300, 0)
    vobs, veff, _ = _synthetic(60, 1)
    tobs, teff, best = _synthetic(200, 2)
    cfg = GrounderConfig(n_vehicles=4, d_model=16, n_heads=2, n_layers=1, ego_relative=True)
    model, _ = train_grounder(obs, eff, vobs, veff, cfg,
                              TrainConfig(lr=3e-3, batch_size=32, max_epochs=25, patience=25, psi_weight=1.0),
                              progress=False)
    flat = eff.reshape(-1, 4)
    mean, std = flat.mean(0), flat.std(0).clamp_min(1e-6)
    mean[1], std[1] = 0.0, 1.0
    assert (psi(teff, mean, std).argmax(-1) == best).all()  # the known answer
    with torch.no_grad():
        chosen = psi(model(tobs), mean, std).argmax(-1)
    agreement = (chosen == best).float().mean().item()
    assert agreement >= 0.95, agreement


def test_ego_relative_changes_the_input_width_only():
    plain = build_grounder(GrounderConfig(n_vehicles=4, d_model=16, n_heads=2))
    rel = build_grounder(GrounderConfig(n_vehicles=4, d_model=16, n_heads=2, ego_relative=True))
    assert plain.vehicle_in.in_features == 4 and rel.vehicle_in.in_features == 8
    assert rel(torch.rand(2, 3, 4, 5)).shape == (2, 3, N_ACTIONS, 4)


def test_common_seeds_share_the_perturbation_across_actions(monkeypatch):
    import gapl.effects.rollouts as ro
    from gapl.envs import make_gym_env

    seen = []
    monkeypatch.setattr(ro, "rollout_once",
                        lambda core, a, cfg, seed, stats=None: seen.append((a, seed)) or np.zeros(4))
    env = make_gym_env("highway", vehicles_count=5)
    env.reset(seed=0)
    ro.simulate_effects(env, None, ro.RolloutConfig(num_rollouts=3, common_seeds=True), seed=7)
    shared = {}
    for a, s in seen:
        shared.setdefault(a, []).append(s)
    assert all(shared[a] == shared[0] for a in range(N_ACTIONS)) and len(set(shared[0])) == 3
    seen.clear()
    ro.simulate_effects(env, None, ro.RolloutConfig(num_rollouts=3), seed=7)
    assert len({s for _, s in seen}) == 15
    env.close()


def test_common_seeds_give_identical_rollouts_for_identical_actions():
    """With shared seeds, two requests of the same action from one state are the same rollout; the
    effect of each action is still a real perturbed rollout (not the unperturbed one)."""
    from gapl.effects.rollouts import RolloutConfig, simulate_effects
    from gapl.envs import make_gym_env

    env = make_gym_env("highway", vehicles_count=5)
    env.reset(seed=3)
    cfg = RolloutConfig(horizon=4, num_rollouts=2, common_seeds=True)
    mean, _ = simulate_effects(env, [1, 1], cfg, seed=11)
    np.testing.assert_array_equal(mean[0], mean[1])
    env.close()


def test_warmup_identity_keeps_the_paper_reading_and_names_the_options(tmp_path):
    from gapl.effects.warmup import WarmupConfig

    paper = WarmupConfig(out=str(tmp_path)).identity()
    assert "behaviour" not in paper and "common_seeds" not in paper
    mixed = WarmupConfig(out=str(tmp_path), behaviour="mixed", common_seeds=True).identity()
    assert mixed["behaviour"] == "mixed" and mixed["common_seeds"] is True
    with pytest.raises(ConfigError, match="behaviour"):
        WarmupConfig(out=str(tmp_path), behaviour="idm")


def test_mixed_behaviour_drives_odd_episodes_with_idm_mobil(tmp_path):
    from gapl.effects.warmup import WarmupConfig, chunk_path, run_episode

    kw = dict(scenario="highway", horizon=1, vehicles_count=5, max_episode_steps=6, workers=1)
    rnd = WarmupConfig(out=str(tmp_path / "r"), **kw)
    mix = WarmupConfig(out=str(tmp_path / "m"), behaviour="mixed", epsilon=0.0, **kw)
    for cfg in (rnd, mix):
        for e in (0, 1):
            run_episode(cfg, e)
    load = lambda cfg, e: np.load(chunk_path(cfg.out, e))["observation"]  # noqa: E731
    np.testing.assert_array_equal(load(rnd, 0), load(mix, 0))  # even episodes: the same random driver
    a, b = load(rnd, 1), load(mix, 1)
    assert a.shape != b.shape or not np.array_equal(a, b)  # odd episodes: IDM/MOBIL drives


def _highway_grounder(path, n_vehicles=5, seed=0):
    from gapl.envs import FEATURES
    from gapl.grounder.train import save_grounder

    torch.manual_seed(seed)
    save_grounder(path, build_grounder(GrounderConfig(n_vehicles=n_vehicles, d_model=16, n_heads=2, n_layers=1)),
                  {"scenario": "highway", "features": list(FEATURES)})
    return str(path)


def test_greedy_driver_options_fail_early_naming_the_field(tmp_path):
    from gapl.effects.warmup import WarmupConfig, generate_warmup

    g = _highway_grounder(tmp_path / "g.pt")
    with pytest.raises(ConfigError, match="behaviour=mixed"):
        WarmupConfig(out=str(tmp_path / "a"), driver="greedy", driver_grounder=g)
    with pytest.raises(ConfigError, match="driver_grounder=<a grounder.pt>"):
        WarmupConfig(out=str(tmp_path / "a"), behaviour="mixed", driver="greedy")
    with pytest.raises(ConfigError, match="driver_grounder='nope.pt': no such file"):
        WarmupConfig(out=str(tmp_path / "a"), behaviour="mixed", driver="greedy", driver_grounder="nope.pt")
    with pytest.raises(ConfigError, match="driver=greedy only"):
        WarmupConfig(out=str(tmp_path / "a"), behaviour="mixed", driver_grounder=g)
    with pytest.raises(ConfigError, match="driver"):
        WarmupConfig(out=str(tmp_path / "a"), behaviour="mixed", driver="ppo")
    # a grounder of another scenario stops before any episode runs (no lock, no chunk)
    cfg = WarmupConfig(scenario="merge", out=str(tmp_path / "m"), behaviour="mixed", driver="greedy",
                       driver_grounder=g, vehicles_count=5, samples=5, workers=1)
    with pytest.raises(ConfigError, match="driver_grounder: .*'highway', not 'merge'"):
        generate_warmup(cfg, progress=False)
    assert not (tmp_path / "m").exists()


def test_greedy_driver_drives_odd_episodes_and_names_its_grounder_by_content(tmp_path):
    from gapl.effects.warmup import WarmupConfig, chunk_path, run_episode

    g0, g1 = _highway_grounder(tmp_path / "g0.pt"), _highway_grounder(tmp_path / "g1.pt", seed=1)
    kw = dict(scenario="highway", horizon=1, vehicles_count=5, max_episode_steps=6, workers=1, behaviour="mixed",
              epsilon=0.0)
    idm = WarmupConfig(out=str(tmp_path / "i"), **kw)
    greedy = WarmupConfig(out=str(tmp_path / "g"), driver="greedy", driver_grounder=g0, **kw)
    again = WarmupConfig(out=str(tmp_path / "g2"), driver="greedy", driver_grounder=g0, **kw)
    for cfg in (idm, greedy, again):
        for e in (0, 1):
            run_episode(cfg, e)
    load = lambda cfg, e: np.load(chunk_path(cfg.out, e))["observation"]  # noqa: E731
    np.testing.assert_array_equal(load(idm, 0), load(greedy, 0))  # even episodes: the random driver
    a, b = load(idm, 1), load(greedy, 1)
    assert a.shape != b.shape or not np.array_equal(a, b)  # odd episodes: the grounder's argmax drives
    np.testing.assert_array_equal(load(greedy, 1), load(again, 1))  # deterministic for (seed, episode)
    ident = greedy.identity()
    assert ident["driver"] == "greedy" and ident["driver_grounder"].startswith("sha256:")
    assert "driver" not in idm.identity() and "driver_grounder" not in idm.identity()
    other = WarmupConfig(out=str(tmp_path / "o"), driver="greedy", driver_grounder=g1, **kw).identity()
    assert other["driver_grounder"] != ident["driver_grounder"]
