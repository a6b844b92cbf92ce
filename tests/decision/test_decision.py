import numpy as np
import pytest
import torch
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from gapl.config import ConfigError
from gapl.decision.utility import Distiller, RunningNorm, distiller_loss, executed_utility, psi
from gapl.envs import FEATURES, make_env
from gapl.grounder.model import GrounderConfig, build_grounder
from gapl.grounder.train import save_grounder
from gapl.llm.evaluator import LLMConfig
from gapl.transforms import (
    ADVICE_REWARD_KEY,
    ENV_REWARD_KEY,
    GRO_EFFECTS_KEY,
    LLM_EFFECTS_KEY,
    U_GRO_KEY,
    U_LLM_KEY,
    DistillerTransform,
    GrounderTransform,
    LLMEffectTransform,
    ShapedRewardTransform,
)

MEAN = torch.tensor([1.0, 0.0, 1.0, 0.0])
STD = torch.tensor([1.0, 1.0, 2.0, 1.0])


def test_psi_hand_computed():
    o = torch.tensor([2.0, 0.1, 3.0, 1.0])
    # Nor(R) = 1, Nor(E) = 1, Nor(C) = 1: 1 - 20 * 0.1 - 0.3 * 1 - 0.2 * 1 = -1.5
    assert psi(o, MEAN, STD).item() == pytest.approx(-1.5)
    # more discomfort lowers the utility, as a lower comfort does in the paper
    assert psi(torch.tensor([2.0, 0.1, 3.0, 2.0]), MEAN, STD) < psi(o, MEAN, STD)


def test_executed_utility_baselines_hand_computed():
    u = torch.tensor([[1.0, 2.0, 3.0, 4.0, 10.0], [-5.0, -5.0, -5.0, -5.0, -5.0]])
    a = torch.tensor([4, 1])
    torch.testing.assert_close(executed_utility(u, a, "none"), torch.tensor([10.0, -5.0]))
    # mean over the 5 actions is 4 and -5: relative utilities 6 and 0
    torch.testing.assert_close(executed_utility(u, a, "actions"), torch.tensor([6.0, 0.0]))
    # a state-only offset changes the literal utility but not the relative one
    torch.testing.assert_close(executed_utility(u - 7.0, a, "actions"), executed_utility(u, a, "actions"))
    # best: minus the largest (10 and -5): 0 for the best action, the regret negated for another
    torch.testing.assert_close(executed_utility(u, a, "best"), torch.tensor([0.0, 0.0]))
    torch.testing.assert_close(executed_utility(u, torch.tensor([1, 0]), "best"), torch.tensor([-8.0, 0.0]))
    assert bool((executed_utility(u - 7.0, torch.tensor([0, 3]), "best") <= 0).all())
    with pytest.raises(ValueError, match="baseline='mean'"):
        executed_utility(u, a, "mean")


def test_distiller_transform_rejects_unknown_baseline():
    with pytest.raises(ConfigError, match=r"baseline='zero'.*'actions', 'best', 'none'"):
        DistillerTransform(Distiller(MEAN, STD), baseline="zero")


def test_distiller_shape_and_loss_target_hand_computed():
    d = Distiller(MEAN, STD)
    assert sum(isinstance(m, torch.nn.Linear) for m in d.net) == 3 and d.net[0].out_features == 32
    torch.nn.init.zeros_(d.net[-1].weight)
    torch.nn.init.constant_(d.net[-1].bias, 0.5)
    gro = torch.tensor([[2.0, 0.1, 3.0, 1.0], [1.0, 0.0, 1.0, 0.0]]).expand(3, 5, 2, 4)[..., 0, :]  # [3, 5, 4]
    llm = torch.randn(3, 5, 4)
    # target psi = -1.5 for every entry: loss = (0.5 + 1.5)^2 = 4
    assert distiller_loss(d, llm, gro).item() == pytest.approx(4.0)
    mask = torch.zeros(3, 5, dtype=torch.bool)
    mask[:, 0] = True
    assert distiller_loss(d, llm, gro, mask).item() == pytest.approx(4.0)


