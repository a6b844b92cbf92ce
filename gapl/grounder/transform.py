"""GrounderTransform: writes the grounder's effects o^GRO for all 5 actions into the tensordict."""

from __future__ import annotations

import os

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from gapl.actions import N_ACTIONS
from gapl.effects.functions import N_EFFECTS

GRO_EFFECTS_KEY = ("gapl", "gro_effects")
"""``[..., 5, 4]``: o^GRO per action (index order of gapl.actions), effect order of gapl.effects.functions."""


class GrounderTransform(Transform):
    """Frozen Simulation-based Effect Grounder as a TorchRL transform.

    At reset and after every step it reads the observation (``[..., N, F]``, any batch shape: one
    forward pass serves all parallel envs) and writes ``o^GRO`` of all 5 actions under
    ``out_key`` (default ``("gapl", "gro_effects")``). The grounder is frozen (no gradient) after
    warm-up, as in the paper.

    Args:
        checkpoint: path of a ``grounder.pt`` from ``recipes/train_grounder.py``.
        scenario, n_vehicles, features: if given, the checkpoint must have been trained for them
            (a mismatch raises a clear error instead of silently predicting nonsense).
        model: an already built grounder module instead of a checkpoint.
    """

    def __init__(
        self,
        checkpoint: str | os.PathLike | None = None,
        *,
        model: torch.nn.Module | None = None,
        in_key="observation",
        out_key=GRO_EFFECTS_KEY,
        scenario: str | None = None,
        n_vehicles: int | None = None,
        features=None,
    ):
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        if (checkpoint is None) == (model is None):
            raise ValueError("GrounderTransform needs exactly one of checkpoint= or model=")
        if checkpoint is not None:
            from gapl.grounder.train import load_grounder

            model, self.meta = load_grounder(checkpoint, scenario=scenario, n_vehicles=n_vehicles, features=features)
        else:
            self.meta = {}
        model.eval()
        model.requires_grad_(False)
        self.grounder = model

    @torch.no_grad()
    def _apply_transform(self, observation: torch.Tensor) -> torch.Tensor:
        return self.grounder(observation.to(torch.float32))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        in_spec = observation_spec[self.in_keys[0]]
        out_key = self.out_keys[0]
        if isinstance(out_key, tuple) and len(out_key) > 1:
            parent = observation_spec
            for k in out_key[:-1]:
                if k not in parent.keys():
                    parent[k] = Composite(shape=observation_spec.shape, device=observation_spec.device)
                parent = parent[k]
        observation_spec[out_key] = Unbounded(
            shape=(*in_spec.shape[:-2], N_ACTIONS, N_EFFECTS), dtype=torch.float32, device=in_spec.device
        )
        return observation_spec
