"""Learning curves: curve points inside the main job (``recipes/gapl_ppo.py eval.every_frames``), their
resume after a real ``SIGKILL``, the aggregation of ``gapl.experiments.curves`` on hand-made curves, the evaluation
seeds, bad input named before any work, and a tiny ``recipes/learning_curves.py`` plan end to end."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from recipe_calls import exit_2_stderr

from gapl.actions import ACTION_NAMES
from gapl.config import ConfigError

ROOT = Path(__file__).resolve().parents[2]
MAIN = ROOT / "recipes" / "gapl_ppo.py"
CURVES = ROOT / "recipes" / "learning_curves.py"
FPB = 8


def tiny(stages: Path, out: Path, *extra: str) -> list[str]:
    """A tiny main-job run (merge, 5 vehicles, one in-process env, 8 frames per batch, no final evaluation)."""
    base = [f"out={out}", "scenario=merge", "warmup.samples=40", "warmup.workers=1", "warmup.horizon=4",
            f"warmup.out={stages / 'wu'}", f"grounder.out={stages / 'g'}", "grounder.max_epochs=2", "ppo.num_envs=1",
            "collector.kind=single", f"ppo.frames_per_batch={FPB}", "ppo.minibatch=8", "ppo.epochs=1",
            "eval.episodes=0", "eval.curve_episodes=1", f"llm.cache_path={stages / 'c.sqlite'}", "progress=false",
            "env.vehicles_count=5", "ppo.d_model=16", "checkpoint_every=100"]
    merged = dict(o.split("=", 1) for o in base)
    merged.update(o.split("=", 1) for o in extra)
    return [sys.executable, str(MAIN), *(f"{k}={v}" for k, v in merged.items())]


def run(cmd: list[str], timeout: float = 600) -> subprocess.CompletedProcess:
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                         env=dict(os.environ, LITELLM_LOCAL_MODEL_COST_MAP="True"))
    assert res.returncode == 0, res.stderr[-3000:]
    return res


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def stages(tmp_path_factory):
    """Warm-up data, grounder and LLM cache shared by the runs below (the first run makes them)."""
    return tmp_path_factory.mktemp("stages")


# ======================================================================== curve points in the main job


def test_curve_rows_at_the_requested_frames_and_the_same_policy_as_without(stages, tmp_path):
    with_curve, without = tmp_path / "curve", tmp_path / "plain"
    run(tiny(stages, with_curve, "ppo.total_frames=32", "eval.every_frames=16"))
    run(tiny(stages, without, "ppo.total_frames=32"))
    got = rows(with_curve / "curve.csv")
    assert [(int(r["batch"]), int(r["frames"])) for r in got] == [(0, 0), (2, 16), (4, 32)]
    for r in got:
        assert r["episodes"] == "1" and 0.0 <= float(r["success_rate"]) <= 1.0 and float(r["mean_speed"]) > 0
        assert float(r["collision_rate"]) in (0.0, 1.0) and float(r["action_entropy"]) >= 0
        shares = [float(r[f"share_{name}"]) for name in ACTION_NAMES]  # the executed actions' shares
        assert min(shares) >= 0 and sum(shares) == pytest.approx(1.0)
    a = torch.load(with_curve / "checkpoint.pt", weights_only=False)
    b = torch.load(without / "checkpoint.pt", weights_only=False)
    assert [r["frames"] for r in a["curve"]] == [0, 16, 32]
    assert "curve" not in b or b["curve"] == []
    assert not (without / "curve.csv").exists()
    # evaluation does not touch training: the same policy, distiller, losses and RNG state, bit for bit
    for key in ("actor", "distiller"):
        assert a[key].keys() == b[key].keys()
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key
    assert [h["loss_ppo"] for h in a["history"]] == [h["loss_ppo"] for h in b["history"]]
    assert torch.equal(a["torch_rng"], b["torch_rng"])
    # a resume with another curve setting is refused before any work, naming the key
    res = subprocess.run(tiny(stages, with_curve, "ppo.total_frames=40", "eval.every_frames=8", "resume=true"),
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "eval.every_frames: 16 -> 8" in res.stderr


def test_multi_sync_runs_are_reproducible_and_curve_points_do_not_change_them(stages, tmp_path):
    """With the default ``collector.kind=multi_sync`` the worker processes sample the actions; each seeds its
    generators from its env seed, so two runs of one config (one of them with curve points) collect the same
    batches and train the same weights (a fresh process's torch generator starts from a random seed)."""
    multi = ("collector.kind=multi_sync", "collector.workers=2", "ppo.num_envs=2", "ppo.total_frames=32")
    with_curve, without = tmp_path / "curve", tmp_path / "plain"
    run(tiny(stages, with_curve, *multi, "eval.every_frames=16"))
    run(tiny(stages, without, *multi))
    a = torch.load(with_curve / "checkpoint.pt", weights_only=False)
    b = torch.load(without / "checkpoint.pt", weights_only=False)
    assert [r["frames"] for r in a["curve"]] == [0, 16, 32]
    assert [h["frames"] for h in a["history"]] == [8, 16, 24, 32]
    # the batches: every logged number of each batch (episode returns, crashes, action shares, losses)
    drop = {"frames_per_s"}
    assert [{k: v for k, v in h.items() if k not in drop} for h in a["history"]] == \
        [{k: v for k, v in h.items() if k not in drop} for h in b["history"]]
    for key in ("actor", "distiller"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key


def test_killed_run_resumes_to_the_same_curve_points(stages, tmp_path):
    args = ("preset=wo_distiller", "ppo.total_frames=48", f"eval.every_frames={FPB}")
    reference = tmp_path / "ref"
    run(tiny(stages, reference, *args))
    want = rows(reference / "curve.csv")
    assert [int(r["frames"]) for r in want] == list(range(0, 49, FPB))

    out = tmp_path / "killed"
    proc = subprocess.Popen(tiny(stages, out, *args), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=dict(os.environ, LITELLM_LOCAL_MODEL_COST_MAP="True"))
    deadline = time.time() + 300
    try:
        while time.time() < deadline and proc.poll() is None:  # the first point after training (frame 0 is before)
            if (out / "curve.csv").exists() and any(int(r["frames"]) > 0 for r in rows(out / "curve.csv")):
                break
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    at_kill = rows(out / "curve.csv")
    assert 2 <= len(at_kill) < len(want)
    saved = torch.load(out / "checkpoint.pt", weights_only=False)
    assert [r["frames"] for r in saved["curve"]][: len(at_kill)] == [int(r["frames"]) for r in at_kill]

    run(tiny(stages, out, *args, "resume=true"))
    got = rows(out / "curve.csv")
    assert [(r["batch"], r["frames"]) for r in got] == [(r["batch"], r["frames"]) for r in want]  # no lost or twice
    # the points the checkpoint held are the uninterrupted run's, every column (the same training up to there)
    assert got[: len(saved["curve"])] == want[: len(saved["curve"])]
    assert [r["frames"] for r in torch.load(out / "checkpoint.pt", weights_only=False)["curve"]] == \
        [int(r["frames"]) for r in want]


def test_main_job_rejects_bad_curve_settings_before_work(stages, tmp_path, capsys):
    from gapl.decision import train

    res = subprocess.run(tiny(tmp_path, tmp_path / "run", "eval.every_frames=12"), cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 2 and "eval.every_frames=12 must be a multiple of ppo.frames_per_batch=8" in res.stderr, \
        res.stderr[-2000:]
    assert not (tmp_path / "wu").exists() and not (tmp_path / "run").exists()
    # the others in this process: the recipe's config and run_command over gapl.decision.train.run (recipe_calls)
    for override, shown in (("eval.every_frames=-8", "eval.every_frames=-8 is out of range"),
                            ("eval.curve_episodes=0", "eval.curve_episodes=0 is out of range")):
        err = exit_2_stderr(capsys, "gapl_ppo", train.run, *tiny(tmp_path, tmp_path / "run", override)[2:])
        assert shown in err, err[-2000:]
        assert not (tmp_path / "wu").exists() and not (tmp_path / "run").exists()


# ======================================================================== seeds


def test_curve_episodes_are_evaluate_py_seed_10000_and_no_training_seed():
    from gapl.evaluation import evaluate
    from gapl.experiments.curves import CURVE_SEED, curve_env_seeds, training_env_seeds

    seeds = curve_env_seeds(16)
    assert seeds == [evaluate.episode_seeds(CURVE_SEED, i)[0] for i in range(16)]
    assert len(set(seeds)) == 16
    train = set().union(*(training_env_seeds(s, 4, 128) for s in range(5)))
    assert 0 in train and 1_000_003 in train and len(train) > 5 * 128 * 4  # worker chains and resumes included
    assert not train & set(seeds)


# ======================================================================== aggregation


def write_curve(path: Path, points: list[tuple[int, float, float, float, float]]) -> None:
    from gapl.experiments.curves import curve_csv_bytes

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(curve_csv_bytes([
        {"batch": f // 8, "frames": f, "episodes": 2, "success_rate": s, "collision_rate": c, "return_env": r,
         "return_shaped": 0.0, "mean_speed": v, "progress": 1.0, "action_entropy": 0.5,
         "share_FASTER": s, "share_SLOWER": 1 - s} for f, s, c, r, v in points]))


def curves_cfg(tmp_path: Path, **extra):
    from omegaconf import OmegaConf

    from gapl.config import load_recipe_config
    from gapl.experiments.curves import validate

    raw = OmegaConf.to_container(load_recipe_config(ROOT / "recipes" / "config" / "learning_curves.yaml"))
    raw.pop("hydra")
    raw.update({"scenarios": ["merge"], "variants": ["gapl", "ppo"], "seeds": [0, 1, 2], "frames": 16,
                "every_frames": 8, "curve_episodes": 2, "baselines": ["idm_mobil"], "runs": str(tmp_path / "runs"),
                "out": str(tmp_path / "out"), "train": {"ppo": {"frames_per_batch": 8}}})
    raw.update(extra)
    return validate(raw)


def test_aggregation_of_hand_made_curves_gives_known_means_cis_and_auc(tmp_path):
    from gapl.experiments.curves import _fmt_ci, auc, write_outputs

    cfg = curves_cfg(tmp_path)
    runs = tmp_path / "runs" / "merge"
    ppo = {0: [0.0, 0.25, 0.5], 1: [0.0, 0.5, 0.5], 2: [0.0, 0.75, 0.5]}     # final 0.5 in every seed
    gapl = {0: [0.0, 0.5, 1.0], 1: [0.0, 0.5, 0.5], 2: [0.0, 0.5, 0.75]}
    for name, table in (("ppo", ppo), ("gapl", gapl)):
        for seed, succ in table.items():
            write_curve(runs / f"{name}-s{seed}" / "curve.csv",
                        [(f, s, 1 - s, 10 * s, 20 + s) for f, s in zip((0, 8, 16), succ)])
    (runs / "idm_mobil").mkdir(parents=True)
    (runs / "idm_mobil" / "summary.json").write_text(json.dumps({
        "n_episodes": 2, "seeds": [10000], "success_rate": 0.5, "collision_rate": 0.25,
        "episodes": {"env_return": {"mean": 7.0}, "mean_speed": {"mean": 21.0}, "progress": {"mean": 55.0}},
        "actions": {"fractions": [0.0, 0.75, 0.0, 0.25, 0.0]}}))
    summary = write_outputs(cfg)["merge"]
    t2 = 4.302652729911275  # Student t, 0.975 quantile, 2 degrees of freedom
    out = {(r["name"], r["frames"]): r for r in csv.DictReader(open(tmp_path / "out" / "curves-merge.csv"))}
    r = out[("ppo", "8")]
    assert float(r["success_rate_mean"]) == pytest.approx(0.5) and r["seeds"] == "3"
    assert float(r["success_rate_hi"]) - 0.5 == pytest.approx(t2 * 0.25 / math.sqrt(3))
    assert float(r["collision_rate_mean"]) == pytest.approx(0.5) and float(r["mean_speed_mean"]) == pytest.approx(20.5)
    assert float(out[("gapl", "16")]["success_rate_mean"]) == pytest.approx(0.75)
    assert out[("ppo", "0")]["success_rate_lo"] == "0.0"  # no spread: a zero-width band
    assert float(out[("idm_mobil", "")]["success_rate_mean"]) == 0.5
    assert float(out[("idm_mobil", "")]["return_env_mean"]) == 7.0
    # AUC = trapezoids / frame span: PPO seed 0 (0, .25, .5) -> (0.125 + 0.375) / 2 = 0.25
    assert auc([{"frames": 0, "success_rate": 0.0}, {"frames": 8, "success_rate": 0.25},
                {"frames": 16, "success_rate": 0.5}]) == pytest.approx(0.25)
    v = summary["variants"]
    assert v["ppo"]["auc_success"][0] == pytest.approx((0.25 + 0.375 + 0.5) / 3)
    assert v["gapl"]["auc_success"][0] == pytest.approx((0.5 + 0.375 + 0.4375) / 3)
    lo, hi = v["gapl"]["auc_success"][1:]
    gapl_aucs = [0.5, 0.375, 0.4375]
    half = t2 * torch.tensor(gapl_aucs, dtype=torch.float64).std().item() / math.sqrt(3)
    assert (lo, hi) == pytest.approx((sum(gapl_aucs) / 3 - half, sum(gapl_aucs) / 3 + half))
    # paired by seed: GAPL - PPO = (0.25, 0, -0.0625), above on 1 seed, equal on 1, below on 1
    d = v["gapl"]["auc_minus_ppo"]
    diffs = [0.25, 0.0, -0.0625]
    half_d = t2 * torch.tensor(diffs, dtype=torch.float64).std().item() / math.sqrt(3)
    assert d["seeds"] == 3 and (d["above"], d["equal"], d["below"]) == (1, 1, 1)
    assert d["diff"] == pytest.approx((sum(diffs) / 3, sum(diffs) / 3 - half_d, sum(diffs) / 3 + half_d))
    assert v["ppo"]["auc_minus_ppo"] is None
    assert summary["ppo_final_success"] == pytest.approx(0.5)
    assert v["gapl"]["frames_to_ppo_final"] == 8 and v["ppo"]["frames_to_ppo_final"] == 8
    assert summary["ppo_frames_to_final"] == 8 and v["gapl"]["in_half_ppo_frames"] == "no"  # 8 > 8 / 2
    assert v["ppo"]["in_half_ppo_frames"] is None
    assert float(out[("gapl", "16")]["share_FASTER_mean"]) == pytest.approx(0.75)
    assert float(out[("idm_mobil", "")]["progress_mean"]) == 55.0
    assert v["gapl"]["final"]["share_SLOWER"] == pytest.approx(0.25) and v["ppo"]["final"]["progress"] == 1.0
    md = (tmp_path / "out" / "curves.md").read_text()
    assert "## merge" in md and "GAPL" in md and "IDM/MOBIL" in md
    assert f"| {_fmt_ci(d['diff'])}; 1 / 1 / 1 | 8 | no |" in md  # the paired column, GAPL's row
    # the last point's driving table and the baselines': success, CR, progress, speed, return, actions
    assert "| GAPL | 0.750 | 0.250 | 1.0 | 20.75 | 7.50 | FASTER 75 %, SLOWER 25 % |" in md
    assert "| IDM/MOBIL | 2 | 0.500 | 0.250 | 55.0 | 21.00 | 7.00 | IDLE 75 %, FASTER 25 % |" in md
    assert (tmp_path / "out" / "curves-merge.png").stat().st_size > 10_000


def test_half_the_frames_verdict_known_answers():
    from gapl.experiments.curves import half_frames_verdict

    assert half_frames_verdict(4, 8) == "yes" and half_frames_verdict(2, 8) == "yes"  # at most half: 4 <= 8 / 2
    assert half_frames_verdict(5, 8) == "no" and half_frames_verdict(8, 8) == "no"
    assert half_frames_verdict(None, 8) == "no"  # never reached
    assert half_frames_verdict(0, 0) == "trivial" and half_frames_verdict(4, 0) == "no"
    assert half_frames_verdict(0, None) == "n/a" and half_frames_verdict(None, None) == "n/a"


def test_bad_plan_input_names_the_field_before_any_work(tmp_path):
    for extra, shown in (({"variants": ["gapl", "fancy"]}, "variants[]='fancy' is not allowed"),
                         ({"seeds": []}, "seeds=[] must be a non-empty list"),
                         ({"every_frames": 12}, "every_frames=12 must be a multiple of ppo.frames_per_batch=8"),
                         ({"every_frames": -8}, "every_frames=-8 is out of range"),
                         ({"frames": 20}, "frames=20 must be a multiple of every_frames=8"),
                         ({"scenarios": ["mars"]}, "scenarios[]='mars' is not allowed"),
                         ({"train": {"seed": 3}}, "train: ['seed'] are set by the plan")):
        with pytest.raises(ConfigError, match=shown.replace("[", r"\[").replace("]", r"\]")):
            curves_cfg(tmp_path, **extra)
    res = subprocess.run([sys.executable, str(CURVES), "variants=[gapl,fancy]", f"runs={tmp_path / 'runs'}",
                          f"out={tmp_path / 'out'}"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "error: variants[]='fancy'" in res.stderr
    assert not (tmp_path / "runs").exists() and not (tmp_path / "out").exists()


def test_estimate_counts_the_warmup_only_when_its_data_is_not_on_disk(tmp_path):
    from gapl.decision.config import TrainRunConfig
    from gapl.experiments.curves import make_plan

    wu = tmp_path / "wu"
    cfg = curves_cfg(tmp_path, train={"ppo": {"frames_per_batch": 8}, "warmup": {"out": str(wu), "samples": 400}})
    before = [j.estimate_s for j in make_plan(cfg)]
    warmup_s = 400 / cfg.estimate["warmup_samples_per_s"]["merge"]
    assert before[0] - before[1] == pytest.approx(warmup_s)  # the first run makes the data; the second, same kind
    run = TrainRunConfig.from_dict(cfg.main["merge"])
    wcfg = run.warmup.config(run.scenario, run.env)
    wu.mkdir()
    for meta, counted in (({"identity": wcfg.identity(), "states": wcfg.states - 1}, True),  # another size
                          ({"identity": {**wcfg.identity(), "horizon": 3}, "states": wcfg.states}, True),
                          ({"identity": wcfg.identity(), "states": wcfg.states}, False)):
        (wu / "meta.json").write_text(json.dumps(meta))
        first = make_plan(cfg)[0].estimate_s
        assert first == pytest.approx(before[0] if counted else before[0] - warmup_s)
    (wu / "meta.json").write_text("{not json")
    assert make_plan(cfg)[0].estimate_s == pytest.approx(before[0])


# ======================================================================== the plan end to end


def test_tiny_plan_runs_resumes_and_aggregates(stages, tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "out"
    train = {"warmup.samples": 40, "warmup.workers": 1, "warmup.horizon": 4, "warmup.out": str(stages / "wu"),
             "grounder.out": str(stages / "g"), "grounder.max_epochs": 2, "ppo.num_envs": 1,
             "collector.kind": "single", "ppo.frames_per_batch": FPB, "ppo.minibatch": 8, "ppo.epochs": 1,
             "llm.cache_path": str(stages / "c.sqlite"), "env.vehicles_count": 5, "ppo.d_model": 16}
    cmd = [sys.executable, str(CURVES), "scenarios=[merge]", "variants=[ppo,gapl]", "seeds=[0]", "frames=16",
           f"every_frames={FPB}", "curve_episodes=1", "baselines=[idm_mobil]", f"runs={runs}", f"out={out}",
           *(f"+train.{k}={v}" for k, v in train.items())]
    dry = run([*cmd, "dry_run=true"])
    assert "3 jobs, 3 to run" in dry.stdout and not runs.exists()
    plan = [line.split()[1] for line in dry.stdout.splitlines() if line.startswith("  todo")]
    assert plan == ["merge/gapl-s0", "merge/ppo-s0", "merge/idm_mobil"]  # the grounder's maker first
    assert "preset=wo_distiller seed=0" in dry.stdout and "seeds=[10000]" in dry.stdout
    res = run(cmd)
    assert json.loads(res.stdout[res.stdout.index("{"):])["failed"] == {}
    curve = {v: rows(runs / "merge" / f"{v}-s0" / "curve.csv") for v in ("gapl", "ppo")}
    assert [int(r["frames"]) for r in curve["ppo"]] == [0, 8, 16] == [int(r["frames"]) for r in curve["gapl"]]
    # frame 0: the same initial weights in both variants, so the same driving on the same episodes
    for key in ("success_rate", "collision_rate", "return_env", "mean_speed", "progress", "action_entropy"):
        assert curve["gapl"][0][key] == curve["ppo"][0][key], key
    ev = json.loads((runs / "merge" / "idm_mobil" / "summary.json").read_text())
    assert ev["n_episodes"] == 1 and ev["seeds"] == [10000] and ev["config"]["env"]["vehicles_count"] == 5
    agg = {(r["name"], r["frames"]): r for r in csv.DictReader(open(out / "curves-merge.csv"))}
    assert agg[("ppo", "16")]["seeds"] == "1" and ("idm_mobil", "") in agg and ("gapl", "8") in agg
    again = run([*cmd, "dry_run=true"])  # a second invocation has nothing left to do
    assert "3 jobs, 0 to run" in again.stdout
