"""Planners behind one interface: GAPL's trained policies and the baselines it is compared with.

Every planner drives the gym env of :func:`gapl.envs.make_gym_env` through the 5 meta-actions of
:mod:`gapl.actions`::

    planner.reset(env, seed)            # after env.reset(); seed: per-episode planner randomness
    a = planner.act(env, obs, info)     # obs [N, F], info: gapl.envs info keys; returns 0..4
    planner.on_episode_end(record)      # a gapl.evaluation.metrics.EpisodeRecord (Reflexion learns from it)

A planner may read the env's state (``highway_core(env)``) or clone it
(:func:`gapl.effects.rollouts.clone_env`), never step it. Registry (:data:`PLANNERS`; what each one is and
how it differs from the original method: ``docs/baselines.md``):

=============  ==============  ===============================================================
name           category        decision
=============  ==============  ===============================================================
idm_mobil      classical       highway-env's IDM (longitudinal) and MOBIL (lane change) models
random         classical       uniform random meta-action (seeded)
ppo            trained policy  any ``recipes/gapl_ppo.py`` checkpoint, deterministic argmax
gapl           trained policy  the same, and the checkpoint must be a ``preset=gapl`` run
saycan         LLM-driven      LLM usefulness (softmax of its reward) x (1 - grounder crash prob)
reflexion      LLM-driven      the LLM's top-ranked action; reflections on failed episodes
                               stay in its prompt
rollout        LLM-assisted    LLM top-k candidates, simulator rollouts scored by psi
world_model    LLM-assisted    LLM top-k candidates, the grounder's effects scored by psi
greedy         effect-greedy   argmax psi over all 5 actions of one effect source (the grounder
                               or the LLM), no candidate filtering
=============  ==============  ===============================================================

All LLM calls go through :class:`gapl.llm.evaluator.LLMEffectEvaluator` (litellm; default the
offline rule-based ``gapl-rules/v1``, which is not a language model: outputs name the backend).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from gapl.actions import ACTION_INDEX, ACTION_NAMES, N_ACTIONS
from gapl.config import ConfigError, check_choice, check_float, check_int

PLANNER_CATEGORIES: dict[str, str] = {
    "idm_mobil": "classical",
    "random": "classical",
    "ppo": "trained policy",
    "gapl": "trained policy",
    "saycan": "LLM-driven",
    "reflexion": "LLM-driven",
    "rollout": "LLM-assisted",
    "world_model": "LLM-assisted",
    "greedy": "effect-greedy",
}
PLANNERS: tuple[str, ...] = tuple(PLANNER_CATEGORIES)
NEEDS_GROUNDER: tuple[str, ...] = ("saycan", "rollout", "world_model", "greedy")
"""Planners that need a grounder checkpoint (its effects, or its warm-up statistics for psi)."""
NEEDS_CHECKPOINT: tuple[str, ...] = ("ppo", "gapl")
GREEDY_SOURCES: tuple[str, ...] = ("grounder", "llm")
"""Effect sources of the ``greedy`` planner (``planner_options.greedy_source``)."""


@dataclass(frozen=True)
class PlannerOptions:
    """Knobs of the baselines (``planner_options:`` in ``recipes/config/evaluate.yaml``).

    Attributes:
        horizon: ``L`` [decision steps] stated in the LLM prompt and simulated by ``rollout``.
        num_rollouts: ``K`` stochastic simulator rollouts per candidate (``rollout``).
        top_k: LLM candidate set size (``rollout``, ``world_model``); 5 = every action, no LLM call.
        saycan_temperature: temperature of the softmax that turns the LLM's rewards into SayCan's
            usefulness probabilities.
        max_reflections: reflections kept in Reflexion's prompt (oldest dropped first).
        greedy_source: whose effects ``greedy`` scores by psi: ``grounder`` or ``llm``.
        continuation: after a ``rollout`` candidate's first step, ``repeat`` it (the paper), let
            ``idm_mobil`` drive on or brake with ``slower`` (:data:`gapl.effects.rollouts.CONTINUATIONS`).
    """

    horizon: int = 10
    num_rollouts: int = 1
    top_k: int = 3
    saycan_temperature: float = 1.0
    max_reflections: int = 3
    greedy_source: str = "grounder"
    continuation: str = "repeat"

    def __post_init__(self):
        check_int("planner_options.horizon", self.horizon, min_value=1, max_value=100)
        check_int("planner_options.num_rollouts", self.num_rollouts, min_value=1, max_value=100)
        check_int("planner_options.top_k", self.top_k, min_value=1, max_value=N_ACTIONS)
        check_float("planner_options.saycan_temperature", self.saycan_temperature, min_value=0.0, max_value=100.0,
                    min_inclusive=False)
        check_int("planner_options.max_reflections", self.max_reflections, min_value=0, max_value=20)
        check_choice("planner_options.greedy_source", self.greedy_source, GREEDY_SOURCES)
        from gapl.effects.rollouts import CONTINUATIONS

        check_choice("planner_options.continuation", self.continuation, CONTINUATIONS)


class Planner:
    """Base class (see the module docstring). ``episodic_memory``: the planner carries state from
    one episode to the next, so the evaluator runs a seed's episodes in order in one process."""

    name: str = "planner"
    episodic_memory: bool = False

    def __init__(self) -> None:
        self.llm = None  # an _LLMEffects, where the planner asks an LLM

    def reset(self, env: Any, seed: int) -> None:  # noqa: B027 - optional hook
        """Called after every ``env.reset``."""

    def act(self, env: Any, obs: np.ndarray, info: dict[str, Any]) -> int:
        raise NotImplementedError

    def on_episode_end(self, record: Any) -> None:  # noqa: B027 - optional hook
        """Called with the finished episode's :class:`gapl.evaluation.metrics.EpisodeRecord`."""

    def llm_counts(self) -> tuple[int, int]:
        """Cumulative ``(litellm calls, prompts evaluated)`` of this planner (0, 0 without an LLM)."""
        if self.llm is None:
            return 0, 0
        c = self.llm.evaluator.counters
        return c.calls, c.steps

    def clear_effects_used(self) -> None:
        """Forget the effects of the previous decision (call before :meth:`act`; see :meth:`effects_used`)."""
        for part in (self.llm, getattr(self, "grounder", None)):
            if part is not None:
                part.last = None

    def effects_used(self) -> dict[str, Any]:
        """The effects ``[5, 4]`` this planner computed since :meth:`clear_effects_used`:
        ``{"llm": ..., "llm_valid": bool, "grounder": ...}`` (None for a source it did not ask), for
        the video panel (:mod:`gapl.video`)."""
        llm = getattr(self.llm, "last", None)
        grounder = getattr(getattr(self, "grounder", None), "last", None)
        return {"llm": None if llm is None else llm[0], "llm_valid": True if llm is None else llm[1],
                "grounder": grounder}

    def describe(self) -> dict[str, Any]:
        """Provenance for outputs: category, LLM backend, checkpoints."""
        out: dict[str, Any] = {"planner": self.name, "category": PLANNER_CATEGORIES.get(self.name)}
        out["llm_backend"] = self.llm.evaluator.config.backend if self.llm is not None else None
        return out

    def close(self) -> None:
        if self.llm is not None:
            self.llm.evaluator.close()


