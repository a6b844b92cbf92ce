"""Shaped return of recorded episodes (gapl.evaluation.shaped_return, recipes/shaped_return.py, evaluate shaped_from=):
known answers, the inline / post-hoc round trip, a frozen reward normalisation, replay checks, errors."""

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from recipe_calls import exit_2_stderr

from gapl.config import ConfigError
from gapl.envs import FEATURES, make_gym_env
from gapl.evaluation import evaluate, shaped_return
from gapl.evaluation.shaped_return import ReplayMismatch, ShapedReturnScorer

ROOT = Path(__file__).resolve().parents[2]
N = 5
SCENARIO = "merge"


def save_run(root: Path, name: str, *, preset="gapl", weights=(0.3, 0.6, 0.1), alpha=0.9, baseline="actions",
             scenario=SCENARIO) -> Path:
    """A GAPL-run checkpoint as recipes/gapl_ppo.py writes it: config, distiller, Nor(r_env), a grounder."""
    from gapl.decision.utility import Distiller, RunningNorm
    from gapl.grounder.model import GrounderConfig, build_grounder
    from gapl.grounder.train import save_grounder

    torch.manual_seed(0)
    gdir = root / f"{name}-grounder"
    save_grounder(gdir / "grounder.pt", build_grounder(GrounderConfig(n_vehicles=N, d_model=16, n_heads=2)),
                  {"scenario": scenario, "features": list(FEATURES)})
    distiller = Distiller(torch.tensor([3.0, 0.3, 1.0, 1.0]), torch.tensor([2.0, 0.4, 1.5, 1.5]))
    norm = RunningNorm()
    norm.update(torch.tensor([0.2, 0.9, 0.5, 0.7]))
    cfg = {"scenario": scenario, "preset": preset, "seed": 0, "env": {"vehicles_count": N, "knobs": {}},
           "ppo": {"seq_len": 4, "d_model": 16},
           "decision": {"alpha": alpha, "utility_baseline": baseline, "w_llm": weights[0], "w_gro": weights[1],
                        "w_env": weights[2], "top_n": 5, "mask_actions": False},
           "warmup": {"horizon": 2}, "grounder": {"out": str(gdir)},
           "llm": {"model": "gapl-rules/v1", "cache_path": None, "n_samples": 1}}
    path = root / f"{name}.pt"
    torch.save({"config": cfg, "distiller": distiller.state_dict(), "reward_norm": norm.state_dict(), "loss": {},
                "frames": 0, "batch": 0}, path)
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("shaped")
    return {"root": root,
            "env_only": save_run(root, "env_only", weights=(0.0, 0.0, 1.0)),
            "gro_only": save_run(root, "gro_only", weights=(0.0, 1.0, 0.0), alpha=1.0, baseline="none"),
            "gapl": save_run(root, "gapl"),
            "plain": save_run(root, "plain", preset="wo_distiller"),
            "other_scenario": save_run(root, "other", scenario="highway")}


@pytest.fixture(scope="module")
def evaluated(runs):
    """IDM/MOBIL episodes (2 seeds x 2 episodes, <= 5 steps) scored inline under the default-weight run."""
    ev = evaluate
    out = runs["root"] / "eval"
    cfg = {"planner": "idm_mobil", "scenario": SCENARIO, "episodes": 2, "seeds": [0, 1], "workers": 1,
           "max_steps": 5, "checkpoint": None, "grounder": None, "env": {"vehicles_count": N, "knobs": {}},
           "planner_options": {"horizon": 2, "num_rollouts": 1, "top_k": 3, "saycan_temperature": 1.0,
                               "max_reflections": 3},
           "llm": {"model": "gapl-rules/v1", "temperature": 0.7, "n_samples": 1, "cache_path": None,
                   "quantize": False, "concurrency": 1},
           "out": str(out), "progress": False, "shaped_from": str(runs["gapl"])}
    ev._WORKER.clear()
    ev.run(cfg)
    ev._WORKER.clear()
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()], out


def test_env_only_weights_give_the_env_return(runs, evaluated):
    """Known answer: with (w_llm, w_gro, w_env) = (0, 0, 1) the shaped reward is the env reward itself."""
    records, _ = evaluated
    scorer = ShapedReturnScorer(runs["env_only"])
    try:
        for r in records:
            assert scorer.score_record(r) == pytest.approx(r["env_return"], abs=1e-4)
    finally:
        scorer.close()


