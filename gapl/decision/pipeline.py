"""``make_*`` factories of the GAPL pipeline, shared by the main job (:mod:`gapl.decision.train`) and user code.

Presets (paper Table 2; :data:`PRESETS`, one :class:`Preset` each):

=============  ==================  ===============================  =========================
preset         stages              shaped reward (w_llm, w_gro, w_env)  distiller
=============  ==================  ===============================  =========================
gapl           LLM + grounder      config (SHAPED_REWARD_WEIGHTS)     trained jointly
wo_llm         grounder only       (0, w_llm + w_gro, w_env)         none (u = psi(o^GRO))
wo_sim         LLM only            (w_llm + w_gro, 0, w_env)         none (u = psi(o^LLM))
wo_distiller   none                env reward only (plain PPO)       none
=============  ==================  ===============================  =========================
"""

from __future__ import annotations

import contextlib
import functools
import os
from dataclasses import dataclass
from typing import Any

from gapl.config import ConfigError, option
from gapl.decision.utility import DISTILLER_ALPHA, SHAPED_REWARD_WEIGHTS


@dataclass(frozen=True)
class Preset:
    """One row of the table above: which stages a preset runs and how it weighs the shaped reward.

    Attributes:
        name: the ``preset=`` value.
        uses_llm: runs the LLM stage (``LLMEffectTransform``; needs an LLM evaluator and provider check).
        uses_grounder: runs the grounder stage (``GrounderTransform``; needs a trained grounder).
        trains_distiller: the distiller loss joins the PPO loss (``L = lambda_PPO L_PPO + lambda_Dis L_Dis``).
        distiller_mode: the ``DistillerTransform`` mode (``distill``, ``gro_only``, ``llm_only``), or
            ``None``: no reward stages, the env reward as is (plain PPO).
        weights_rule: how :meth:`weights` maps the configured ``(w_llm, w_gro, w_env)``: ``as_configured``,
            ``llm_to_gro`` (the LLM weight moves to the grounder), ``gro_to_llm`` or ``env_only``.
    """

    name: str
    uses_llm: bool
    uses_grounder: bool
    trains_distiller: bool
    distiller_mode: str | None
    weights_rule: str

    WEIGHTS_RULES = ("as_configured", "llm_to_gro", "gro_to_llm", "env_only")

    @property
    def shapes_reward(self) -> bool:
        """Whether the env has the reward stages (``DistillerTransform`` + ``ShapedRewardTransform``)."""
        return self.distiller_mode is not None

    def weights(self, w_llm: float, w_gro: float, w_env: float) -> tuple[float, float, float]:
        """The shaped-reward weights this preset trains with, from the configured ones."""
        if self.weights_rule == "llm_to_gro":
            return 0.0, w_llm + w_gro, w_env
        if self.weights_rule == "gro_to_llm":
            return w_llm + w_gro, 0.0, w_env
        if self.weights_rule == "env_only":
            return 0.0, 0.0, 1.0
        return w_llm, w_gro, w_env


PRESETS: dict[str, Preset] = {p.name: p for p in (
    Preset("gapl", uses_llm=True, uses_grounder=True, trains_distiller=True, distiller_mode="distill",
           weights_rule="as_configured"),
    Preset("wo_llm", uses_llm=False, uses_grounder=True, trains_distiller=False, distiller_mode="gro_only",
           weights_rule="llm_to_gro"),
    Preset("wo_sim", uses_llm=True, uses_grounder=False, trains_distiller=False, distiller_mode="llm_only",
           weights_rule="gro_to_llm"),
    Preset("wo_distiller", uses_llm=False, uses_grounder=False, trains_distiller=False, distiller_mode=None,
           weights_rule="env_only"),
)}
"""The presets by name (paper Table 2)."""


def get_preset(preset: str | Preset) -> Preset:
    """The :class:`Preset` of a name (``ConfigError`` naming the allowed ones) or the preset itself."""
    if isinstance(preset, Preset):
        return preset
    from gapl.config import check_choice

    return PRESETS[check_choice("preset", preset, PRESETS)]


def preset_weights(preset: str | Preset, w_llm: float, w_gro: float, w_env: float) -> tuple[float, float, float]:
    """:meth:`Preset.weights` of ``preset``."""
    return get_preset(preset).weights(w_llm, w_gro, w_env)


def make_gapl_env(
    scenario: str,
    *,
    preset: str | Preset = "gapl",
    num_envs: int = 4,
    grounder_checkpoint: str | None = None,
    distiller=None,
    reward_norm=None,
    llm_config=None,
    alpha: float = DISTILLER_ALPHA,
    utility_baseline: str = "actions",
    env_reward_norm: str = "running",
    update_reward_norm: bool = True,
    weights: tuple[float, float, float] = SHAPED_REWARD_WEIGHTS,
    top_n: int = 5,
    horizon: int = 10,
    seq_len: int = 4,
    vehicles_count: int = 10,
    env_knobs: dict[str, Any] | None = None,
    env_grid: dict[str, Any] | None = None,
    seed: int | None = None,
    evaluator=None,
    batched: str = "parallel",
    reward_stages: bool = True,
    effect_stages: bool = True,
):
    """The transformed env of one preset: ``ParallelEnv(num_envs)`` (or one env) + the GAPL stages.

    Order: LLMEffectTransform, GrounderTransform, DistillerTransform, ShapedRewardTransform,
    the last ``seq_len`` observations stacked as ``observation_stack`` (UnsqueezeTransform + CatFrames), RewardSum of the shaped and the raw reward, StepCounter.

    ``batched``: ``parallel`` (one process per env, ``ParallelEnv``) or ``serial`` (``SerialEnv``: all
    envs in this process, e.g. inside a collector's worker). ``reward_stages=False`` leaves out
    DistillerTransform and ShapedRewardTransform (``reward`` stays the env reward, summed into
    ``("gapl", "episode_env_reward")``): the env side of :class:`TrainingCollection`'s
    ``multi_sync`` collection, whose :class:`RewardStages` apply them in the main process.
    ``effect_stages=False`` (only with ``reward_stages=False``) leaves out LLMEffectTransform and
    GrounderTransform too: the env side of ``collector.effects=batch``, whose :class:`EffectStages` evaluate the
    batch's states in the main process.
    ``env_grid`` (``{knob: [values]}``, :class:`gapl.envs.grid.EnvGrid`): each env draws one cell per
    episode from its seed (:class:`gapl.envs.grid.GridEnvWrapper`; the td carries
    :data:`gapl.envs.grid.GRID_INFO_KEYS`); ``None``: every episode at ``env_knobs``.
    """
    from torchrl.envs import (
        CatFrames,
        Compose,
        ParallelEnv,
        RewardSum,
        SerialEnv,
        StepCounter,
        TransformedEnv,
        UnsqueezeTransform,
    )

    from gapl.config import check_choice
    from gapl.envs import make_env
    from gapl.transforms import (
        ENV_REWARD_KEY,
        DistillerTransform,
        GrounderTransform,
        LLMEffectTransform,
        ShapedRewardTransform,
    )

    knobs = dict(vehicles_count=vehicles_count, **(env_knobs or {}))
    if env_grid is not None:
        knobs["grid"] = env_grid
    create = functools.partial(make_env, scenario, **knobs)
    check_choice("batched", batched, ("parallel", "serial"))
    if num_envs == 1:
        base = create()
    elif batched == "parallel":
        base = ParallelEnv(num_envs, create, use_buffers=False)
    else:
        base = SerialEnv(num_envs, create)
    if seed is not None:
        base.set_seed(seed)
    preset = get_preset(preset)
    w_llm, w_gro, w_env = preset.weights(*weights)
    if not effect_stages and reward_stages:
        raise ValueError("effect_stages=False needs reward_stages=False: the reward stages read the effects at every step")
    stages = []
    if preset.uses_llm and effect_stages:
        stages.append(LLMEffectTransform(scenario, llm_config, horizon=horizon, top_n=top_n, env_knobs=env_knobs,
                                         evaluator=evaluator))
    if preset.uses_grounder and effect_stages:
        stages.append(GrounderTransform(grounder_checkpoint, scenario=scenario, n_vehicles=vehicles_count))
    if preset.shapes_reward and not reward_stages:  # the env reward, summed as in the full stack
        sums = RewardSum(in_keys=["reward"], out_keys=[("gapl", "episode_env_reward")])
    elif preset.shapes_reward:
        stages.append(DistillerTransform(distiller, alpha=alpha, reward_norm=reward_norm, mode=preset.distiller_mode,
                                         baseline=utility_baseline, env_reward_norm=env_reward_norm,
                                         update_norm=update_reward_norm))
        stages.append(ShapedRewardTransform(w_llm=w_llm, w_gro=w_gro, w_env=w_env))
        sums = RewardSum(in_keys=["reward", ENV_REWARD_KEY], out_keys=["episode_reward", ("gapl", "episode_env_reward")])
    else:
        sums = RewardSum(in_keys=["reward"], out_keys=["episode_reward"])
    stages += [
        UnsqueezeTransform(dim=-3, in_keys=["observation"], out_keys=["observation_stack"]),  # [..., 1, N, F]
        CatFrames(N=seq_len, dim=-3, in_keys=["observation_stack"], out_keys=["observation_stack"]),  # [..., T, N, F]
        sums,
        StepCounter(),
    ]
    return TransformedEnv(base, Compose(*stages))


