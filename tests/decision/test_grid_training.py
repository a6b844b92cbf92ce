"""Training over the env grid (``env.grid``): the main job draws a (lanes, density) cell per episode from its
seeds and logs it per episode; the warm-up data are drawn over the same grid, each episode's cell a function of
its reset seed."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gapl.config import ConfigError
from gapl.decision.config import TrainRunConfig
from gapl.effects import warmup as warmup_mod
from gapl.effects.warmup import WarmupConfig, generate_warmup, load_warmup
from gapl.envs.grid import PAPER_GRID, EnvGrid, seeded_cell_index

ROOT = Path(__file__).resolve().parents[2]
GRID = {k: list(v) for k, v in PAPER_GRID.items()}
GRID_ARG = "env.grid={lanes_count:[2,3,4],vehicles_density:[2,3]}"
TINY_WARMUP = dict(scenario="highway", horizon=2, vehicles_count=5, max_episode_steps=3, seed=3,
                   env={"duration": 5, "grid": GRID})


def tiny_grid_run(tmp_path, *extra):
    return [sys.executable, str(ROOT / "recipes" / "gapl_ppo.py"), "scenario=highway", f"out={tmp_path / 'run'}",
            "warmup.samples=40", "warmup.workers=1", f"warmup.out={tmp_path / 'wu'}", f"grounder.out={tmp_path / 'g'}",
            "grounder.max_epochs=2", "ppo.num_envs=2", "ppo.frames_per_batch=32", "ppo.minibatch=16", "ppo.epochs=1",
            "eval.episodes=1", f"llm.cache_path={tmp_path / 'c.sqlite'}", "progress=false", "env.vehicles_count=5",
            "ppo.d_model=16", "+env.knobs.duration=5", GRID_ARG, *extra]


def test_grid_run_draws_every_cell_logged_per_episode(tmp_path):
    res = subprocess.run(tiny_grid_run(tmp_path, "ppo.total_frames=192"), cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    cells = EnvGrid.from_mapping(GRID, "highway", vehicles_count=5).cells()
    drawn = []
    for row in history:
        assert len(row["episode_cells"]) == row["episodes"]  # one entry per finished episode
        for c in row["episode_cells"]:
            assert cells[c["grid_cell"]] == {"lanes_count": c["lanes_count"], "vehicles_density": c["vehicles_density"]}
            drawn.append(c["grid_cell"])
    assert sorted(set(drawn)) == list(range(6))  # every configuration of the paper's grid was drawn
    logged = (tmp_path / "run" / "logs").rglob("grid_episodes_cell*")
    assert {p.stem.split("cell")[-1] for p in logged} >= {str(i) for i in set(drawn)}
    # the warm-up data of the run were drawn over the same grid
    meta = json.loads((tmp_path / "wu" / "meta.json").read_text())
    assert meta["identity"]["env"]["grid"] == GRID and len(meta["episode_cells"]) == meta["episodes"]
    # the stored config keeps the grid (a resume with another grid is refused by RESUME_KEYS' env)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["frames"] == 192


def test_train_config_checks_the_grid_before_any_work():
    cfg = TrainRunConfig.from_dict({"env": {"grid": {"lanes_count": (2, 4)}}})
    assert cfg.env.grid == {"lanes_count": [2, 4]}
    assert cfg.warmup.config(cfg.scenario, cfg.env).env == {"grid": {"lanes_count": [2, 4]}}
    assert TrainRunConfig.from_dict({}).env.grid is None
    with pytest.raises(ConfigError, match=r"env\.grid\.lanes_count.*allowed|lanes_count"):
        TrainRunConfig.from_dict({"env": {"grid": {"lanes_count": [2, 5]}}})
    with pytest.raises(ConfigError, match=r"env\.grid\.speed: unknown grid knob; allowed knobs"):
        TrainRunConfig.from_dict({"env": {"grid": {"speed": [1]}}})
    with pytest.raises(ConfigError, match=r"env\.grid\.lanes_count and env\.knobs\.lanes_count"):
        TrainRunConfig.from_dict({"env": {"knobs": {"lanes_count": 3}, "grid": {"lanes_count": [2, 3]}}})
    with pytest.raises(ConfigError, match=r"env\.grid.*highway"):
        TrainRunConfig.from_dict({"scenario": "merge", "env": {"grid": {"vehicles_density": [2, 3]}}})


def test_warmup_over_a_grid_is_seeded_per_episode_and_a_prefix(tmp_path):
    small = WarmupConfig(samples=20, workers=1, out=str(tmp_path / "small"), **TINY_WARMUP)
    large = WarmupConfig(samples=45, workers=1, out=str(tmp_path / "large"), **TINY_WARMUP)
    again = WarmupConfig(samples=45, workers=1, out=str(tmp_path / "again"), **TINY_WARMUP)
    for cfg in (small, large, again):
        generate_warmup(cfg, progress=False)
    (ds, ms), (dl, ml), (da, ma) = (load_warmup(c.out) for c in (small, large, again))
    n = ds.batch_size[0]
    for key in ("observation", "effects", "effects_std", "episode", "step"):
        np.testing.assert_array_equal(ds[key].numpy(), dl[key].numpy()[:n])  # a smaller dataset is a prefix
        np.testing.assert_array_equal(dl[key].numpy(), da[key].numpy())  # the same seed, the same data
    grid = EnvGrid.from_mapping(GRID, "highway", vehicles_count=5, knobs={"duration": 5})
    expected = [seeded_cell_index(grid, warmup_mod._episode_seeds(3, e)[0]) for e in range(ml["episodes"])]
    assert ml["episode_cells"] == expected == [large.episode_cell(e) for e in range(ml["episodes"])]
    assert ms["episode_cells"] == expected[: ms["episodes"]] and len(set(expected)) > 1
    # each episode runs on the road of its cell
    for e in range(3):
        warmup_mod.run_episode(WarmupConfig(samples=5, workers=1, out=str(tmp_path / "one"), **TINY_WARMUP), e)
        env = next(v for v in warmup_mod._ENV_CACHE.values() if getattr(v, "grid", None) == grid)
        cell = grid.cells()[expected[e]]
        assert env.unwrapped.config["lanes_count"] == cell["lanes_count"]
        assert len(env.unwrapped.road.network.graph["0"]["1"]) == cell["lanes_count"]
        assert env.unwrapped.config["vehicles_density"] == cell["vehicles_density"]


def test_warmup_grid_errors_name_the_field():
    with pytest.raises(ConfigError, match=r"env\.grid\.lanes_count"):
        WarmupConfig(scenario="highway", env={"grid": {"lanes_count": "234"}})
    with pytest.raises(ConfigError, match=r"env\.grid.*highway"):
        WarmupConfig(scenario="merge", env={"grid": {"vehicles_density": [2, 3]}})
    assert WarmupConfig(scenario="highway").env_grid() is None


def test_a_bad_grid_on_the_command_line_stops_before_any_work(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "recipes" / "gapl_ppo.py"), f"out={tmp_path / 'run'}",
                          f"warmup.out={tmp_path / 'wu'}", "env.grid={lanes_count:[2,5]}"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "env.grid: cell {'lanes_count': 5}: lanes_count=5 is not allowed; allowed values: [2, 3, 4]" in res.stderr
    assert not (tmp_path / "run").exists() and not (tmp_path / "wu").exists()


def test_llm_prompt_under_a_grid_converts_y_with_each_states_lanes_count():
    """The LLM stage's prompt gives other vehicles' dy in metres with the range of the state's own cell: at a
    reset every vehicle is on a lane centre, so each dy is a multiple of the 4 m lane width."""
    from gapl.envs import make_env
    from gapl.llm.transform import LLMEffectTransform

    grid = {"lanes_count": [2, 4], "vehicles_density": [3]}
    env = make_env("highway", vehicles_count=5, grid=grid)
    stage = LLMEffectTransform("highway")  # the base knobs: highway-fast's 3 lanes
    lanes_seen = set()
    for seed in range(6):
        td = env.reset(seed=seed)
        lanes = int(td["grid_lanes_count"])
        lanes_seen.add(lanes)
        (data,) = stage.online_data(td)
        assert data["road"]["lanes"] == lanes
        assert stage.metadata_for(lanes)["features_range"]["y"] == [-4.0 * lanes, 4.0 * lanes]
        dys = [v["dy"] for v in data["vehicles"]]
        assert dys and all(abs(dy / 4.0 - round(dy / 4.0)) < 1e-3 for dy in dys), (lanes, dys)
    assert lanes_seen == {2, 4}
    env.close()
