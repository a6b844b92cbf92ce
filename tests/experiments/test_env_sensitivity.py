"""gapl.experiments.env_sensitivity: known answers on a fake result set, the evaluation plan, and a tiny real run."""

import json
import math

import pytest

from gapl.config import ConfigError, from_mapping
from gapl.envs.grid import PAPER_GRID, EnvGrid
from gapl.experiments.env_sensitivity import (
    SensitivityConfig,
    build_table,
    cell_label,
    evaluation_configs,
    plot_heatmap,
    result_entry,
    run,
)

CELLS = EnvGrid.from_mapping({k: list(v) for k, v in PAPER_GRID.items()}, "highway").cells()
TRAIN = {"vehicles_count": 10, "knobs": {}}


def fake_entries():
    """GAPL: success 0.5 / 0.75 on seeds 0 / 1 in every cell, CR 1 - success, progress 100 l + 10 d and
    speed 20 + l - d (known per cell); IDM/MOBIL: one seed, success = l / 4, and no (4 lanes, density 3) cell."""
    out = []
    for c in CELLS:
        lanes, d = c["lanes_count"], c["vehicles_density"]
        per = {"0": {"success": 0.5, "crashed": 0.5, "progress": 100.0 * lanes + 10 * d, "mean_speed": 20.0 + lanes - d},
               "1": {"success": 0.75, "crashed": 0.25, "progress": 100.0 * lanes + 10 * d + 2.0,
                     "mean_speed": 20.0 + lanes - d}}
        out.append({"method": "gapl", "cell": c, "per_seed": per, "train_env": TRAIN, "eval_env": None})
        if (lanes, d) != (4, 3):
            out.append({"method": "idm_mobil", "cell": c, "train_env": None, "per_seed": {
                "0": {"success": lanes / 4, "crashed": 1 - lanes / 4, "progress": 50.0, "mean_speed": 25.0}}})
    return out


def test_known_means_stds_and_intervals_per_cell():
    md, data = build_table(fake_entries(), CELLS, ["gapl", "idm_mobil"])
    s = data["stats"]["gapl"]["lanes 2, density 3"]
    assert s["success"]["mean"] == pytest.approx(0.625) and s["success"]["n"] == 2
    assert s["success"]["std"] == pytest.approx(math.sqrt(2 * 0.125**2))  # ddof 1
    half = 12.7062047 * s["success"]["std"] / math.sqrt(2)  # t_{0.975, 1}
    assert s["success"]["ci95"] == pytest.approx((0.625 - half, 0.625 + half), rel=1e-6)
    assert s["cr"]["mean"] == pytest.approx(0.375)
    assert s["progress"]["mean"] == pytest.approx(231.0) and s["speed"]["mean"] == pytest.approx(19.0)
    idm = data["stats"]["idm_mobil"]
    assert idm["lanes 3, density 2"]["success"] == {"mean": 0.75, "std": None, "n": 1, "values": [0.75], "ci95": None}
    assert "lanes 4, density 3" not in idm
    assert data["train_env"] == {"gapl": TRAIN, "idm_mobil": None}
    # the markdown: rates in %, one seed as (n=1), a missing cell n/a, both training configurations named
    assert "| method | lanes 2, density 2 | lanes 2, density 3 | lanes 3, density 2 |" in md
    success = md.split("**success [%]**")[1].split("**CR [%]**")[0]
    assert "| GAPL | 62.5 ± 17.7 |" in success
    assert success.strip().splitlines()[-1].endswith("| 100.0 (n=1) | n/a |")
    assert "GAPL: N=10, knobs=the defaults" in md and "IDM/MOBIL: not trained" in md


def test_heatmap_has_a_panel_per_method_and_metric(tmp_path):
    import matplotlib.image as mpimg

    _, data = build_table(fake_entries(), CELLS, ["gapl", "idm_mobil"])
    path = plot_heatmap(data, tmp_path / "h.png")
    img = mpimg.imread(path)
    assert img.shape[0] > 200 and img.shape[1] > 800  # 2 rows x 4 columns of panels


