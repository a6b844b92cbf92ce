"""gapl.grounder.report and recipes/grounder_report.py: a tiny report end to end (report.json, curves,
checkpoint, the doc section), bad input named before any data is read, the command line."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gapl.config import ConfigError
from gapl.grounder import report
from gapl.grounder.train import load_grounder

ROOT = Path(__file__).resolve().parents[2]
TINY = dict(scenario="merge", samples=50, horizon=2, vehicles_count=5, max_episode_steps=4, workers=1)


@pytest.fixture(scope="module")
def warmups(tmp_path_factory):
    """A training and a test warm-up set of independent episodes (seeds 3 and 4)."""
    from gapl.effects.warmup import WarmupConfig, generate_warmup

    root = tmp_path_factory.mktemp("warmups")
    for name, seed in (("train", 3), ("test", 4)):
        generate_warmup(WarmupConfig(seed=seed, out=str(root / name), **TINY), progress=False)
    return root / "train", root / "test"


def report_cfg(warmups, tmp_path, **over) -> dict:
    cfg = {"scenario": "merge", "data": str(warmups[0]), "test_data": str(warmups[1]), "sizes": [0, 25, 50],
           "archs": ["transformer", "mlp"], "out": str(tmp_path / "out"), "doc": str(tmp_path / "grounder.md"),
           "checkpoint": str(tmp_path / "g" / "grounder.pt"), "progress": False,
           "model": {"d_model": 16, "n_heads": 2, "n_layers": 1, "dropout": 0.0},
           "train": {"lr": 1e-3, "batch_size": 4, "max_epochs": 2, "patience": 2, "val_fraction": 0.3, "seed": 0}}
    return {**cfg, **over}


def test_tiny_report_writes_every_output_and_replaces_its_doc_section(warmups, tmp_path):
    cfg = report_cfg(warmups, tmp_path)
    results = report.run(cfg, "python recipes/grounder_report.py scenario=merge")
    assert list(results["sizes"]) == ["0", "25", "50"] and list(results["sizes"]["0"]) == ["transformer"]
    assert set(results["sizes"]["50"]) == {"training mean", "transformer", "mlp"}
    assert results["test_seed"] == 4 and results["data"]["seed"] == 3 and results["test_states"] == 10
    assert json.loads((tmp_path / "out" / "report.json").read_text()) == json.loads(json.dumps(results))
    assert (tmp_path / "out" / "curves_mlp_25.png").is_file() and (tmp_path / "out" / "curves_transformer_50.png").is_file()
    _, meta = load_grounder(cfg["checkpoint"], scenario="merge", n_vehicles=5)
    assert meta["test_metrics"] == results["sizes"]["50"]["transformer"]["metrics"]
    text = (tmp_path / "grounder.md").read_text()
    assert text.startswith("# Grounder accuracy\n") and "Command: `python recipes/grounder_report.py scenario=merge`" in text
    assert report.HEADER.splitlines()[0] in text and "| training mean |" in text
    report.write_markdown(cfg, results)  # the section is replaced, not appended
    assert (tmp_path / "grounder.md").read_text().count("<!-- section:merge -->") == 1


def test_metric_row_known_answer():
    m = {d: {"mae": 0.5, "r2": float("nan")} for d in ("reward", "energy", "comfort")}
    m["crash"] = {"mae": 0.25, "r2": 1.0, "auroc": 0.75, "brier": 0.125}
    assert report.metric_row("x", m) == ("| x | 0.500 | nan | 0.250 | 1.000 | 0.500 | nan | 0.500 | nan | 0.750 | "
                                         "0.125 |")


@pytest.mark.parametrize("over,match", [
    ({"scenario": "city"}, r"scenario='city' is not allowed; allowed values: \['highway'"),
    ({"archs": ["cnn"]}, r"archs\[\]='cnn' is not allowed; allowed values: \['transformer', 'mlp'\]"),
    ({"sizes": [-5]}, r"sizes\[\]=-5 is out of range"),
    ({"sizes": []}, r"sizes=\[\] must be a non-empty list"),
    ({"train": {"lr": 0}}, r"train.lr=0.0 is out of range; allowed values: numbers in \(0.0, 1.0\]"),
    ({"model": {"d_model": 16, "arch": "mlp"}}, r"model: unknown key\(s\) \['arch'\]"),
    ({"bogus": 1}, r"config: unknown key\(s\) \['bogus'\]"),
])
def test_bad_input_is_named_before_any_data_is_read(tmp_path, over, match):
    cfg = report_cfg((tmp_path / "no-data", tmp_path / "no-test"), tmp_path, **over)
    with pytest.raises(ConfigError, match=match):
        report.run(cfg, "test")
    assert not (tmp_path / "out").exists() and not (tmp_path / "grounder.md").exists()


def test_recipe_command_line(warmups, tmp_path):
    base = [sys.executable, str(ROOT / "recipes" / "grounder_report.py"), "scenario=merge", f"data={warmups[0]}",
            f"test_data={warmups[1]}", "sizes=[0,50]", "archs=[transformer]", f"out={tmp_path / 'out'}",
            f"doc={tmp_path / 'grounder.md'}", f"checkpoint={tmp_path / 'g.pt'}", "progress=false", "model.d_model=16",
            "model.n_heads=2", "model.n_layers=1", "train.max_epochs=2", "train.batch_size=4", "train.val_fraction=0.3"]
    res = subprocess.run(base, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip() == f"wrote {tmp_path / 'grounder.md'} and {tmp_path / 'out'}/report.json"
    command = json.loads((tmp_path / "out" / "report.json").read_text())["command"]
    assert command == "python recipes/grounder_report.py " + " ".join(base[2:])
    res = subprocess.run([*base, "archs=[cnn]"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "error: archs[]='cnn' is not allowed" in res.stderr
