"""gapl.experiments (plan, runner, report) and recipes/paper_tables.py: the plan, config errors, the report on
fake results, the command line (dry run, the tiny budget end to end)."""

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
import recipe_calls
from omegaconf import OmegaConf
from scipy import stats

from gapl.config import ConfigError, describe, load_recipe_config
from gapl.experiments import paper_tables, plan, report, runner

ROOT = Path(__file__).resolve().parents[2]


def config(tmp_path, **budget_changes):
    """The composed config as the recipe sees it (the schema of its YAML's defaults list), with tmp directories
    (and changes to the tiny budget)."""
    cfg = load_recipe_config(ROOT / "recipes" / "config" / "paper_tables.yaml")
    cfg.pop("hydra")
    cfg.budget = "tiny"
    cfg.runs, cfg.artifacts, cfg.out = str(tmp_path / "runs"), str(tmp_path / "art"), str(tmp_path / "out")
    cfg.llm.cache_path = str(tmp_path / "cache.sqlite")
    cfg.progress = False
    for k, v in budget_changes.items():
        OmegaConf.update(cfg, f"budgets.tiny.{k}", v, merge=False)
    return OmegaConf.to_container(cfg, resolve=True)


def cli(tmp_path, *extra):
    return [sys.executable, str(ROOT / "recipes" / "paper_tables.py"), "budget=tiny", f"runs={tmp_path / 'runs'}",
            f"artifacts={tmp_path / 'art'}", f"out={tmp_path / 'out'}", f"llm.cache_path={tmp_path / 'c.sqlite'}",
            *extra]


# ------------------------------------------------------------------------------------------ plan


def test_small_plan_shares_cells_chains_warmups_and_fits_two_hours(tmp_path):
    cfg = config(tmp_path)
    cfg["budget"] = "small"
    plan.validate(cfg)
    cells, tables = plan.make_plan(cfg)
    # the GAPL highway run of seed 0 is one cell for Tables 1 and 2, Fig. 3 at L = 10 and App. F's blue
    t1 = next(e for e in tables["table1"] if e["scenario"] == "highway" and e["method"] == "gapl")
    t2 = next(e for e in tables["table2"] if e["scenario"] == "highway" and e["preset"] == "gapl")
    f3 = next(e for e in tables["fig3"] if e["scenario"] == "highway" and e["length"] == 10)
    af = next(e for e in tables["appf"] if e["scenario"] == "highway" and e["config"] == "blue")
    assert t1["trains"] == t2["trains"] and len(t1["trains"]) == 3
    assert f3["trains"] == af["trains"] == t1["trains"][:2]  # sensitivity studies: seeds 0 and 1 in this budget
    t3 = {e["size"]: e for e in tables["table3"]}
    inter = next(e for e in tables["table1"] if e["scenario"] == "intersection" and e["method"] == "gapl")
    assert t3[2400]["evals"] == inter["evals"][:2]
    assert cells[t3[0]["trains"][0]].meta["preset"] == "wo_sim"  # size 0: no grounder
    # the warm-ups of Table 3 form a chain: each starts from the next smaller one's episodes
    arts = sorted((c for c in cells.values() if c.kind == "artifact" and c.meta["scenario"] == "intersection"
                   and c.meta["horizon"] == 10), key=lambda c: c.meta["samples"])
    assert [c.meta["samples"] for c in arts] == [800, 1200, 1800, 2400]
    for small, big in zip(arts, arts[1:]):
        assert small.key in big.deps and big.meta["seed_chunks_from"] == small.meta["warmup"]
    # every training cell waits for its artifact; trained evaluations for their training run
    for c in cells.values():
        if c.kind == "train":
            assert any(cells[d].kind == "artifact" for d in c.deps)
            assert c.config["ppo"]["total_frames"] == 4096 and c.config["resume"] is True
        if c.kind == "eval" and c.meta["train"]:
            assert c.deps == (c.meta["train"],) and c.config["checkpoint"].endswith("checkpoint.pt")
    keys = plan.needed(cells, tables, list(plan.TABLES))
    kinds = [cells[k].kind for k in keys]
    assert kinds == sorted(kinds, key=["artifact", "train", "eval", "score"].index)
    # Table 1's shaped return: seed s of every method scored by the GAPL run of the same scenario and seed s
    for e in tables["table1"]:
        gapl = next(g for g in tables["table1"] if g["scenario"] == e["scenario"] and g["method"] == "gapl")
        assert len(e["scores"]) == len(e["evals"]) == 3
        for ev, sc, run in zip(e["evals"], e["scores"], gapl["trains"]):
            assert cells[sc].kind == "score" and cells[sc].deps == (ev, run)
            assert cells[sc].config["checkpoint"] == str(cells[run].dir / "checkpoint.pt")
            assert cells[sc].config["episodes"] == str(cells[ev].dir / "episodes.jsonl")
    assert not any("scores" in e for t in ("table2", "table3", "fig3", "appf") for e in tables[t])
    est = plan.estimate(cells, keys, cfg)
    assert est["to_run"] == len(keys) == len(cells)
    assert est["serial_s"] == pytest.approx(sum(est[f"{k}_s"] for k in ("artifact", "train", "eval", "score")))
    assert est["wall_s"] == pytest.approx(est["serial_s"] / cfg["estimate"]["parallel_speedup"])
    # the 2-hour goal: the model says ~1.5 h; the measured run is in docs/paper_tables.md
    assert est["wall_s"] < 1.75 * 3600, est
    # only Table 4: Table 1's evaluations of its scenarios and what they need, nothing else
    t4 = plan.needed(cells, tables, ["table4"])
    assert all(cells[k].meta["scenario"] in ("roundabout", "intersection") for k in t4)
    assert not any(cells[k].kind == "train" and cells[k].meta["preset"] in ("wo_llm",) for k in t4)