def test_grounder_only_weights_give_the_summed_psi_of_the_executed_actions(runs, evaluated):
    """Known answer: (0, 1, 0), alpha = 1, no baseline: sum_t psi(o^GRO(s_t, a_t)), computed here without the stack."""
    from gapl.decision.utility import psi
    from gapl.grounder.train import load_grounder

    records, _ = evaluated
    state = torch.load(runs["gro_only"], weights_only=False)
    mean, std = state["distiller"]["mean"], state["distiller"]["std"]
    model, _ = load_grounder(Path(state["config"]["grounder"]["out"]) / "grounder.pt", scenario=SCENARIO, n_vehicles=N)
    env = make_gym_env(SCENARIO, vehicles_count=N)
    scorer = ShapedReturnScorer(runs["gro_only"])
    try:
        for r in records[:2]:
            obs, _ = env.reset(seed=r["env_seed"])
            expected = 0.0
            for a in r["actions"]:
                with torch.no_grad():
                    eff = model(torch.as_tensor(np.asarray(obs, dtype=np.float32)).unsqueeze(0))[0]
                expected += float(psi(eff, mean, std)[a])
                obs, *_ = env.step(a)
            assert scorer.score_record(r) == pytest.approx(expected, rel=1e-4, abs=1e-4)
    finally:
        scorer.close()
        env.close()


def test_inline_and_post_hoc_scores_agree_and_the_normalisation_stays_frozen(runs, evaluated):
    records, out = evaluated
    assert all(r["shaped_return"] is not None and r["extra"]["shaped_from"] == str(runs["gapl"]) for r in records)
    assert any(abs(r["shaped_return"] - r["env_return"]) > 1e-3 for r in records)  # not the env return
    summary = shaped_return.run({"episodes": str(out / "episodes.jsonl"), "checkpoint": str(runs["gapl"]),
                                "out": str(out / "post"), "tolerance": 0.01, "progress": False})
    post = [json.loads(line) for line in (out / "post" / "episodes.jsonl").read_text().splitlines()]
    assert [r["shaped_return"] for r in post] == pytest.approx([r["shaped_return"] for r in records], abs=1e-6)
    assert summary["steps_replayed"] == sum(r["steps"] for r in records)
    assert summary["across_seeds"]["shaped_return"]["n"] == 2
    scorer = ShapedReturnScorer(runs["gapl"])
    try:
        norm = scorer.env.transform[2].reward_norm
        count = float(norm.count)
        first = [scorer.score_record(r) for r in records]
        again = [scorer.score_record(r) for r in reversed(records)][::-1]
        assert first == again and float(norm.count) == count  # replays do not update Nor(r_env)
    finally:
        scorer.close()


def test_an_episode_that_does_not_replay_is_an_error(runs, evaluated):
    records, _ = evaluated
    r = copy.deepcopy(next(x for x in records if x["steps"] >= 3))
    r["trajectory"][2][0] += 0.5
    scorer = ShapedReturnScorer(runs["env_only"])
    try:
        with pytest.raises(ReplayMismatch, match="step 2 is 0.5"):
            scorer.score_record(r)
        r = copy.deepcopy(records[0])
        r["trajectory"] = r["trajectory"][:-1]
        with pytest.raises(ValueError, match="trajectory has"):
            scorer.score_record(r)
        r = copy.deepcopy(records[0])
        r["scenario"] = "highway"
        with pytest.raises(ConfigError, match="scenario='highway'"):
            scorer.score_record(r)
    finally:
        scorer.close()


def test_runs_without_a_shaped_reward_and_missing_files_are_refused(runs, tmp_path):
    with pytest.raises(ConfigError, match="preset='wo_distiller'.*allowed presets"):
        ShapedReturnScorer(runs["plain"])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ShapedReturnScorer(tmp_path / "nope.pt")
    torch.save({"config": {}}, tmp_path / "bad.pt")
    with pytest.raises(ConfigError, match="not a recipes/gapl_ppo.py checkpoint"):
        ShapedReturnScorer(tmp_path / "bad.pt")


def test_recipe_errors_name_the_field(runs, evaluated, tmp_path, capsys):
    _, out = evaluated
    base = [sys.executable, str(ROOT / "recipes" / "shaped_return.py"), "progress=false", f"out={tmp_path / 'o'}"]
    res = subprocess.run([*base, f"episodes={tmp_path / 'missing.jsonl'}", f"checkpoint={runs['gapl']}"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "episodes=" in res.stderr and "does not exist" in res.stderr
    # the other errors in this process: the recipe's config and run_command over shaped_return.run
    err = exit_2_stderr(capsys, "shaped_return", shaped_return.run, *base[2:], f"episodes={out / 'episodes.jsonl'}",
                        f"checkpoint={runs['other_scenario']}")
    assert "scenario='highway'" in err
    err = exit_2_stderr(capsys, "shaped_return", shaped_return.run, *base[2:], f"episodes={out / 'episodes.jsonl'}",
                        f"checkpoint={runs['gapl']}", "tolerance=0")
    assert "tolerance" in err
    res = subprocess.run([*base, f"episodes={out / 'episodes.jsonl'}", f"checkpoint={runs['gapl']}"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("idm_mobil on merge: 4 episodes, shaped return ") and "steps replayed" in res.stdout
    assert (tmp_path / "o" / "episodes.jsonl").is_file() and (tmp_path / "o" / "summary.json").is_file()
