"""GAPL stages as TorchRL transforms (installed as ``gapl.transforms``).

Each paper component is one transform; the keys they write are documented constants:

* :class:`GrounderTransform` -> ``GRO_EFFECTS_KEY = ("gapl", "gro_effects")``, ``[..., 5, 4]``

``LLMEffectTransform``, ``DistillerTransform`` and ``ShapedRewardTransform`` land with their issues.
"""

from gapl.transforms.grounder import GRO_EFFECTS_KEY, GrounderTransform

__all__ = ["GRO_EFFECTS_KEY", "GrounderTransform"]
