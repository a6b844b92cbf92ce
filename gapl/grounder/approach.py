"""Closest-approach features for the grounder (``GrounderConfig.approach``).

Whether an action crashes within the rollout horizon is mostly a matter of geometry and timing: where the ego
will be under that action and where the observed vehicles will be. A Transformer trained on a few thousand
single-rollout samples does not learn that sharp function of positions and velocities on its own
(``docs/advice.md``, "What limits the advice"), so with ``approach=True`` the grounder also gets it
computed from the observation:

* every observed vehicle moves on at its observed velocity;
* the ego, under each of the 5 meta-actions held for the horizon (the paper's repeat reading), moves along its
  current heading (the direction of its observed velocity; ``+x`` when it stands still) with a speed that goes to the highest (FASTER) or lowest (SLOWER) target speed of the scenario
  at :data:`ACCELERATION`, or stays (IDLE, lane changes), and the lane changes add a lateral shift of one lane
  width (:data:`LANE_WIDTH`) to the left or right over :data:`LANE_CHANGE_TIME`;
* on a grid of times ``0, 0.5, ..., 10 s`` (the paper's L = 10 decisions at one per second, whatever the dataset's
  horizon) the distance between the ego and each vehicle is measured in the
  ego's current frame, in car lengths along its heading and car widths across (:data:`CAR_SIZE`), so a
  distance below 1 is about a collision.

The minimum of that distance over the first 1, 2, 4 and 10 s (their ``log1p``) and the time of the closest
approach (over 10 s) are 5 features per action, added to its query token; the same minima under IDLE are 4
features per vehicle, added to its token. Nothing here is learned and nothing reads the simulator: the
observation's normalised values are mapped back to metres and m/s with the observation's own ranges, the
:class:`ObservationFrame` of the dataset (:func:`observation_frame`).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import astuple, dataclass
from typing import Any

import torch

from gapl.actions import N_ACTIONS

ACCELERATION = 5.0
"""[m/s^2] how fast the ego's speed moves to a new target speed (highway-env's speed controller: 1 / 0.6 s gain,
at most 6 m/s^2; one target-speed step of 4.5-5 m/s per decision)."""
LANE_WIDTH = 4.0
"""[m] highway-env's ``AbstractLane.DEFAULT_WIDTH``: the lateral shift of a lane change."""
LANE_CHANGE_TIME = 2.0
"""[s] the time a lane change takes to shift the ego by one lane width (linear ramp)."""
CAR_SIZE = (5.0, 2.0)
"""[m] highway-env's vehicle length and width: the units of the distance along and across the ego's heading."""
HORIZONS = (1.0, 2.0, 4.0, 10.0)
"""[s] the windows of the per-action and per-vehicle minimum distance."""
TIME_STEP = 0.5
"""[s] the time grid's step."""
N_ACTION_FEATURES = len(HORIZONS) + 1
N_VEHICLE_FEATURES = len(HORIZONS)
_FAR = 1e3


@dataclass(frozen=True)
class ObservationFrame:
    """How the Kinematics observation maps back to metres and m/s, and the scenario's target speeds.

    Args:
        absolute: the observation is in the world frame (intersection, roundabout); ``False``: the other
            vehicles' rows are relative to the ego (highway, merge).
        x, y, vx, vy: the half-ranges of the observation's normalisation (``features_range``: ``[-r, r]`` -> ``[-1, 1]``).
        speed_min, speed_max: the lowest and highest target speed of the ego's meta-actions [m/s].
    """

    absolute: bool
    x: float
    y: float
    vx: float
    vy: float
    speed_min: float
    speed_max: float

    def __post_init__(self):
        for name in ("x", "y", "vx", "vy"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"ObservationFrame.{name}={getattr(self, name)!r} must be > 0 (a half-range)")
        if not float(self.speed_min) <= float(self.speed_max):
            raise ValueError(f"ObservationFrame.speed_min={self.speed_min!r} must be <= speed_max={self.speed_max!r}")

    def as_tuple(self) -> tuple[float, ...]:
        """The 7 numbers ``GrounderConfig.frame`` stores (``absolute`` as 1.0 / 0.0)."""
        return tuple(float(v) for v in astuple(self))

    @classmethod
    def from_tuple(cls, values: tuple[float, ...] | list[float]) -> ObservationFrame:
        if len(values) != 7:
            raise ValueError(f"an observation frame has 7 numbers (absolute, x, y, vx, vy, speed_min, speed_max), "
                             f"got {list(values)}")
        return cls(bool(values[0]), *(float(v) for v in values[1:]))


def observation_frame(env_id: str, env_config: Mapping[str, Any]) -> ObservationFrame:
    """The :class:`ObservationFrame` of an env built from ``env_config`` (a warm-up dataset's ``env_config``): one
    reset of the stock highway-env env, whose observation computes its ``features_range`` then (highway's lateral
    range depends on its lanes)."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)
    from highway_env.vehicle.controller import MDPVehicle

    env = gym.make(env_id, config=dict(env_config))
    try:
        env.reset(seed=0)
        obs_type = env.unwrapped.observation_type
        ranges = getattr(obs_type, "features_range", None)
        if not ranges:
            obs_type.observe()  # the range is set on the first observation
            ranges = obs_type.features_range
        speeds = (env_config.get("action") or {}).get("target_speeds")
        speeds = list(speeds) if speeds is not None else list(MDPVehicle.DEFAULT_TARGET_SPEEDS)
        return ObservationFrame(
            absolute=bool(obs_type.absolute),
            x=abs(float(ranges["x"][1])), y=abs(float(ranges["y"][1])),
            vx=abs(float(ranges["vx"][1])), vy=abs(float(ranges["vy"][1])),
            speed_min=float(min(speeds)), speed_max=float(max(speeds)),
        )
    finally:
        env.close()


@functools.lru_cache(maxsize=16)
def _constants(frame: ObservationFrame, device: torch.device) -> tuple[torch.Tensor, ...]:
    """The per-frame constants of :func:`approach_features` (made once per frame and device): the observation's
    scale, the time grid ``[T]``, each action's lateral shift ``[5, T]``, the horizons' grid indices and the
    fallback heading."""
    steps = round(max(HORIZONS) / TIME_STEP)
    t = torch.arange(steps + 1, device=device, dtype=torch.float32) * TIME_STEP
    ramp = (t / LANE_CHANGE_TIME).clamp(max=1.0) * LANE_WIDTH
    zero = torch.zeros_like(ramp)
    lateral = torch.stack([ramp, zero, -ramp, zero, zero])  # LL, IDLE, LR, FASTER, SLOWER
    scale = torch.tensor([frame.x, frame.y, frame.vx, frame.vy], device=device)
    idx = torch.tensor([round(h / TIME_STEP) for h in HORIZONS], device=device)
    return scale, t, lateral, idx, torch.tensor([1.0, 0.0], device=device)


def approach_features(observation: torch.Tensor, frame: ObservationFrame) -> tuple[torch.Tensor, torch.Tensor]:
    """``observation [B, N, 5]`` (presence, x, y, vx, vy; normalised) -> ``(per_action [B, 5, 5], per_vehicle [B, N, 4])``.

    See the module docstring. Padding rows (presence 0) and the ego's own row get the largest distance in the
    per-action minima and zeros as per-vehicle features."""
    obs = observation
    scale, t, lateral, idx, forward = _constants(frame, obs.device)
    phys = obs[..., 1:5] * scale
    ego = phys[:, 0]
    ve = ego[:, 2:]
    if frame.absolute:
        rel_p = phys[..., :2] - ego[:, None, :2]
        v_rel = phys[..., 2:] - ve[:, None]
    else:
        rel_p, v_rel = phys[..., :2], phys[..., 2:]
    speed = ve.norm(dim=-1)
    moving = speed > 0.1
    u = torch.where(moving[:, None], ve / speed.clamp_min(1e-6)[:, None], forward)
    left = torch.stack([u[:, 1], -u[:, 0]], -1)  # highway-env's y points right of the heading

    # the ego's speed profile per action [B, 5, T] and its travelled distance along u
    change = torch.cat([speed.new_zeros(speed.shape[0], 3), frame.speed_max - speed[:, None],
                        frame.speed_min - speed[:, None]], 1)  # LL, IDLE, LR, FASTER, SLOWER
    reach = ACCELERATION * t
    prof = speed[:, None, None] + torch.minimum(torch.maximum(change[..., None], -reach), reach)
    dist = torch.nn.functional.pad(torch.cumsum((prof[..., 1:] + prof[..., :-1]) * (TIME_STEP / 2), -1), (1, 0))
    # each vehicle relative to the ego, along its heading (car lengths) and across it (car widths), at each time,
    # per action: [B, 5, N, T]; the others move at their own velocity, the ego as the action makes it
    v_abs = v_rel + ve[:, None]
    p_along, v_along = (rel_p * u[:, None]).sum(-1), (v_abs * u[:, None]).sum(-1)  # [B, N]
    p_across, v_across = (rel_p * left[:, None]).sum(-1), (v_abs * left[:, None]).sum(-1)
    along = ((p_along[..., None] + v_along[..., None] * t)[:, None] - dist[:, :, None]) / CAR_SIZE[0]
    across = ((p_across[..., None] + v_across[..., None] * t)[:, None] - lateral[None, :, None]) / CAR_SIZE[1]
    d2 = along.square() + across.square()
    present = obs[..., 0] > 0.5
    present = torch.cat([present.new_zeros(present.shape[0], 1), present[:, 1:]], 1)  # not the ego itself
    d2 = d2.masked_fill(~present[:, None, :, None], _FAR**2)

    running = torch.cummin(d2, -1).values[..., idx]  # [B, 5, N, H]: the minimum up to each horizon
    per_action = torch.log1p(running.amin(2).sqrt())  # [B, 5, H]
    closest = d2.amin(2).argmin(-1).float() * (TIME_STEP / max(HORIZONS))
    per_action = torch.cat([per_action, closest[..., None]], -1)
    per_vehicle = torch.log1p(running[:, 1].sqrt()).masked_fill(~present[..., None], 0.0)  # IDLE's, [B, N, H]
    assert per_action.shape[1:] == (N_ACTIONS, N_ACTION_FEATURES)
    return per_action, per_vehicle