# ------------------------------------------------------------------------------------ components


class _LLMEffects:
    """o^LLM ``[5, 4]`` of one state through the LLM Effect Evaluator (the same prompt as training)."""

    def __init__(self, scenario: str, llm_config: Any, horizon: int, env_knobs: dict[str, Any]):
        from gapl.envs import scenario_metadata
        from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator

        self.metadata = scenario_metadata(scenario, **env_knobs)
        self.horizon = horizon
        self.evaluator = LLMEffectEvaluator(llm_config or LLMConfig())

    def online_data(self, obs: np.ndarray, info: dict[str, Any]) -> dict[str, Any]:
        from gapl.llm.prompt import render_online_data

        return render_online_data(obs, info, self.metadata, self.horizon, quantize=self.evaluator.config.quantize)

    def effects(self, obs: np.ndarray, info: dict[str, Any]) -> tuple[np.ndarray, bool]:
        eff, valid = self.evaluator.evaluate([self.online_data(obs, info)], self.horizon)
        self.last = (eff[0].astype(np.float64), bool(valid[0]))  # Planner.effects_used
        return self.last

    def candidates(self, obs: np.ndarray, info: dict[str, Any], top_k: int) -> np.ndarray:
        """Indices of the LLM's ``top_k`` actions by its reward estimate (all 5 when the answer is invalid)."""
        if top_k >= N_ACTIONS:
            return np.arange(N_ACTIONS)
        eff, valid = self.effects(obs, info)
        if not valid:
            return np.arange(N_ACTIONS)
        return np.argsort(-eff[:, 0], kind="stable")[:top_k]


