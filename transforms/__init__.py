"""GAPL stages as TorchRL transforms (installed as ``gapl.transforms``).

Each paper component is one transform: ``LLMEffectTransform``, ``GrounderTransform``,
``DistillerTransform``, ``ShapedRewardTransform``. They land with their issues.
"""

__all__: list[str] = []
