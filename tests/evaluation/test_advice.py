"""gapl.evaluation.advice, gapl.evaluation.advice_report and recipes/advice_report.py: known-answer metrics, deterministic and resumable truth
sets, bad inputs named before any long work, the LLM path through an OpenAI-compatible server, the
greedy planner."""

import json
import os
import subprocess
import sys
import time
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import torch
from fake_openai import FakeOpenAI

from gapl.actions import ACTION_INDEX, N_ACTIONS
from gapl.config import ConfigError
from gapl.envs import FEATURES
from gapl.evaluation import advice, advice_report

ROOT = Path(__file__).resolve().parents[2]

TINY = dict(scenario="highway", states=6, num_rollouts=1, horizon=2, per_episode=1, stride=2, vehicles_count=5)


def table(rows):
    """Effects [S, 5, 4] whose psi (mean 0, std 1) is exactly ``rows``: only o_R is non-zero."""
    rows = np.asarray(rows, dtype=np.float64)
    eff = np.zeros((*rows.shape, 4))
    eff[..., 0] = rows
    return eff


def fake_truth(effects, policy):
    arrays = {"effects": np.asarray(effects), "policy": np.asarray(policy)}
    return advice.TruthSet("hand-made", arrays, {"policies": ["random", "idm_mobil"]})


TRUTH_PSI = [[1, 2, 3, 4, 5], [5, 4, 3, 2, 1], [0, 0, 10, 0, 0], [1, 0, 0, 0, 0]]
PRED_PSI = [[1, 2, 3, 4, 5], [1, 2, 3, 4, 5], [1, 1, 1, 1, 1], [0, 1, 0, 0, 0]]


def test_decision_metrics_known_answers():
    m = advice.decision_metrics(np.array(PRED_PSI, float), np.array(TRUTH_PSI, float))
    assert m["agreement"] == 0.25  # only state 0
    assert m["regret"] == pytest.approx((0 + 4 + 10 + 1) / 4)  # ties choose the lowest index (state 2: action 0)
    assert m["regret_random"] == pytest.approx((2 + 2 + 8 + 0.8) / 4)
    # mean regret of always a: 3.5, 3.75, 1.25, 3.75, 3.75 -> LANE_RIGHT
    assert m["constant_action"] == "LANE_RIGHT" and m["regret_constant"] == pytest.approx(1.25)
    assert m["agreement_constant"] == 0.25
    assert m["agreement_random"] == pytest.approx(0.2)  # no ties: one best action of 5
    # Spearman: +1, -1, undefined (constant prediction), -0.25 (one pair swapped among ties)
    assert m["spearman_states"] == 3 and m["spearman"] == pytest.approx((1 - 1 - 0.25) / 3)
    assert m["best_share"] == {"LANE_LEFT": 0.5, "IDLE": 0.0, "LANE_RIGHT": 0.25, "FASTER": 0.0, "SLOWER": 0.25}
    assert m["chosen_share"]["SLOWER"] == 0.5
    # mean of psi(a) - mean_b psi(b) over the states (row means 3, 3, 2, 0.2); sums to 0 over the actions
    adv = m["truth_advantage"]
    assert [adv[a] for a in ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")] == pytest.approx(
        [-0.3, -0.55, 1.95, -0.55, -0.55])


def test_agreement_counts_every_action_tied_for_best_in_the_truth():
    # state 0: LANE_LEFT and IDLE tie (a lane change that cannot happen); state 1: no tie; state 2: three-way tie
    truth = np.array([[3, 3, 1, 0, 2], [0, 1, 2, 3, 4], [5, 0, 5, 5, 1]], float)
    pred = np.array([[0, 9, 0, 0, 0], [0, 0, 0, 9, 0], [0, 0, 0, 9, 0]], float)  # IDLE, FASTER, FASTER
    m = advice.decision_metrics(pred, truth)
    assert m["agreement"] == pytest.approx(2 / 3)  # states 0 and 2 agree through the tie; state 1 does not
    assert m["agreement_random"] == pytest.approx((2 / 5 + 1 / 5 + 3 / 5) / 3)  # a random action hits a tied best
    assert m["regret"] == pytest.approx((0 + 1 + 0) / 3)  # agreement and zero regret go together
    # best_share keeps the truth's argmax (ties: the lowest index)
    assert m["best_share"]["LANE_LEFT"] == pytest.approx(2 / 3) and m["best_share"]["SLOWER"] == pytest.approx(1 / 3)
    # the constant action is scored the same way: always FASTER (regret 3, 1, 0 -> 4/3; LANE_LEFT 0, 4, 0 -> 4/3,
    # the lowest index wins the tie) -> LANE_LEFT, psi-best in states 0 and 2
    assert m["constant_action"] == "LANE_LEFT" and m["agreement_constant"] == pytest.approx(2 / 3)
    # a gap just above the tolerance is not a tie
    near = truth.copy()
    near[0, 1] -= 10 * advice.TIE_ATOL
    assert advice.decision_metrics(pred, near)["agreement"] == pytest.approx(1 / 3)