def test_result_entry_reads_an_evaluation_summary():
    summary = {"per_seed": {"0": {"success": 1.0, "crashed": 0.0, "progress": 10.0, "mean_speed": 20.0, "ade": 3.0}},
               "train_env": TRAIN, "eval_env": {"vehicles_count": 10, "knobs": {"lanes_count": 2}}, "n_episodes": 4}
    e = result_entry("ppo", {"lanes_count": 2}, summary)
    assert e["per_seed"] == {"0": {"success": 1.0, "crashed": 0.0, "progress": 10.0, "mean_speed": 20.0}}
    assert e["train_env"] == TRAIN and e["eval_env"]["knobs"] == {"lanes_count": 2} and e["n_episodes"] == 4


def test_plan_is_methods_by_cells_with_env_shift(tmp_path):
    cfg = from_mapping(SensitivityConfig, {"gapl_checkpoint": "g/s{seed}/checkpoint.pt", "ppo_checkpoint": "p.pt",
                                           "grounder": "gr.pt", "seeds": [0, 1], "out": str(tmp_path)})
    plan = evaluation_configs(cfg)
    assert len(plan) == 4 * 6
    assert [m for m, _, _ in plan[::6]] == ["gapl", "ppo", "idm_mobil", "rollout"]
    for method, cell, ev in plan:
        assert ev["env_shift"] is True and ev["env"]["knobs"] == cell and ev["seeds"] == [0, 1]
        assert ev["out"] == str(tmp_path / method / cell_label(cell).replace(", ", "-").replace(" ", ""))
    assert plan[0][2]["checkpoint"] == "g/s{seed}/checkpoint.pt" and plan[6][2]["checkpoint"] == "p.pt"
    assert plan[18][2]["planner"] == "rollout" and plan[18][2]["grounder"] == "gr.pt"


@pytest.mark.parametrize("mapping,match", [
    ({}, "methods has 'gapl': it needs gapl_checkpoint"),
    ({"methods": ["idm_mobil", "fancy"]}, "methods\\[\\]='fancy'"),
    ({"methods": ["idm_mobil"], "grid": {"lanes_count": [2, 7]}}, "lanes_count=7"),
    ({"methods": ["idm_mobil"], "scenario": "merge"}, "scenario='merge'"),
    ({"methods": ["idm_mobil"], "seeds": [1, 1]}, "distinct"),
])
def test_bad_configs_name_the_field(mapping, match):
    with pytest.raises(ConfigError, match=match):
        from_mapping(SensitivityConfig, mapping)


def test_tiny_real_run_writes_table_and_heatmap(tmp_path):
    res = run({"methods": ["idm_mobil"], "grid": {"lanes_count": [2, 4], "vehicles_density": [3]}, "episodes": 1,
               "max_steps": 2, "vehicles_count": 5, "out": str(tmp_path)})
    assert [(e["method"], e["cell"]) for e in res["entries"]] == [
        ("idm_mobil", {"lanes_count": 2, "vehicles_density": 3}), ("idm_mobil", {"lanes_count": 4, "vehicles_density": 3})]
    summary = json.loads((tmp_path / "idm_mobil" / "lanes4-density3" / "summary.json").read_text())
    assert summary["env_shift"] is True and summary["eval_env"]["knobs"] == {"lanes_count": 4, "vehicles_density": 3}
    # each cell's episodes ran on its own road (one process evaluates both: nothing carries over)
    first = {c: json.loads((tmp_path / "idm_mobil" / c / "episodes.jsonl").read_text().splitlines()[0])
             for c in ("lanes2-density3", "lanes4-density3")}
    assert first["lanes2-density3"]["env_seed"] == first["lanes4-density3"]["env_seed"]
    assert first["lanes2-density3"]["trajectory"] != first["lanes4-density3"]["trajectory"]
    assert (tmp_path / "env_sensitivity.png").stat().st_size > 0
    assert "IDM/MOBIL" in (tmp_path / "env_sensitivity.md").read_text()
    results = json.loads((tmp_path / "results.json").read_text())
    assert len(results["entries"]) == 2 and results["cells"][1] == {"lanes_count": 4, "vehicles_density": 3}
    # a second run reuses the finished evaluations
    mtime = (tmp_path / "idm_mobil" / "lanes2-density3" / "summary.json").stat().st_mtime_ns
    run({"methods": ["idm_mobil"], "grid": {"lanes_count": [2, 4], "vehicles_density": [3]}, "episodes": 1,
         "max_steps": 2, "vehicles_count": 5, "out": str(tmp_path)})
    assert (tmp_path / "idm_mobil" / "lanes2-density3" / "summary.json").stat().st_mtime_ns == mtime
