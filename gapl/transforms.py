"""All GAPL stages as TorchRL transforms, in one import (each lives in the package of its paper module:
:mod:`gapl.llm.transform`, :mod:`gapl.grounder.transform`, :mod:`gapl.decision.transforms`).

The keys they write are documented constants:

* :class:`GrounderTransform` -> ``GRO_EFFECTS_KEY = ("gapl", "gro_effects")``, ``[..., 5, 4]``
* :class:`LLMEffectTransform` -> ``LLM_EFFECTS_KEY = ("gapl", "llm_effects")`` ``[..., 5, 4]``,
  ``LLM_VALID_KEY`` ``[...]`` bool, ``LLM_CANDIDATES_KEY`` ``[..., 5]`` bool

* :class:`DistillerTransform` -> ``U_LLM_KEY = ("gapl", "u_llm")``, ``U_GRO_KEY = ("gapl", "u_gro")``,
  ``U_ENV_KEY = ("gapl", "u_env")`` (the env-reward share of both)
* :class:`ShapedRewardTransform` -> ``reward`` (shaped), ``ENV_REWARD_KEY = ("gapl", "env_reward")`` and
  ``ADVICE_REWARD_KEY = ("gapl", "advice_reward")`` (the advice's share of the shaped reward)
"""

from gapl.decision.transforms import (
    ADVICE_REWARD_KEY,
    ENV_REWARD_KEY,
    U_ENV_KEY,
    U_GRO_KEY,
    U_LLM_KEY,
    DistillerTransform,
    ShapedRewardTransform,
)
from gapl.grounder.transform import GRO_EFFECTS_KEY, GrounderTransform
from gapl.llm.transform import LLM_CANDIDATES_KEY, LLM_EFFECTS_KEY, LLM_VALID_KEY, LLMEffectTransform

__all__ = [
    "ADVICE_REWARD_KEY", "ENV_REWARD_KEY", "U_ENV_KEY", "U_GRO_KEY", "U_LLM_KEY", "DistillerTransform", "ShapedRewardTransform",
    "GRO_EFFECTS_KEY", "GrounderTransform",
    "LLM_CANDIDATES_KEY", "LLM_EFFECTS_KEY", "LLM_VALID_KEY", "LLMEffectTransform",
]