def test_small_plan_env_sensitivity_reuses_table1_runs_and_trains_over_the_grid(tmp_path):
    cfg = config(tmp_path)
    cfg["budget"] = "small"
    plan.validate(cfg)
    cells, tables = plan.make_plan(cfg)
    entries = tables["envsens"]
    grid = cfg["budgets"]["small"]["envsens"]["grid"]
    assert grid == {"lanes_count": [2, 3, 4], "vehicles_density": [2, 3]}
    methods = ["gapl", "ppo", "idm_mobil", "rollout", "gapl_grid", "ppo_grid"]
    assert [e["method"] for e in entries] == [m for m in methods for _ in range(6)]
    assert [e["cell"] for e in entries[:6]] == [{"lanes_count": lanes, "vehicles_density": d} for lanes in (2, 3, 4)
                                                 for d in (2, 3)]
    t1 = {e["method"]: e for e in tables["table1"] if e["scenario"] == "highway"}
    art = next(c for c in cells.values() if c.kind == "artifact" and c.meta["scenario"] == "highway"
               and c.meta["samples"] == 2400 and c.meta["horizon"] == 10 and not c.config["env"]["grid"])
    for e in entries:
        assert len(e["evals"]) == 1  # one seed in this budget
        ev = cells[e["evals"][0]]
        assert ev.config["env_shift"] is True and ev.config["env"]["knobs"] == e["cell"]
        assert ev.config["episodes"] == 2 and ev.key.startswith("eval/highway/envsens/")
        if e["method"] in ("gapl", "ppo"):  # Table 1's seed-0 runs, trained at the tables' configuration
            assert e["trains"] == t1[e["method"]]["trains"][:1] and ev.deps == tuple(e["trains"])
        elif e["method"] == "rollout":  # Table 1's grounder
            assert ev.deps == (art.key,) and ev.config["grounder"] == art.meta["grounder"]
        elif e["method"] == "idm_mobil":
            assert ev.deps == ()
        else:  # trained over the grid, with a warm-up and grounder drawn over it
            run = cells[e["trains"][0]]
            assert run.config["env"]["grid"] == grid and run.meta["preset"] == {"gapl_grid": "gapl",
                                                                                "ppo_grid": "wo_distiller"}[e["method"]]
            grid_art = cells[run.deps[0]]
            assert grid_art.config["env"]["grid"] == grid and grid_art.config["warmup"]["out"] != art.config["warmup"]["out"]
            assert "seed_chunks_from" not in grid_art.meta  # its episodes are drawn over the grid: no smaller set to reuse
            assert art.key not in grid_art.deps and ev.config["checkpoint"] == str(run.dir / "checkpoint.pt")
    grid_runs = {k for e in entries for k in e["trains"]} - {k for e in tables["table1"] for k in e["trains"]}
    assert len(grid_runs) == 2  # gapl and ppo over the grid, seed 0
    # the sensitivity table alone: its 36 evaluations, the Table 1 runs and artifacts they need, two grid runs
    keys = plan.needed(cells, tables, ["envsens"])
    assert sum(cells[k].kind == "eval" for k in keys) == 36 and sum(cells[k].kind == "train" for k in keys) == 4


CONFIG_ERRORS = [
    ("budget=huge", "budget='huge' is not allowed; allowed values: ['tiny', 'small', 'paper']"),
    ("tables=[table1,table9]", "tables[]='table9' is not allowed"),
    ("budgets.tiny.seeds=[]", "budgets.tiny.seeds=[] must be a non-empty list"),
    ("budgets.tiny.table1.methods=[gapl,cadet]", "budgets.tiny.table1.methods[]='cadet' is not allowed"),
    ("budgets.tiny.table4.scenarios=[highway]", "must be one of Table 1's scenarios"),
    ("weight_configs.red=[0.5,0.5,0.5]", "must sum to 1"),
    ("~weight_configs.blue", "weight_configs lacks 'blue'"),
    ("+budgets.tiny.train_overrides.ppo.nope=1", "recipes/gapl_ppo.py has no config field 'ppo.nope'"),
    ("budgets.tiny.envsens.grid_methods=[rollout]", "budgets.tiny.envsens.grid_methods[]='rollout' is not allowed"),
    ("budgets.tiny.envsens.scenario=merge", "budgets.tiny.envsens.scenario='merge' is not allowed"),
    ("budgets.tiny.envsens.grid={lanes_count:[2,5]}", "budgets.tiny.envsens.grid: cell {'lanes_count': 5, "
     "'vehicles_density': 2}: lanes_count=5 is not allowed"),
]