def test_distiller_learns_a_fixed_grounder():
    torch.manual_seed(0)
    gro = torch.rand(256, 5, 4) * torch.tensor([5.0, 1.0, 10.0, 10.0])
    llm = gro * torch.tensor([0.5, 1.0, 2.0, 0.3]) + torch.tensor([1.0, 0.0, -1.0, 2.0]) + 0.05 * torch.randn(256, 5, 4)
    llm[..., 1] = llm[..., 1].clamp(0, 1)
    d = Distiller(gro.reshape(-1, 4).mean(0), gro.reshape(-1, 4).std(0))
    opt = torch.optim.Adam(d.parameters(), lr=3e-3)
    first = distiller_loss(d, llm, gro).item()
    for _ in range(300):
        loss = distiller_loss(d, llm, gro)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.2 * first


def test_running_norm_matches_numpy():
    x = np.random.default_rng(0).normal(3.0, 2.0, size=500)
    rn = RunningNorm()
    for chunk in np.array_split(x, 7):
        rn.update(torch.tensor(chunk))
    assert rn.mean.item() == pytest.approx(x.mean())
    assert rn.std.item() == pytest.approx(x.std(ddof=1))


@pytest.mark.parametrize("kwargs,match", [(dict(w_llm=1.2), r"w_llm=1.2.*\[0.0, 1.0\]"),
                                          (dict(w_llm=0.5, w_gro=0.5, w_env=0.5), "sum to 1")])
