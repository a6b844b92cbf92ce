"""gapl.config's typed configs (option, from_mapping, check_config) and the main job's TrainRunConfig."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from gapl.config import ConfigError, check_config, describe, from_mapping, option, to_mapping


@dataclass(frozen=True)
class Inner:
    kind: str = option("a", "which one", choices=("a", "b"))
    workers: int = option(2, "processes", min=1, max=64)


@dataclass(frozen=True)
class Outer:
    lr: float = option(3e-4, "learning rate", min=0.0, max=1.0, min_inclusive=False)
    flag: bool = option(False, "a switch")
    cap: int | None = option(None, "a cap or none", min=1)
    name: str = option("x", "a name")
    knobs: dict = option(default_factory=dict, doc="free mapping")
    inner: Inner = field(default_factory=Inner)

    def check(self):
        if self.flag and self.cap is None:
            raise ConfigError("flag=true needs cap")


def test_defaults_and_nested_build():
    cfg = from_mapping(Outer, {"lr": 1, "inner": {"workers": 4}})
    assert cfg.lr == 1.0 and isinstance(cfg.lr, float) and cfg.inner == Inner(workers=4)
    assert to_mapping(cfg)["inner"] == {"kind": "a", "workers": 4}
    assert from_mapping(Outer, to_mapping(cfg)) == cfg


@pytest.mark.parametrize("raw,match", [
    ({"lr": 0}, r"^ppo\.lr=0\.0 is out of range; allowed values: numbers in \(0\.0, 1\.0\]$"),
    ({"lr": "hot"}, r"ppo\.lr='hot' must be a number; allowed values: numbers in \(0\.0, 1\.0\]"),
    ({"flag": "yes"}, r"ppo\.flag='yes' is not allowed; allowed values: \[True, False\]"),
    ({"cap": 0}, r"ppo\.cap=0 is out of range; allowed values: integers in \[1, inf\]"),
    ({"cap": 1.5}, r"ppo\.cap=1\.5 must be an integer"),
    ({"inner": {"kind": "c"}}, r"ppo\.inner\.kind='c' is not allowed; allowed values: \['a', 'b'\]"),
    ({"inner": {"workers": 65}}, r"ppo\.inner\.workers=65 is out of range; allowed values: integers in \[1, 64\]"),
    ({"inner": {"wrokers": 1}}, r"ppo\.inner: unknown key\(s\) \['wrokers'\]; allowed keys: \['kind', 'workers'\]"),
    ({"lrr": 1}, r"ppo: unknown key\(s\) \['lrr'\]; allowed keys: \['cap', 'flag', 'inner', 'knobs', 'lr', 'name'\]"),
    ({"inner": 3}, r"ppo\.inner=3 must be a mapping"),
    ({"knobs": [1]}, r"ppo\.knobs=\[1\] must be a mapping"),
    ({"name": ""}, r"ppo\.name='' must be a non-empty string"),
    ({"flag": True}, r"flag=true needs cap"),
])
def test_errors_name_the_dotted_field_and_the_allowed_values(raw, match):
    with pytest.raises(ConfigError, match=match):
        from_mapping(Outer, raw, prefix="ppo")


def test_not_strict_ignores_unknown_keys_and_checks_nothing():
    cfg = from_mapping(Outer, {"lr": 5, "gone": 1}, strict=False)
    assert cfg.lr == 5
    with pytest.raises(ConfigError, match="lr=5"):
        check_config(cfg)


def test_describe_lists_every_field_with_its_doc():
    rows = {name: (default, doc) for name, default, doc in describe(Outer)}
    assert rows["inner.workers"] == (2, "processes") and rows["knobs"] == ({}, "free mapping")


# ----------------------------------------------------------------------------- the main job's config
ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]


def _hydra_compose(*overrides):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        cfg = compose("gapl_ppo", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


def test_hydra_composes_the_dataclass_defaults():
    from gapl.decision.config import TrainRunConfig

    composed = _hydra_compose("scenario=merge", "ppo.lr=0.001")
    typed = TrainRunConfig.from_dict(composed)
    assert typed == TrainRunConfig.from_dict({"scenario": "merge", "ppo": {"lr": 0.001}})
    assert typed.out == "runs/gapl_ppo/merge-gapl-s0" and typed.warmup.out == "artifacts/warmup/merge-n10"
    assert composed == typed.to_dict()


def test_load_recipe_config_equals_hydra_compose():
    from omegaconf import OmegaConf

    from gapl.config import load_recipe_config

    base = load_recipe_config(ROOT / "recipes" / "config" / "gapl_ppo.yaml")
    base.pop("hydra")
    assert OmegaConf.to_container(base, resolve=True) == _hydra_compose()


def test_the_yaml_writes_no_default():
    from omegaconf import OmegaConf

    body = OmegaConf.to_container(OmegaConf.load(ROOT / "recipes" / "config" / "gapl_ppo.yaml"))
    assert set(body) == {"defaults", "hydra"}


def test_every_field_has_a_doc():
    from gapl.decision.config import TrainRunConfig

    missing = [name for name, _, doc in describe(TrainRunConfig) if not doc and not name.startswith("llm.")]
    assert missing == []


def test_typed_config_runs_the_same_checks_as_the_dict():
    from gapl.decision.config import TrainRunConfig

    for raw, match in (({"preset": "fancy"}, "preset='fancy' is not allowed"),
                       ({"ppo": {"frames_per_batch": 30, "num_envs": 4}}, "must be a multiple of ppo.num_envs=4"),
                       ({"ppo": {"d_model": 18}}, "must be a multiple of 4"),
                       ({"decision": {"w_llm": 0.5}}, "sum to 1"),
                       ({"eval": {"every_frames": 100}}, "every_frames"),
                       ({"llm": {"max_calls": 3}, "collector": {"effects": "step"}},
                        "llm.max_calls=3 needs the LLM calls in the main process"),
                       ({"llm": {"max_cost_usd": 1.0}, "decision": {"mask_actions": True}},
                        "llm.max_cost_usd=1.0 needs the LLM calls in the main process"),
                       ({"warmup": {"horizon": 0}}, r"horizon=0 is out of range"),
                       ({"grounder": {"lr": 0}}, r"lr=0.0 is out of range")):
        with pytest.raises(ConfigError, match=match):
            TrainRunConfig.from_dict(raw)


def test_presets_are_typed():
    from gapl.decision.pipeline import PRESETS, get_preset, preset_weights

    assert list(PRESETS) == ["gapl", "wo_llm", "wo_sim", "wo_distiller"]
    gapl, wo_llm, wo_sim, plain = PRESETS.values()
    assert (gapl.uses_llm, gapl.uses_grounder, gapl.trains_distiller) == (True, True, True)
    assert wo_llm.uses_grounder and not wo_llm.uses_llm and wo_sim.uses_llm and not wo_sim.uses_grounder
    assert not plain.shapes_reward and plain.weights(0.3, 0.6, 0.1) == (0.0, 0.0, 1.0)
    assert wo_llm.weights(0.3, 0.6, 0.1) == (0.0, 0.8999999999999999, 0.1) == preset_weights("wo_llm", 0.3, 0.6, 0.1)
    assert get_preset(gapl) is gapl
    with pytest.raises(ConfigError, match=r"preset='x' is not allowed; allowed values: \['gapl', 'wo_llm'"):
        get_preset("x")


def test_shaped_reward_defaults_are_written_once():
    import inspect

    from gapl.decision.config import DecisionConfig
    from gapl.decision.pipeline import make_gapl_env
    from gapl.decision.transforms import DistillerTransform, ShapedRewardTransform
    from gapl.decision.utility import DISTILLER_ALPHA, SHAPED_REWARD_WEIGHTS

    d = DecisionConfig()
    assert d.weights == SHAPED_REWARD_WEIGHTS and d.alpha == DISTILLER_ALPHA
    sig = inspect.signature(make_gapl_env).parameters
    assert sig["weights"].default == SHAPED_REWARD_WEIGHTS and sig["alpha"].default == DISTILLER_ALPHA
    shaped = inspect.signature(ShapedRewardTransform).parameters
    assert tuple(shaped[k].default for k in ("w_llm", "w_gro", "w_env")) == SHAPED_REWARD_WEIGHTS
    assert inspect.signature(DistillerTransform).parameters["alpha"].default == DISTILLER_ALPHA
    for path in ("gapl/decision/pipeline.py", "gapl/decision/transforms.py", "gapl/decision/config.py"):
        text = (ROOT / path).read_text()
        assert "0.3, 0.6, 0.1" not in text and "= 0.9" not in text, path


def test_run_checkpoint_reads_the_stored_config(tmp_path):
    import torch

    from gapl.runs import EVAL_FIX, DamagedFileError, RunCheckpoint

    path = tmp_path / "checkpoint.pt"
    torch.save({"config": {"scenario": "merge", "preset": "wo_llm", "decision": {"w_llm": 0.3}, "gone": 1},
                "batch": 2, "frames": 64}, path)
    ck = RunCheckpoint.load(path, fix=EVAL_FIX)
    assert (ck.batch, ck.frames, ck.missing(("batch", "optim"))) == (2, 64, ["optim"])
    cfg = ck.config
    assert cfg.preset_spec.uses_grounder and not cfg.preset_spec.uses_llm
    assert cfg.decision.env_reward_norm == "none"  # a stored config without the key: the identity Nor(r_env)
    assert cfg.out == "runs/gapl_ppo/merge-wo_llm-s0"
    path.write_bytes(b"garbage")
    with pytest.raises(DamagedFileError, match="is damaged"):
        RunCheckpoint.load(path, fix=EVAL_FIX)


def test_grounder_mirror_is_on_where_the_road_is_symmetric():
    from gapl.decision.config import TrainRunConfig

    def mirror(**raw):
        cfg = TrainRunConfig.from_dict(raw)
        return cfg.grounder.use_mirror(cfg.scenario, cfg.env)

    assert mirror(scenario="highway") is True  # auto
    assert mirror(scenario="merge") is False
    assert mirror(scenario="highway", grounder={"mirror": "off"}) is False
    assert mirror(scenario="highway", env={"knobs": {"lanes_count": 4}}, grounder={"mirror": "on"}) is True
    assert mirror(scenario="highway", env={"grid": {"lanes_count": [2, 4]}}) is False  # auto: lanes vary
    with pytest.raises(ConfigError, match=r"grounder.mirror=on applies to scenarios \['highway'\].*'roundabout'"):
        TrainRunConfig.from_dict({"scenario": "roundabout", "grounder": {"mirror": "on"}})
    with pytest.raises(ConfigError, match="grounder.mirror=on needs one lanes_count"):
        TrainRunConfig.from_dict({"scenario": "highway", "grounder": {"mirror": "on"},
                                  "env": {"grid": {"lanes_count": [2, 4]}}})
    with pytest.raises(ConfigError, match=r"grounder.mirror='yes'.*allowed values: \['auto', 'on', 'off'\]"):
        TrainRunConfig.from_dict({"grounder": {"mirror": "yes"}})
    # a config stored before the option existed: its grounder was not mirrored
    stored = TrainRunConfig.from_dict({"scenario": "highway"}).to_dict()
    del stored["grounder"]["mirror"]
    assert TrainRunConfig.from_stored(stored).grounder.mirror == "off"


def test_grounder_approach_needs_one_env_configuration():
    from gapl.decision.config import TrainRunConfig

    assert TrainRunConfig.from_dict({"scenario": "intersection", "grounder": {"approach": True}}).grounder.approach
    with pytest.raises(ConfigError, match=r"grounder.approach=true needs one env configuration.*\['lanes_count'\]"):
        TrainRunConfig.from_dict({"grounder": {"approach": True}, "env": {"grid": {"lanes_count": [2, 4]}}})
    with pytest.raises(ConfigError, match="grounder.approach="):
        TrainRunConfig.from_dict({"grounder": {"approach": "yes"}})
    stored = TrainRunConfig.from_dict({"scenario": "intersection"}).to_dict()
    del stored["grounder"]["approach"]  # a config stored before the option existed: its grounder had none
    assert TrainRunConfig.from_stored(stored).grounder.approach is False
