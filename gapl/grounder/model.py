"""Simulation-based Effect Grounder GRO_phi(s, a) (paper: "Effect Grounder Model", Appendix A).

A multi-head Transformer: the ``N`` vehicle rows of the Kinematics observation become tokens
(``(x, y, vx, vy)`` -> ``d_model``, plus a learned ego/other type embedding), the 5 actions become
5 learned query tokens, and one Transformer encoder runs over ``[5 action tokens, N vehicle
tokens]`` with padding vehicles (``presence == 0``) masked out. Each action token's output feeds
four heads, so **one forward pass predicts all 5 actions** for a batch of states:

* reward head   -> ``o_R``  (linear, de-normalised with the stored mean / std)
* crash head    -> ``o_P``  in ``[0, 1]`` (a logit through a sigmoid; trained with BCE, see below)
* energy head   -> ``o_E``  (linear, de-normalised)
* comfort head  -> ``o_C``  (linear, de-normalised; positive = discomfort, see gapl.effects.functions)

Training targets: reward, energy and comfort are standardised per dimension with the training
split's mean and std (stored in the model's buffers, so a checkpoint carries its normalisation);
their loss is MSE on the standardised values. The crash target is a probability (the fraction
of crashing rollouts, 0/1 when K = 1), so its head is trained with binary cross-entropy on the
logit, which keeps the output in [0, 1] and does not saturate on the many exact zeros.

**Mirror** (``GrounderConfig.mirror``, highway only): a straight road of equal lanes looks the same in a mirror,
with LANE_LEFT and LANE_RIGHT swapped, and highway-env's traffic is nearly symmetric too (MOBIL tries the left lane
first), so the crash probability, energy and comfort of an action are (nearly) those of the swapped action in the
mirrored state. With ``mirror=True`` one pass runs over the state and its mirror (:func:`mirror_observation`) and
those three effects are the mean of the two views' head outputs (the crash head: the mean logit); the reward is
the state's own, since highway's reward pays the right lane. Trained that way, every warm-up state teaches the crash,
energy and comfort heads about its mirror too (``docs/advice.md``, "The mirror").

**Closest-approach features** (``GrounderConfig.approach``, any scenario; off by default): each action's query
token also gets the geometry of that action held for the horizon against the observed vehicles at their observed
velocities, and each vehicle's token the same under IDLE (:mod:`gapl.grounder.approach`; the observation's ranges
come from the dataset, ``GrounderConfig.frame``).

``GrounderMLP`` is the baseline of the same interface (flattened observation -> 5 x 4), used to
check that the Transformer earns its keep.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from gapl.actions import N_ACTIONS
from gapl.config import check_choice, check_float, check_int
from gapl.effects.functions import N_EFFECTS
from gapl.grounder.approach import N_ACTION_FEATURES, N_VEHICLE_FEATURES, ObservationFrame, approach_features

CRASH = 1
REGRESSED = (0, 2, 3)  # reward, energy, comfort: standardised + MSE
MIRROR_ACTIONS = (2, 1, 0, 3, 4)  # LANE_LEFT <-> LANE_RIGHT
MAX_LANES = 8


@dataclass(frozen=True)
class GrounderConfig:
    arch: str = "transformer"  # transformer | mlp
    n_vehicles: int = 10  # N, rows of the observation
    n_features: int = 5  # presence + (x, y, vx, vy)
    d_model: int = 64
    n_heads: int = 4
    n_layers: int = 2
    dropout: float = 0.0
    ego_relative: bool = False  # also feed each vehicle's (x, y, vx, vy) minus the ego's (transformer only)
    mirror: bool = False  # average crash, energy and comfort over the state and its left-right mirror (highway)
    lanes: int = 0  # mirror: lanes of the straight road (the dataset's lanes_count; set from the data)
    approach: bool = False  # also feed closest-approach features per action and vehicle (gapl.grounder.approach)
    frame: tuple = ()  # approach: the observation's ObservationFrame as 7 numbers (set from the data)

    def __post_init__(self):
        check_choice("arch", self.arch, ("transformer", "mlp"))
        check_choice("ego_relative", self.ego_relative, (True, False))
        check_choice("mirror", self.mirror, (True, False))
        check_int("lanes", self.lanes, min_value=0, max_value=MAX_LANES)
        check_choice("approach", self.approach, (True, False))
        object.__setattr__(self, "frame", tuple(float(v) for v in self.frame))
        if self.approach:
            if self.arch != "transformer":
                raise ValueError(f"approach=True needs arch='transformer' (its query and vehicle tokens), got arch={self.arch!r}")
            ObservationFrame.from_tuple(self.frame)  # 7 numbers, valid ranges
        if self.mirror and self.lanes < 2:
            raise ValueError(f"mirror=True needs the road's lanes (2..{MAX_LANES}), got lanes={self.lanes}")
        check_int("n_vehicles", self.n_vehicles, min_value=1)
        check_int("n_features", self.n_features, min_value=2)
        check_int("d_model", self.d_model, min_value=4)
        check_int("n_heads", self.n_heads, min_value=1)
        check_int("n_layers", self.n_layers, min_value=1)
        check_float("dropout", self.dropout, min_value=0.0, max_value=0.99)
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model={self.d_model} must be divisible by n_heads={self.n_heads}")


class _Base(nn.Module):
    """Normalisation buffers and the output transform shared by both architectures."""

    def __init__(self, cfg: GrounderConfig):
        super().__init__()
        self.cfg = cfg
        self.register_buffer("target_mean", torch.zeros(N_EFFECTS))
        self.register_buffer("target_std", torch.ones(N_EFFECTS))

    def set_normalization(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        mean = torch.as_tensor(mean, dtype=torch.float32).clone()
        std = torch.as_tensor(std, dtype=torch.float32).clone().clamp_min(1e-6)
        mean[CRASH], std[CRASH] = 0.0, 1.0  # the crash head is a logit, not standardised
        self.target_mean.copy_(mean)
        self.target_std.copy_(std)

    def normalize_targets(self, effects: torch.Tensor) -> torch.Tensor:
        return (effects - self.target_mean) / self.target_std

    def raw(self, observation: torch.Tensor) -> torch.Tensor:
        """Head outputs before de-normalisation: ``[..., 5, 4]``; index 1 is the crash logit.

        With ``mirror``, one pass over the state and its mirror (:func:`mirror_observation`): the reward
        is the state's own (highway's reward pays the right lane, so it is not symmetric); energy, comfort
        and the crash logit are the mean of the two views' (the mean logit: a geometric mean of the crash
        odds; the mean probability made the advice brake more, ``docs/advice.md``, "The mirror")."""
        self._check_obs(observation)
        if not self.cfg.mirror:
            return self._raw(observation)
        batch = observation.shape[:-2]
        obs = observation.reshape(-1, *observation.shape[-2:])
        z, zm = self._raw(torch.cat([obs, mirror_observation(obs, self.cfg.lanes)])).split(obs.shape[0])
        zm = zm[:, list(MIRROR_ACTIONS)]
        out = torch.cat([z[..., :CRASH], (z[..., CRASH:] + zm[..., CRASH:]) / 2], -1)  # reward first, then the rest
        return out.reshape(*batch, N_ACTIONS, N_EFFECTS)

    def _raw(self, observation: torch.Tensor) -> torch.Tensor:
        """The architecture's head outputs ``[..., 5, 4]`` of one view."""
        raise NotImplementedError

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        """``observation [..., N, F]`` -> effects ``[..., 5, 4]`` in simulator units."""
        z = self.raw(observation)
        out = z * self.target_std + self.target_mean
        return torch.cat([out[..., :CRASH], torch.sigmoid(z[..., CRASH : CRASH + 1]), out[..., CRASH + 1 :]], -1)

    def _check_obs(self, observation: torch.Tensor) -> None:
        if observation.shape[-2:] != (self.cfg.n_vehicles, self.cfg.n_features):
            raise ValueError(
                f"grounder expects observations [..., {self.cfg.n_vehicles}, {self.cfg.n_features}] "
                f"(N vehicles x features), got {list(observation.shape)}"
            )


