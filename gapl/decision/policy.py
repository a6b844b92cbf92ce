"""Transformer + PPO policy (paper: "Policy Execution", Appendix A: sequence length 4).

The observation stack ``[..., T=4, N, F]`` (TorchRL ``CatFrames`` of the last 4 Kinematics frames)
becomes ``T * N`` vehicle tokens (features ``x, y, vx, vy`` -> ``d_model``, plus learned frame and
ego/other embeddings; padding vehicles masked) and one learned summary token; a small
Transformer encoder reads them and the summary token feeds the head. The actor (5 logits,
optionally masked to the LLM's candidate set) and the critic (a scalar value) are separate
networks of the same shape.
"""

from __future__ import annotations

import torch
from torch import nn

from gapl.actions import N_ACTIONS


class FrameSetTransformer(nn.Module):
    def __init__(self, n_frames: int, n_vehicles: int, n_features: int, out_dim: int,
                 d_model: int = 64, n_heads: int = 4, n_layers: int = 2):
        super().__init__()
        self.n_frames, self.n_vehicles, self.n_features = n_frames, n_vehicles, n_features
        self.inp = nn.Linear(n_features - 1, d_model)
        self.frame = nn.Embedding(n_frames, d_model)
        self.kind = nn.Embedding(2, d_model)
        self.summary = nn.Parameter(torch.zeros(1, 1, d_model))
        layer = nn.TransformerEncoderLayer(d_model, n_heads, 2 * d_model, 0.0, batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        self.head = nn.Sequential(nn.LayerNorm(d_model), nn.Linear(d_model, d_model), nn.Tanh(), nn.Linear(d_model, out_dim))
        frames = torch.arange(n_frames).repeat_interleave(n_vehicles)
        kinds = (torch.arange(n_vehicles) > 0).long().repeat(n_frames)
        self.register_buffer("frames", frames, persistent=False)
        self.register_buffer("kinds", kinds, persistent=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        batch = obs.shape[:-3]
        x = obs.reshape(-1, self.n_frames * self.n_vehicles, self.n_features)
        present = x[..., 0] > 0.5
        tokens = self.inp(x[..., 1:]) + self.frame(self.frames) + self.kind(self.kinds)
        tokens = torch.cat([self.summary.expand(x.shape[0], -1, -1), tokens], dim=1)
        pad = torch.cat([torch.zeros_like(present[:, :1]), ~present], dim=1)
        h = self.encoder(tokens, src_key_padding_mask=pad)[:, 0]
        return self.head(h).reshape(*batch, -1)


def make_actor_critic(action_spec, n_frames: int, n_vehicles: int, n_features: int, d_model: int = 64,
                      n_heads: int = 4, n_layers: int = 2, obs_key="observation_stack", mask_key=None):
    """TorchRL ``ProbabilisticActor`` (Categorical, or MaskedCategorical over ``mask_key``) and ``ValueOperator``."""
    from tensordict.nn import TensorDictModule
    from torchrl.modules import MaskedCategorical, ProbabilisticActor, ValueOperator

    actor_net = FrameSetTransformer(n_frames, n_vehicles, n_features, N_ACTIONS, d_model, n_heads, n_layers)
    critic_net = FrameSetTransformer(n_frames, n_vehicles, n_features, 1, d_model, n_heads, n_layers)
    logits = TensorDictModule(actor_net, in_keys=[obs_key], out_keys=["logits"])
    if mask_key is None:
        actor = ProbabilisticActor(logits, in_keys=["logits"], distribution_class=torch.distributions.Categorical,
                                   spec=action_spec, return_log_prob=True)
    else:
        actor = ProbabilisticActor(logits, in_keys={"logits": "logits", "mask": mask_key},
                                   distribution_class=MaskedCategorical, spec=action_spec, return_log_prob=True)
    critic = ValueOperator(critic_net, in_keys=[obs_key])
    return actor, critic