def test_shaped_reward_weights_validated(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        ShapedRewardTransform(**kwargs)


@pytest.fixture(params=["actions", "none"])
def stack(tmp_path, request):
    torch.manual_seed(0)
    model = build_grounder(GrounderConfig(n_vehicles=5, d_model=16, n_heads=2))
    model.set_normalization(torch.tensor([3.0, 0.0, 5.0, 5.0]), torch.tensor([2.0, 1.0, 10.0, 10.0]))
    ckpt = tmp_path / "g.pt"
    save_grounder(ckpt, model, {"scenario": "merge", "features": list(FEATURES)})
    distiller = Distiller(model.target_mean, model.target_std)
    env = TransformedEnv(make_env("merge", seed=0, vehicles_count=5), Compose(
        LLMEffectTransform("merge", LLMConfig(cache_path=str(tmp_path / "c.sqlite"))),
        GrounderTransform(ckpt, scenario="merge"),
        DistillerTransform(distiller, alpha=0.9, baseline=request.param),
        ShapedRewardTransform(w_llm=0.3, w_gro=0.6, w_env=0.1),
    ))
    return env, distiller, request.param


def test_full_stack_specs_and_shaped_reward_formula(stack):
    env, distiller, baseline = stack
    check_env_specs(env)
    dt = env.transform[2]
    dt.reward_norm.update(torch.tensor([0.2, 0.8, 0.5]))
    dt.update_norm = False  # freeze Nor(r_env) so the formula can be recomputed exactly
    td = env.rollout(6, break_when_any_done=False)
    a = td["action"]
    rows = torch.arange(len(a))
    r_env = td["next", *ENV_REWARD_KEY].squeeze(-1)
    psi_gro = psi(td[GRO_EFFECTS_KEY], distiller.mean, distiller.std)  # [T, 5]
    with torch.no_grad():
        d_llm = distiller(td[LLM_EFFECTS_KEY])
    if baseline == "actions":  # relative to the mean over the 5 actions, by hand
        psi_gro, d_llm = psi_gro - psi_gro.mean(-1, keepdim=True), d_llm - d_llm.mean(-1, keepdim=True)
    nr = (r_env - dt.reward_norm.mean.float()) / dt.reward_norm.std.float()
    u_gro = 0.9 * psi_gro[rows, a] + 0.1 * nr
    u_llm = 0.9 * d_llm[rows, a] + 0.1 * nr
    torch.testing.assert_close(td["next", *U_GRO_KEY].squeeze(-1), u_gro, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(td["next", *U_LLM_KEY].squeeze(-1), u_llm, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(td["next", "reward"].squeeze(-1), 0.1 * r_env + 0.3 * u_llm + 0.6 * u_gro,
                               rtol=1e-4, atol=1e-5)
    assert torch.isfinite(td["next", "reward"]).all()
    # the advice's share: the shaped reward without its env-reward terms
    advice = 0.9 * (0.3 * d_llm[rows, a] + 0.6 * psi_gro[rows, a])
    torch.testing.assert_close(td["next", *ADVICE_REWARD_KEY].squeeze(-1), advice, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(td["next", "reward"].squeeze(-1) - advice, 0.1 * r_env + 0.9 * 0.1 * nr,
                               rtol=1e-4, atol=1e-5)


def test_advice_credit_step_adds_the_advice_to_its_own_step_only():
    """decision.advice_credit=step: GAE runs on the reward without the advice, then each step's advantage gets its
    own step's advice; the collected reward is left as it was (known answer with a zero critic, gamma 0.5)."""
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule
    from torchrl.objectives.value import GAE

    from gapl.decision.train import advantages

    class Zero(torch.nn.Module):
        def forward(self, obs):
            return torch.zeros(*obs.shape[:-1], 1)

    critic = TensorDictModule(Zero(), in_keys=["observation"], out_keys=["state_value"])
    gae = GAE(gamma=0.5, lmbda=1.0, value_network=critic, average_gae=False, deactivate_vmap=True)
    reward = torch.tensor([1.0, 2.0, 4.0]).reshape(1, 3, 1)
    advice = torch.tensor([0.5, -1.0, 2.0]).reshape(1, 3, 1)

    def batch():
        false = torch.zeros(1, 3, 1, dtype=torch.bool)
        return TensorDict({"observation": torch.zeros(1, 3, 2), "next": {
            "observation": torch.zeros(1, 3, 2), "reward": reward.clone(), ("gapl", "advice_reward"): advice.clone(),
            "done": false, "terminated": false}}, [1, 3])

    ret, step = batch(), batch()
    advantages(ret, gae, "return")
    advantages(step, gae, "step")
    # return: discounted sums of the shaped reward (advice included)
    torch.testing.assert_close(ret["advantage"].flatten(), torch.tensor([1 + 0.5 * 2 + 0.25 * 4, 2 + 0.5 * 4, 4.0]))
    # step: the same sums of reward - advice = [0.5, 3, 2], plus each step's own advice
    expected = torch.tensor([0.5 + 0.5 * 3 + 0.25 * 2, 3 + 0.5 * 2, 2.0]) + advice.flatten()
    torch.testing.assert_close(step["advantage"].flatten(), expected)
    torch.testing.assert_close(step["value_target"].flatten(), torch.tensor([0.5 + 1.5 + 0.5, 4.0, 2.0]))
    torch.testing.assert_close(step["next", "reward"], reward)
    with pytest.raises(ValueError, match="credit='later'"):
        advantages(batch(), gae, "later")


def test_reward_norm_is_updated_in_a_transformed_env_unless_frozen(stack):
    """TorchRL's TransformedEnv puts its transforms in eval mode when built; Nor(r_env) must still
    learn its statistics from the collected steps (it did not before 2026-12-15), and stay fixed when frozen."""
    env, _, _ = stack
    dt = env.transform[2]
    dt.reward_norm.load_state_dict(RunningNorm().state_dict())
    dt.update_norm, dt.env_reward_norm = True, "running"
    assert not dt.training  # the pitfall: the module flag says eval, updates happen anyway
    td = env.rollout(5, break_when_any_done=False)
    r_env = td["next", *ENV_REWARD_KEY].reshape(-1).double()
    assert float(dt.reward_norm.count) == 5
    torch.testing.assert_close(dt.reward_norm.mean, r_env.mean())
    torch.testing.assert_close(dt.reward_norm.std, r_env.std().clamp_min(1e-3))
    dt.update_norm = False
    env.rollout(3, break_when_any_done=False)
    assert float(dt.reward_norm.count) == 5


def test_env_reward_norm_none_uses_the_raw_env_reward(stack):
    env, distiller, baseline = stack
    dt = env.transform[2]
    dt.reward_norm.update(torch.tensor([0.2, 0.8, 0.5]))
    dt.env_reward_norm = "none"
    try:
        td = env.rollout(4, break_when_any_done=False)
    finally:
        dt.env_reward_norm = "running"
    a, rows = td["action"], torch.arange(td.shape[0])
    psi_gro = psi(td[GRO_EFFECTS_KEY], distiller.mean, distiller.std)
    if baseline == "actions":
        psi_gro = psi_gro - psi_gro.mean(-1, keepdim=True)
    r_env = td["next", *ENV_REWARD_KEY].squeeze(-1)
    torch.testing.assert_close(td["next", *U_GRO_KEY].squeeze(-1), 0.9 * psi_gro[rows, a] + 0.1 * r_env,
                               rtol=1e-4, atol=1e-5)
    with pytest.raises(ConfigError, match="env_reward_norm='z'"):
        DistillerTransform(distiller, env_reward_norm="z")
