"""recipes/evaluate.py (gapl.evaluation.evaluate): deterministic for fixed seeds (whatever the number of workers),
the library's evaluate_planner gives the recipe's episodes, config errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from recipe_calls import exit_2_stderr

ROOT = Path(__file__).resolve().parents[2]


def evaluate_overrides(out, *extra):
    return ["scenario=merge", "episodes=2", "seeds=[0,3]", "max_steps=4", "env.vehicles_count=5", "progress=false",
            f"out={out}", *extra]


def evaluate(out, *extra):
    cmd = [sys.executable, str(ROOT / "recipes" / "evaluate.py"), *evaluate_overrides(out, *extra)]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


def episodes(out):
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    for r in rows:
        r.pop("decision_ms")
    return rows


def test_same_seeds_give_identical_episodes_with_one_or_two_workers(tmp_path):
    res1 = evaluate(tmp_path / "a", "planner=random", "workers=1")
    assert res1.returncode == 0, res1.stderr[-3000:]
    res2 = evaluate(tmp_path / "b", "planner=random", "workers=2")
    assert res2.returncode == 0, res2.stderr[-3000:]
    a, b = episodes(tmp_path / "a"), episodes(tmp_path / "b")
    assert a == b
    assert [(r["seed"], r["episode"]) for r in a] == [(0, 0), (0, 1), (3, 0), (3, 1)]
    assert len({r["env_seed"] for r in a}) == 4 and all(r["steps"] <= 4 for r in a)
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["n_episodes"] == 4 and summary["seeds"] == [0, 3]
    assert summary["collision_rate"] == pytest.approx(sum(r["crashed"] for r in a) / 4)
    assert "collision rate" in res1.stdout and "ADE [m]" in res1.stdout
    # the library, without a config: the same (seed, episode) pairs give the same episodes, in any order
    from gapl.evaluation.evaluate import evaluate_planner
    from gapl.evaluation.planners import make_planner

    records = evaluate_planner(make_planner("random", scenario="merge", vehicles_count=5), "merge", [(3, 1), (0, 0)],
                               vehicles_count=5, max_steps=4)
    lib = [json.loads(json.dumps(r.to_json())) for r in records]
    for r in lib:
        r.pop("decision_ms")
    assert lib == [a[3], a[0]]


def test_target_trajectory_does_not_depend_on_the_planner(tmp_path):
    res = evaluate(tmp_path / "idm", "planner=idm_mobil", "workers=1", "seeds=[0]")
    assert res.returncode == 0, res.stderr[-3000:]
    res = evaluate(tmp_path / "rnd", "planner=random", "workers=1", "seeds=[0]")
    assert res.returncode == 0, res.stderr[-3000:]
    idm, rnd = episodes(tmp_path / "idm"), episodes(tmp_path / "rnd")
    for x, y in zip(idm, rnd):
        n = min(len(x["target"]), len(y["target"]))
        assert x["env_seed"] == y["env_seed"] and x["target"][:n] == y["target"][:n]
        assert x["trajectory"][0] == y["trajectory"][0]
    assert [r["actions"] for r in idm] != [r["actions"] for r in rnd]


BAD_CONFIG = [
    ("planner=fancy", "planner='fancy'"), ("seeds=[]", "seeds=[]"), ("workers=0", "workers=0"),
    ("planner=ppo", "needs checkpoint"), ("planner_options.top_k=9", "top_k=9"), ("llm.temperature=9", "temperature=9"),
    ("env_shift=maybe", "env_shift='maybe'"),
]


def test_bad_config_fails_before_work_on_the_command_line(tmp_path):
    override, match = BAD_CONFIG[0]
    res = evaluate(tmp_path / "x", override)
    assert res.returncode == 2 and match in res.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("override,match", BAD_CONFIG[1:])
def test_bad_config_fails_before_work(tmp_path, capsys, override, match):
    """The recipe's config and run_command over gapl.evaluation.evaluate.run, in this process (recipe_calls)."""
    from gapl.evaluation import evaluate as library

    assert match in exit_2_stderr(capsys, "evaluate", library.run, *evaluate_overrides(tmp_path / "x", override))
    assert not (tmp_path / "x").exists()
