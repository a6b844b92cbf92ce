"""Typed config of the main job (``recipes/gapl_ppo.py``, :func:`gapl.decision.train.run`): one dataclass
per concern, each field with its default, its doc and its allowed values (:func:`gapl.config.option`).

The defaults are written here only. ``recipes/config/gapl_ppo.yaml`` composes the Hydra schema
:data:`SCHEMA_NAME` (the plain dict of :class:`TrainRunConfig`'s defaults, registered in Hydra's
``ConfigStore`` on import of this module), so ``python recipes/gapl_ppo.py ppo.lr=1e-3`` overrides any
field and an unknown key is Hydra's error. The schema is untyped on purpose: every value is
checked by :func:`gapl.config.check_config` (through :meth:`TrainRunConfig.from_dict`), whose
messages name the dotted field and the allowed values.

Sections reuse the configs of their stage: ``llm:`` is :class:`gapl.llm.evaluator.LLMConfig` itself,
``collector:`` is :class:`gapl.decision.pipeline.CollectorConfig`; ``warmup:`` and ``grounder:`` are the
main job's view of :class:`gapl.effects.warmup.WarmupConfig` and :class:`gapl.grounder.train.TrainConfig`
(their defaults, except the main job's small ``warmup.samples``), converted by :meth:`WarmupStage.config`
and :meth:`GrounderStage.config`, which also validate them.

Example:
    >>> from gapl.decision.config import TrainRunConfig
    >>> cfg = TrainRunConfig.from_dict({"scenario": "merge", "ppo": {"lr": 1e-3}})
    >>> cfg.ppo.lr, cfg.out, cfg.preset_spec.uses_llm
    (0.001, 'runs/gapl_ppo/merge-gapl-s0', True)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from gapl.config import ConfigError, check_config, from_mapping, interpolate, option, to_mapping
from gapl.decision.pipeline import LEGACY_ADVICE_CREDIT, LEGACY_ENV_REWARD_NORM, PRESETS, CollectorConfig, Preset
from gapl.decision.utility import (
    ADVICE_CREDITS,
    DISTILLER_ALPHA,
    ENV_REWARD_NORMS,
    SHAPED_REWARD_WEIGHTS,
    UTILITY_BASELINES,
)
from gapl.effects.rollouts import CONTINUATIONS
from gapl.effects.warmup import WARMUP_BEHAVIOURS, WARMUP_DRIVERS, WarmupConfig
from gapl.grounder.train import TrainConfig
from gapl.llm.evaluator import LLMConfig

SCHEMA_NAME = "gapl_ppo_schema"
"""Hydra ``ConfigStore`` name of the main job's defaults (``defaults: [gapl_ppo_schema, _self_]``)."""

MAX_NUM_ENVS = 64
"""Upper bound of ``ppo.num_envs``: one process per env (``ParallelEnv``); more only thrashes a machine."""

MAX_TOTAL_FRAMES = 1_000_000_000
"""Upper bound of ``ppo.total_frames`` (1e9: years of collection at this pipeline's tens of frames per second)."""

@dataclass(frozen=True)
class EnvConfig:
    """``env:`` the scenario's settings."""

    vehicles_count: int = option(WarmupConfig.vehicles_count, "N, observed vehicles (ego included)", min=2, max=50)
    knobs: dict = option(default_factory=dict, doc="further scenario knobs: lanes_count, vehicles_density, ... "
                                                   "(gapl.envs.scenario_config)")
    grid: dict | None = option(None, "train over a grid of knob values, one cell drawn per episode from the env's "
                               "seed (gapl.envs.grid.EnvGrid), e.g. {lanes_count: [2, 3, 4], vehicles_density: [2, 3]} "
                               "(the paper's, gapl.envs.grid.PAPER_GRID); knobs: lanes_count, vehicles_density "
                               "(highway), not also in env.knobs; the warm-up data, the final evaluation and the curve "
                               "points are drawn over the same grid; null: every episode at env.knobs")