def test_braking_split_of_the_disagreements_known_answers():
    # A: SLOWER best, FASTER chosen (went where braking is best); B: LANE_LEFT, IDLE and SLOWER tie, SLOWER chosen
    # (agrees); C: IDLE best, SLOWER chosen (braked where the truth goes); D: IDLE best, LANE_RIGHT chosen
    truth = np.array([[0, 0, 0, 0, 5], [3, 3, 1, 0, 3], [0, 4, 0, 0, 1], [0, 4, 2, 0, 1]], float)
    pred = np.array([[0, 0, 0, 9, 0], [0, 0, 0, 0, 9], [0, 0, 0, 0, 9], [0, 0, 9, 0, 0]], float)
    m = advice.decision_metrics(pred, truth)
    b = m["braking"]
    assert b["brake_best"] == 0.5  # A and B (a tie counts)
    assert (b["missed_go"], b["missed_brake"], b["wrong_go"]) == (0.25, 0.25, 0.25)
    assert (b["regret_missed_go"], b["regret_missed_brake"], b["regret_wrong_go"]) == pytest.approx((3 / 4, 5 / 4, 2 / 4))
    assert m["regret"] == pytest.approx(b["regret_missed_go"] + b["regret_missed_brake"] + b["regret_wrong_go"])
    # the shared tables: state 1 brakes where LANE_LEFT is best, states 2 and 3 choose a wrong "go" action
    b = advice.decision_metrics(np.array(PRED_PSI, float), np.array(TRUTH_PSI, float))["braking"]
    assert (b["brake_best"], b["missed_go"], b["missed_brake"], b["wrong_go"]) == (0.25, 0.25, 0.0, 0.5)
    assert (b["regret_missed_go"], b["regret_wrong_go"]) == pytest.approx((4 / 4, 11 / 4))


def test_psi_crash_term_changes_the_best_action():
    eff = table([[0, 2, 0, 5, 0]])
    eff[0, 3, 1] = 0.5  # FASTER: highest reward but crash probability 0.5 -> psi 5 - 20 * 0.5 = -5
    psi = advice.psi_values(eff, np.zeros(4), np.ones(4))
    assert psi[0].tolist() == pytest.approx([0, 2, 0, -5, 0]) and psi[0].argmax() == ACTION_INDEX["IDLE"]


def test_score_source_by_policy_and_effect_errors():
    truth = fake_truth(table(TRUTH_PSI), [0, 0, 1, 1])
    pred = table(PRED_PSI)
    res = advice.score_source(pred, truth, np.zeros(4), np.ones(4))
    assert res["overall"]["agreement"] == 0.25
    assert res["by_policy"]["random"]["agreement"] == 0.5 and res["by_policy"]["idm_mobil"]["agreement"] == 0.0
    assert res["by_policy"]["random"]["regret"] == pytest.approx(2.0)
    e = res["overall"]["effects"]["reward"]
    t, p = np.array(TRUTH_PSI, float).ravel(), np.array(PRED_PSI, float).ravel()
    assert e["mae"] == pytest.approx(np.abs(t - p).mean())
    assert e["r2"] == pytest.approx(1 - ((t - p) ** 2).sum() / ((t - t.mean()) ** 2).sum())
    assert np.isnan(res["overall"]["effects"]["crash"]["r2"])  # the truth's crash is constant (0)
    with pytest.raises(ConfigError, match=r"effect source gives \(3, 5, 4\)"):
        advice.score_source(pred[:3], truth, np.zeros(4), np.ones(4))


def test_calibration_known_answers():
    c = advice.calibration(np.array([0.05, 0.05, 0.95, 1.0]), np.array([0.0, 0.5, 1.0, 0.5]))
    # bin 0: mean p 0.05, mean q 0.25; bin 9 (1.0 included): mean p 0.975, mean q 0.75
    assert c["ece"] == pytest.approx(0.5 * 0.2 + 0.5 * 0.225)
    assert c["brier"] == pytest.approx((0.05**2 + 0.45**2 + 0.05**2 + 0.5**2) / 4)
    assert c["bins_data"][0][0] == 2 and c["bins_data"][9][0] == 2 and c["bins_data"][5][0] == 0
    assert advice.calibration(np.array([0.3, 0.3]), np.array([0.3, 0.3]))["ece"] == pytest.approx(0.0)


