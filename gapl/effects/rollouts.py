"""Stochastic simulator rollouts: the grounder's targets o^SIM (paper Eq. GRO four).

From a live env state and an action ``a``: clone the state, perturb the other vehicles, drive ``L``
decision steps, aggregate the instantaneous effects (:mod:`gapl.effects.functions`), and do this ``K``
times. The source env is never touched.

What the ego does after the first step (``RolloutConfig.continuation``, :data:`CONTINUATIONS`):

* ``repeat`` (the default, the paper's reading): ``a`` is repeated for all ``L`` steps, so the
  effects are those of holding the decision (ten SLOWER steps, ten lane changes);
* ``idm_mobil``: ``a`` is executed once, then highway-env's IDM/MOBIL driver
  (:class:`gapl.evaluation.planners.IDMMobilPlanner`) decides the other ``L - 1`` steps, so the
  effects are those of taking ``a`` now and then driving on as an ordinary driver would;
* ``slower``: ``a`` is executed once, then SLOWER for the other ``L - 1`` steps, so the effects are
  those of taking ``a`` now and then braking: whether the ego can still stop safely after ``a``
  (a cautious driver's reading, between holding ``a`` and handing over to IDM/MOBIL).

Perturbation ``xi`` (the other drivers' unobserved behaviour), per clone:

1. the clone's RNG is reseeded (``np_random`` of the env and its road: spawning, random choices);
2. every other vehicle with a behaviour model gets ``randomize_behavior()`` (highway-env's own
   re-draw of the IDM acceleration exponent ``DELTA``);
3. every other vehicle's IDM desired speed ``target_speed`` is scaled by ``1 + U(-j, j)``
   (``speed_jitter = j``, default 0.1).

Reseeding alone changes nothing in most scenarios (other vehicles are deterministic given their
parameters), and 1 + 2 alone gave zero spread over K = 4 rollouts on 12 of 12 random-policy
states in roundabout and in intersection; the desired-speed jitter (3) is what makes the
outcome vary there.

A rollout stops early when the clone terminates (crash, merge end, intersection arrival): the
effect sums run over the steps actually executed. Episode time limits are ignored inside a
rollout (the simulator just keeps going), so states near the end of an episode still get a full
horizon. Observations are skipped in the clone (``observe()`` is a pure read in ``sorted``
order), which makes a rollout step 15-30 % cheaper with identical dynamics.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np

from gapl.actions import ACTION_INDEX, N_ACTIONS
from gapl.config import check_choice, check_float, check_int
from gapl.effects.functions import N_EFFECTS, aggregate_effects, ego_control, step_effects

ROLLOUT_LENGTHS = (8, 10, 12, 16)
"""The paper's rollout lengths L (Appendix A, Fig. 3). Others are accepted if positive."""

CONTINUATIONS = ("repeat", "idm_mobil", "slower")
"""What the ego does after a rollout's first step (module docstring): ``repeat`` the action (the
paper), let ``idm_mobil`` drive on, or brake (``slower``)."""


@dataclass(frozen=True)
class RolloutConfig:
    """How o^SIM is produced.

    Attributes:
        horizon: ``L``, decision steps per rollout (paper: {8, 10, 12, 16}; default 10).
        num_rollouts: ``K``, rollouts per (state, action); the targets are their mean.
        gamma: discount of the reward sum (paper: ``gamma in (0, 1]``; we use PPO's 0.95).
        perturb: re-randomize the other vehicles' behaviour in each clone.
        speed_jitter: relative range of the other vehicles' desired-speed re-draw (0 disables).
        common_seeds: give rollout ``k`` of every action the same perturbation seed (common random
            numbers). Each action's effects keep their distribution; the *differences* between
            the actions of a state, which decide the advice, lose the noise of independent draws
            of the other drivers. ``False`` draws independent seeds per action.
        continuation: after the first step, ``repeat`` the action (the paper), let the ``idm_mobil``
            driver decide, or brake with ``slower`` (:data:`CONTINUATIONS`).
    """

    horizon: int = 10
    num_rollouts: int = 1
    gamma: float = 0.95
    perturb: bool = True
    speed_jitter: float = 0.1
    common_seeds: bool = False
    continuation: str = "repeat"

    def __post_init__(self):
        check_int("horizon", self.horizon, min_value=1, max_value=1000)
        check_int("num_rollouts", self.num_rollouts, min_value=1, max_value=1000)
        check_float("gamma", self.gamma, min_value=0.0, max_value=1.0, min_inclusive=False)
        check_choice("perturb", self.perturb, (True, False))
        check_float("speed_jitter", self.speed_jitter, min_value=0.0, max_value=0.5)
        check_choice("common_seeds", self.common_seeds, (True, False))
        check_choice("continuation", self.continuation, CONTINUATIONS)