@dataclass(frozen=True)
class WarmupStage:
    """``warmup:`` the warm-up data stage (:class:`gapl.effects.warmup.WarmupConfig`)."""

    samples: int = option(8000, "(state, action) samples (paper: 24000; 8000 keeps the main job near 10 min here, "
                          "docs/advice.md)", min=1)
    horizon: int = option(WarmupConfig.horizon, "L, decision steps per rollout (also the LLM prompt's horizon)")
    num_rollouts: int = option(WarmupConfig.num_rollouts, "K, rollouts per (state, action)")
    continuation: str = option(WarmupConfig.continuation, "after a rollout's first step: repeat the action (the "
                               "paper) | idm_mobil (an IDM/MOBIL driver drives on) | slower (the ego brakes; "
                               "gapl.effects.rollouts)",
                               choices=CONTINUATIONS)
    workers: int = option(WarmupConfig.workers, "worker processes (1: in this process)", min=1, max=64)
    behaviour: str = option(WarmupConfig.behaviour, "who drives the warm-up episodes: random (the paper) | mixed "
                            "(every other episode driven by `driver`)", choices=WARMUP_BEHAVIOURS)
    epsilon: float = option(WarmupConfig.epsilon, "behaviour=mixed: random-action chance in the driven episodes")
    driver: str = option(WarmupConfig.driver, "behaviour=mixed: idm_mobil | greedy (argmax psi of driver_grounder)",
                         choices=WARMUP_DRIVERS)
    driver_grounder: str | None = option(None, "driver=greedy: the grounder.pt whose advice drives")
    out: str = option("artifacts/warmup/${scenario}-n${env.vehicles_count}", "the dataset's directory (reused when "
                      "its config matches)")

    def config(self, scenario: str, env: EnvConfig) -> WarmupConfig:
        """The warm-up job's config of this stage (validates horizon, num_rollouts, the scenario and its knobs)."""
        knobs = dict(env.knobs) if env.grid is None else {**env.knobs, "grid": dict(env.grid)}
        return WarmupConfig(scenario=scenario, samples=self.samples, horizon=self.horizon,
                            num_rollouts=self.num_rollouts, vehicles_count=env.vehicles_count, env=knobs,
                            workers=self.workers, seed=0, out=self.out, continuation=self.continuation,
                            behaviour=self.behaviour, epsilon=self.epsilon, driver=self.driver,
                            driver_grounder=self.driver_grounder)


MIRROR_CHOICES = ("auto", "on", "off")
"""``grounder.mirror``'s values."""

LEGACY_GROUNDER_MIRROR = "off"
"""``grounder.mirror`` of a stored config written before the option existed (its grounder was not mirrored)."""


@dataclass(frozen=True)
class GrounderStage:
    """``grounder:`` the grounder stage (:class:`gapl.grounder.train.TrainConfig`)."""

    out: str = option("artifacts/grounder/${scenario}-n${env.vehicles_count}", "the grounder's directory (reused "
                      "when its data and config match)")
    max_epochs: int = option(TrainConfig.max_epochs, "most training epochs (the paper's, Appendix A)")
    patience: int = option(TrainConfig.patience, "early stopping on the validation loss [epochs]")
    lr: float = option(TrainConfig.lr, "Adam learning rate")
    batch_size: int = option(TrainConfig.batch_size, "states per minibatch (x 5 actions)")
    mirror: str = option("auto", "average crash, energy and comfort over the state and its left-right mirror "
                         "(gapl.grounder.model.GrounderConfig.mirror): auto (on where the road is symmetric: highway "
                         "with one lanes_count; off elsewhere) | on (highway only) | off", choices=MIRROR_CHOICES)
    approach: bool = option(False, "also feed the grounder closest-approach features per action and vehicle "
                            "(gapl.grounder.approach; docs/advice.md, \"Closest-approach features\")")

    def config(self) -> TrainConfig:
        """The grounder training's config (validates the values)."""
        return TrainConfig(lr=self.lr, batch_size=self.batch_size, max_epochs=self.max_epochs, patience=self.patience)

    def use_mirror(self, scenario: str, env: EnvConfig) -> bool:
        """Whether the grounder mirrors (``mirror=on`` where it does not apply is a ``ConfigError``)."""
        from gapl.grounder.train import MIRROR_SCENARIOS, check_mirror

        lanes_grid = "lanes_count" in (env.grid or {})
        if self.mirror == "on":
            check_mirror(True, scenario, "grounder.mirror", given="on")
            if lanes_grid:
                raise ConfigError("grounder.mirror=on needs one lanes_count; env.grid varies it (use auto or off)")
            return True
        return self.mirror == "auto" and scenario in MIRROR_SCENARIOS and not lanes_grid