LEGACY_ENV_REWARD_NORM = "none"
"""``decision.env_reward_norm`` of a stored run config without the key: its ``Nor(r_env)`` was the
identity (never updated: the TransformedEnv eval-mode pitfall, :class:`gapl.decision.transforms.DistillerTransform`)."""

LEGACY_ADVICE_CREDIT = "return"
"""``decision.advice_credit`` of a stored run config without the key: the paper's credit (GAE on the shaped reward)."""


def run_config(cfg):
    """A :class:`gapl.decision.config.TrainRunConfig` as is; a plain dict (a run's stored config, or a
    partial one: missing keys get the defaults) read by :meth:`~gapl.decision.config.TrainRunConfig.from_stored`."""
    from gapl.decision.config import TrainRunConfig

    return cfg if isinstance(cfg, TrainRunConfig) else TrainRunConfig.from_stored(cfg)


def make_gapl_env_from_config(cfg, grounder_checkpoint, distiller, reward_norm, evaluator, *,
                              num_envs: int, seed: int | None, update_reward_norm: bool = True,
                              batched: str = "parallel", reward_stages: bool = True, effect_stages: bool = True):
    """:func:`make_gapl_env` from a main-job config (:class:`gapl.decision.config.TrainRunConfig`, or a
    run's stored config dict: :func:`run_config`; its ``decision``, ``warmup``, ``ppo`` and ``env``
    sections): the env of training (``update_reward_norm=True``), of the final evaluation and of
    shaped-return replays (``False``: ``Nor(r_env)`` frozen). ``batched``, ``reward_stages``, ``effect_stages``: as
    in :func:`make_gapl_env`."""
    cfg = run_config(cfg)
    d = cfg.decision
    return make_gapl_env(
        cfg.scenario, preset=cfg.preset, num_envs=num_envs,
        grounder_checkpoint=str(grounder_checkpoint) if grounder_checkpoint else None,
        distiller=distiller, reward_norm=reward_norm, alpha=d.alpha, utility_baseline=d.utility_baseline,
        env_reward_norm=d.env_reward_norm, update_reward_norm=update_reward_norm, weights=d.weights,
        top_n=d.top_n, horizon=cfg.warmup.horizon, seq_len=cfg.ppo.seq_len,
        vehicles_count=cfg.env.vehicles_count, env_knobs=dict(cfg.env.knobs), env_grid=cfg.env.grid, seed=seed,
        evaluator=evaluator, batched=batched, reward_stages=reward_stages, effect_stages=effect_stages)


COLLECTOR_KINDS = ("multi_sync", "single")
"""``collector.kind`` of the main job (see :class:`TrainingCollection`)."""
COLLECTOR_BACKENDS = ("local", "ray")
"""``collector.backend`` of the main job: where the collector's workers run (see :class:`TrainingCollection`)."""
COLLECTOR_EFFECTS = ("auto", "batch", "step")
"""``collector.effects`` of the main job: when the LLM stage and the grounder evaluate the states (see
:meth:`CollectorConfig.effects_mode`)."""