class _Grounder:
    """The frozen grounder and psi with its warm-up normalisation statistics."""

    def __init__(self, checkpoint: str, scenario: str, vehicles_count: int):
        import torch

        from gapl.envs import FEATURES
        from gapl.grounder.train import load_grounder

        self.torch = torch
        self.model, self.meta = load_grounder(checkpoint, scenario=scenario, n_vehicles=vehicles_count,
                                              features=list(FEATURES))
        self.model.requires_grad_(False)
        self.checkpoint = str(checkpoint)
        self.mean = self.model.target_mean.clone()
        self.std = self.model.target_std.clone()

    def effects(self, obs: np.ndarray) -> np.ndarray:
        with self.torch.no_grad():
            out = self.model(self.torch.as_tensor(np.asarray(obs, dtype=np.float32)).unsqueeze(0))[0]
        self.last = out.numpy().astype(np.float64)  # Planner.effects_used
        return self.last

    def psi(self, effects: np.ndarray) -> np.ndarray:
        from gapl.decision.utility import psi

        return psi(self.torch.as_tensor(effects, dtype=self.torch.float32), self.mean, self.std).numpy()


def _argmax_among(scores: np.ndarray, allowed: np.ndarray | None = None) -> int:
    """Index of the best score (ties: the lowest action index), optionally restricted to ``allowed``."""
    scores = np.asarray(scores, dtype=np.float64)
    if allowed is not None:
        masked = np.full(N_ACTIONS, -np.inf)
        masked[allowed] = scores[allowed]
        scores = masked
    return int(np.argmax(scores))


# -------------------------------------------------------------------------------------- classical


