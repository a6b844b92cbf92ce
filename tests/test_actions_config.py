import pytest

from gapl.actions import ACTION_NAMES, PAPER_ACTION_NAMES, action_index
from gapl.config import ConfigError, check_choice, check_float, check_int, deep_merge


def test_action_table_matches_highway_env():
    from highway_env.envs.common.action import DiscreteMetaAction

    assert tuple(DiscreteMetaAction.ACTIONS_ALL[i] for i in range(5)) == ACTION_NAMES


@pytest.mark.parametrize(
    "name,index",
    [("Turn-Left", 0), ("turn_left", 0), ("LANE_LEFT", 0), ("idle", 1), ("Turn-Right", 2),
     ("lane right", 2), ("Acceleration", 3), ("FASTER", 3), ("Deceleration", 4), ("slower", 4)],
)
def test_action_aliases(name, index):
    assert action_index(name) == index


def test_paper_names_map_in_order():
    assert [action_index(n) for n in PAPER_ACTION_NAMES] == [0, 1, 2, 3, 4]


def test_unknown_action_names_allowed():
    with pytest.raises(ValueError, match="allowed"):
        action_index("Jump")


def test_deep_merge_keeps_nested_keys():
    base = {"action": {"type": "DiscreteMetaAction", "target_speeds": [0, 4.5, 9]}, "duration": 13}
    merged = deep_merge(base, {"action": {"lateral": True}})
    assert merged["action"] == {"type": "DiscreteMetaAction", "target_speeds": [0, 4.5, 9], "lateral": True}
    assert base["action"] == {"type": "DiscreteMetaAction", "target_speeds": [0, 4.5, 9]}  # not mutated


def test_checks_name_field_and_allowed_values():
    with pytest.raises(ConfigError, match=r"lanes_count=7.*\[2, 3, 4\]"):
        check_choice("lanes_count", 7, (2, 3, 4))
    with pytest.raises(ConfigError, match=r"horizon=0.*\[1, inf\]"):
        check_int("horizon", 0, min_value=1)
    with pytest.raises(ConfigError, match="horizon='ten' must be an integer"):
        check_int("horizon", "ten", min_value=1)
    with pytest.raises(ConfigError, match=r"w_llm=1.5.*\[0.0, 1.0\]"):
        check_float("w_llm", 1.5, min_value=0.0, max_value=1.0)
    with pytest.raises(ConfigError, match="w_llm=nan"):
        check_float("w_llm", float("nan"), min_value=0.0, max_value=1.0)


def test_atomic_write_replaces_whole_file_with_usual_permissions(tmp_path):
    import os
    import stat

    from gapl.io import atomic_write_bytes, atomic_write_json

    target = tmp_path / "sub" / "a.json"
    atomic_write_json(target, {"x": 1})
    atomic_write_bytes(target, b'{"x": 2}')
    assert target.read_bytes() == b'{"x": 2}'
    assert [p.name for p in target.parent.iterdir()] == ["a.json"]  # no temp file left
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask
