"""Effect-Aware Decision Maker pieces: the utility psi, the distiller D_theta and its loss.

Paper, "Grounding Distiller Module" and "Distiller Training":

* ``psi(o) = Nor(o_R) - w_P o_P - w_E Nor(o_E) - w_C Nor(o_C)`` with ``(w_P, w_E, w_C) = (20, 0.3, 0.2)``.
  **Comfort sign**: the paper writes ``+ w_C Nor(o_C)`` with the prompt's comfort, a negative sum
  (larger = more comfortable). gapl's ``o_C`` is the positive discomfort ``sum g_c`` (see
  ``gapl.effects.functions``), and standardisation is odd (``Nor(-x) = -Nor(x)``), so the same utility reads
  ``- w_C Nor(o_C)`` here. This is the only place the sign is handled.
* ``Nor`` of effects is a **fixed** per-dimension standardisation taken from the warm-up data (the
  grounder checkpoint stores it as ``target_mean`` / ``target_std``); ``o_P`` is a probability and
  enters un-normalised, as in the paper. ``Nor(r_env)`` is a running standardisation
  (:class:`RunningNorm`), since per-step env rewards are not in the warm-up data.
* ``D_theta``: a 3-layer MLP with 32 hidden units from an LLM effect vector (standardised with the
  same fixed statistics) to a scalar.
* ``L_Dis = mean over candidate actions of (D_theta(o^LLM) - sg(psi(o^GRO)))^2``.
* **Baseline of the executed action's utility** (not in the paper; ``UTILITY_BASELINES``):
  ``"actions"`` (default) uses ``psi(o[a]) - mean_b psi(o[b])`` over the 5 actions of the same
  state, ``"best"`` uses ``psi(o[a]) - max_b psi(o[b])`` (at most 0: the executed action's regret, negated),
  ``"none"`` uses ``psi(o[a])`` as written. As written, psi is dominated by ``-20 o_P`` and
  is about -7 per step in ordinary highway states, so a policy maximising it learns to end
  episodes early by crashing (measured, docs/decision.md). Subtracting a per-state baseline removes
  that level without changing which action the utility prefers in a state; whether the agent
  survives is then decided by the env-reward terms, as in plain PPO. With ``"actions"`` following the
  advice earns a positive reward at every step, which pays for making episodes long (a car that waits
  until the time limit instead of arriving); with ``"best"`` following it earns 0 and the env reward alone
  pays for arriving.
"""

from __future__ import annotations

import torch
from torch import nn

UTILITY_WEIGHTS = (20.0, 0.3, 0.2)
"""(w_P, w_E, w_C), Appendix A."""

UTILITY_BASELINES = ("actions", "best", "none")
"""How the executed action's utility is referenced (module docstring): ``actions``, ``best`` or ``none``."""

ADVICE_CREDITS = ("return", "step")
"""How PPO credits the advice's share of the shaped reward (``decision.advice_credit``, docs/decision.md): ``return``
(the paper: the shaped reward is the reward, so GAE spreads the advice over the discounted return of the steps
before it) or ``step`` (GAE on the shaped reward without the advice's share; each step's advice share is then
added to that step's advantage only)."""

ENV_REWARD_NORMS = ("running", "none")
"""``Nor(r_env)`` in the utilities: ``running`` (:class:`RunningNorm`'s statistics) or ``none`` (the raw reward)."""

DISTILLER_ALPHA = 0.9
"""alpha, the distiller weight in ``u = alpha psi(...) + (1 - alpha) Nor(r_env)`` (paper)."""

SHAPED_REWARD_WEIGHTS = (0.3, 0.6, 0.1)
"""``(w_llm, w_gro, w_env)`` of the shaped reward ``w_env r_env + w_llm u_llm + w_gro u_gro`` (Appendix F, best)."""


def psi(effects: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, weights=UTILITY_WEIGHTS) -> torch.Tensor:
    """Utility of effect vectors ``[..., 4]`` -> ``[...]`` (see the module docstring)."""
    w_p, w_e, w_c = weights
    nor = (effects - mean) / std
    return nor[..., 0] - w_p * effects[..., 1] - w_e * nor[..., 2] - w_c * nor[..., 3]


def executed_utility(utilities: torch.Tensor, action: torch.Tensor, baseline: str = "actions") -> torch.Tensor:
    """Utility of the executed action: ``utilities [..., 5]`` at ``action [...]`` -> ``[...]``, minus the
    mean over the 5 actions when ``baseline == "actions"``, minus their maximum when ``baseline == "best"``."""
    chosen = utilities.gather(-1, action.long().unsqueeze(-1)).squeeze(-1)
    if baseline == "actions":
        return chosen - utilities.mean(-1)
    if baseline == "best":
        return chosen - utilities.amax(-1)
    if baseline == "none":
        return chosen
    raise ValueError(f"baseline={baseline!r}; allowed: {UTILITY_BASELINES}")


class Distiller(nn.Module):
    """D_theta: 3-layer MLP, 32 hidden units, effect vector ``[..., 4]`` -> scalar ``[...]``."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor, hidden: int = 32):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32).clone())
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32).clone().clamp_min(1e-6))
        self.net = nn.Sequential(nn.Linear(4, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 1))

    def forward(self, effects: torch.Tensor) -> torch.Tensor:
        x = (effects - self.mean) / self.std
        x = torch.cat([x[..., :1], effects[..., 1:2], x[..., 2:]], dim=-1)  # crash stays a probability
        return self.net(x).squeeze(-1)


def distiller_loss(distiller: Distiller, llm_effects: torch.Tensor, gro_effects: torch.Tensor,
                   mask: torch.Tensor | None = None, weights=UTILITY_WEIGHTS) -> torch.Tensor:
    """``mean_{masked (state, action)} (D(o^LLM) - sg(psi(o^GRO)))^2``; effects ``[..., 5, 4]``, mask ``[..., 5]``."""
    target = psi(gro_effects, distiller.mean, distiller.std, weights).detach()
    err = (distiller(llm_effects) - target) ** 2
    if mask is None:
        return err.mean()
    mask = mask.to(err.dtype)
    return (err * mask).sum() / mask.sum().clamp_min(1.0)


class RunningNorm(nn.Module):
    """Running standardisation (Welford) of a scalar stream, e.g. ``Nor(r_env)``."""

    def __init__(self, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("m2", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.detach().reshape(-1).to(torch.float64)
        if x.numel() == 0:
            return
        n, mean, m2 = self.count, self.mean, self.m2
        bn, bmean = x.numel(), x.mean()
        bm2 = ((x - bmean) ** 2).sum()
        delta = bmean - mean
        total = n + bn
        self.mean.copy_(mean + delta * bn / total)
        self.m2.copy_(m2 + bm2 + delta**2 * n * bn / total)
        self.count.copy_(total)

    @property
    def std(self) -> torch.Tensor:
        var = self.m2 / (self.count - 1) if self.count > 1 else torch.ones((), dtype=torch.float64)
        return var.clamp_min(self.eps).sqrt()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x.to(torch.float64) - self.mean) / self.std).to(x.dtype)