class IDMMobilPlanner(Planner):
    """highway-env's own driver models deciding for the ego, mapped onto the 5 meta-actions.

    At each decision an ``IDMVehicle`` copy of the ego (same position, speed, lanes, route; desired
    speed = the ego's highest target speed) takes the ego's place in the road for the duration of
    the query, and:

    * lateral: MOBIL (``IDMVehicle.mobil``) is asked about each reachable side lane, as
      ``IDMVehicle.change_lane_policy`` does (every decision: the policy period of 1 s equals its
      ``LANE_CHANGE_DELAY``); no new lane change while one is in progress;
    * longitudinal: the sign of the IDM acceleration ``a`` (the minimum over the current and the
      target lane while changing lanes) with a dead band of ``ACC_DEADBAND`` = 0.5 m/s^2:
      FASTER (next target speed) if ``a > 0.5`` and a higher target speed exists, SLOWER if
      ``a < -0.5``, else IDLE. (Mapping ``v + a dt`` to the nearest target speed never accelerates:
      target speeds are 5 m/s apart and IDM's free-road acceleration at 25 m/s is ~1.5 m/s^2.)

    One meta-action per step: SLOWER when IDM wants to brake, else MOBIL's lane change, else the
    longitudinal choice. The ego itself stays highway-env's ``MDPVehicle``, so the low-level
    control is the same as for every other planner.
    """

    name = "idm_mobil"
    ACC_DEADBAND = 0.5  # [m/s^2]

    def act(self, env, obs, info):
        from highway_env.vehicle.behavior import IDMVehicle

        from gapl.envs import highway_core

        core = highway_core(env)
        ego, road = core.vehicle, core.road
        if ego.crashed:
            return ACTION_INDEX["IDLE"]
        idm = IDMVehicle.create_from(ego)
        idm.route = list(ego.route) if ego.route else None
        idm.target_speed = float(np.max(ego.target_speeds))
        slot = road.vehicles.index(ego)
        road.vehicles[slot] = idm  # neighbour queries must see the copy, not the ego at the same spot
        try:
            lane_change = None
            if ego.lane_index == ego.target_lane_index:
                for lane_index in road.network.side_lanes(ego.lane_index):
                    if not road.network.get_lane(lane_index).is_reachable_from(ego.position) or abs(ego.speed) < 1:
                        continue
                    if idm.mobil(lane_index):
                        lane_change = lane_index  # the last recommended lane wins, as in change_lane_policy
            front, rear = road.neighbour_vehicles(idm, ego.lane_index)
            acc = idm.acceleration(ego_vehicle=idm, front_vehicle=front, rear_vehicle=rear)
            if ego.lane_index != ego.target_lane_index:
                front, rear = road.neighbour_vehicles(idm, ego.target_lane_index)
                acc = min(acc, idm.acceleration(ego_vehicle=idm, front_vehicle=front, rear_vehicle=rear))
        finally:
            road.vehicles[slot] = ego
        acc = float(np.clip(acc, -idm.ACC_MAX, idm.ACC_MAX))
        if acc < -self.ACC_DEADBAND:
            longitudinal = "SLOWER"
        elif acc > self.ACC_DEADBAND and float(ego.target_speed) < float(np.max(ego.target_speeds)):
            longitudinal = "FASTER"
        else:
            longitudinal = "IDLE"
        if longitudinal != "SLOWER" and lane_change is not None:
            return ACTION_INDEX["LANE_LEFT"] if lane_change[2] < ego.lane_index[2] else ACTION_INDEX["LANE_RIGHT"]
        return ACTION_INDEX[longitudinal]


class RandomPlanner(Planner):
    """Uniform random meta-action, seeded per episode."""

    name = "random"

    def __init__(self) -> None:
        super().__init__()
        self.rng = np.random.default_rng(0)

    def reset(self, env, seed):
        self.rng = np.random.default_rng(seed)

    def act(self, env, obs, info):
        return int(self.rng.integers(N_ACTIONS))


# --------------------------------------------------------------------------------- trained policy


def load_policy_checkpoint(path: str | os.PathLike) -> tuple[Any, dict[str, Any]]:
    """The deterministic actor of a ``recipes/gapl_ppo.py`` checkpoint and the run's config.

    Returns ``(logits module, config)``; the module maps ``observation_stack [B, T, N, F]`` to
    5 logits. Weights come from ``state["actor"]`` if the checkpoint has it, else from the
    actor part of the ``ClipPPOLoss`` state (``actor_network_params.*``).
    """
    from torchrl.data import Categorical

    from gapl.decision.policy import make_actor_critic
    from gapl.envs import FEATURES
    from gapl.runs import EVAL_FIX, RunCheckpoint

    path = str(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"policy checkpoint {path!r} does not exist (train one with recipes/gapl_ppo.py)")
    state = RunCheckpoint.load(path, fix=EVAL_FIX).state  # a damaged file: DamagedFileError naming it
    if not isinstance(state, dict) or "config" not in state or not ({"actor", "loss"} & set(state)):
        raise ConfigError(f"{path!r} is not a recipes/gapl_ppo.py checkpoint (needs 'config' and 'loss' or 'actor')")
    cfg = state["config"]
    p, d = cfg["ppo"], cfg["decision"]
    actor, _ = make_actor_critic(Categorical(N_ACTIONS), p["seq_len"], cfg["env"]["vehicles_count"], len(FEATURES),
                                 d_model=p["d_model"])
    if "actor" in state:
        weights = state["actor"]
    else:
        prefix = "actor_network_params."
        weights = {k[len(prefix):]: v for k, v in state["loss"].items() if k.startswith(prefix)}
    expected = actor.state_dict().keys()  # the loss also holds non-persistent buffers (frame/kind indices)
    actor.load_state_dict({k: v for k, v in weights.items() if k in expected}, strict=True)
    actor.eval()
    logits = actor.module[0]  # TensorDictModule(observation_stack -> logits)
    logits.requires_grad_(False)
    return logits, {**cfg, "_mask_actions": bool(d.get("mask_actions", False)), "_frames": state.get("frames")}


