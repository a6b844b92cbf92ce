import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from recipe_calls import exit_2_stderr

ROOT = Path(__file__).resolve().parents[2]


def tiny(tmp_path, *extra):
    return [sys.executable, str(ROOT / "recipes" / "gapl_ppo.py"), "scenario=merge", f"out={tmp_path / 'run'}",
            "warmup.samples=40", "warmup.workers=1", f"warmup.out={tmp_path / 'wu'}", f"grounder.out={tmp_path / 'g'}",
            "grounder.max_epochs=2", "ppo.num_envs=2", "ppo.frames_per_batch=32", "ppo.minibatch=16", "ppo.epochs=1",
            "eval.episodes=1", f"llm.cache_path={tmp_path / 'c.sqlite'}", "progress=false", "env.vehicles_count=5",
            "ppo.d_model=16", *extra]


def test_tiny_run_writes_summary_then_resumes(tmp_path):
    res = subprocess.run(tiny(tmp_path, "ppo.total_frames=64", "checkpoint_every=1"), cwd=ROOT, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    out = tmp_path / "run"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 64 and summary["preset"] == "gapl"
    assert "rule-based" in summary["llm_backend"]
    assert 0.0 <= summary["collision_rate"] <= 1.0
    assert summary["llm_calls_per_step_train"] > 0
    state = torch.load(out / "checkpoint.pt", weights_only=False)
    assert state["frames"] == 64 and state["batch"] == 2
    assert float(state["reward_norm"]["count"]) == 64  # Nor(r_env) learnt from every collected step
    history = json.loads((out / "history.json").read_text())
    assert [h["frames"] for h in history] == [32, 64]
    for h in history:  # the sampling policy's entropy (5 actions: at most ln 5) and its actions' shares
        assert 0.0 < h["policy_entropy"] <= math.log(5) + 1e-6
        assert len(h["action_share"]) == 5 and sum(h["action_share"]) == pytest.approx(1.0, abs=1e-3)
        assert all(32 * share == pytest.approx(round(32 * share), abs=1e-2) for share in h["action_share"])
    # resume with a larger budget: continues from frame 64, does not start over
    res = subprocess.run(tiny(tmp_path, "ppo.total_frames=96", "checkpoint_every=1", "resume=true"), cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    history = json.loads((out / "history.json").read_text())
    assert [h["frames"] for h in history] == [32, 64, 96]
    assert json.loads((out / "summary.json").read_text())["frames"] == 96


def test_plain_ppo_preset_runs(tmp_path):
    from gapl.evaluation.evaluate import episode_seeds

    res = subprocess.run(tiny(tmp_path, "preset=wo_distiller", "ppo.total_frames=32", "eval.episodes=2"), cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["llm_backend"] is None and summary["llm_calls_per_step_train"] == 0.0
    # IDM/MOBIL on the same episodes: recipes/evaluate.py seeds=[10000]'s env seeds, the same start states
    seeds = [episode_seeds(10_000, i)[0] for i in range(2)]
    assert [e["env_seed"] for e in summary["episodes"]] == seeds
    base = summary["baseline"]
    assert base["planner"] == "idm_mobil" and base["episodes"] == 2 and base["env_seeds"] == seeds
    for mine, theirs in zip(summary["episodes"], summary["baseline_episodes"], strict=True):
        assert mine["start_position"] == pytest.approx(theirs["trajectory"][0], abs=1e-4)
    assert 0.0 <= base["success_rate"] <= 1.0 and base["driving"]["episodes"] == 2
    assert "policy (wo_distiller)" in res.stdout and "idm_mobil" in res.stdout  # printed side by side
    # the checkpoint holds the actor's weights (recipes/evaluate.py loads them)
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert len(state["actor"]) > 0 and state["frames"] == 32
    # resuming with nothing left to train, with eval.episodes=0: a summary without an evaluation stage
    res = subprocess.run(tiny(tmp_path, "preset=wo_distiller", "ppo.total_frames=32", "resume=true", "eval.episodes=0"),
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["eval_episodes"] == 0 and summary["collision_rate"] is None and summary["frames"] == 32


BAD_CONFIG = [("preset=fancy", "preset='fancy'"), ("decision.w_llm=1.5", "w_llm=1.5"),
              ("llm.temperature=9", "temperature=9")]


def test_bad_config_fails_before_work_on_the_command_line(tmp_path):
    override, match = BAD_CONFIG[0]
    res = subprocess.run(tiny(tmp_path, override), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode != 0 and match in res.stderr
    assert not (tmp_path / "wu").exists()


@pytest.mark.parametrize("override,match", BAD_CONFIG[1:])
def test_bad_config_fails_before_work(tmp_path, capsys, override, match):
    """The recipe's config and run_command over gapl.decision.train.run, in this process (recipe_calls)."""
    from gapl.decision import train

    assert match in exit_2_stderr(capsys, "gapl_ppo", train.run, *tiny(tmp_path, override)[2:])
    assert not (tmp_path / "wu").exists()


def test_one_optimizer_step_updates_policy_and_distiller(tmp_path):
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from gapl.decision.pipeline import make_gapl_env
    from gapl.decision.policy import make_actor_critic
    from gapl.decision.utility import Distiller, distiller_loss
    from gapl.envs import FEATURES
    from gapl.grounder.model import GrounderConfig, build_grounder
    from gapl.grounder.train import save_grounder
    from gapl.llm.evaluator import LLMConfig
    from gapl.transforms import GRO_EFFECTS_KEY, LLM_CANDIDATES_KEY, LLM_EFFECTS_KEY

    torch.manual_seed(0)
    g = build_grounder(GrounderConfig(n_vehicles=5, d_model=16, n_heads=2))
    save_grounder(tmp_path / "g.pt", g, {"scenario": "merge", "features": list(FEATURES)})
    distiller = Distiller(torch.zeros(4), torch.ones(4))
    env = make_gapl_env("merge", num_envs=1, grounder_checkpoint=str(tmp_path / "g.pt"), distiller=distiller,
                        llm_config=LLMConfig(cache_path=str(tmp_path / "c.sqlite")), vehicles_count=5)
    actor, critic = make_actor_critic(env.action_spec, 4, 5, len(FEATURES), d_model=16)
    with torch.no_grad():
        batch = env.rollout(8, actor, break_when_any_done=False)
        env.close()
        GAE(gamma=0.95, lmbda=0.95, value_network=critic)(batch)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.1)
    opt = torch.optim.Adam([{"params": loss.parameters(), "lr": 3e-4}, {"params": distiller.parameters(), "lr": 3e-3}])
    before = {"actor": [p.clone() for p in actor.parameters()], "critic": [p.clone() for p in critic.parameters()],
              "distiller": [p.clone() for p in distiller.parameters()]}
    t = loss(batch)
    total = t["loss_objective"] + t["loss_critic"] + t["loss_entropy"] + distiller_loss(
        distiller, batch[LLM_EFFECTS_KEY], batch[GRO_EFFECTS_KEY], batch[LLM_CANDIDATES_KEY])
    opt.zero_grad()
    total.backward()
    opt.step()
    for name, module in (("actor", actor), ("critic", critic), ("distiller", distiller)):
        changed = any(not torch.equal(a, b) for a, b in zip(before[name], module.parameters()))
        assert changed, f"{name} parameters did not change"
