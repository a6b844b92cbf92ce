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