@dataclass(frozen=True)
class DecisionConfig:
    """``decision:`` the Effect-Aware Decision Maker: utilities and the shaped reward (docs/decision.md)."""

    alpha: float = option(DISTILLER_ALPHA, "distiller weight in u_llm / u_gro", min=0.0, max=1.0)
    utility_baseline: str = option("actions", "actions: psi(o[a]) - mean_b psi(o[b]); best: psi(o[a]) - max_b psi(o[b]) "
                                   "(<= 0); none: psi(o[a]) as written",
                                   choices=UTILITY_BASELINES)
    advice_credit: str = option("return", "return: the shaped reward is PPO's reward, the advice enters the "
                                "discounted return (the paper) | step: GAE on the shaped reward without the advice's "
                                "share, which is added to its own step's advantage only (docs/decision.md)",
                                choices=ADVICE_CREDITS)
    env_reward_norm: str = option("running", "Nor(r_env) in u_llm / u_gro: running (standardised, statistics of the "
                                  "training steps) | none (the raw r_env)", choices=ENV_REWARD_NORMS)
    w_llm: float = option(SHAPED_REWARD_WEIGHTS[0], "shaped reward weight of u_llm (Appendix F, best)", min=0.0, max=1.0)
    w_gro: float = option(SHAPED_REWARD_WEIGHTS[1], "shaped reward weight of u_gro", min=0.0, max=1.0)
    w_env: float = option(SHAPED_REWARD_WEIGHTS[2], "shaped reward weight of r_env", min=0.0, max=1.0)
    top_n: int = option(5, "LLM candidate set size", min=1, max=5)
    mask_actions: bool = option(False, "restrict the policy to the LLM's candidates")

    @property
    def weights(self) -> tuple[float, float, float]:
        """``(w_llm, w_gro, w_env)`` as configured (a preset may change them: :meth:`Preset.weights`)."""
        return self.w_llm, self.w_gro, self.w_env


@dataclass(frozen=True)
class PPOConfig:
    """``ppo:`` joint PPO + distiller training (Appendix A)."""

    num_envs: int = option(4, "parallel envs", min=1, max=MAX_NUM_ENVS)
    frames_per_batch: int = option(256, "frames per collected batch (a multiple of num_envs)", min=1)
    total_frames: int = option(4096, "training budget [frames] (paper-size: README); the one PPO key that may grow "
                               "on resume=true", min=1, max=MAX_TOTAL_FRAMES)
    epochs: int = option(4, "passes over each batch", min=1)
    minibatch: int = option(128, "frames per optimizer step", min=1)
    gamma: float = option(0.95, "discount", min=0.0, max=1.0)
    lmbda: float = option(0.95, "GAE lambda", min=0.0, max=1.0)
    clip: float = option(0.2, "PPO clip epsilon", min=0.0, max=1.0)
    entropy: float = option(0.1, "entropy bonus coefficient", min=0.0, max=10.0)
    lr: float = option(3.0e-4, "actor-critic learning rate", min=0.0, max=1.0)
    distiller_lr: float = option(3.0e-3, "distiller learning rate (same optimizer, own group)", min=0.0, max=1.0)
    lambda_ppo: float = option(1.0, "lambda_PPO in L = lambda_PPO L_PPO + lambda_Dis L_Dis", min=0.0, max=100.0)
    lambda_dis: float = option(1.0, "lambda_Dis", min=0.0, max=100.0)
    seq_len: int = option(4, "frames seen by the Transformer policy", min=1)
    d_model: int = option(64, "policy width (a multiple of 4, the attention heads)", min=8)
    max_grad_norm: float = option(0.5, "gradient clipping norm", min=0.0, max=1e6)

    def check(self) -> None:
        if self.frames_per_batch % self.num_envs:
            raise ConfigError(f"ppo.frames_per_batch={self.frames_per_batch} must be a multiple of "
                              f"ppo.num_envs={self.num_envs}")
        if self.d_model % 4:
            raise ConfigError(f"ppo.d_model={self.d_model} must be a multiple of 4 (the attention heads)")