@dataclass(frozen=True)
class CollectorConfig:
    """``collector:`` how training batches are collected (:class:`TrainingCollection`); on-policy either
    way: each batch of ``ppo.frames_per_batch`` frames comes from the current policy, the update runs
    while no env steps, the next batch starts from the updated weights."""

    kind: str = option("multi_sync", "multi_sync: TorchRL MultiSyncCollector, `workers` processes each stepping "
                       "num_envs/workers envs (a SerialEnv) with the frame stack (and the LLM stage and grounder with "
                       "effects=step) and a policy copy synced every batch, distiller + shaped reward in the main "
                       "process (fastest here, docs/benchmarks.md) | single: one Collector over ParallelEnv(num_envs), "
                       "the whole stack in the main process", choices=COLLECTOR_KINDS)
    workers: int = option(2, "most worker processes (multi_sync) or Ray actors (backend=ray): the largest divisor "
                          "of ppo.num_envs up to it (each worker steps the same number of envs); unused by single",
                          min=1, max=64)
    backend: str = option("local", "local: the `kind` collector in processes of this machine | ray: TorchRL's "
                          "RayCollector, the multi_sync layout on Ray actors (1 CPU each; an embedded Ray on this "
                          "machine or the cluster at `address`): each actor steps num_envs/workers envs with the "
                          "env-side stages, receives the policy's weights before every batch, and the batches of "
                          "all actors are stacked (sync)", choices=COLLECTOR_BACKENDS)
    address: str | None = option(None, "backend=ray: null starts an embedded Ray on this machine with `workers` "
                                 "CPUs (stopped at the end); auto | ray://host:port | host:port joins that running "
                                 "cluster (every node needs this Python environment and the grounder checkpoint's "
                                 "path; see gapl.experiments.ray_cluster)")
    effects: str = option("auto", "batch: the LLM stage and the grounder evaluate each collected batch's states in the "
                          "main process, one LLM evaluator call and one grounder pass per batch (multi_sync only; "
                          "not with decision.mask_actions, whose policy reads the LLM's candidates at every step) | "
                          "step: they are env transforms, run at every step in the workers | auto: batch where "
                          "allowed, else step (docs/benchmarks.md)", choices=COLLECTOR_EFFECTS)
    connect_timeout_s: float = option(30.0, "backend=ray: seconds the cluster at `address` has to answer before the "
                                      "run stops with an error naming collector.address", min=1.0, max=600.0)

    def __post_init__(self):
        from gapl.config import check_config

        check_config(self, "collector")

    def check(self) -> None:
        if self.backend == "ray" and self.kind != "multi_sync":
            raise ConfigError(f"collector.backend=ray runs the multi_sync layout on Ray actors; collector.kind="
                              f"{self.kind!r} is local only: allowed with backend=ray: collector.kind=multi_sync")
        if self.address is not None:
            if self.backend != "ray":
                raise ConfigError(f"collector.address={self.address!r} needs collector.backend=ray (the local "
                                  "backend starts no Ray); allowed: collector.backend=ray, or collector.address=null")
            from gapl.experiments.ray_cluster import address_target

            address_target(self.address, "collector.address")

    def effects_mode(self, mask_actions: bool) -> str:
        """``batch`` or ``step``: ``effects`` with ``auto`` resolved (``batch`` unless ``kind=single`` or
        ``mask_actions``); ``ConfigError`` naming both fields where ``effects=batch`` is not allowed."""
        if self.effects == "batch" and (self.kind == "single" or mask_actions):
            why = ("collector.kind=single runs the reward stages inside the env, at every step" if self.kind == "single"
                   else "decision.mask_actions=true: the policy reads the LLM's candidates at every step")
            raise ConfigError(f"collector.effects='batch' evaluates the states after the batch is collected, but {why}; "
                              "allowed: collector.effects=step or auto")
        if self.effects != "auto":
            return self.effects
        return "step" if (self.kind == "single" or mask_actions) else "batch"

    def processes(self, num_envs: int) -> int:
        """The env worker processes a run of ``num_envs`` envs starts on its own machine: ``multi_sync`` its
        :meth:`workers_for` processes, ``single`` a ``ParallelEnv`` of ``num_envs`` (0 for one env, stepped in
        the main process), ``backend=ray`` 0 (its actors are Ray tasks that declare their own CPU)."""
        if self.backend == "ray":
            return 0
        if self.kind == "multi_sync":
            return self.workers_for(num_envs)
        return num_envs if num_envs > 1 else 0

    def workers_for(self, num_envs: int) -> int:
        """The worker processes ``multi_sync`` starts for ``num_envs`` envs: the largest divisor of
        ``num_envs`` that is at most ``workers``."""
        return max(k for k in range(1, min(self.workers, num_envs) + 1) if num_envs % k == 0)