# ------------------------------------------------------------------------- truth sets

KILL_SCRIPT = """
import json, sys, time
import gapl.evaluation.advice as A
orig = A.run_episode
def slow(*args):
    out = orig(*args)
    time.sleep(1.0)
    return out
A.run_episode = slow
A.generate_truth(A.TruthConfig(**json.loads(sys.argv[1])), progress=False)
"""


@pytest.fixture(scope="module")
def truth_dir(tmp_path_factory):
    """A tiny truth set made with 2 worker processes."""
    out = tmp_path_factory.mktemp("truth") / "a"
    advice.generate_truth(advice.TruthConfig(**TINY, workers=2, out=str(out)), progress=False)
    return out


def test_truth_set_contents(truth_dir):
    t = advice.load_truth(truth_dir)
    assert t.states == 6 and t.policies == ["random", "idm_mobil"]
    assert t["observation"].shape == (6, 5, len(FEATURES)) and t["k1_effects"].shape == (6, 5, 4)
    assert t["policy"].tolist() == [0, 0, 0, 1, 1, 1] and t.meta["states_per_policy"] == {"random": 3, "idm_mobil": 3}
    assert t["ego_position"].shape == (6, 2) and set(advice.SCENE_KEYS) <= set(t.arrays)
    assert t.meta["config"]["seed"] == 1000 and "versions" in t.meta
    assert (t["effects_std"] == 0).all()  # K = 1: no spread


def test_truth_generation_is_deterministic_and_resumes_after_a_kill(truth_dir, tmp_path):
    out = tmp_path / "b"
    cfg = {**TINY, "workers": 1, "out": str(out)}
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, json.dumps(cfg)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while not list(out.glob("chunks/*/ep*.npz")):
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.time() < deadline, "no chunk written in 120 s"
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    assert not (out / "truth.npz").exists()  # killed mid-run
    advice.generate_truth(advice.TruthConfig(**cfg), progress=False)
    a, b = advice.load_truth(truth_dir), advice.load_truth(out)
    assert sum(b.meta["states_resumed_from_chunks"].values()) >= 1
    for k in advice.ARRAY_KEYS:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    stamp = (out / "truth.npz").stat().st_mtime_ns
    advice.generate_truth(advice.TruthConfig(**cfg), progress=False)  # same settings: reused as is
    assert (out / "truth.npz").stat().st_mtime_ns == stamp
    with pytest.raises(ConfigError, match=r"fields \['num_rollouts'\] differ"):
        advice.generate_truth(advice.TruthConfig(**{**cfg, "num_rollouts": 2}), progress=False)


def test_bad_truth_sets_are_named(truth_dir, tmp_path):
    import shutil

    cut = tmp_path / "cut"
    shutil.copytree(truth_dir, cut)
    with np.load(cut / "truth.npz") as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(cut / "truth.npz", **{k: (v[:4] if k == "effects" else v) for k, v in arrays.items()})
    with pytest.raises(ConfigError, match=r"truncated: meta.json says states=6 but effects has 4 rows"):
        advice.load_truth(cut)
    np.savez(cut / "truth.npz", **{k: v[:0] for k, v in arrays.items()})
    meta = json.loads((cut / "meta.json").read_text())
    (cut / "meta.json").write_text(json.dumps({**meta, "states": 0}))
    with pytest.raises(ConfigError, match="is empty"):
        advice.load_truth(cut)
    with pytest.raises(FileNotFoundError, match="no meta.json and truth.npz"):
        advice.load_truth(tmp_path / "missing")
    # the recipe refuses a damaged set that it would reuse, before any work
    cfg = recipe_cfg(**{"scenarios": ["highway"], "truth.out": str(cut), "doc": str(tmp_path / "a.md"),
                        **{f"truth.{k}": v for k, v in TINY.items() if k != "scenario"}})
    with pytest.raises(ConfigError, match="is empty"):
        advice_report.run(cfg, "test")
    assert not (tmp_path / "a.md").exists()


# ------------------------------------------------------------------------- recipe

def recipe_cfg(**over):
    from omegaconf import OmegaConf

    from gapl.config import load_recipe_config

    cfg = OmegaConf.to_container(load_recipe_config(ROOT / "recipes" / "config" / "advice_report.yaml"), resolve=True)
    cfg.pop("hydra")
    for key, value in over.items():
        node = cfg
        *parents, last = key.split(".")
        for p in parents:
            node = node[p]
        node[last] = value
    return cfg


