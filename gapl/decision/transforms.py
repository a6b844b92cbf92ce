"""Effect-Aware Decision Maker as TorchRL transforms: DistillerTransform and ShapedRewardTransform.

Place them after ``LLMEffectTransform`` and ``GrounderTransform`` in a ``Compose``: at each step
they read the effects written for the state the action was taken in (the step's input
tensordict) and the env reward of the step (the output), and write:

* ``DistillerTransform``: ``("gapl", "u_llm")`` and ``("gapl", "u_gro")`` for the executed action,
  ``u_llm = alpha D(o^LLM[a]) + (1 - alpha) Nor(r_env)`` and
  ``u_gro = alpha psi(o^GRO[a]) + (1 - alpha) Nor(r_env)``; where the LLM answer was invalid,
  ``u_llm`` falls back to ``u_gro`` (counted in ``llm_fallback_steps``; in the ``llm_only`` mode of
  the w/o SIM ablation, which has no grounder, the utility term is 0 instead). With
  ``baseline="actions"`` (the default, see ``gapl.decision.utility.UTILITY_BASELINES``) the utility of the
  executed action is taken relative to the mean utility of the 5 actions in the same state, i.e.
  ``D(o^LLM[a]) - mean_b D(o^LLM[b])`` and ``psi(o^GRO[a]) - mean_b psi(o^GRO[b])``;
  ``baseline="best"`` takes it relative to the best action's (``- max_b``, at most 0);
  ``baseline="none"`` is the paper's formula read literally.
  It also writes ``("gapl", "u_env")``, the env-reward share ``(1 - alpha) Nor(r_env)`` inside both
  utilities.
* ``ShapedRewardTransform``: ``reward = w_env r_env + w_llm u_llm + w_gro u_gro``, the raw env
  reward under ``("gapl", "env_reward")`` and, where ``u_env`` is there, the advice's share of the shaped
  reward under ``("gapl", "advice_reward")``: ``w_llm (u_llm - u_env) + w_gro (u_gro - u_env)``, what the
  main job's ``decision.advice_credit=step`` credits to its own step only (``docs/decision.md``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from gapl.decision.utility import DISTILLER_ALPHA, ENV_REWARD_NORMS, SHAPED_REWARD_WEIGHTS
from gapl.grounder.transform import GRO_EFFECTS_KEY
from gapl.llm.transform import LLM_EFFECTS_KEY, LLM_VALID_KEY

U_LLM_KEY = ("gapl", "u_llm")
U_GRO_KEY = ("gapl", "u_gro")
U_ENV_KEY = ("gapl", "u_env")
ENV_REWARD_KEY = ("gapl", "env_reward")
ADVICE_REWARD_KEY = ("gapl", "advice_reward")


def _add_reward_keys(spec: Composite, keys, shape) -> Composite:
    for key in keys:
        parent = spec
        for k in key[:-1]:
            if k not in parent.keys():
                parent[k] = Composite(shape=spec.shape, device=spec.device)
            parent = parent[k]
        spec[key] = Unbounded(shape, dtype=torch.float32, device=spec.device)
    return spec


class DistillerTransform(Transform):
    """Grounding distiller: writes the LLM and grounder utilities of the executed action.

    Args:
        distiller: a :class:`gapl.decision.utility.Distiller` (trained jointly with PPO; used here without grad).
        alpha: distiller weight (:data:`gapl.decision.utility.DISTILLER_ALPHA`).
        reward_norm: a :class:`gapl.decision.utility.RunningNorm` for ``Nor(r_env)``.
        env_reward_norm: ``"running"``: ``Nor(r_env)`` standardises with ``reward_norm``'s running
            statistics; ``"none"``: the raw ``r_env`` (what the pitfall below amounts to; stored run
            configs without the key read as ``"none"``, ``gapl.decision.pipeline.LEGACY_ENV_REWARD_NORM``).
        update_norm: update ``reward_norm`` with every step's env reward (training); ``False``
            freezes it (evaluation, shaped-return replays). An explicit switch, not ``self.training``:
            TorchRL's ``TransformedEnv`` puts its transforms in eval mode when it is built, so a
            ``training`` test is silently never true in a collector.
    """

    MODES = ("distill", "llm_only", "gro_only")
    ENV_REWARD_NORMS = ENV_REWARD_NORMS

    def __init__(self, distiller, alpha: float = DISTILLER_ALPHA, reward_norm=None, weights=None,
                 mode: str = "distill", baseline: str = "actions", env_reward_norm: str = "running",
                 update_norm: bool = True):
        from gapl.config import check_choice, check_float
        from gapl.decision.utility import UTILITY_BASELINES, UTILITY_WEIGHTS, RunningNorm

        super().__init__(in_keys=[LLM_EFFECTS_KEY, GRO_EFFECTS_KEY, "action", "reward"],
                         out_keys=[U_LLM_KEY, U_GRO_KEY, U_ENV_KEY])
        self.alpha = check_float("alpha", alpha, min_value=0.0, max_value=1.0)
        # distill: the paper; llm_only ("w/o SIM"): no grounder, u_llm = alpha psi(o^LLM) + ...;
        # gro_only ("w/o LLM"): no LLM, u_llm = u_gro
        self.mode = check_choice("mode", mode, self.MODES)
        self.baseline = check_choice("baseline", baseline, UTILITY_BASELINES)
        self.env_reward_norm = check_choice("env_reward_norm", env_reward_norm, self.ENV_REWARD_NORMS)
        self.update_norm = check_choice("update_norm", update_norm, (True, False))
        self.distiller = distiller
        self.reward_norm = reward_norm if reward_norm is not None else RunningNorm()
        self.weights = tuple(weights) if weights is not None else UTILITY_WEIGHTS
        self.llm_fallback_steps = 0

    @torch.no_grad()
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        from gapl.decision.utility import executed_utility, psi

        action = tensordict.get("action")
        reward = next_tensordict.get("reward")  # [..., 1]
        if self.env_reward_norm == "none":
            nr = reward.squeeze(-1)
        else:
            if self.update_norm:
                self.reward_norm.update(reward)
            nr = self.reward_norm(reward).squeeze(-1)
        mean, std = self.distiller.mean, self.distiller.std
        if self.mode != "llm_only":
            psi_gro = psi(tensordict.get(GRO_EFFECTS_KEY), mean, std, self.weights)  # [..., 5]
            u_gro = self.alpha * executed_utility(psi_gro, action, self.baseline) + (1 - self.alpha) * nr
        if self.mode == "gro_only":
            u_llm = u_gro
        else:
            o_llm = tensordict.get(LLM_EFFECTS_KEY)
            head = psi(o_llm, mean, std, self.weights) if self.mode == "llm_only" else self.distiller(o_llm)
            u_llm = self.alpha * executed_utility(head, action, self.baseline) + (1 - self.alpha) * nr
        if self.mode == "llm_only":
            u_gro = u_llm
        valid = tensordict.get(LLM_VALID_KEY, None)
        if valid is not None and self.mode == "distill":
            self.llm_fallback_steps += int((~valid).sum())
            u_llm = torch.where(valid, u_llm, u_gro)
        elif valid is not None and self.mode == "llm_only":  # no grounder to fall back on: a neutral utility
            self.llm_fallback_steps += int((~valid).sum())
            u_llm = u_gro = torch.where(valid, u_llm, (1 - self.alpha) * nr)
        next_tensordict.set(U_LLM_KEY, u_llm.unsqueeze(-1).to(torch.float32))
        next_tensordict.set(U_GRO_KEY, u_gro.unsqueeze(-1).to(torch.float32))
        next_tensordict.set(U_ENV_KEY, ((1 - self.alpha) * nr).unsqueeze(-1).to(torch.float32))
        return next_tensordict

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        return _add_reward_keys(reward_spec, self.out_keys, reward_spec["reward"].shape)


class ShapedRewardTransform(Transform):
    """``reward = w_env r_env + w_llm u_llm + w_gro u_gro`` (paper Eq. shaped reward; default weights:
    Appendix F's best, :data:`gapl.decision.utility.SHAPED_REWARD_WEIGHTS`); the raw reward is kept under
    ``("gapl", "env_reward")``; where the step has ``("gapl", "u_env")`` (``DistillerTransform``), the advice's
    share ``w_llm (u_llm - u_env) + w_gro (u_gro - u_env)`` under ``("gapl", "advice_reward")``.

    Args:
        w_llm: weight of ``u_llm``.
        w_gro: weight of ``u_gro``.
        w_env: weight of the env reward; the three sum to 1 (the paper's constraint).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from gapl.decision.transforms import ShapedRewardTransform
        >>> t = ShapedRewardTransform(w_llm=0.3, w_gro=0.6, w_env=0.1)
        >>> nxt = TensorDict({"reward": torch.ones(1), ("gapl", "u_llm"): torch.full((1,), 2.0),
        ...                   ("gapl", "u_gro"): torch.full((1,), 3.0), ("gapl", "u_env"): torch.full((1,), 0.5)}, [])
        >>> out = t._step(TensorDict({}, []), nxt)
        >>> round(float(out["reward"]), 4), round(float(out["gapl", "advice_reward"]), 4)
        (2.5, 1.95)
    """

    def __init__(self, w_llm: float = SHAPED_REWARD_WEIGHTS[0], w_gro: float = SHAPED_REWARD_WEIGHTS[1],
                 w_env: float = SHAPED_REWARD_WEIGHTS[2]):
        from gapl.config import ConfigError, check_float

        super().__init__(in_keys=["reward", U_LLM_KEY, U_GRO_KEY], out_keys=["reward", ENV_REWARD_KEY])
        self.w_llm = check_float("w_llm", w_llm, min_value=0.0, max_value=1.0)
        self.w_gro = check_float("w_gro", w_gro, min_value=0.0, max_value=1.0)
        self.w_env = check_float("w_env", w_env, min_value=0.0, max_value=1.0)
        if abs(self.w_llm + self.w_gro + self.w_env - 1.0) > 1e-6:
            raise ConfigError(f"w_llm + w_gro + w_env = {self.w_llm + self.w_gro + self.w_env:g}; the paper's "
                              "constraint requires they sum to 1")

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        r = next_tensordict.get("reward")
        next_tensordict.set(ENV_REWARD_KEY, r.clone())
        shaped = self.w_env * r
        if self.w_llm:
            shaped = shaped + self.w_llm * next_tensordict.get(U_LLM_KEY)
        if self.w_gro:
            shaped = shaped + self.w_gro * next_tensordict.get(U_GRO_KEY)
        next_tensordict.set("reward", shaped.to(r.dtype))
        u_env = next_tensordict.get(U_ENV_KEY, None)
        if u_env is not None:
            advice = torch.zeros_like(u_env)
            if self.w_llm:
                advice = advice + self.w_llm * (next_tensordict.get(U_LLM_KEY) - u_env)
            if self.w_gro:
                advice = advice + self.w_gro * (next_tensordict.get(U_GRO_KEY) - u_env)
            next_tensordict.set(ADVICE_REWARD_KEY, advice.to(r.dtype))
        return next_tensordict

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        keys = [ENV_REWARD_KEY, ADVICE_REWARD_KEY] if U_ENV_KEY in reward_spec.keys(True) else [ENV_REWARD_KEY]
        return _add_reward_keys(reward_spec, keys, reward_spec["reward"].shape)
