"""gapl.envs.grid: an env that draws its (lanes, density) cell per episode from a seeded generator, applies it
before highway-env's reset, and reports it in the info and the TorchRL td."""

import math

import numpy as np
import pytest
import torch

from gapl.config import ConfigError
from gapl.envs import make_env, make_gym_env
from gapl.envs.grid import PAPER_GRID, EnvGrid, finished_episode_cells

GRID = {"lanes_count": [2, 3, 4], "vehicles_density": [2, 3]}


def implied_densities(env):
    """The vehicles density each other vehicle's spawn gap implies: highway-env places vehicle i at
    ``offset * U(0.9, 1.1)`` beyond the farthest one so far, ``offset = (12 + v_i) exp(-5/40 lanes) / density``."""
    core = env.unwrapped
    lanes = len(core.road.network.graph["0"]["1"])
    xs = [float(v.position[0]) for v in core.road.vehicles]
    out = []
    for i in range(1, len(xs)):
        gap = xs[i] - max(xs[:i])
        out.append((12.0 + float(core.road.vehicles[i].speed)) * math.exp(-5 / 40 * lanes) / gap)
    return np.asarray(out)


def draws(seed, resets=30):
    env = make_gym_env("highway", vehicles_count=5, grid=GRID)
    cells = [int(env.reset(seed=seed)[1]["grid_cell"])]
    cells += [int(env.reset()[1]["grid_cell"]) for _ in range(resets - 1)]
    env.close()
    return cells


def test_grid_cells_are_the_product_in_order():
    grid = EnvGrid.from_mapping(GRID, "highway", vehicles_count=5)
    assert grid.cells() == [{"lanes_count": lanes, "vehicles_density": d} for lanes in (2, 3, 4) for d in (2, 3)]
    assert grid.to_mapping() == GRID and EnvGrid.from_mapping(grid, "highway") == grid
    assert {k: list(v) for k, v in PAPER_GRID.items()} == GRID


def test_thirty_seeded_resets_draw_every_cell_and_each_road_is_the_drawn_one():
    env = make_gym_env("highway", vehicles_count=5, grid=GRID)
    cells = env.grid.cells()
    seen = []
    for k in range(30):
        obs, info = env.reset(seed=11) if k == 0 else env.reset()
        cell = cells[int(info["grid_cell"])]
        seen.append(int(info["grid_cell"]))
        core = env.unwrapped
        assert obs.shape == (5, 5)
        assert core.config["lanes_count"] == cell["lanes_count"] == int(info["grid_lanes_count"])
        assert core.config["vehicles_density"] == cell["vehicles_density"] == pytest.approx(float(info["grid_vehicles_density"]))
        assert len(core.road.network.graph["0"]["1"]) == cell["lanes_count"] == int(info["lanes_count"])
        d = implied_densities(env)
        assert len(d) == core.config["vehicles_count"]
        assert (d >= cell["vehicles_density"] / 1.1 - 1e-9).all() and (d <= cell["vehicles_density"] / 0.9 + 1e-9).all()
        if k < 3:  # a step keeps the episode's cell
            _, _, _, _, info = env.step(1)
            assert int(info["grid_cell"]) == seen[-1]
    assert sorted(set(seen)) == list(range(6))
    env.close()


def test_the_draws_are_a_function_of_the_seed():
    a = draws(11)
    assert draws(11) == a and draws(12) != a
    # a reset with a seed restarts the sequence: the evaluation's per-episode seeds give per-episode cells
    env = make_gym_env("highway", vehicles_count=5, grid=GRID)
    firsts = [int(env.reset(seed=s)[1]["grid_cell"]) for s in (11, 12, 11)]
    assert firsts[0] == firsts[2] == a[0]
    env.close()


def test_torchrl_env_carries_the_cell_and_logs_it_per_episode():
    env = make_env("highway", vehicles_count=5, grid={"lanes_count": [2, 4]}, seed=3, duration=3)
    torch.manual_seed(0)  # rollout's random actions come from torch's RNG: the same actions both times
    td = env.rollout(14, break_when_any_done=False)
    assert td["observation"].shape == (14, 5, 5)
    assert td["next", "grid_lanes_count"].dtype.is_floating_point is False
    per_episode = finished_episode_cells(td)
    assert len(per_episode) == int(td["next", "done"].sum()) >= 2
    assert all(c["lanes_count"] == (2, 4)[c["grid_cell"]] and c["vehicles_density"] == 1.0 for c in per_episode)
    # the same seed gives the same cells
    again = make_env("highway", vehicles_count=5, grid={"lanes_count": [2, 4]}, seed=3, duration=3)
    torch.manual_seed(0)
    assert finished_episode_cells(again.rollout(14, break_when_any_done=False)) == per_episode
    env.close()
    again.close()


@pytest.mark.parametrize("grid,knobs,scenario,match", [
    ({"lanes": [2]}, {}, "highway", "env.grid.lanes: unknown grid knob; allowed knobs: ['lanes_count', 'vehicles_density']"),
    ({"lanes_count": [2, 2]}, {}, "highway", "env.grid.lanes_count=[2, 2] has duplicates"),
    ({"lanes_count": []}, {}, "highway", "env.grid.lanes_count=[] must be a non-empty list"),
    ({"lanes_count": [2, 5]}, {}, "highway", "lanes_count=5"),
    ({"vehicles_density": [2, 9]}, {}, "highway", "vehicles_density=9"),
    ({"lanes_count": [2, 3]}, {"lanes_count": 3}, "highway", "env.grid.lanes_count and env.knobs.lanes_count=3"),
    ({"vehicles_density": [2, 3]}, {}, "merge", "grids apply to scenario 'highway'"),
    ({}, {}, "highway", "must be a non-empty mapping"),
])
def test_bad_grids_are_config_errors_before_an_env_is_built(grid, knobs, scenario, match):
    with pytest.raises(ConfigError, match=match.replace("[", r"\[").replace("]", r"\]").replace("(", r"\(")):
        make_gym_env(scenario, vehicles_count=5, grid=grid, **knobs)