class PolicyPlanner(Planner):
    """A trained Transformer-PPO policy, deterministic: ``argmax`` of its logits.

    It sees the last ``seq_len`` observations, oldest first, padded at reset with copies of the
    first one (TorchRL ``CatFrames(padding="same")``, as in training). Where the run masked the
    policy to the LLM's candidates (``decision.mask_actions``), the same top-n mask is applied.
    """

    name = "ppo"
    required_preset: str | None = None

    def __init__(self, checkpoint: str, scenario: str, vehicles_count: int, env_knobs: dict[str, Any],
                 llm_config: Any = None, env_shift: bool = False):
        super().__init__()
        import torch

        self.torch = torch
        self.checkpoint = str(checkpoint)
        self.logits, self.run_config = load_policy_checkpoint(checkpoint)
        cfg = self.run_config
        self.preset = cfg.get("preset")
        if self.required_preset is not None and self.preset != self.required_preset:
            raise ConfigError(f"planner={self.name!r} needs a preset={self.required_preset!r} checkpoint; "
                              f"{self.checkpoint!r} is preset={self.preset!r} (use planner=ppo for any checkpoint)")
        if cfg["scenario"] != scenario:
            raise ConfigError(f"checkpoint {self.checkpoint!r} was trained on scenario={cfg['scenario']!r}, "
                              f"not {scenario!r}")
        from gapl.envs.grid import check_env_match, env_section

        check_env_match(scenario, cfg["env"], {"vehicles_count": vehicles_count, "knobs": env_knobs},
                        what=f"checkpoint {self.checkpoint!r}", env_shift=env_shift)
        self.train_env = env_section(cfg["env"])
        self.seq_len = int(cfg["ppo"]["seq_len"])
        self.top_n = int(cfg["decision"].get("top_n", N_ACTIONS))
        if cfg["_mask_actions"] and _preset_uses_llm(self.preset) and self.top_n < N_ACTIONS:
            self.llm = _LLMEffects(scenario, llm_config, int(cfg["warmup"]["horizon"]), env_knobs)
        self.frames: list[np.ndarray] = []

    def reset(self, env, seed):
        self.frames = []

    def act(self, env, obs, info):
        from tensordict import TensorDict

        frame = np.asarray(obs, dtype=np.float32)
        if not self.frames:
            self.frames = [frame] * self.seq_len
        else:
            self.frames = [*self.frames[1:], frame]
        stack = self.torch.as_tensor(np.stack(self.frames)).unsqueeze(0)
        with self.torch.no_grad():
            logits = self.logits(TensorDict({"observation_stack": stack}, batch_size=[1]))["logits"][0].numpy()
        allowed = self.llm.candidates(obs, info, self.top_n) if self.llm is not None else None
        return _argmax_among(logits, allowed)

    def describe(self):
        return {**super().describe(), "checkpoint": self.checkpoint, "preset": self.preset,
                "train_seed": self.run_config.get("seed"), "train_frames": self.run_config.get("_frames"),
                "train_env": self.train_env}


def _preset_uses_llm(preset: str | None) -> bool:
    """Whether the run's preset asks the LLM (:attr:`gapl.decision.pipeline.Preset.uses_llm`)."""
    from gapl.decision.pipeline import PRESETS

    return preset in PRESETS and PRESETS[preset].uses_llm


class GAPLPlanner(PolicyPlanner):
    """:class:`PolicyPlanner` that insists on a checkpoint of the full method (``preset=gapl``)."""

    name = "gapl"
    required_preset = "gapl"


# ------------------------------------------------------------------------------------ LLM-driven