EVAL_BASELINES = ("idm_mobil", "random", "none")
"""``eval.baseline``: the planners of :mod:`gapl.evaluation.planners` the main job's summary compares with
(cheap ones: no LLM, no rollouts), or ``none``."""


@dataclass(frozen=True)
class EvalConfig:
    """``eval:`` the final evaluation, learning-curve points and videos."""

    episodes: int = option(8, "deterministic evaluation episodes (0: none)", min=0)
    every_frames: int = option(0, "learning curve: also evaluate every so many training frames (and at frame 0), "
                               "rows in <out>/curve.csv; a multiple of ppo.frames_per_batch; 0: final only", min=0)
    curve_episodes: int = option(8, "episodes per curve point, fixed env seeds "
                                 "(gapl.experiments.curves.curve_env_seeds)", min=1)
    baseline: str = option("idm_mobil", "planner also evaluated on the same episodes (same env reset seeds), "
                           "printed beside the policy in the summary; none: no baseline", choices=EVAL_BASELINES)
    video: bool = option(False, "MP4 + GIF of the saved policy in <out>/videos, effects panel beside the road")
    video_episodes: int = option(1, "eval.video=true: how many episodes get a video", min=1)


@dataclass(frozen=True)
class TrainRunConfig:
    """The main job: warm-up data -> grounder -> joint PPO + distiller training -> evaluation summary."""

    scenario: str = option("highway", "highway | merge | roundabout | intersection")
    preset: str = option("gapl", "gapl | wo_llm | wo_sim | wo_distiller (ablations, paper Table 2; "
                         "gapl.decision.pipeline.PRESETS)", choices=tuple(PRESETS))
    seed: int = option(0, "training seed (policy init, env seeds)", min=0)
    out: str = option("runs/gapl_ppo/${scenario}-${preset}-s${seed}", "the run directory")
    resume: bool = option(False, "continue from <out>/checkpoint.pt")
    checkpoint_every: int = option(4, "batches between checkpoints", min=1)
    logger: str = option("csv", "csv | tensorboard | wandb | mlflow (offline, files in out; <out>/logs CSV always; "
                         "docs/logging.md)")
    progress: bool = option(True, "progress bars")
    env: EnvConfig = field(default_factory=EnvConfig)
    warmup: WarmupStage = field(default_factory=WarmupStage)
    grounder: GrounderStage = field(default_factory=GrounderStage)
    llm: LLMConfig = field(default_factory=LLMConfig)
    decision: DecisionConfig = field(default_factory=DecisionConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    @property
    def preset_spec(self) -> Preset:
        """The :class:`gapl.decision.pipeline.Preset` named by ``preset``."""
        return PRESETS[self.preset]

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any] | TrainRunConfig) -> TrainRunConfig:
        """The checked config of a plain nested dict (Hydra's, missing keys: the defaults) or of a
        ``TrainRunConfig``; ``${...}`` in the paths are resolved against the config's values."""
        cfg = raw if isinstance(raw, cls) else from_mapping(cls, raw)
        return check_config(cfg.resolved())

    @classmethod
    def from_stored(cls, raw: Mapping[str, Any]) -> TrainRunConfig:
        """The config stored in a run's checkpoint, read as written (unknown keys ignored, values not
        checked); a config without ``decision.env_reward_norm`` gets :data:`LEGACY_ENV_REWARD_NORM`, one without
        ``decision.advice_credit`` gets :data:`LEGACY_ADVICE_CREDIT`, one without ``grounder.mirror``
        :data:`LEGACY_GROUNDER_MIRROR`, one without ``grounder.approach`` ``False`` (its grounder had none)."""
        decision = dict(raw.get("decision") or {})
        decision.setdefault("env_reward_norm", LEGACY_ENV_REWARD_NORM)
        decision.setdefault("advice_credit", LEGACY_ADVICE_CREDIT)
        grounder = {"mirror": LEGACY_GROUNDER_MIRROR, "approach": False, **(raw.get("grounder") or {})}
        return from_mapping(cls, {**raw, "decision": decision, "grounder": grounder}, strict=False).resolved()

    def to_dict(self) -> dict[str, Any]:
        """The plain nested dict (what a checkpoint stores as its ``config``)."""
        return to_mapping(self)

    def resolved(self) -> TrainRunConfig:
        """The config with ``${key}`` / ``${section.key}`` in ``out``, ``warmup.out`` and ``grounder.out``
        replaced by the values (as Hydra's interpolation does)."""
        def sub(text: str) -> str:
            return interpolate(self, text)

        return dataclasses.replace(self, out=sub(self.out),
                                   warmup=dataclasses.replace(self.warmup, out=sub(self.warmup.out)),
                                   grounder=dataclasses.replace(self.grounder, out=sub(self.grounder.out)))

    def check(self) -> None:
        """Rules about several fields (each value alone is checked by its field's metadata)."""
        check_env_grid(self)
        check_stage_configs(self)
        check_preset_weights(self)
        check_curve(self)
        check_collector(self)