@pytest.mark.parametrize("changes,train_cpus", [
    ({"num_envs": 4}, 2),  # multi_sync: 2 env worker processes
    ({"num_envs": 1}, 1),  # one env worker process; the main process waits while it steps
    ({"num_envs": 4, "train_overrides": {"collector": {"kind": "single"}}}, 4),  # ParallelEnv(4): 4 env processes
    ({"num_envs": 1, "train_overrides": {"collector": {"kind": "single"}}}, 1),  # in the main process
])
def test_a_cell_declares_the_cpus_its_processes_use(tmp_path, changes, train_cpus):
    """A training cell's Ray task holds as many CPUs as its env worker processes (two runs of 2 worker
    processes each are not put side by side on a 2-core machine), an artifact its 2 warm-up workers, the
    others one."""
    cfg = config(tmp_path, frames_per_batch=64, **changes)
    cfg["tables"], cfg["workers"] = ["table1"], 2
    cells, _ = plan.make_plan(plan.validate(cfg))
    got = {(c.kind, runner.cell_cpus(c, runner.cell_threads(2))) for c in cells.values()}
    assert got == {("artifact", 2), ("train", train_cpus), ("eval", 1), ("score", 1)}


def test_config_errors_before_any_work_on_the_command_line(tmp_path):
    override, match = CONFIG_ERRORS[0]
    res = subprocess.run(cli(tmp_path, override), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and match in res.stderr, res.stderr[-2000:]
    assert not (tmp_path / "runs").exists() and not (tmp_path / "art").exists()


@pytest.mark.parametrize("override,match", CONFIG_ERRORS[1:])
def test_config_errors_before_any_work(tmp_path, override, match):
    """What recipes/paper_tables.py's main does, in this process: its composed config (recipe_calls), checked by
    PaperTablesConfig.from_dict, then paper_tables.run; a ConfigError is its exit status 2."""
    cmd = cli(tmp_path, override)
    with pytest.raises(ConfigError) as err:
        paper_tables.run(plan.PaperTablesConfig.from_dict(recipe_calls.values("paper_tables", *cmd[2:])),
                         "python recipes/paper_tables.py " + " ".join(cmd[2:]))
    assert match in str(err.value)
    assert not (tmp_path / "runs").exists() and not (tmp_path / "art").exists()


def test_the_yaml_writes_no_default_and_hydra_composes_the_typed_defaults(tmp_path):
    body = OmegaConf.to_container(OmegaConf.load(ROOT / "recipes" / "config" / "paper_tables.yaml"))
    assert set(body) == {"defaults", "hydra"} and body["defaults"] == [plan.SCHEMA_NAME, "_self_"]
    composed = load_recipe_config(ROOT / "recipes" / "config" / "paper_tables.yaml")
    composed.pop("hydra")
    composed = OmegaConf.to_container(composed, resolve=True)
    typed = plan.PaperTablesConfig.from_dict({})
    assert composed == typed.to_dict() and typed.out == "docs/results/small" and typed.runs == "runs/paper/small"
    assert plan.validate(composed) == typed
    for name in plan.BUDGETS:  # the budgets' values are written once, in BUDGET_DEFAULTS
        assert composed["budgets"][name] == plan.BUDGET_DEFAULTS[name]
    missing = [name for name, _, doc in describe(plan.PaperTablesConfig) if not doc]
    assert missing == []


@pytest.mark.parametrize("change,match", [
    (lambda c: c["budgets"]["tiny"].pop("frames"), r"budgets.tiny lacks \['frames'\]; every budget sets"),
    (lambda c: c["budgets"]["tiny"]["envsens"].pop("grid"), r"budgets.tiny.envsens lacks \['grid'\]"),
    (lambda c: c["budgets"]["tiny"].update(frame=1), r"budgets.tiny: unknown key\(s\) \['frame'\]"),
    (lambda c: c["budgets"].update(huge={}), r"budgets: unknown key\(s\) \['huge'\]"),
    (lambda c: c.update(nope=1), r"config: unknown key\(s\) \['nope'\]"),
    (lambda c: c["budgets"]["paper"].update(num_envs=100), r"budgets.paper.num_envs=100 is out of range"),
    (lambda c: c["budgets"]["tiny"].update(frames=16), r"budgets.tiny.frames=16 is out of range; allowed values: "
                                                       r"integers in \[32, inf\]"),
    (lambda c: c["budgets"]["tiny"].update(num_envs=3), "budgets.tiny.frames_per_batch=32 must be a multiple of "
                                                        "budgets.tiny.num_envs=3"),
    (lambda c: c["budgets"]["tiny"]["table3"].update(sizes=[0]), "table3.sizes and paper_sizes must be non-empty"),
    (lambda c: c["budgets"]["tiny"]["appf"].update(configs=["pink"]), r"budgets.tiny.appf.configs\[\]='pink'"),
    (lambda c: c["estimate"]["episode_steps"].pop("merge"), "estimate.episode_steps lacks scenario 'merge'"),
    (lambda c: c["estimate"].update(parallel_speedup=0), "estimate.parallel_speedup=0.0 is out of range"),
    (lambda c: c["case_study"].update(methods=["cadet"]), r"case_study.methods\[\]='cadet' is not allowed"),
    (lambda c: c["cluster"].update(address="nowhere"), "cluster.address='nowhere' is not a Ray address"),
    (lambda c: c.update(workers=0), r"workers=0 is out of range"),
    (lambda c: c["method_labels"].update(cadet="Cadet"), r"method_labels: unknown key\(s\) \['cadet'\]"),
])
def test_typed_config_errors_name_the_dotted_field(tmp_path, change, match):
    cfg = config(tmp_path)
    change(cfg)
    with pytest.raises(ConfigError, match=match):
        plan.validate(cfg)


def test_dry_run_prints_the_plan_and_every_command_and_runs_nothing(tmp_path):
    res = subprocess.run(cli(tmp_path, "dry_run=true"), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.splitlines()
    assert lines[0].startswith("paper_tables budget=tiny tables=['table1', 'table2', 'table3', 'fig3', 'appf', "
                               "'table4', 'envsens']: 12 cells, 12 to run (estimated ")
    cells = [line for line in lines[1:] if line.startswith("  todo ")]
    assert len(cells) == len(lines) - 1 == 12
    kinds = [line.split()[1].split("/")[0] for line in cells]
    assert kinds == sorted(kinds, key=["artifact", "train", "eval", "score"].index)
    assert all("python recipes/" in line for line in cells)
    assert "warm-up and grounder stages only" in cells[0]
    assert any(" python recipes/shaped_return.py episodes=" in line for line in cells)
    shifted = [line for line in cells if "/envsens/" in line.split()[1]]  # the sensitivity table: 2 cells, no training
    assert len(shifted) == 2 and all("env_shift=true" in line and "planner=idm_mobil" in line for line in shifted)
    assert not (tmp_path / "runs").exists() and not (tmp_path / "art").exists() and not (tmp_path / "out").exists()
    # one table: only what it reads
    res = subprocess.run(cli(tmp_path, "dry_run=true", "tables=[table3]"), cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0 and "tables=['table3']" in res.stdout and "score/" not in res.stdout, res.stderr[-2000:]


def test_a_cell_made_with_another_config_is_refused(tmp_path):
    cfg = config(tmp_path)
    cells, tables = plan.make_plan(cfg)
    keys = plan.needed(cells, tables, ["table1"])
    cell = next(cells[k] for k in keys if cells[k].kind == "train")
    cell.dir.mkdir(parents=True)
    other = json.loads(json.dumps(cell.config))
    other["ppo"]["lr"] = 1.0
    (cell.dir / "cell.json").write_text(json.dumps({"config": other}))
    with pytest.raises(ConfigError, match=r"another config \(fields \['ppo.lr'\] differ\)"):
        plan.check_existing(cells, keys)
    # a cell made before an option existed is the same job when that option is null (off) now
    ev = next(cells[k] for k in keys if cells[k].kind == "eval")
    ev.dir.mkdir(parents=True)
    old = json.loads(json.dumps(ev.config))
    assert old.pop("shaped_from") is None
    (ev.dir / "cell.json").write_text(json.dumps({"config": old}))
    other["ppo"]["lr"] = cell.config["ppo"]["lr"]
    (cell.dir / "cell.json").write_text(json.dumps({"config": other}))
    plan.check_existing(cells, keys)
    old["shaped_from"] = "some/checkpoint.pt"  # but not when it was set
    (ev.dir / "cell.json").write_text(json.dumps({"config": old}))
    with pytest.raises(ConfigError, match=r"fields \['shaped_from'\] differ"):
        plan.check_existing(cells, keys)
    old["shaped_from"] = None
    (ev.dir / "cell.json").write_text(json.dumps({"config": old}))


def test_a_training_cell_from_before_env_reward_norm_is_reused_only_as_none(tmp_path):
    """Cells made before decision.env_reward_norm existed trained with the raw r_env (docs/decision.md)."""
    cells, tables = plan.make_plan(config(tmp_path))
    keys = plan.needed(cells, tables, ["table1"])
    train = next(cells[k] for k in keys if cells[k].kind == "train")
    art = next(cells[k] for k in keys if cells[k].kind == "artifact")
    for c in (train, art):
        old = json.loads(json.dumps(c.config))
        assert old["decision"].pop("env_reward_norm") == "running"  # today's default
        c.dir.mkdir(parents=True)
        (c.dir / "cell.json").write_text(json.dumps({"config": old}))
    # only the training cell is refused (an artifact depends on its warm-up and grounder fields only)
    with pytest.raises(ConfigError, match=r"train/merge/gapl.*\['decision.env_reward_norm'\] differ.*"
                                          r"train_overrides.decision.env_reward_norm=none"):
        plan.check_existing(cells, keys)
    cells, tables = plan.make_plan(config(tmp_path, train_overrides={"ppo": {"minibatch": 16, "epochs": 1, "d_model": 16},
                                                                   "decision": {"env_reward_norm": "none"}}))
    assert cells[train.key].config["decision"]["env_reward_norm"] == "none"
    plan.check_existing(cells, keys)


def test_cells_made_before_llm_fields_and_env_shift_existed_are_reused(tmp_path):
    """Cells whose stored config lacks fields added to the recipes since (the llm section's LLMConfig
    fields, evaluate's env_shift) ran as those fields' values today: the same job, reused."""
    cells, tables = plan.make_plan(config(tmp_path))
    keys = plan.needed(cells, tables, ["table1"])
    train = next(cells[k] for k in keys if cells[k].kind == "train")
    ev = next(cells[k] for k in keys if cells[k].kind == "eval")
    old_train = json.loads(json.dumps(train.config))
    for f in ("backoff", "extra", "max_tokens", "parse_retries", "response_format"):
        del old_train["llm"][f]
    old_eval = json.loads(json.dumps(ev.config))
    assert old_eval.pop("env_shift") is False
    for c, old in ((train, old_train), (ev, old_eval)):
        c.dir.mkdir(parents=True)
        (c.dir / "cell.json").write_text(json.dumps({"config": old}))
    plan.check_existing(cells, keys)
    old_train["llm"]["temperature"] = 0.1  # a field the old cell has, set otherwise: another job, no legacy hint
    (train.dir / "cell.json").write_text(json.dumps({"config": old_train}))
    with pytest.raises(ConfigError, match=r"fields \['llm.temperature'\] differ\); use another runs= directory or "
                                          r"delete that cell directory$"):
        plan.check_existing(cells, keys)


def test_warmup_chunks_are_reused_only_for_the_same_identity(tmp_path):
    src, dst, alien = tmp_path / "w40", tmp_path / "w80", tmp_path / "other"
    for d in (src, alien):
        (d / "chunks").mkdir(parents=True)
    (src / "warmup_config.json").write_text(json.dumps({"horizon": 10}))
    for e in range(3):
        (src / "chunks" / f"ep{e:06d}.npz").write_bytes(b"x" * (e + 1))
    assert runner.seed_chunks(str(src), str(dst)) == 3
    assert sorted(p.name for p in (dst / "chunks").iterdir()) == ["ep000000.npz", "ep000001.npz", "ep000002.npz"]
    assert runner.seed_chunks(str(src), str(dst)) == 0  # already there
    (alien / "warmup_config.json").write_text(json.dumps({"horizon": 12}))
    assert runner.seed_chunks(str(src), str(alien)) == 0  # another identity: nothing copied
    assert not list((alien / "chunks").iterdir())


# --------------------------------------------------------------------- the report on fake results

# per seed: (collision rate, ADE, FDE, env return)
FAKE = {"gapl": [(0.0, 5.0, 8.0, 20.0), (0.125, 6.0, 9.0, 18.0), (0.125, 7.0, 10.0, 22.0)],
        "world_model": [(0.25, 9.0, 12.0, 10.0), (0.375, 8.0, 14.0, 12.0), (0.5, 10.0, 13.0, 11.0)],
        "idm_mobil": [(0.25, 4.0, 6.0, 9.0), (0.375, 5.0, 7.0, 9.5), (0.5, 6.0, 8.0, 8.0)]}  # same CR, less return


def welch_p(a, b):
    na, nb = len(a), len(b)
    va, vb = stats.tvar(a), stats.tvar(b)
    se2 = va / na + vb / nb
    t = (sum(a) / na - sum(b) / nb) / math.sqrt(se2)
    df = se2**2 / ((va / na) ** 2 / (na - 1) + (vb / nb) ** 2 / (nb - 1))
    return 2 * stats.t.sf(abs(t), df)


def write_fake_results(cells, tables):
    by_eval = {}
    for e in tables["table1"]:
        for i, k in enumerate(e["evals"]):
            by_eval[k] = FAKE[e["method"]][i]
    for c in cells.values():
        seed = c.meta.get("seed", 0)
        cr, ade, fde, ret = by_eval.get(c.deps[0] if c.kind == "score" else c.key, (1.0, 1.0, 1.0, 1.0))
        if c.kind == "score":  # the shaped return: twice the env return, a known answer
            res = {"per_seed": {str(seed): {"shaped_return": 2.0 * ret}}}
        elif c.kind == "eval":
            res = {"per_seed": {str(seed): {"crashed": cr, "ade": ade, "fde": fde, "env_return": ret,
                                            "decision_ms": 2.0 + seed, "llm_calls_per_step": 0.5,
                                            "llm_prompts_per_step": 1.0}}}
        elif c.kind == "train":
            res = {"llm_calls_per_step_train": 0.25, "llm_cache_hit_rate_train": 0.5,
                   "history": [{"frames": 32, "episode_return_env": 1.0, "episode_return_shaped": -1.0,
                                "episodes": 2, "crashes": 1},
                               {"frames": 64, "episode_return_env": 3.0 + seed, "episode_return_shaped": 0.0,
                                "episodes": 2, "crashes": 0}]}
        else:
            res = {}
        c.dir.mkdir(parents=True, exist_ok=True)
        if c.kind == "eval":
            track = [[10.0 * t, 4.0] for t in range(5)]
            (c.dir / "episodes.jsonl").write_text(json.dumps({
                "planner": c.meta["planner"], "trajectory": track, "target": [[x, 0.0] for x, _ in track],
                "crashed": False, "ade": ade, "fde": fde, "steps": 4}) + "\n")
        (c.dir / "result.json").write_text(json.dumps({"wall_s": 1.0, "result": res}))


def test_report_on_fake_results_known_means_stds_and_p_values(tmp_path):
    cfg = config(tmp_path, seeds=[0, 1, 2], sensitivity_seeds=[0, 1, 2])
    cells, tables = plan.make_plan(cfg)
    write_fake_results(cells, tables)
    info = {"command": "python recipes/paper_tables.py budget=tiny", "date": "2026-01-01T00:00:00", "wall_s": 1.0,
            "ran": 0, "skipped": len(cells), "failed": {}, "cells_wall_s": 1.0 * len(cells)}
    results = report.write_report(cfg, cells, tables, list(plan.TABLES), info, Path(cfg["out"]))
    md = (Path(cfg["out"]) / "tables.md").read_text()
    t1 = results["tables"]["table1"]["merge"]
    assert t1["best_baseline"] == "world_model"  # ties with idm_mobil on CR, higher return
    gapl_cr = [100 * v[0] for v in FAKE["gapl"]]
    assert t1["methods"]["gapl"]["cr"]["mean"] == pytest.approx(1 / 12)
    assert t1["methods"]["gapl"]["cr"]["std"] == pytest.approx(stats.tstd(gapl_cr) / 100)
    for i, metric in enumerate(("cr", "ade", "fde", "reward")):
        expected = welch_p([v[i] for v in FAKE["gapl"]], [v[i] for v in FAKE["world_model"]])
        assert t1["welch"][metric]["p"] == pytest.approx(expected), metric
    # the markdown rows: CR in %, bold best per row, the best baseline named, the p-values printed
    p_cr = pt_fmt_p(welch_p([v[0] for v in FAKE["gapl"]], [v[0] for v in FAKE["world_model"]]))
    assert (f"| merge | CR [%] | **8.33 ± 7.22** | 37.50 ± 12.50 | 37.50 ± 12.50 | World model (LLMCWM-like) | "
            f"{p_cr} |") in md
    assert "|  | ADE [m] | 6.00 ± 1.00 | **5.00 ± 1.00** | 9.00 ± 1.00 |" in md
    assert "|  | Reward (env return) | **20.00 ± 2.00** | 8.83 ± 0.76 | 11.00 ± 1.00 |" in md
    assert "|  | Shaped return (GAPL run's reward) | **40.00 ± 4.00** | 17.67 ± 1.53 | 22.00 ± 2.00 |" in md
    assert t1["welch"]["shaped"]["p"] == pytest.approx(t1["welch"]["reward"]["p"])  # t is scale-invariant
    assert "9 of 9 score cells finished" in md  # 3 methods x 3 seeds
    # Table 4: decision time per step, prompts and calls, the paper's numbers where it has them
    assert "| merge | GAPL | 3.0 ± 1.0 | 1.00 ± 0.00 | 0.50 ± 0.00 | 0.25 ± 0.00 (cache hits 50 %) | — | — |" in md
    # App F: last training batch's return over seeds (3, 4, 5)
    assert results["tables"]["appf"]["merge"]["blue"]["train_env_return"]["mean"] == pytest.approx(4.0)
    # the comparison with the paper: GAPL 8.33 % vs the paper's 2.72 % on merge, inside our 95 % CI
    comp = results["paper_comparison"]["merge"]
    assert comp["paper_cr_percent"] == 2.72 and comp["level"] == "agree" and comp["ranking"] == "agree"
    assert comp["significance"] == ("agree" if t1["welch"]["cr"]["p"] < 0.05 else "disagree")
    assert comp["best_baseline"] == "world_model" and comp["gapl_success_percent"] == \
        f"{100 * t1['methods']['gapl']['success']['mean']:.2f}"
    assert "*Why:*" in md and "docs/paper_tables.md" in md and "gapl-rules/v1" in md
    for name in ("training_curves_merge.png", "fig3_rollout_length.png", "appf_training_curves.png",
                 "case_study.png"):
        assert name in results["plots"] and (Path(cfg["out"]) / name).stat().st_size > 1000
    assert json.loads((Path(cfg["out"]) / "results.json").read_text())["tables"]["table1"]["merge"]["best_baseline"] \
        == "world_model"


def pt_fmt_p(p):
    from gapl.experiments.tables import fmt_p

    return fmt_p(p)


# per (method, cell): success and crash rate of seeds 0 and 1 (progress, speed: the cell's lanes count and 10 m/s)
SENS_FAKE = {("gapl", 2): ((1.0, 0.0), (0.5, 0.5)), ("gapl", 4): ((0.5, 0.0), (0.0, 0.5)),
             ("ppo_grid", 2): ((0.0, 1.0), (0.0, 1.0)), ("ppo_grid", 4): ((1.0, 0.0), (1.0, 0.0)),
             ("idm_mobil", 2): ((0.5, 0.5), (0.5, 0.5)), ("idm_mobil", 4): ((0.25, 0.25), (0.75, 0.25))}


def test_envsens_report_on_fake_results_known_means_stds_heatmap(tmp_path):
    cfg = config(tmp_path, envsens={"scenario": "highway", "seeds": [0, 1], "eval_episodes": 1,
                                    "methods": ["gapl", "idm_mobil"], "grid_methods": ["ppo"],
                                    "grid": {"lanes_count": [2, 4], "vehicles_density": [3]}})
    plan.validate(cfg)
    cells, tables = plan.make_plan(cfg)
    write_fake_results(cells, tables)
    for e in tables["envsens"]:
        lanes = e["cell"]["lanes_count"]
        for seed, k in enumerate(e["evals"]):
            success, crashed = SENS_FAKE[(e["method"], lanes)][seed]
            res = {"per_seed": {str(seed): {"success": success, "crashed": crashed, "progress": 100.0 * lanes + seed,
                                            "mean_speed": 10.0}}}
            (cells[k].dir / "result.json").write_text(json.dumps({"wall_s": 1.0, "result": res}))
    info = {"command": "python recipes/paper_tables.py budget=tiny", "date": "2026-01-01T00:00:00", "wall_s": 1.0,
            "ran": 0, "skipped": len(cells), "failed": {}, "cells_wall_s": 1.0 * len(cells)}
    results = report.write_report(cfg, cells, tables, list(plan.TABLES), info, Path(cfg["out"]))
    sens = results["tables"]["envsens"]
    assert sens["methods"] == ["gapl", "idm_mobil", "ppo_grid"]
    assert [c["lanes_count"] for c in sens["cells"]] == [2, 4]
    g2 = sens["stats"]["gapl"]["lanes 2, density 3"]
    assert g2["success"]["mean"] == pytest.approx(0.75) and g2["success"]["std"] == pytest.approx(stats.tstd([1, 0.5]))
    assert g2["cr"]["mean"] == pytest.approx(0.25) and g2["progress"]["mean"] == pytest.approx(200.5)
    half = stats.t.ppf(0.975, 1) * stats.tstd([1, 0.5]) / math.sqrt(2)
    assert g2["success"]["ci95"] == pytest.approx([0.75 - half, 0.75 + half])
    assert sens["stats"]["ppo_grid"]["lanes 4, density 3"]["success"]["mean"] == pytest.approx(1.0)
    assert sens["stats"]["ppo_grid"]["lanes 4, density 3"]["success"]["std"] == pytest.approx(0.0)
    assert sens["train_env"]["ppo_grid"]["grid"] == {"lanes_count": [2, 4], "vehicles_density": [3]}
    assert sens["train_env"]["gapl"] == {"vehicles_count": 5, "knobs": {}} and sens["train_env"]["idm_mobil"] is None
    md = (Path(cfg["out"]) / "tables.md").read_text()
    assert "## Environment sensitivity" in md
    assert "| GAPL | 75.0 ± 35.4 | 25.0 ± 35.4 |" in md  # success [%] per cell
    assert "| PPO (trained over the grid) | 0.0 ± 0.0 | 100.0 ± 0.0 |" in md
    assert "over the grid {'lanes_count': [2, 4], 'vehicles_density': [3]}" in md
    assert "env_sensitivity.png" in results["plots"] and (Path(cfg["out"]) / "env_sensitivity.png").stat().st_size > 1000


def test_report_says_what_is_missing(tmp_path):
    cfg = config(tmp_path)
    cells, tables = plan.make_plan(cfg)
    info = {"command": "x", "date": "d", "wall_s": 0.0, "ran": 0, "skipped": 0, "failed": {}, "cells_wall_s": 0.0}
    results = report.write_report(cfg, cells, tables, ["table1"], info, Path(cfg["out"]))
    assert set(results["incomplete"]) == set(plan.TABLES) and not results["tables"]
    assert "Not generated yet: 0 of" in (Path(cfg["out"]) / "tables.md").read_text()


def test_report_only_runs_nothing_and_reports_the_missing_cells(tmp_path):
    cfg = dict(config(tmp_path), report_only=True, tables=["table1"])
    out = paper_tables.run(cfg)
    assert out["run"]["ran"] == 0 and "table1" in out["incomplete"]
    assert not (tmp_path / "art").exists()  # no warm-up, no training
    assert "Not generated yet" in (tmp_path / "out" / "tables.md").read_text()


# ---------------------------------------------------------------------------------- end to end


def test_tiny_budget_end_to_end_then_resume_skips_finished_cells(tmp_path):
    t0 = time.time()
    res = subprocess.run(cli(tmp_path), cwd=ROOT, capture_output=True, text=True, timeout=600)
    first = time.time() - t0
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    out = tmp_path / "out"
    md = (out / "tables.md").read_text()
    results = json.loads((out / "results.json").read_text())
    assert set(results["tables"]) == {"table1", "table2", "table3", "fig3", "appf", "table4", "envsens"}
    sens = results["tables"]["envsens"]  # IDM/MOBIL on highway's lanes 2 and 4 (density 2), env_shift=true
    assert sens["methods"] == ["idm_mobil"] and [c["lanes_count"] for c in sens["cells"]] == [2, 4]
    assert all(sens["stats"]["idm_mobil"][c]["cr"]["n"] == 1 for c in ("lanes 2, density 2", "lanes 4, density 2"))
    assert "env_sensitivity.png" in results["plots"] and (out / "env_sensitivity.png").stat().st_size > 1000
    assert "| IDM/MOBIL |" in md and "lanes 4, density 2" in md
    assert results["run"]["ran"] == 12 and results["run"]["skipped"] == 0  # 9 jobs + 3 shaped-return scores
    for row in ("| merge | CR [%] |", "|  | ADE [m] |", "|  | FDE [m] |", "|  | Reward (env return) |",
                "| 0 | 0 | no grounder (preset wo_sim) |", "| 60 | 24000 | gapl |", "| merge | 10 |",
                "| merge | blue (0.3, 0.6, 0.1) |", "| merge | World model (LLMCWM-like) |"):
        assert row in md, row
    t1 = results["tables"]["table1"]["merge"]
    assert set(t1["methods"]) == {"gapl", "idm_mobil", "world_model"}
    assert t1["methods"]["gapl"]["cr"]["n"] == 1 and t1["welch"]["cr"]["p"] is None  # one seed: n/a
    assert all(t1["methods"][m]["shaped"]["n"] == 1 for m in t1["methods"])  # every method scored
    scored = json.loads((tmp_path / "runs" / "score" / "merge" / "idm_mobil-s0" / "episodes.jsonl").read_text()
                        .splitlines()[0])
    assert scored["shaped_return"] is not None and scored["extra"]["shaped_from"].endswith("checkpoint.pt")
    assert "gapl-rules/v1" in md and "Compared with the paper's Table 1" in md
    assert {"case_study.png", "training_curves_merge.png"} <= set(results["plots"])
    # the evaluation records hold trajectories; the training run its checkpoint and history
    rec = json.loads((tmp_path / "runs" / "eval" / "merge" / "idm_mobil-s0" / "episodes.jsonl").read_text()
                     .splitlines()[0])
    assert rec["planner"] == "idm_mobil" and len(rec["trajectory"]) == rec["steps"] + 1
    assert list((tmp_path / "runs" / "train" / "merge").glob("gapl-*-s0/checkpoint.pt"))
    # a Ray worker process runs several cells (runner.CELLS_PER_WORKER), each in its own worker.json
    pids = [json.loads(p.read_text())["pid"] for p in (tmp_path / "runs").rglob("worker.json")]
    assert len(pids) == 12 and len(set(pids)) < len(pids)
    # a rerun reuses every finished cell and rewrites the same tables
    t0 = time.time()
    res = subprocess.run(cli(tmp_path), cwd=ROOT, capture_output=True, text=True, timeout=300)
    second = time.time() - t0
    assert res.returncode == 0, res.stderr[-3000:]
    assert "12 cells, 0 to run" in res.stdout and "0 cells run, 12 skipped" in res.stdout
    again = json.loads((out / "results.json").read_text())
    assert again["tables"]["table1"] == results["tables"]["table1"]
    assert second < first / 2, (first, second)