class RewardStages:
    """DistillerTransform and ShapedRewardTransform applied to collected batches in the main process.

    A batch ``[num_envs, T]`` of the ``multi_sync`` env side (``reward`` = env reward) is processed step
    by step in time order, all envs of a step together, exactly as the two transforms would have
    run inside the env: the same ``Nor(r_env)`` updates in the same order, the distiller's current
    weights (it changes only in the update, between batches). Writes ``("next", "reward")`` (the
    shaped reward), ``("next", "gapl", "env_reward")``, ``u_llm``, ``u_gro``, ``u_env``, ``advice_reward`` and
    ``episode_reward`` (root and next; the running sum of the shaped reward, restarted where ``step_count`` is 0,
    carried across batches), i.e. the keys the ``single`` collection's batches have.
    """

    def __init__(self, cfg, distiller, reward_norm, update_reward_norm: bool = True):
        from gapl.transforms import DistillerTransform, ShapedRewardTransform

        cfg = run_config(cfg)
        d, preset = cfg.decision, cfg.preset_spec
        w_llm, w_gro, w_env = preset.weights(*d.weights)
        self.distill = DistillerTransform(distiller, alpha=d.alpha, reward_norm=reward_norm,
                                          mode=preset.distiller_mode, baseline=d.utility_baseline,
                                          env_reward_norm=d.env_reward_norm, update_norm=update_reward_norm)
        self.shape = ShapedRewardTransform(w_llm=w_llm, w_gro=w_gro, w_env=w_env)
        self._episode = None  # [num_envs, 1] shaped return so far of each env's running episode

    def __call__(self, batch):
        import torch
        from tensordict import TensorDict

        from gapl.transforms import ADVICE_REWARD_KEY, ENV_REWARD_KEY, U_ENV_KEY, U_GRO_KEY, U_LLM_KEY

        n, steps = batch.shape
        root_keys = [k for k in ("action", *self.distill.in_keys[:2], ("gapl", "llm_valid"))
                     if k in batch.keys(True)]
        outs = []
        for t in range(steps):
            root = batch[:, t].select(*root_keys)
            nxt = TensorDict({"reward": batch["next", "reward"][:, t]}, [n])
            self.distill._step(root, nxt)
            self.shape._step(root, nxt)
            outs.append(nxt)
        out = torch.stack(outs, dim=1)
        if self._episode is None:
            self._episode = torch.zeros(n, 1, dtype=out["reward"].dtype)
        starts = batch["step_count"].reshape(n, steps) == 0
        before, after = [], []
        for t in range(steps):
            prev = torch.where(starts[:, t:t + 1], torch.zeros_like(self._episode), self._episode)
            self._episode = prev + out["reward"][:, t]
            before.append(prev)
            after.append(self._episode)
        for key in ("reward", ENV_REWARD_KEY, U_LLM_KEY, U_GRO_KEY, U_ENV_KEY, ADVICE_REWARD_KEY):
            batch.set(("next", *((key,) if isinstance(key, str) else key)), out.get(key))
        batch.set("episode_reward", torch.stack(before, dim=1))
        batch.set(("next", "episode_reward"), torch.stack(after, dim=1))
        return batch


class EffectStages:
    """LLMEffectTransform and GrounderTransform applied to collected batches in the main process
    (``collector.effects=batch``).

    A batch ``[num_envs, T]`` of an env side without the two stages gets, at every root state (the state each
    action was taken in), the keys they write inside the env: ``o^LLM``, its validity and the LLM's candidates
    (one :meth:`gapl.llm.evaluator.LLMEffectEvaluator.evaluate` call for the batch's states, in time order,
    all envs of a step together, as the in-env stage sees them) and ``o^GRO`` (one grounder pass). The reward
    stages and the distiller loss read exactly these root keys.

    What differs from the in-env stages: those also evaluate every next state, including an episode's last
    one, whose effects nothing reads (the reset state's take its place), so here each state is evaluated once and
    the LLM counters count the batch's root states; the ``("next", "gapl", ...)`` effect keys are not written.
    The LLM's effects are the same bit for bit (the same prompts); the grounder's agree to float rounding
    (about 1e-6: one pass over the batch instead of one per step, and the matmuls block by batch size).

    Args:
        cfg: the run's config (:func:`run_config`).
        grounder_checkpoint: the grounder of presets with one (else unused).
        evaluator: the run's :class:`gapl.llm.evaluator.LLMEffectEvaluator` (presets with the LLM stage): its
            counters, cache and ``llm.max_failure_ratio`` check are the run's.
    """

    def __init__(self, cfg, grounder_checkpoint, evaluator):
        from gapl.transforms import GrounderTransform, LLMEffectTransform

        cfg = run_config(cfg)
        preset = cfg.preset_spec
        self.llm = (LLMEffectTransform(cfg.scenario, cfg.llm, horizon=cfg.warmup.horizon, top_n=cfg.decision.top_n,
                                       env_knobs=dict(cfg.env.knobs), evaluator=evaluator)
                    if preset.uses_llm else None)
        self.grounder = (GrounderTransform(str(grounder_checkpoint), scenario=cfg.scenario,
                                           n_vehicles=cfg.env.vehicles_count) if preset.uses_grounder else None)
        self.stages = [t for t in (self.llm, self.grounder) if t is not None]

    def __call__(self, batch):
        n, steps = batch.shape
        keys = {k for t in self.stages for k in t.in_keys} | ({"grid_lanes_count"} if self.llm is not None else set())
        states = batch.select(*keys, strict=False).transpose(0, 1).contiguous().reshape(-1)  # time order
        for stage in self.stages:
            stage._call(states)
        states = states.reshape(steps, n).transpose(0, 1)
        for stage in self.stages:
            for key in stage.out_keys:
                batch.set(key, states.get(key).contiguous())
        return batch


