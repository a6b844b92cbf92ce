"""Evaluation under a configuration shift (gapl.envs.grid.check_env_match, recipes/evaluate.py env_shift=true):
a knob-only change is accepted with env_shift=true, refused by default; a change of the observation or action
space is refused either way, before any episode; every summary records the training and the evaluation env."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gapl.config import ConfigError
from gapl.envs.grid import check_env_match, env_spaces, space_mismatches

ROOT = Path(__file__).resolve().parents[2]
SHIFT = ["+env.knobs.lanes_count=4", "+env.knobs.vehicles_density=3"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny real plain-PPO highway run (N = 5, highway-fast's 3 lanes and density 1)."""
    tmp = tmp_path_factory.mktemp("shift")
    cmd = [sys.executable, str(ROOT / "recipes" / "gapl_ppo.py"), "scenario=highway", "preset=wo_distiller",
           f"out={tmp / 'run'}", "warmup.samples=40", "warmup.workers=1", f"warmup.out={tmp / 'wu'}",
           f"grounder.out={tmp / 'g'}", "grounder.max_epochs=2", "ppo.num_envs=2", "ppo.frames_per_batch=32",
           "ppo.minibatch=16", "ppo.epochs=1", "eval.episodes=0", f"llm.cache_path={tmp / 'c.sqlite'}",
           "progress=false", "env.vehicles_count=5", "ppo.d_model=16", "ppo.total_frames=32"]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return tmp / "run" / "checkpoint.pt"


def evaluate(out, *extra):
    cmd = [sys.executable, str(ROOT / "recipes" / "evaluate.py"), "scenario=highway", "episodes=1", "seeds=[0]",
           "max_steps=3", "env.vehicles_count=5", "workers=1", "progress=false", f"out={out}", *extra]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_spaces_depend_on_what_the_policy_sees_not_on_the_road():
    base = env_spaces("highway", 5)
    assert base["observation.shape"] == (5, 5) and base["action.n"] == 5
    assert base["observation.features"] == ["presence", "x", "y", "vx", "vy"]
    for lanes in (2, 3, 4):
        for density in (2, 3):
            assert env_spaces("highway", 5, {"lanes_count": lanes, "vehicles_density": density}) == base
    assert env_spaces("highway", 5, {"duration": 10, "fast_sim": False}) == base


@pytest.mark.parametrize("evaluation,fields", [
    ({"vehicles_count": 7, "knobs": {}}, ["observation.vehicles_count: 5 (training) vs 7 (evaluation)",
                                          "observation.shape: (5, 5) (training) vs (7, 5) (evaluation)"]),
    ({"vehicles_count": 5, "knobs": {"overrides": {"observation": {"features": ["presence", "x", "y"]}}}},
     ["observation.features: ['presence', 'x', 'y', 'vx', 'vy'] (training) vs ['presence', 'x', 'y'] (evaluation)",
      "observation.shape: (5, 5) (training) vs (5, 3) (evaluation)"]),
    ({"vehicles_count": 5, "knobs": {"lanes_count": 2, "overrides": {"action": {"lateral": False}}}},
     ["action.n: 5 (training) vs 3 (evaluation)"]),
])
def test_a_different_space_is_refused_naming_the_fields_and_both_values(evaluation, fields):
    train = {"vehicles_count": 5, "knobs": {}}
    assert space_mismatches("highway", train, evaluation) == fields
    with pytest.raises(ConfigError) as err:
        check_env_match("highway", train, evaluation, what="checkpoint 'x.pt'", env_shift=True)
    assert all(f in str(err.value) for f in fields) and "checkpoint 'x.pt'" in str(err.value)


def test_strict_match_ignores_fast_sim_only():
    train = {"vehicles_count": 5, "knobs": {}}
    check_env_match("highway", train, {"vehicles_count": 5, "knobs": {"fast_sim": False}}, what="c")
    with pytest.raises(ConfigError, match="set them to match, or pass env_shift=true"):
        check_env_match("highway", train, {"vehicles_count": 5, "knobs": {"lanes_count": 4}}, what="c")
    check_env_match("highway", train, {"vehicles_count": 5, "knobs": {"lanes_count": 4}}, what="c", env_shift=True)


def test_recipe_refuses_a_shift_by_default_and_evaluates_it_with_env_shift(checkpoint, tmp_path):
    res = evaluate(tmp_path / "strict", "planner=ppo", f"checkpoint={checkpoint}", *SHIFT)
    assert res.returncode == 2, res.stderr[-3000:]
    assert "set them to match" in res.stderr and "env_shift=true" in res.stderr
    assert "env.knobs={'lanes_count': 4, 'vehicles_density': 3}" in res.stderr
    assert not (tmp_path / "strict").exists()

    res = evaluate(tmp_path / "shift", "planner=ppo", f"checkpoint={checkpoint}", "env_shift=true", *SHIFT)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((tmp_path / "shift" / "summary.json").read_text())
    assert summary["train_env"] == {"vehicles_count": 5, "knobs": {}}
    assert summary["eval_env"] == {"vehicles_count": 5, "knobs": {"lanes_count": 4, "vehicles_density": 3}}
    assert summary["env_shift"] is True and summary["provenance"]["train_env"] == {"vehicles_count": 5, "knobs": {}}
    assert "trained with vehicles_count=5, knobs={}" in res.stdout and "(env_shift=true)" in res.stdout
    # the same evaluation at the training config, strict: the default path records both configs too
    res = evaluate(tmp_path / "same", "planner=ppo", f"checkpoint={checkpoint}")
    assert res.returncode == 0, res.stderr[-3000:]
    same = json.loads((tmp_path / "same" / "summary.json").read_text())
    assert same["train_env"] == same["eval_env"] == {"vehicles_count": 5, "knobs": {}} and same["env_shift"] is False


def test_recipe_refuses_another_observation_space_before_any_episode(checkpoint, tmp_path):
    res = evaluate(tmp_path / "x", "planner=ppo", f"checkpoint={checkpoint}", "env_shift=true", "env.vehicles_count=6",
                   "+env.knobs.lanes_count=4")
    assert res.returncode == 2, res.stderr[-3000:]
    assert "observation.vehicles_count: 5 (training) vs 6 (evaluation)" in res.stderr
    assert "observation.shape: (5, 5) (training) vs (6, 5) (evaluation)" in res.stderr
    assert not (tmp_path / "x").exists()


def test_untrained_planner_records_no_training_env(tmp_path):
    res = evaluate(tmp_path / "idm", "planner=idm_mobil", "env_shift=true", *SHIFT)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((tmp_path / "idm" / "summary.json").read_text())
    assert summary["train_env"] is None
    assert summary["eval_env"]["knobs"] == {"lanes_count": 4, "vehicles_density": 3}
    rows = [json.loads(line) for line in (tmp_path / "idm" / "episodes.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["steps"] <= 3
