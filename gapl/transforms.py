"""All GAPL stages as TorchRL transforms, in one import (each lives in the package of its paper module:
:mod:`gapl.llm.transform`, :mod:`gapl.grounder.transform`, :mod:`gapl.decision.transforms`).

The keys they write are documented constants:

* :class:`GrounderTransform` -> ``GRO_EFFECTS_KEY = ("gapl", "gro_effects")``, ``[..., 5, 4]``
* :class:`LLMEffectTransform` -> ``LLM_EFFECTS_KEY = ("gapl", "llm_effects")`` ``[..., 5, 4]``,
  ``LLM_VALID_KEY`` ``[...]`` bool, ``LLM_CANDIDATES_KEY`` ``[..., 5]`` bool

* :class:`DistillerTransform` -> ``U_LLM_KEY = ("gapl", "u_llm")``, ``U_GRO_KEY = ("gapl", "u_gro")``
* :class:`ShapedRewardTransform` -> ``reward`` (shaped) and ``ENV_REWARD_KEY = ("gapl", "env_reward")``
"""

from gapl.decision.transforms import ENV_REWARD_KEY, U_GRO_KEY, U_LLM_KEY, DistillerTransform, ShapedRewardTransform
from gapl.grounder.transform import GRO_EFFECTS_KEY, GrounderTransform
from gapl.llm.transform import LLM_CANDIDATES_KEY, LLM_EFFECTS_KEY, LLM_VALID_KEY, LLMEffectTransform

__all__ = [
    "ENV_REWARD_KEY", "U_GRO_KEY", "U_LLM_KEY", "DistillerTransform", "ShapedRewardTransform",
    "GRO_EFFECTS_KEY", "GrounderTransform",
    "LLM_CANDIDATES_KEY", "LLM_EFFECTS_KEY", "LLM_VALID_KEY", "LLMEffectTransform",
]