def _counter_fields() -> tuple[str, ...]:
    """The :class:`gapl.llm.evaluator.LLMCounters` fields a ``multi_sync`` worker reports to the main process."""
    from dataclasses import fields

    from gapl.llm.evaluator import LLMCounters

    return tuple(f.name for f in fields(LLMCounters))


class _WorkerEnv:
    """Picklable factory of one worker's env (``multi_sync`` process or ``backend=ray`` actor):
    ``SerialEnv`` of its envs + the env-side stages, with its own LLM evaluator when ``llm`` is true
    (``effect_stages=False``, ``collector.effects=batch``: without the LLM stage and the grounder).
    ``multi_sync`` passes ``counters``: the evaluator writes its counters into row ``row`` of that
    float64 memmap after every ``evaluate``, without a flush (the main process reads the file between
    batches, when workers are idle); a Ray actor's counters are read from its env instead (``counters=None``:
    :meth:`TrainingCollection._gather_counters`).

    With a ``seed``, a call in another process than the one that built the factory (the worker) also seeds
    that process's torch, numpy and ``random`` generators from it: the worker's policy copy samples the
    actions there, and a fresh process's torch generator starts from a random seed, so without it two runs of
    one config would collect different batches. (TorchRL's ``MultiSyncCollector.set_seed`` seeds the workers'
    generators too, but also re-seeds their envs with its own scheme, which would replace the env seeds here.)"""

    def __init__(self, cfg, grounder_checkpoint, num_envs: int, seed: int | None,
                 counters: str | None, row: int, n_rows: int, llm: bool, effect_stages: bool = True):
        self.cfg, self.grounder_checkpoint, self.num_envs, self.seed = cfg, grounder_checkpoint, num_envs, seed
        self.counters, self.row, self.n_rows, self.llm = counters, row, n_rows, llm
        self.effect_stages = effect_stages
        self._builder_pid = os.getpid()

    def __call__(self):
        import dataclasses
        import random

        import numpy as np
        import torch

        if self.seed is not None and os.getpid() != self._builder_pid:
            torch.manual_seed(self.seed)
            np.random.seed(self.seed % 2**32)
            random.seed(self.seed)

        evaluator = None
        if self.llm:
            from gapl.llm.evaluator import LLMEffectEvaluator

            # the failure-ratio check runs in the main process over each batch's states (TrainingCollection)
            evaluator = LLMEffectEvaluator(dataclasses.replace(self.cfg.llm, max_failure_ratio=1.0))
        if self.counters is not None:
            # A shared mapping: the main process's read of the file sees these writes through the page cache,
            # so no msync per step (one costs about a fifth of the LLM stage: docs/benchmarks.md).
            table = np.memmap(self.counters, dtype=np.float64, mode="r+",
                              shape=(self.n_rows, len(_counter_fields()))).view(np.ndarray)
            evaluate, row, names = evaluator.evaluate, self.row, _counter_fields()

            def evaluate_and_report(online_data, horizon):
                try:
                    return evaluate(online_data, horizon)
                finally:
                    c = evaluator.counters
                    table[row] = [float(getattr(c, f)) for f in names]

            evaluator.evaluate = evaluate_and_report
        return make_gapl_env_from_config(self.cfg, self.grounder_checkpoint, None, None, evaluator,
                                         num_envs=self.num_envs, seed=self.seed, batched="serial", reward_stages=False,
                                         effect_stages=self.effect_stages)