class SayCanPlanner(Planner):
    """SayCan-style: ``argmax_a  p_LLM(a) * (1 - p_crash^GRO(a))``.

    Usefulness ``p_LLM = softmax(o_R^LLM / tau)`` over the 5 actions (the LLM's reward estimates;
    uniform when its answer is invalid); affordance = the grounder's probability that the action
    does not lead to a crash within the horizon.
    """

    name = "saycan"

    def __init__(self, scenario, llm_config, options: PlannerOptions, grounder: _Grounder, env_knobs):
        super().__init__()
        self.llm = _LLMEffects(scenario, llm_config, options.horizon, env_knobs)
        self.grounder = grounder
        self.tau = options.saycan_temperature

    def scores(self, obs, info) -> np.ndarray:
        eff, valid = self.llm.effects(obs, info)
        if valid:
            z = eff[:, 0] / self.tau
            usefulness = np.exp(z - z.max())
            usefulness /= usefulness.sum()
        else:
            usefulness = np.full(N_ACTIONS, 1.0 / N_ACTIONS)
        affordance = 1.0 - np.clip(self.grounder.effects(obs)[:, 1], 0.0, 1.0)
        return usefulness * affordance

    def act(self, env, obs, info):
        return _argmax_among(self.scores(obs, info))

    def describe(self):
        return {**super().describe(), "grounder": self.grounder.checkpoint}


REFLECTION_PROMPT = """You drove an autonomous vehicle in the {scenario} scenario and the episode ended in a collision.
Last decision steps before the collision (step, chosen action, ego speed m/s, ego lane, your crash estimate for that action):
{steps}
Write a short reflection (at most 3 sentences): what went wrong, and what you will do differently in similar situations."""


class ReflexionPlanner(Planner):
    """Reflexion-style: the LLM chooses the action; after a failed episode it writes a reflection
    that stays in its prompt for the following episodes (at most ``max_reflections``, newest last).

    The prompt is the Appendix B effect prompt plus a decision section ("the first object of your
    array is the action you will execute") and the reflections. The executed action is the first
    of the LLM's array, i.e. its highest reward estimate (averaged over its ``n_samples``
    answers). After an episode that ended in a collision, a language model writes the reflection
    from the last steps of the episode; the offline rule-based backend cannot write text, so a
    fixed template states the same facts. With that backend a reflection changes the prompt (and
    the cache key) but not the rules that answer it.
    """

    name = "reflexion"
    episodic_memory = True

    def __init__(self, scenario, llm_config, options: PlannerOptions, env_knobs):
        super().__init__()
        self.scenario = scenario
        self.llm = _LLMEffects(scenario, llm_config, options.horizon, env_knobs)
        self.max_reflections = options.max_reflections
        self.reflections: list[str] = []
        self.episodes_seen = 0
        self.trace: list[tuple[int, int, float, int, float]] = []

    def reset(self, env, seed):
        self.trace = []

    def prompt(self, obs, info) -> str:
        from gapl.llm.prompt import build_prompt

        base = build_prompt(self.llm.online_data(obs, info), self.llm.horizon, json_object=self.llm.evaluator.json_object)
        lines = ["", "", "(E) Decision.",
                 "You are also the driver: the first object of your array is the action that will be executed now."]
        if self.reflections:
            lines.append("Reflections on your earlier failed episodes in this scenario (keep them in mind):")
            lines += [f"- {r}" for r in self.reflections]
        return base + "\n".join(lines)

    def act(self, env, obs, info):
        prompt = self.prompt(obs, info)
        ev = self.llm.evaluator
        ev.counters.steps += 1
        eff, valid = ev.evaluate_prompt(prompt)
        action = int(np.argmax(eff[:, 0])) if valid else ACTION_INDEX["IDLE"]
        self.trace.append((len(self.trace), action, float(info["speed"]), int(info["ego_lane"]),
                           float(eff[action, 1]) if valid else math.nan))
        return action

    def write_reflection(self, record) -> str:
        last = self.trace[-3:]
        steps = "\n".join(f"{t}, {ACTION_NAMES[a]}, {v:.1f}, {lane}, {p:.2f}" for t, a, v, lane, p in last)
        ev = self.llm.evaluator
        if ev.config.provider != "gapl-rules":
            prompt = REFLECTION_PROMPT.format(scenario=self.scenario, steps=steps)
            try:
                texts, _ = ev._request([{"role": "user", "content": prompt}], 1)  # counted like every call
                text = " ".join((texts[0] if texts else "").split())[:600]
                if text:
                    return text
            except Exception:  # noqa: BLE001 - a failed reflection falls back to the template
                pass
        t, a, v, lane, p = last[-1] if last else (0, ACTION_INDEX["IDLE"], 0.0, 0, math.nan)
        return (f"Episode {record.episode}: collision after step {t} when I chose {ACTION_NAMES[a]} at {v:.1f} m/s in "
                f"lane {lane}, although I estimated its crash probability at {p:.2f}; in similar states I will prefer "
                f"the action with the lowest crash estimate over a higher reward.")

    def on_episode_end(self, record):
        self.episodes_seen += 1
        if record.crashed and self.max_reflections > 0:
            self.reflections = [*self.reflections, self.write_reflection(record)][-self.max_reflections:]

    def describe(self):
        return {**super().describe(), "reflections": list(self.reflections)}


