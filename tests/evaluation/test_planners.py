"""Every planner runs an episode in every scenario; known behaviour of the individual planners."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from gapl.actions import ACTION_INDEX, N_ACTIONS
from gapl.config import ConfigError
from gapl.envs import FEATURES, SCENARIOS, make_gym_env
from gapl.evaluation.metrics import EpisodeTracker, route_reference
from gapl.evaluation.planners import PLANNERS, PlannerOptions, make_planner
from gapl.llm.evaluator import LLMConfig

N = 5
OPTIONS = PlannerOptions(horizon=2, num_rollouts=1, top_k=3)


def save_policy_checkpoint(path, scenario, preset="wo_distiller", mask_actions=False):
    """A randomly initialised actor saved the way recipes/gapl_ppo.py saves its checkpoint."""
    from torchrl.data import Categorical
    from torchrl.objectives import ClipPPOLoss

    from gapl.decision.policy import make_actor_critic

    torch.manual_seed(0)
    actor, critic = make_actor_critic(Categorical(N_ACTIONS), 4, N, len(FEATURES), d_model=16)
    loss = ClipPPOLoss(actor, critic)
    cfg = {"scenario": scenario, "preset": preset, "seed": 0, "env": {"vehicles_count": N, "knobs": {}},
           "ppo": {"seq_len": 4, "d_model": 16}, "decision": {"mask_actions": mask_actions, "top_n": 3},
           "warmup": {"horizon": 2}}
    torch.save({"loss": loss.state_dict(), "config": cfg, "frames": 0, "batch": 0}, path)
    return actor


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    from gapl.grounder.model import GrounderConfig, build_grounder
    from gapl.grounder.train import save_grounder

    root = tmp_path_factory.mktemp("planners")
    out = {}
    for s in SCENARIOS:
        torch.manual_seed(0)
        g = build_grounder(GrounderConfig(n_vehicles=N, d_model=16, n_heads=2))
        save_grounder(root / f"g-{s}.pt", g, {"scenario": s, "features": list(FEATURES)})
        save_policy_checkpoint(root / f"ppo-{s}.pt", s)
        save_policy_checkpoint(root / f"gapl-{s}.pt", s, preset="gapl")
        out[s] = {"grounder": str(root / f"g-{s}.pt"), "ppo": str(root / f"ppo-{s}.pt"),
                  "gapl": str(root / f"gapl-{s}.pt"), "env": make_gym_env(s, vehicles_count=N)}
    yield out
    for a in out.values():
        a["env"].close()


def build(name, scenario, assets, **kw):
    a = assets[scenario]
    return make_planner(name, scenario=scenario, vehicles_count=N, options=kw.pop("options", OPTIONS),
                        llm_config=LLMConfig(cache_path=None, n_samples=1), grounder=a["grounder"],
                        checkpoint=a.get(name, a["ppo"]), **kw)


def run(planner, env, scenario, seed=1, steps=3):
    obs, info = env.reset(seed=seed)
    planner.reset(env, seed)
    tracker = EpisodeTracker(route_reference(env, scenario), info)
    for _ in range(steps):
        a = planner.act(env, obs, info)
        assert isinstance(a, int) and 0 <= a < N_ACTIONS
        obs, r, term, trunc, info = env.step(a)
        tracker.step(a, r, info)
        if term or trunc:
            break
    calls, prompts = planner.llm_counts()
    rec = tracker.finish(planner=planner.name, scenario=scenario, seed=0, episode=0, env_seed=seed, truncated=False,
                         llm_calls=calls, llm_prompts=prompts)
    planner.on_episode_end(rec)
    return rec


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("name", PLANNERS)
def test_every_planner_runs_an_episode_in_every_scenario(assets, name, scenario):
    planner = build(name, scenario, assets)
    try:
        rec = run(planner, assets[scenario]["env"], scenario)
    finally:
        planner.close()
    assert rec.steps >= 1 and np.isfinite([rec.ade, rec.fde, rec.energy, rec.comfort, rec.env_return]).all()
    info = planner.describe()
    assert info["planner"] == name
    uses_llm = name in ("saycan", "reflexion", "rollout", "world_model")
    assert (info["llm_backend"] is not None) == uses_llm
    if uses_llm:
        assert "rule-based" in info["llm_backend"] and rec.llm_prompts_per_step == pytest.approx(1.0)


def test_idm_mobil_accelerates_on_an_empty_road_and_brakes_behind_a_slow_leader():
    from highway_env.vehicle.kinematics import Vehicle

    env = make_gym_env("highway", vehicles_count=N, overrides={"vehicles_count": 0})
    try:
        env.reset(seed=0)
        planner = make_planner("idm_mobil", scenario="highway")
        core = env.unwrapped
        assert len(core.road.vehicles) == 1
        assert planner.act(env, None, None) == ACTION_INDEX["FASTER"]  # 25 m/s, desired 30, nobody ahead
        ego = core.vehicle
        leader = Vehicle(core.road, ego.position + np.array([12.0, 0.0]), heading=0.0, speed=5.0)
        core.road.vehicles.append(leader)
        assert planner.act(env, None, None) == ACTION_INDEX["SLOWER"]
        assert core.road.vehicles[0] is ego  # the IDM copy took the ego's place only during the query
    finally:
        env.close()


def test_policy_planner_is_the_deterministic_torchrl_actor(assets, tmp_path):
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    actor = save_policy_checkpoint(tmp_path / "p.pt", "merge")
    planner = make_planner("ppo", scenario="merge", vehicles_count=N, checkpoint=str(tmp_path / "p.pt"))
    env = assets["merge"]["env"]
    obs, info = env.reset(seed=2)
    planner.reset(env, 0)
    frames = [obs] * 4
    for _ in range(4):
        a = planner.act(env, obs, info)
        stack = torch.as_tensor(np.stack(frames), dtype=torch.float32).unsqueeze(0)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            expected = actor(TensorDict({"observation_stack": stack}, batch_size=[1]))["action"].item()
        assert a == expected
        obs, _, term, _, info = env.step(a)
        frames = [*frames[1:], obs]
        if term:
            break
    assert planner.describe()["preset"] == "wo_distiller"


def test_gapl_planner_rejects_a_plain_ppo_checkpoint_and_other_scenarios(assets):
    with pytest.raises(ConfigError, match="preset='gapl'"):
        make_planner("gapl", scenario="merge", vehicles_count=N, checkpoint=assets["merge"]["ppo"])
    with pytest.raises(ConfigError, match="scenario='merge'"):
        make_planner("ppo", scenario="highway", vehicles_count=N, checkpoint=assets["merge"]["ppo"])
    with pytest.raises(ConfigError, match="vehicles_count"):
        make_planner("ppo", scenario="merge", vehicles_count=10, checkpoint=assets["merge"]["ppo"])
    with pytest.raises(ConfigError, match="needs grounder"):
        make_planner("saycan", scenario="merge")
    with pytest.raises(ConfigError, match="planner='fancy'"):
        make_planner("fancy", scenario="merge")


def test_saycan_multiplies_usefulness_by_affordance(assets):
    planner = build("saycan", "highway", assets)
    env = assets["highway"]["env"]
    obs, info = env.reset(seed=4)
    eff, _ = planner.llm.effects(obs, info)
    p = np.exp(eff[:, 0] - eff[:, 0].max())
    p /= p.sum()
    expected = p * (1 - planner.grounder.effects(obs)[:, 1])
    np.testing.assert_allclose(planner.scores(obs, info), expected, rtol=1e-6)
    assert planner.act(env, obs, info) == int(np.argmax(expected))
    planner.close()


def test_world_model_picks_the_best_psi_among_the_llm_candidates(assets):
    planner = build("world_model", "merge", assets)
    env = assets["merge"]["env"]
    obs, info = env.reset(seed=4)
    cand = planner.llm.candidates(obs, info, 3)
    assert len(cand) == 3
    u = planner.grounder.psi(planner.grounder.effects(obs))
    assert planner.act(env, obs, info) == int(cand[np.argmax(u[cand])])
    planner.close()


def test_reflexion_keeps_reflections_of_failed_episodes_in_its_prompt(assets):
    planner = build("reflexion", "highway", assets, options=PlannerOptions(horizon=2, max_reflections=2))
    env = assets["highway"]["env"]
    obs, info = env.reset(seed=4)
    planner.reset(env, 0)
    before = planner.prompt(obs, info)
    planner.act(env, obs, info)
    planner.on_episode_end(SimpleNamespace(crashed=False, episode=0))
    assert planner.reflections == [] and planner.prompt(obs, info) == before
    for ep in (1, 2, 3):
        planner.on_episode_end(SimpleNamespace(crashed=True, episode=ep))
    assert len(planner.reflections) == 2 and planner.reflections[0].startswith("Episode 2")
    after = planner.prompt(obs, info)
    assert after != before and planner.reflections[-1] in after
    # the chosen action is the LLM's top-ranked one
    eff, _ = planner.llm.evaluator.evaluate_prompt(after)
    assert planner.act(env, obs, info) == int(np.argmax(eff[:, 0]))
    planner.close()


def test_rollout_planner_is_reproducible_for_a_seed(assets):
    env = assets["roundabout"]["env"]
    options = PlannerOptions(horizon=2, num_rollouts=2, top_k=N_ACTIONS)  # all actions: no LLM call
    actions = []
    for _ in range(2):
        planner = build("rollout", "roundabout", assets, options=options)
        assert planner.llm is None
        actions.append(run(planner, env, "roundabout", seed=7, steps=3).actions)
    assert actions[0] == actions[1]


def test_rollout_planner_passes_its_continuation_to_the_rollouts(assets):
    from gapl.config import ConfigError

    options = PlannerOptions(horizon=3, num_rollouts=1, top_k=N_ACTIONS, continuation="idm_mobil")
    planner = build("rollout", "roundabout", assets, options=options)
    assert planner.rollout.continuation == "idm_mobil" and planner.describe()["continuation"] == "idm_mobil"
    assert build("rollout", "roundabout", assets, options=OPTIONS).rollout.continuation == "repeat"
    with pytest.raises(ConfigError, match=r"planner_options\.continuation.*repeat.*idm_mobil"):
        PlannerOptions(continuation="idm")