class TrainingCollection:
    """How the main job collects its training batches (``collector.kind``, ``collector.backend``).

    All kinds are on-policy in the same way: a batch of ``ppo.frames_per_batch`` frames
    (``ppo.num_envs`` envs x ``frames_per_batch / num_envs`` steps) is collected with the current
    policy, the PPO update runs on it while no env steps, and the next batch starts from the
    updated weights (``multi_sync``: ``MultiSyncCollector(update_at_each_batch=True)`` copies the
    weights into every worker before it is told to collect; ``backend=ray``:
    ``RayCollector(sync=True, update_after_each_batch=True)`` sends them to every actor). Episodes
    run on across batches in all of them.

    * ``single``: ``Collector`` over :func:`make_gapl_env_from_config` (``ParallelEnv``, all stages in
      the main process; one pipe round trip per step and env).
    * ``multi_sync``: ``workers`` processes, each with ``num_envs / workers`` envs in a ``SerialEnv``,
      the env-side stages (LLM stage with its own evaluator and cache connection, grounder, frame
      stack, step counter) and a policy copy: no IPC per step, one transfer per batch; the stages of
      both cores run at once. The reward-side stages (distiller, shaped reward: they depend on the
      distiller being trained and on ``Nor(r_env)``'s running statistics) run in the main process
      on each batch (:class:`RewardStages`). The LLM counters of the workers are added to the main
      evaluator's after each batch; ``llm.max_failure_ratio`` is checked then, over the batch's states.
    * ``backend=ray``: the ``multi_sync`` layout with Ray actors as workers (TorchRL's
      ``RayCollector``, one ``Collector`` per actor, 1 CPU each), on an embedded Ray or a cluster
      (``collector.address``); the actors' LLM counters are read from their envs after each batch
      (``get_distant_attr``). The env-side stages run in the actors (next to the envs, one transfer
      per batch) and the reward side here, as for ``multi_sync``.
    * ``collector.effects=batch`` (what ``auto`` picks for ``multi_sync`` without ``decision.mask_actions``):
      the workers (or actors) step the envs and the frame stack only; the LLM stage and the grounder evaluate
      each batch's states here, before the reward stages (:class:`EffectStages`: one LLM evaluator call and one
      grounder pass per batch instead of one per step and worker), with the run's own evaluator, so there
      are no worker counters to gather.

    Attributes:
        env: an env with the training specs (``single``: the training env itself).
    """

    def __init__(self, cfg, grounder_checkpoint, distiller, reward_norm, evaluator, *,
                 collector: CollectorConfig | None = None, seed: int | None):
        cfg = run_config(cfg)
        collector = collector if collector is not None else cfg.collector
        self.cfg, self.kind, self.evaluator = cfg, collector.kind, evaluator
        self.backend, self._collector_cfg = collector.backend, collector
        self.num_envs = cfg.ppo.num_envs
        self.workers = collector.workers_for(self.num_envs)
        self.effects = collector.effects_mode(cfg.decision.mask_actions and cfg.preset_spec.uses_llm)
        self._collector = None
        self._counters_path = None
        self._ray = contextlib.ExitStack()
        self.reward_stages = self.effect_stages = None
        self._worker_llm = False
        if self.kind == "single":
            self.env = make_gapl_env_from_config(cfg, grounder_checkpoint, distiller, reward_norm, evaluator,
                                                 num_envs=self.num_envs, seed=seed)
            return
        import tempfile

        import numpy as np

        in_workers = self.effects == "step"
        self._worker_llm = evaluator is not None and in_workers  # the LLM stage runs in the workers
        if self._worker_llm:
            self._base = {f: getattr(evaluator.counters, f) for f in _counter_fields()}
            if self.backend == "local":
                fd, self._counters_path = tempfile.mkstemp(prefix="gapl-llm-counters-", suffix=".f64")
                os.close(fd)
                np.memmap(self._counters_path, dtype=np.float64, mode="w+",
                          shape=(self.workers, len(_counter_fields()))).flush()
        per = self.num_envs // self.workers
        self._factories = [
            _WorkerEnv(cfg, grounder_checkpoint, per, None if seed is None else seed + 10_007 * i,
                       self._counters_path, i, self.workers, llm=self._worker_llm, effect_stages=in_workers)
            for i in range(self.workers)]
        # the specs (policy construction) from one env of the env side, built here and never stepped
        self.env = make_gapl_env_from_config(cfg, grounder_checkpoint, None, None, evaluator, num_envs=1,
                                             seed=None, batched="serial", reward_stages=False, effect_stages=in_workers)
        if not in_workers and (cfg.preset_spec.uses_llm or cfg.preset_spec.uses_grounder):
            self.effect_stages = EffectStages(cfg, grounder_checkpoint, evaluator)
        if cfg.preset_spec.shapes_reward:
            self.reward_stages = RewardStages(cfg, distiller, reward_norm)

    def probe(self):
        """A tensordict to run the policy on once before training (its shapes; no LLM call for ``multi_sync``)."""
        if self.kind == "single":
            return self.env.reset()
        return self.env.fake_tensordict()

    def collector(self, policy, frames_per_batch: int, total_frames: int):
        """The TorchRL collector of ``total_frames`` frames in batches of ``frames_per_batch``."""
        if self.kind == "single":
            from torchrl.collectors import Collector

            self._collector = Collector(self.env, policy, frames_per_batch=frames_per_batch,
                                        total_frames=total_frames, auto_register_policy_transforms=False)
        elif self.backend == "ray":
            self.env.close()
            self._collector = self._ray_collector(policy, frames_per_batch, total_frames)
        else:
            from torchrl.collectors import MultiSyncCollector

            self.env.close()
            self._collector = MultiSyncCollector(self._factories, policy, frames_per_batch=frames_per_batch,
                                                 total_frames=total_frames, cat_results=0, update_at_each_batch=True,
                                                 auto_register_policy_transforms=False)
        return self._collector

    def _ray_collector(self, policy, frames_per_batch: int, total_frames: int):
        """``RayCollector``: ``workers`` remote ``Collector`` actors of ``frames_per_batch / workers`` frames
        each, on the Ray that :func:`gapl.experiments.ray_cluster.connect` started or joined."""
        import ray
        from torchrl.collectors import Collector
        from torchrl.collectors.distributed import RayCollector

        from gapl.experiments.ray_cluster import ClusterConfig, connect

        c = self._collector_cfg
        if not ray.is_initialized():  # else: the caller's Ray (e.g. inside a Ray task), left running
            self._ray.enter_context(connect(ClusterConfig(address=c.address, connect_timeout_s=c.connect_timeout_s),
                                            self.workers, prefix="collector"))
        collector = RayCollector(self._factories, policy, collector_class=Collector, sync=True,
                                 update_after_each_batch=True, frames_per_batch=frames_per_batch,
                                 total_frames=total_frames, remote_configs={"num_cpus": 1, "num_gpus": 0},
                                 collector_kwargs={"auto_register_policy_transforms": False})
        collector.update_policy_weights_()  # connect the weight sync now (the first batch sends them again)
        return collector

    def postprocess(self, batch):
        """The batch as training reads it: effect stages (``collector.effects=batch``) and reward stages applied,
        the workers' LLM counters gathered (``multi_sync``, ``backend=ray``, ``collector.effects=step``)."""
        if self.kind == "single":
            return batch
        if tuple(batch.shape[:1]) != (self.num_envs,) or batch.ndim != 2:
            # multi_sync, one env per worker: [workers * T], each worker's steps in a row;
            # backend=ray: [workers, envs per worker, T] (or [workers, T]), stacked
            batch = batch.reshape(self.num_envs, -1)
        if self.effect_stages is not None:  # the run's evaluator: its counters and failure-ratio check
            batch = self.effect_stages(batch)
        if self.reward_stages is not None:
            batch = self.reward_stages(batch)
        if self._worker_llm:
            self._gather_counters()
            from gapl.transforms import LLM_VALID_KEY

            valid = batch[LLM_VALID_KEY].reshape(self.num_envs, -1)
            self.evaluator._recent.extend((~valid).T.reshape(-1).tolist())  # time order, all envs of a step
            self.evaluator._check_failure_ratio()
        return batch

    def _gather_counters(self) -> None:
        import numpy as np

        if self.backend == "ray":  # the LLM stage is the env's first transform (make_gapl_env)
            rows = self._collector.get_distant_attr("env.transform[0].counters")
            table = np.array([[float(getattr(c, f)) for f in _counter_fields()] for c in rows], dtype=np.float64)
        else:
            table = np.fromfile(self._counters_path, dtype=np.float64).reshape(self.workers,
                                                                               len(_counter_fields()))
        counters, budget = self.evaluator.counters, getattr(self.evaluator, "budget", None)
        calls, cost = counters.calls, counters.cost_usd
        for j, f in enumerate(_counter_fields()):
            base = self._base[f]
            setattr(counters, f, type(base)(base + table[:, j].sum()))
        if budget is not None:  # the run's spending (no cap with multi_sync: validated by the recipe)
            budget.calls += counters.calls - calls
            budget.add_cost(counters.cost_usd - cost)

    @property
    def is_closed(self) -> bool:
        return self._collector is None and self.env.is_closed

    def close(self) -> None:
        """Shut the collector (and its workers) down, close the envs and stop an embedded Ray; idempotent."""
        if self._collector is not None:
            if self.backend == "ray" and self._worker_llm and self._collector.remote_collectors:
                self._gather_counters()  # the actors' last counts (after the last batch they are final)
            self._collector.shutdown()
            if self.backend == "local" and self.kind == "multi_sync" and self._worker_llm:
                self._gather_counters()
            self._collector = None
        self._ray.close()
        if not self.env.is_closed:
            self.env.close()
        if self._counters_path is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._counters_path)
            self._counters_path = None