class _Heads(nn.Module):
    """Four separate heads, one per effect dimension."""

    def __init__(self, d: int):
        super().__init__()
        self.heads = nn.ModuleList(nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1)) for _ in range(N_EFFECTS))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.cat([head(h) for head in self.heads], dim=-1)


class GrounderTransformer(_Base):
    def __init__(self, cfg: GrounderConfig):
        super().__init__(cfg)
        d = cfg.d_model
        n_in = (cfg.n_features - 1) * (2 if cfg.ego_relative else 1)
        self.vehicle_in = nn.Linear(n_in + (N_VEHICLE_FEATURES if cfg.approach else 0), d)
        if cfg.approach:
            self.frame = ObservationFrame.from_tuple(cfg.frame)
            self.action_in = nn.Linear(N_ACTION_FEATURES, d)
        self.vehicle_type = nn.Embedding(2, d)  # 0 = ego, 1 = other
        self.action_tokens = nn.Embedding(N_ACTIONS, d)
        layer = nn.TransformerEncoderLayer(d, cfg.n_heads, 4 * d, cfg.dropout, batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.heads = _Heads(d)
        types = torch.ones(cfg.n_vehicles, dtype=torch.long)
        types[0] = 0
        self.register_buffer("types", types, persistent=False)

    def _raw(self, observation: torch.Tensor) -> torch.Tensor:
        batch = observation.shape[:-2]
        obs = observation.reshape(-1, *observation.shape[-2:])
        present = obs[..., 0] > 0.5
        present[:, 0] = True  # the ego is always there
        feats = obs[..., 1:]
        if self.cfg.ego_relative:  # highway-env observes the ego in the world frame; others per scenario
            feats = torch.cat([feats, feats - feats[:, :1]], -1)
        actions = self.action_tokens.weight.expand(obs.shape[0], -1, -1)
        if self.cfg.approach:  # closest-approach features (gapl.grounder.approach)
            per_action, per_vehicle = approach_features(obs, self.frame)
            feats = torch.cat([feats, per_vehicle], -1)
            actions = actions + self.action_in(per_action)
        tokens = self.vehicle_in(feats) + self.vehicle_type(self.types)
        x = torch.cat([actions, tokens], dim=1)
        pad = torch.cat([torch.zeros(obs.shape[0], N_ACTIONS, dtype=torch.bool, device=obs.device), ~present], 1)
        h = self.norm(self.encoder(x, src_key_padding_mask=pad)[:, :N_ACTIONS])
        return self.heads(h).reshape(*batch, N_ACTIONS, N_EFFECTS)


class GrounderMLP(_Base):
    """Baseline: flattened (presence-masked) observation -> shared trunk -> 4 heads per action."""

    def __init__(self, cfg: GrounderConfig):
        super().__init__(cfg)
        d = cfg.d_model
        hidden = 4 * d
        self.trunk = nn.Sequential(
            nn.Linear(cfg.n_vehicles * cfg.n_features, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
            nn.Linear(hidden, N_ACTIONS * d), nn.GELU(),
        )
        self.heads = _Heads(d)

    def _raw(self, observation: torch.Tensor) -> torch.Tensor:
        batch = observation.shape[:-2]
        obs = observation.reshape(-1, self.cfg.n_vehicles * self.cfg.n_features)
        h = self.trunk(obs).reshape(-1, N_ACTIONS, self.cfg.d_model)
        return self.heads(h).reshape(*batch, N_ACTIONS, N_EFFECTS)


def mirror_observation(observation: torch.Tensor, lanes: int) -> torch.Tensor:
    """The left-right mirror of highway Kinematics observations ``[..., N, 5]`` on a straight road of ``lanes`` lanes.

    highway-env observes the ego in the road frame and the others relative to it, normalised to [-1, 1] over
    ``+-4 m x lanes`` laterally, so lane ``k``'s centre is ``y = k / lanes``: the ego's ``y`` becomes
    ``(lanes - 1) / lanes - y``, the others' relative ``y`` and everyone's ``vy`` change sign, and the rest
    (presence, ``x``, ``vx``, padding rows of zeros) stays. LANE_LEFT in the mirror is LANE_RIGHT in the state
    (:data:`MIRROR_ACTIONS`).
    """
    out = observation.clone()
    out[..., 1:, 2] = -observation[..., 1:, 2]
    out[..., 0, 2] = (lanes - 1) / lanes - observation[..., 0, 2]
    out[..., 4] = -observation[..., 4]
    return out


def build_grounder(cfg: GrounderConfig) -> _Base:
    return GrounderTransformer(cfg) if cfg.arch == "transformer" else GrounderMLP(cfg)


def psi_standardized(z: torch.Tensor, crash: torch.Tensor) -> torch.Tensor:
    """psi (``gapl.decision.utility.psi``) of standardised effects ``z [..., 4]`` with crash probability ``crash [...]``.

    Reward, energy and comfort in ``z`` are already ``Nor(o)`` (the grounder's own statistics, the
    ones psi uses downstream), so this equals ``psi`` of the de-normalised effects exactly.
    """
    from gapl.decision.utility import UTILITY_WEIGHTS

    w_p, w_e, w_c = UTILITY_WEIGHTS
    return z[..., 0] - w_p * crash - w_e * z[..., 2] - w_c * z[..., 3]


def grounder_loss(model: _Base, observation: torch.Tensor, effects: torch.Tensor,
                  psi_weight: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Multi-task loss: MSE on standardised reward/energy/comfort + BCE on the crash logit, plus
    ``psi_weight`` times the **centred-utility loss** (the advice term, below).

    The centred-utility loss is the MSE between predicted and target ``psi(o[a]) - mean_b psi(o[b])``
    over the 5 actions of each state, divided by ``w_P^2 = 400`` (so a wrong crash difference of 1
    costs 1). It trains exactly the quantity the shaped reward uses (``utility_baseline=actions``)
    and the advice is read from (which action is best in a state): the per-effect losses weigh
    the between-state spread of each effect, which is mostly not what separates the actions of one
    state. psi is linear in the effects for fixed statistics, so with K = 1 targets the regression
    target's conditional mean is the psi of the mean effects, as for the effect heads.

    Returns ``(total, per_dimension [4])`` (the per-effect terms, without the advice term).
    """
    z = model.raw(observation)
    target = model.normalize_targets(effects)
    mse = ((z[..., REGRESSED] - target[..., REGRESSED]) ** 2).flatten(0, -2).mean(0)
    bce = nn.functional.binary_cross_entropy_with_logits(z[..., CRASH], effects[..., CRASH].clamp(0, 1))
    per_dim = torch.stack([mse[0], bce, mse[1], mse[2]])
    total = per_dim.sum()
    if psi_weight > 0:
        pred = psi_standardized(z, torch.sigmoid(z[..., CRASH]))
        true = psi_standardized(target, effects[..., CRASH].clamp(0, 1))
        diff = (pred - pred.mean(-1, keepdim=True)) - (true - true.mean(-1, keepdim=True))
        total = total + psi_weight * (diff**2).mean() / 400.0
    return total, per_dim


def config_dict(cfg: GrounderConfig) -> dict:
    return asdict(cfg)