# ---------------------------------------------------------------------------------- LLM-assisted


class RolloutPlanner(Planner):
    """Plan-R1-like: the LLM's top-k candidates are simulated and the best by psi is executed.

    Each candidate is repeated for ``horizon`` steps in ``num_rollouts`` perturbed clones of the
    live simulator state (:func:`gapl.effects.rollouts.simulate_effects`, the grounder's own targets);
    their mean effects are scored by psi (warm-up statistics from the grounder checkpoint). The
    planner therefore has privileged, exact access to the simulator state.
    """

    name = "rollout"

    def __init__(self, scenario, llm_config, options: PlannerOptions, grounder: _Grounder, env_knobs):
        from gapl.effects.rollouts import RolloutConfig

        super().__init__()
        self.top_k = options.top_k
        if self.top_k < N_ACTIONS:
            self.llm = _LLMEffects(scenario, llm_config, options.horizon, env_knobs)
        self.grounder = grounder
        self.rollout = RolloutConfig(horizon=options.horizon, num_rollouts=options.num_rollouts,
                                     continuation=options.continuation)
        self.seed_seq = np.random.SeedSequence(0)
        self.t = 0

    def reset(self, env, seed):
        self.seed_seq = np.random.SeedSequence(seed)
        self.t = 0

    def act(self, env, obs, info):
        from gapl.effects.rollouts import simulate_effects

        cand = self.llm.candidates(obs, info, self.top_k) if self.llm is not None else np.arange(N_ACTIONS)
        cand = sorted(int(a) for a in cand)
        seed = np.random.SeedSequence(self.seed_seq.entropy, spawn_key=(self.t,))
        self.t += 1
        mean, _ = simulate_effects(env, cand, self.rollout, seed=seed)
        scores = np.full(N_ACTIONS, -np.inf)
        scores[cand] = self.grounder.psi(mean)
        return _argmax_among(scores)

    def describe(self):
        return {**super().describe(), "grounder_stats": self.grounder.checkpoint, "top_k": self.top_k,
                "horizon": self.rollout.horizon, "num_rollouts": self.rollout.num_rollouts,
                "continuation": self.rollout.continuation}


class WorldModelPlanner(Planner):
    """LLMCWM-like: the LLM proposes its top-k actions, the learned world model (the grounder)
    predicts their effects and psi picks the best."""

    name = "world_model"

    def __init__(self, scenario, llm_config, options: PlannerOptions, grounder: _Grounder, env_knobs):
        super().__init__()
        self.top_k = options.top_k
        if self.top_k < N_ACTIONS:
            self.llm = _LLMEffects(scenario, llm_config, options.horizon, env_knobs)
        self.grounder = grounder

    def act(self, env, obs, info):
        cand = self.llm.candidates(obs, info, self.top_k) if self.llm is not None else np.arange(N_ACTIONS)
        return _argmax_among(self.grounder.psi(self.grounder.effects(obs)), np.asarray(cand))

    def describe(self):
        return {**super().describe(), "grounder": self.grounder.checkpoint, "top_k": self.top_k}


