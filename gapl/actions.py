"""The one action table every GAPL module uses.

All four scenarios run highway-env's ``DiscreteMetaAction`` with both lateral and
longitudinal meta-actions, so index ``i`` means the same manoeuvre everywhere:

=====  ============  =====================  =======================
index  highway-env   paper (Appendix B)     meaning
=====  ============  =====================  =======================
0      LANE_LEFT     Turn-Left              change to the left lane
1      IDLE          IDLE                   keep lane and speed
2      LANE_RIGHT    Turn-Right             change to the right lane
3      FASTER        Acceleration           next higher target speed
4      SLOWER        Deceleration           next lower target speed
=====  ============  =====================  =======================
"""

from __future__ import annotations

ACTION_NAMES: tuple[str, ...] = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
"""highway-env's names, in env index order."""

PAPER_ACTION_NAMES: tuple[str, ...] = (
    "Turn-Left",
    "IDLE",
    "Turn-Right",
    "Acceleration",
    "Deceleration",
)
"""The names Appendix B's prompt uses, in env index order."""

N_ACTIONS: int = len(ACTION_NAMES)

ACTION_INDEX: dict[str, int] = {name: i for i, name in enumerate(ACTION_NAMES)}


def _canon(name: str) -> str:
    return "".join(ch for ch in name.lower() if ch.isalnum())


# Every accepted spelling (case, '-', '_' and spaces ignored) -> env index.
_ALIASES: dict[str, int] = {}
for _i, (_hw, _paper) in enumerate(zip(ACTION_NAMES, PAPER_ACTION_NAMES)):
    _ALIASES[_canon(_hw)] = _i
    _ALIASES[_canon(_paper)] = _i
for _alias, _i in {
    "left": 0, "laneleft": 0, "changelaneleft": 0, "turnleft": 0,
    "right": 2, "laneright": 2, "changelaneright": 2, "turnright": 2,
    "keep": 1, "keeplane": 1, "maintain": 1, "idle": 1,
    "accelerate": 3, "speedup": 3, "faster": 3,
    "decelerate": 4, "slowdown": 4, "brake": 4, "slower": 4,
}.items():
    _ALIASES[_alias] = _i


def action_index(name: str) -> int:
    """Map any accepted action name (highway-env's or the paper's, any case) to its env index.

    >>> action_index("Turn-Left"), action_index("lane_right"), action_index("Acceleration")
    (0, 2, 3)
    """
    if not isinstance(name, str):
        raise TypeError(f"action name must be a string, got {type(name).__name__}")
    try:
        return _ALIASES[_canon(name)]
    except KeyError:
        raise ValueError(
            f"unknown action name {name!r}; allowed: {list(ACTION_NAMES)} or {list(PAPER_ACTION_NAMES)}"
        ) from None