def save_tiny_grounder(path, scenario, n=5):
    from gapl.grounder.model import GrounderConfig, build_grounder
    from gapl.grounder.train import save_grounder

    torch.manual_seed(0)
    save_grounder(path, build_grounder(GrounderConfig(n_vehicles=n, d_model=16, n_heads=2)),
                  {"scenario": scenario, "features": list(FEATURES)})
    return str(path)


def test_recipe_truth_section_has_truth_config_defaults():
    cfg = recipe_cfg()["truth"]
    assert cfg["out"] == "artifacts/advice/{scenario}-k{num_rollouts}-l{horizon}-s{seed}"
    defaults = advice.TruthConfig()
    for f in fields(advice.TruthConfig):
        if f.name not in ("scenario", "out"):
            assert cfg[f.name] == getattr(defaults, f.name), f.name


@pytest.mark.parametrize("over,exc,match", [
    ({"truth.num_rollouts": 0}, ConfigError, "truth.num_rollouts"),
    ({"truth.states": 0}, ConfigError, "truth.states"),
    ({"truth.policies": ["ppo"]}, ConfigError, "truth.checkpoint"),
    ({"truth.bogus": 1}, ConfigError, "truth: unknown"),
    ({"scenarios": ["mars"]}, ConfigError, "scenarios"),
    ({"grounder": "GROUNDER_OTHER_SCENARIO"}, ConfigError, r"grounder: .*scenario='merge', not 'highway'"),
    ({"grounder": "GROUNDER_OTHER_N"}, ConfigError, r"grounder: .*N=5, not 10"),
    ({"grounder": "missing.pt"}, FileNotFoundError, "grounder='missing.pt' does not exist"),
    ({"generate": False}, FileNotFoundError, "no meta.json and truth.npz"),
    ({"llm.temperature": 9}, ConfigError, "temperature=9"),
])
def test_bad_inputs_stop_before_any_work(tmp_path, over, exc, match):
    paths = {"GROUNDER_OTHER_SCENARIO": save_tiny_grounder(tmp_path / "m.pt", "merge", n=10),
             "GROUNDER_OTHER_N": save_tiny_grounder(tmp_path / "h.pt", "highway", n=5)}
    over = {k: paths.get(v, v) if isinstance(v, str) else v for k, v in over.items()}
    cfg = recipe_cfg(**{"scenarios": ["highway"], "truth.out": str(tmp_path / "truth"), "doc": str(tmp_path / "a.md"),
                        **over})
    t0 = time.time()
    with pytest.raises(exc, match=match):
        advice_report.run(cfg, "test")
    assert time.time() - t0 < 30 and not (tmp_path / "truth").exists() and not (tmp_path / "a.md").exists()