class GreedyPlanner(Planner):
    """The advice as a driver: ``argmax_a psi(o(a))`` over all 5 actions of one effect source.

    ``greedy_source=grounder``: the grounder's effects; ``llm``: the LLM's (an invalid answer
    gives IDLE). psi uses the grounder checkpoint's warm-up statistics either way. No candidate
    filtering, no simulator access: it drives as well as the source's advice is good
    (``docs/advice.md``; its upper bound is ``rollout`` with ``top_k=5``).
    """

    name = "greedy"

    def __init__(self, scenario, llm_config, options: PlannerOptions, grounder: _Grounder, env_knobs):
        super().__init__()
        self.source = options.greedy_source
        self.grounder = grounder
        if self.source == "llm":
            self.llm = _LLMEffects(scenario, llm_config, options.horizon, env_knobs)

    def effects(self, obs, info) -> np.ndarray | None:
        """The source's effects ``[5, 4]`` (None for an invalid LLM answer)."""
        if self.llm is None:
            return self.grounder.effects(obs)
        eff, valid = self.llm.effects(obs, info)
        return eff if valid else None

    def act(self, env, obs, info):
        eff = self.effects(obs, info)
        if eff is None:
            return ACTION_INDEX["IDLE"]
        return _argmax_among(self.grounder.psi(eff))

    def describe(self):
        return {**super().describe(), "grounder": self.grounder.checkpoint, "greedy_source": self.source}


# --------------------------------------------------------------------------------------- factory

PLANNER_CLASSES: dict[str, type[Planner]] = {
    cls.name: cls for cls in (IDMMobilPlanner, RandomPlanner, PolicyPlanner, GAPLPlanner, SayCanPlanner,
                              ReflexionPlanner, RolloutPlanner, WorldModelPlanner, GreedyPlanner)
}
assert tuple(PLANNER_CLASSES) == PLANNERS


def make_planner(
    name: str,
    *,
    scenario: str,
    vehicles_count: int = 10,
    env_knobs: dict[str, Any] | None = None,
    options: PlannerOptions | None = None,
    llm_config: Any = None,
    grounder: str | None = None,
    checkpoint: str | None = None,
    env_shift: bool = False,
) -> Planner:
    """Build planner ``name`` (one of :data:`PLANNERS`) for a scenario; clear errors for missing inputs.

    ``env_shift``: a checkpoint (``ppo``, ``gapl``) may be evaluated on other env knobs than it was
    trained with when the observation and action spaces are the same (:func:`gapl.envs.grid.check_env_match`)."""
    check_choice("planner", name, PLANNERS)
    knobs = dict(env_knobs or {})
    options = options or PlannerOptions()
    if name in NEEDS_CHECKPOINT and not checkpoint:
        raise ConfigError(f"planner={name!r} needs checkpoint=<a recipes/gapl_ppo.py checkpoint.pt>")
    if name in NEEDS_GROUNDER and not grounder:
        raise ConfigError(f"planner={name!r} needs grounder=<a grounder.pt> (recipes/train_grounder.py)")
    if name == "idm_mobil":
        return IDMMobilPlanner()
    if name == "random":
        return RandomPlanner()
    if name == "ppo":
        return PolicyPlanner(checkpoint, scenario, vehicles_count, knobs, llm_config, env_shift)
    if name == "gapl":
        return GAPLPlanner(checkpoint, scenario, vehicles_count, knobs, llm_config, env_shift)
    if name == "reflexion":
        return ReflexionPlanner(scenario, llm_config, options, knobs)
    g = _Grounder(grounder, scenario, vehicles_count)
    cls = {"saycan": SayCanPlanner, "rollout": RolloutPlanner, "world_model": WorldModelPlanner,
           "greedy": GreedyPlanner}[name]
    return cls(scenario, llm_config, options, g, knobs)