def check_env_grid(cfg: TrainRunConfig) -> None:
    """``env.grid`` is a valid :class:`gapl.envs.grid.EnvGrid` for the scenario, ``env.vehicles_count`` and
    ``env.knobs`` (``ConfigError`` naming ``env.grid.<knob>`` and the allowed values); it is kept as
    ``{knob: [values]}`` (plain lists, as a checkpoint stores it)."""
    if cfg.env.grid is None:
        return
    from gapl.envs.grid import EnvGrid

    grid = EnvGrid.from_mapping(cfg.env.grid, cfg.scenario, vehicles_count=cfg.env.vehicles_count,
                                knobs=cfg.env.knobs, field="env.grid")
    object.__setattr__(cfg.env, "grid", grid.to_mapping())  # frozen dataclass, as check_config does


def check_stage_configs(cfg: TrainRunConfig) -> None:
    """``warmup:`` and ``grounder:`` convert to their stage's configs (which check their own values)."""
    cfg.warmup.config(cfg.scenario, cfg.env)
    cfg.grounder.config()
    cfg.grounder.use_mirror(cfg.scenario, cfg.env)
    if cfg.grounder.approach and cfg.env.grid:
        raise ConfigError(f"grounder.approach=true needs one env configuration (the observation's ranges); env.grid "
                          f"varies {sorted(cfg.env.grid)}")


def check_preset_weights(cfg: TrainRunConfig) -> None:
    """The preset's shaped-reward weights sum to 1 (``ShapedRewardTransform``'s constraint)."""
    from gapl.decision.transforms import ShapedRewardTransform

    ShapedRewardTransform(*cfg.preset_spec.weights(*cfg.decision.weights))


def check_curve(cfg: TrainRunConfig) -> None:
    """``eval.every_frames`` against ``ppo.frames_per_batch`` (:func:`gapl.experiments.curves.check_curve_settings`)."""
    from gapl.experiments.curves import check_curve_settings

    check_curve_settings(cfg.eval.every_frames, cfg.eval.curve_episodes, cfg.ppo.frames_per_batch)


def check_collector(cfg: TrainRunConfig) -> None:
    """``collector.effects`` fits ``collector.kind`` and ``decision.mask_actions``; LLM budget caps need the LLM
    calls in the main process, where the run's budget is kept: ``collector.kind=single``, or ``multi_sync`` with
    ``collector.effects`` resolved to ``batch``."""
    effects = cfg.collector.effects_mode(cfg.decision.mask_actions and cfg.preset_spec.uses_llm)
    llm = cfg.llm
    caps = [k for k in ("max_calls", "max_cost_usd") if getattr(llm, k) is not None]
    if caps and cfg.collector.kind == "multi_sync" and effects == "step":
        raise ConfigError(f"llm.{caps[0]}={getattr(llm, caps[0])!r} needs the LLM calls in the main process, where the "
                          "run's budget is kept; with collector.kind=multi_sync and collector.effects=step (or "
                          "decision.mask_actions=true) they happen in the worker processes, each with its own budget; "
                          "allowed: collector.kind=single, or collector.effects=batch/auto without "
                          "decision.mask_actions, or no cap (null)")


def register_schema() -> None:
    """Register :data:`SCHEMA_NAME` (the defaults of :class:`TrainRunConfig`) in Hydra's ``ConfigStore``."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node=TrainRunConfig().to_dict())


register_schema()