@pytest.fixture
def fake_key(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-FAKE-KEY-123")


def test_report_with_grounder_and_llm_through_an_openai_compatible_server(truth_dir, tmp_path, fake_key):
    g = save_tiny_grounder(tmp_path / "g.pt", "highway", n=5)
    with FakeOpenAI() as srv:
        cfg = recipe_cfg(scenarios=["highway"], generate=False, grounder=g, progress=False,
                         doc=str(tmp_path / "advice.md"), figures=str(tmp_path / "fig"), out=str(tmp_path / "rep"),
                         **{"truth.out": str(truth_dir), "truth.vehicles_count": 5, "llm.model": "openai/fake-model",
                            "llm.api_base": srv.api_base, "llm.cache_path": None, "llm.n_samples": 1})
        (report,) = advice_report.run(cfg, "python recipes/advice_report.py llm.model=openai/fake-model")
        assert len(srv.requests) == 6  # one prompt per truth state
    assert list(report["sources"]) == ["simulator K = 1", "grounder", "LLM openai/fake-model"]
    llm = report["sources"]["LLM openai/fake-model"]["overall"]
    assert llm["valid"] == 1.0 and llm["states"] == 6
    # the fake server answers with the offline rules: the same numbers as the default backend
    truth = advice.load_truth(truth_dir)
    from gapl.llm.evaluator import LLMConfig

    rules, ok, _ = advice.llm_effects(LLMConfig(cache_path=None, n_samples=1), truth)
    ref = advice.score_source(rules, truth, np.array(report["psi_mean"]), np.array(report["psi_std"]), ok)
    assert llm["agreement"] == ref["overall"]["agreement"] and llm["regret"] == pytest.approx(ref["overall"]["regret"])
    assert "grounder" in report["psi_stats"]
    text = (tmp_path / "advice.md").read_text()
    assert text.count("<!-- section:highway -->") == 1 and "| LLM openai/fake-model |" in text
    b = report["sources"]["grounder"]["overall"]["braking"]  # the disagreements' split, one row per source
    assert f"| grounder | {advice._pct(b['missed_go'])} / {advice._f(b['regret_missed_go'])} | " in text
    assert (tmp_path / "fig" / "highway_reliability.png").stat().st_size > 1000
    assert json.loads((tmp_path / "rep" / "report-highway.json").read_text())["truth"]["states"] == 6
    advice.update_doc(tmp_path / "advice.md", "highway", "<!-- section:highway -->\nnew\n<!-- end:highway -->\n")
    assert (tmp_path / "advice.md").read_text().count("section:highway") == 1


def test_recipe_command_line_writes_the_report_and_names_bad_input(truth_dir, tmp_path):
    g = save_tiny_grounder(tmp_path / "g.pt", "highway", n=5)
    cmd = [sys.executable, str(ROOT / "recipes" / "advice_report.py"), "scenarios=[highway]", "generate=false",
           f"grounder={g}", "llm_source=false", "progress=false", f"truth.out={truth_dir}", "truth.vehicles_count=5",
           f"doc={tmp_path / 'advice.md'}", f"figures={tmp_path / 'fig'}", f"out={tmp_path / 'rep'}"]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.startswith("highway: 6 truth states (K = 1)\n  simulator K = 1 ") and "  grounder " in res.stdout
    assert f"wrote {tmp_path / 'advice.md'}, {tmp_path / 'fig'}/ and {tmp_path / 'rep'}/" in res.stdout
    report = json.loads((tmp_path / "rep" / "report-highway.json").read_text())
    assert report["command"] == "python recipes/advice_report.py " + " ".join(cmd[2:])
    assert f"Command: `{report['command']}`" in (tmp_path / "advice.md").read_text()
    res = subprocess.run([*cmd, "scenarios=[mars]", f"doc={tmp_path / 'b.md'}"], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 2 and "error: scenarios[]='mars' is not allowed" in res.stderr
    assert not (tmp_path / "b.md").exists()


# ------------------------------------------------------------------------- planners

class _FixedGrounder:
    checkpoint = "fixed"

    def __init__(self, effects):
        self._effects = effects

    def effects(self, obs):
        return self._effects

    def psi(self, effects):
        return advice.psi_values(effects, np.zeros(4), np.ones(4))


def test_greedy_planner_picks_the_argmax_psi_of_a_fixed_table():
    from gapl.evaluation.planners import GreedyPlanner, PlannerOptions

    eff = table([[0, 2, 1, 5, -1]])[0]
    eff[3, 1] = 0.5  # FASTER has the best reward but psi 5 - 10 = -5
    p = GreedyPlanner("highway", None, PlannerOptions(), _FixedGrounder(eff), {})
    assert p.act(None, np.zeros((5, 5)), {}) == ACTION_INDEX["IDLE"]
    eff[1, 1] = 0.5
    assert p.act(None, np.zeros((5, 5)), {}) == ACTION_INDEX["LANE_RIGHT"]
    with pytest.raises(ConfigError, match="planner_options.greedy_source"):
        PlannerOptions(greedy_source="oracle")


@pytest.mark.parametrize("source", ["grounder", "llm"])
def test_greedy_and_rollout_top5_planners_on_a_live_env(tmp_path, source):
    from gapl.envs import make_gym_env
    from gapl.evaluation.planners import PlannerOptions, make_planner
    from gapl.llm.evaluator import LLMConfig

    g = save_tiny_grounder(tmp_path / "g.pt", "highway", n=5)
    env = make_gym_env("highway", vehicles_count=5)
    obs, info = env.reset(seed=3)
    opts = PlannerOptions(horizon=2, top_k=5, greedy_source=source)
    p = make_planner("greedy", scenario="highway", vehicles_count=5, options=opts, grounder=g,
                     llm_config=LLMConfig(cache_path=None, n_samples=1))
    a = p.act(env, obs, info)
    assert a == int(np.argmax(p.grounder.psi(p.effects(obs, info))))
    assert (p.llm is not None) == (source == "llm") and p.describe()["greedy_source"] == source
    r = make_planner("rollout", scenario="highway", vehicles_count=5, options=opts, grounder=g)
    assert r.llm is None and 0 <= r.act(env, obs, info) < N_ACTIONS and r.llm_counts() == (0, 0)
    env.close()
