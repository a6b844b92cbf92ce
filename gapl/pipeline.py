"""``make_*`` factories of the GAPL pipeline, shared by ``recipes/gapl_ppo.py`` and user code.

Presets (paper Table 2):

=============  ==================  ===============================  =========================
preset         stages              shaped reward (w_llm, w_gro, w_env)  distiller
=============  ==================  ===============================  =========================
gapl           LLM + grounder      config (default 0.3, 0.6, 0.1)     trained jointly
wo_llm         grounder only       (0, w_llm + w_gro, w_env)         none (u = psi(o^GRO))
wo_sim         LLM only            (w_llm + w_gro, 0, w_env)         none (u = psi(o^LLM))
wo_distiller   none                env reward only (plain PPO)       none
=============  ==================  ===============================  =========================
"""

from __future__ import annotations

import functools
from typing import Any

PRESETS = ("gapl", "wo_llm", "wo_sim", "wo_distiller")


def preset_weights(preset: str, w_llm: float, w_gro: float, w_env: float) -> tuple[float, float, float]:
    from gapl.config import check_choice

    check_choice("preset", preset, PRESETS)
    if preset == "wo_llm":
        return 0.0, w_llm + w_gro, w_env
    if preset == "wo_sim":
        return w_llm + w_gro, 0.0, w_env
    if preset == "wo_distiller":
        return 0.0, 0.0, 1.0
    return w_llm, w_gro, w_env


def make_gapl_env(
    scenario: str,
    *,
    preset: str = "gapl",
    num_envs: int = 4,
    grounder_checkpoint: str | None = None,
    distiller=None,
    reward_norm=None,
    llm_config=None,
    alpha: float = 0.9,
    utility_baseline: str = "actions",
    env_reward_norm: str = "running",
    update_reward_norm: bool = True,
    weights: tuple[float, float, float] = (0.3, 0.6, 0.1),
    top_n: int = 5,
    horizon: int = 10,
    seq_len: int = 4,
    vehicles_count: int = 10,
    env_knobs: dict[str, Any] | None = None,
    seed: int | None = None,
    evaluator=None,
):
    """The transformed env of one preset: ``ParallelEnv(num_envs)`` (or one env) + the GAPL stages.

    Order: LLMEffectTransform, GrounderTransform, DistillerTransform, ShapedRewardTransform,
    the last ``seq_len`` observations stacked as ``observation_stack`` (UnsqueezeTransform + CatFrames), RewardSum of the shaped and the raw reward, StepCounter.
    """
    from torchrl.envs import CatFrames, Compose, ParallelEnv, RewardSum, StepCounter, TransformedEnv, UnsqueezeTransform

    from gapl.envs import make_env
    from gapl.transforms import (
        ENV_REWARD_KEY, DistillerTransform, GrounderTransform, LLMEffectTransform, ShapedRewardTransform,
    )

    knobs = dict(vehicles_count=vehicles_count, **(env_knobs or {}))
    create = functools.partial(make_env, scenario, **knobs)
    base = ParallelEnv(num_envs, create, use_buffers=False) if num_envs > 1 else create()
    if seed is not None:
        base.set_seed(seed)
    w_llm, w_gro, w_env = preset_weights(preset, *weights)
    stages = []
    if preset in ("gapl", "wo_sim"):
        stages.append(LLMEffectTransform(scenario, llm_config, horizon=horizon, top_n=top_n, env_knobs=env_knobs,
                                         evaluator=evaluator))
    if preset in ("gapl", "wo_llm"):
        stages.append(GrounderTransform(grounder_checkpoint, scenario=scenario, n_vehicles=vehicles_count))
    if preset != "wo_distiller":
        mode = {"gapl": "distill", "wo_llm": "gro_only", "wo_sim": "llm_only"}[preset]
        stages.append(DistillerTransform(distiller, alpha=alpha, reward_norm=reward_norm, mode=mode,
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
"""``decision.env_reward_norm`` of a run whose config predates the key (2026-12-15): its ``Nor(r_env)``
was never updated (the TransformedEnv eval-mode pitfall, :class:`gapl.transforms.DistillerTransform`),
i.e. the identity."""


def make_gapl_env_from_config(cfg: dict[str, Any], grounder_checkpoint, distiller, reward_norm, evaluator, *,
                              num_envs: int, seed: int | None, update_reward_norm: bool = True):
    """:func:`make_gapl_env` from a ``recipes/gapl_ppo.py`` config (its ``decision``, ``warmup``, ``ppo`` and
    ``env`` groups): the env of training (``update_reward_norm=True``), of the recipe's evaluation and of
    shaped-return replays (``False``: ``Nor(r_env)`` frozen)."""
    d = cfg["decision"]
    return make_gapl_env(
        cfg["scenario"], preset=cfg["preset"], num_envs=num_envs,
        grounder_checkpoint=str(grounder_checkpoint) if grounder_checkpoint else None,
        distiller=distiller, reward_norm=reward_norm, alpha=d["alpha"], utility_baseline=d["utility_baseline"],
        env_reward_norm=d.get("env_reward_norm", LEGACY_ENV_REWARD_NORM), update_reward_norm=update_reward_norm,
        weights=(d["w_llm"], d["w_gro"], d["w_env"]),
        top_n=d["top_n"], horizon=cfg["warmup"]["horizon"], seq_len=cfg["ppo"]["seq_len"],
        vehicles_count=cfg["env"]["vehicles_count"], env_knobs=dict(cfg["env"]["knobs"]), seed=seed,
        evaluator=evaluator)