def _no_observation() -> None:
    return None


def clone_env(core: Any, seed: int | None, perturb: bool = True, speed_jitter: float = 0.1) -> Any:
    """Deep-copy a highway-env ``AbstractEnv``, reseed it and (optionally) perturb other vehicles."""
    clone = copy.deepcopy(core)
    clone.observation_type.observe = _no_observation  # instance attribute: only the clone
    clone.render_mode = None
    if seed is not None:
        rng = np.random.default_rng(seed)
        clone.np_random = rng
        clone.road.np_random = rng
    if perturb:
        rng = clone.road.np_random
        for vehicle in clone.road.vehicles:
            if vehicle is clone.vehicle or not hasattr(vehicle, "randomize_behavior"):
                continue
            vehicle.randomize_behavior()
            if speed_jitter > 0 and hasattr(vehicle, "target_speed"):
                vehicle.target_speed = float(vehicle.target_speed) * (1.0 + rng.uniform(-speed_jitter, speed_jitter))
    return clone


def rollout_once(core: Any, action: int, config: RolloutConfig, seed: int | None,
                 stats: dict[str, int] | None = None) -> np.ndarray:
    """One stochastic rollout of ``action`` over ``config.horizon`` decision steps: a 4-vector.

    The first step executes ``action``; the others repeat it or follow ``config.continuation``'s driver.
    ``stats["steps"]``, if given, is increased by the number of decision steps executed.
    """
    clone = clone_env(core, seed, config.perturb, config.speed_jitter)
    driver = None
    if config.continuation == "idm_mobil":
        from gapl.evaluation.planners import IDMMobilPlanner

        driver = IDMMobilPlanner()
    prev_acc, prev_steer = ego_control(clone.vehicle)
    steps = []
    for step in range(config.horizon):
        if step == 0 or config.continuation == "repeat":
            executed = action
        elif config.continuation == "slower":
            executed = ACTION_INDEX["SLOWER"]
        else:
            executed = driver.act(clone, None, {})
        _, reward, terminated, _, _ = clone.step(executed)
        acc, steer = ego_control(clone.vehicle)
        steps.append(step_effects(reward, clone.vehicle.crashed, acc, steer, prev_acc, prev_steer))
        prev_acc, prev_steer = acc, steer
        if terminated:
            break
    if stats is not None:
        stats["steps"] = stats.get("steps", 0) + len(steps)
    return aggregate_effects(np.stack(steps), config.gamma)


def simulate_effects(
    env: Any,
    actions: int | list[int] | None = None,
    config: RolloutConfig = RolloutConfig(),
    seed: int | np.random.SeedSequence | None = None,
    stats: dict[str, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """o^SIM of each action from the env's current state.

    Args:
        env: a TorchRL env from :func:`gapl.envs.make_env`, a gym env, or a bare highway-env env.
        actions: one action index, a list, or ``None`` for all 5.
        config: horizon ``L``, ``K`` rollouts, gamma, perturbation.
        seed: seeds the clones' RNGs (reproducible targets for a given seed).
        stats: optional counters; ``stats["steps"]`` accumulates the simulated decision steps.

    Returns:
        ``(mean, std)``, each ``[len(actions), 4]`` (``[5, 4]`` by default) in
        :data:`gapl.effects.functions.EFFECT_NAMES` order; ``std`` is the spread over the ``K`` rollouts
        (zeros when ``K == 1``).
    """
    from gapl.envs import highway_core

    core = highway_core(env)
    if actions is None:
        actions = list(range(N_ACTIONS))
    elif isinstance(actions, (int, np.integer)):
        actions = [int(actions)]
    for a in actions:
        check_choice("action", int(a), range(N_ACTIONS))
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    if config.common_seeds:
        seeds = np.broadcast_to(ss.generate_state(config.num_rollouts), (len(actions), config.num_rollouts))
    else:
        seeds = ss.generate_state(len(actions) * config.num_rollouts).reshape(len(actions), config.num_rollouts)
    out = np.zeros((len(actions), config.num_rollouts, N_EFFECTS))
    for i, a in enumerate(actions):
        for k in range(config.num_rollouts):
            out[i, k] = rollout_once(core, int(a), config, int(seeds[i, k]), stats)
    return out.mean(axis=1), out.std(axis=1)
