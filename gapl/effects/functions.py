"""Instantaneous effect functions G = {g_r, g_p, g_e, g_c} and their trajectory aggregation.

Paper, "Simulation-based Effect Grounder", Eq. (GRO four) and Eq. (g_defs). One effect vector
``o = (o_R, o_P, o_E, o_C)`` always has this order (``EFFECT_NAMES``).

Per decision step ``l`` of a rollout:

* ``g_r = r_l``: the env reward of that step.
* ``g_p = p_l``: the simulator's crash indicator, ``1.0`` if the ego is crashed after the step.
* ``g_e = ||u_l||^2`` with ``u = (acceleration [m/s^2], steering [rad])``: the ego's low-level
  command, read from highway-env's ``vehicle.action`` after the step (the command its
  controller applied on the last simulation frame of the decision step).
* ``g_c = (acc_l - acc_{l-1})^2``: squared change of the commanded acceleration between
  consecutive decision steps ``[(m/s^2)^2]``; ``acc_{-1}`` is the ego's acceleration in the
  source state, before the rollout starts.
* On the step where the ego crashes, ``g_e`` and ``g_c`` reuse the previous command (highway-env
  replaces the command of a crashed vehicle with an artificial full stop; see
  :func:`step_effects`).

Trajectory level, over the ``L`` steps that were executed:

* ``o_R = sum_l gamma^l g_r``  (discounted reward)
* ``o_P = 1 - prod_l (1 - g_p)``  (probability of at least one crash)
* ``o_E = sum_l g_e``
* ``o_C = sum_l g_c``

Sign convention (used everywhere in gapl): ``o_C`` is a positive *discomfort* (jerk) sum, larger
is worse. The paper's prompt defines comfort as the *negative* sum; the LLM stage converts its
answers to this convention.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

EFFECT_NAMES: tuple[str, ...] = ("reward", "crash", "energy", "comfort")
N_EFFECTS: int = len(EFFECT_NAMES)


def ego_control(vehicle: Any) -> tuple[float, float]:
    """Return the ego's current low-level command ``(acceleration, steering)`` as floats."""
    action = getattr(vehicle, "action", None) or {}
    return float(action.get("acceleration", 0.0)), float(action.get("steering", 0.0))


def step_effects(
    reward: float,
    crashed: bool,
    acceleration: float,
    steering: float,
    prev_acceleration: float,
    prev_steering: float = 0.0,
) -> np.ndarray:
    """The four instantaneous effects ``(g_r, g_p, g_e, g_c)`` of one decision step.

    On a step that ends crashed, highway-env overwrites the ego's command with an artificial
    stop (``acceleration = -speed``, erratic steering): a simulator artefact, not control effort.
    That step's ``g_e`` and ``g_c`` use the previous step's command instead; the crash itself is
    what ``g_p`` measures.
    """
    if crashed:
        acceleration, steering = prev_acceleration, prev_steering
    return np.array(
        [
            float(reward),
            1.0 if crashed else 0.0,
            acceleration**2 + steering**2,
            (acceleration - prev_acceleration) ** 2,
        ],
        dtype=np.float64,
    )


def aggregate_effects(steps: np.ndarray | Sequence[Sequence[float]], gamma: float) -> np.ndarray:
    """Aggregate per-step effects ``[T, 4]`` into one trajectory effect ``[4]``.

    ``o_R = sum gamma^l g_r``, ``o_P = 1 - prod (1 - g_p)``, ``o_E = sum g_e``, ``o_C = sum g_c``.
    ``g_p`` may be a probability in ``[0, 1]`` (not only a 0/1 indicator).
    """
    steps = np.asarray(steps, dtype=np.float64).reshape(-1, N_EFFECTS)
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma={gamma!r} is out of range; allowed values: numbers in (0, 1]")
    discounts = gamma ** np.arange(steps.shape[0])
    return np.array(
        [
            float(np.sum(discounts * steps[:, 0])),
            float(1.0 - np.prod(1.0 - steps[:, 1])),
            float(np.sum(steps[:, 2])),
            float(np.sum(steps[:, 3])),
        ],
        dtype=np.float64,
    )
