"""Offline effect "LLMs" behind litellm, so the whole path (prompt, call, parse, validate, cache) is
the one a hosted model takes.

``gapl-rules/v1`` (the default) is **not a language model**: :func:`rule_based_effects` reads the
prompt's online-data JSON and estimates each action's effects with kinematics. It is deterministic,
needs no network and no key, and every summary names it as the backend that produced the numbers.

Model of one action over the horizon ``T = L * step_seconds``:

* the ego's speed moves towards the action's target speed (FASTER / SLOWER: next target speed
  up / down) with time constant ``TAU``; a lane change shifts the ego one lane (4 m) sideways, and
  is a no-op if that lane does not exist (highway-env ignores it too);
* every observed vehicle moves at constant relative velocity in the ego frame; the crash
  probability of that pair is a logistic function of their closest approach over ``[0, T]`` in a
  metric scaled by the vehicle size (5 m long, 2 m wide); ``Crash = 1 - prod(1 - p_i)``;
* reward: the scenario's speed term on the mean speed plus the right-lane term (highway, merge),
  summed with gamma over L steps, scaled down by the crash probability, minus the collision
  penalty times it, minus a small lane-change cost;
* energy: sum of squared accelerations (plus steering for a lane change); comfort: minus the sum
  of squared acceleration changes (the prompt's sign).

Batched requests: the handler answers several prompts in one ``litellm.completion`` call when the
call carries them as :data:`BATCH_PROMPTS_PARAM` (a list of prompt texts; ``messages`` then holds
the first). The answer has ``n`` choices per prompt, in prompt order (choices ``k*n .. k*n+n-1``
answer prompt ``k``), and the usage is the sum of the per-prompt usages. A handler that does this
says so with the class attribute ``answers_batches = True`` (:func:`answers_batches`), and
:class:`gapl.llm.evaluator.LLMEffectEvaluator` then sends one call per batch of states instead of
one per state: the same answers and counters, without litellm's per-call overhead for every state.
"""

from __future__ import annotations

import json
import math
from typing import Any

from gapl.actions import ACTION_NAMES, PAPER_ACTION_NAMES

TAU = 1.5  # [s] speed-tracking time constant
MAX_ACC = 5.0  # [m/s^2]
LANE_WIDTH = 4.0  # [m]
LANE_CHANGE_STEER = 0.1  # [rad], typical steering during a lane change, for ~2 s
GAMMA = 0.95
SPEED_W, RIGHT_W, COLLISION_W, LANE_CHANGE_W = 0.4, 0.1, 1.0, 0.05


def _target_speed(speed: float, targets: list[float], action: str) -> float:
    targets = sorted(targets) or [speed]
    i = min(range(len(targets)), key=lambda k: abs(targets[k] - speed))
    if action == "FASTER":
        i = min(i + 1, len(targets) - 1)
    elif action == "SLOWER":
        i = max(i - 1, 0)
    return float(targets[i])


def _pair_crash(lon: float, lat: float, ulon: float, ulat: float, horizon_s: float) -> float:
    a, b = 1 / 25.0, 1 / 4.0  # (1/5 m)^2, (1/2 m)^2
    denom = a * ulon**2 + b * ulat**2
    t = 0.0 if denom < 1e-9 else min(max(-(a * lon * ulon + b * lat * ulat) / denom, 0.0), horizon_s)
    d = math.sqrt(a * (lon + ulon * t) ** 2 + b * (lat + ulat * t) ** 2)
    return 1.0 / (1.0 + math.exp(6.0 * (d - 1.2)))


def rule_based_effects(data: dict[str, Any]) -> list[dict[str, Any]]:
    """Effects of the 5 actions for one online-data dict, as the prompt's JSON objects."""
    ego, road = data["ego"], data["road"]
    horizon = int(data["horizon_steps"])
    dt = float(data["step_seconds"])
    T = horizon * dt
    speed = float(ego["speed"])
    h = math.radians(float(ego["heading_deg"]))
    cos_h, sin_h = math.cos(h), math.sin(h)
    lo, hi = (float(x) for x in road.get("reward_speed_range", [20.0, 30.0]))
    lateral_road = data["scenario"] in ("highway", "merge")
    lanes = max(int(road["lanes"]), 1)
    discount = sum(GAMMA**k for k in range(horizon))
    out = []
    for name in ACTION_NAMES:
        shift = {"LANE_LEFT": -1, "LANE_RIGHT": 1}.get(name, 0)
        possible = (shift < 0 and road["lane_change_left_possible"]) or (shift > 0 and road["lane_change_right_possible"])
        if shift and not possible:
            shift = 0
        v_target = _target_speed(speed, road["target_speeds"], name)
        dv = v_target - speed
        # mean speed change over the horizon under first-order tracking
        dv_mean = dv * (1 - TAU / T * (1 - math.exp(-T / TAU))) if T > 0 else 0.0
        crash_free = 1.0
        for v in data["vehicles"]:
            lon = v["dx"] * cos_h + v["dy"] * sin_h
            lat = -v["dx"] * sin_h + v["dy"] * cos_h
            ulon = v["dvx"] * cos_h + v["dvy"] * sin_h - dv_mean
            ulat = -v["dvx"] * sin_h + v["dvy"] * cos_h
            lat -= shift * LANE_WIDTH  # after the lane change the ego sits one lane over
            crash_free *= 1.0 - _pair_crash(lon, lat, ulon, ulat, T)
        crash = min(max(1.0 - crash_free, 0.0), 1.0)
        mean_speed = speed + dv_mean
        r_speed = min(max((mean_speed - lo) / max(hi - lo, 1e-6), 0.0), 1.0)
        lane_after = min(max(int(ego["lane"]) + shift, 0), lanes - 1)
        r_right = lane_after / (lanes - 1) if lateral_road and lanes > 1 else 0.0
        per_step = SPEED_W * r_speed + RIGHT_W * r_right
        reward = discount * per_step * (1.0 - crash) - COLLISION_W * crash - (LANE_CHANGE_W if shift else 0.0)
        acc0 = max(-MAX_ACC, min(MAX_ACC, dv / TAU))
        accs = [acc0 * math.exp(-k * dt / TAU) for k in range(horizon)]
        energy = sum(a * a for a in accs) + (2 * LANE_CHANGE_STEER**2 if shift else 0.0)
        jerk = sum((accs[k] - (accs[k - 1] if k else 0.0)) ** 2 for k in range(horizon))
        jerk += 2 * LANE_CHANGE_STEER**2 if shift else 0.0
        why = []
        if name in ("LANE_LEFT", "LANE_RIGHT") and not shift:
            why.append("no lane on that side: acts like IDLE")
        why.append(f"target speed {v_target:g} m/s")
        why.append(f"collision risk {crash:.2f} from closest approaches")
        out.append({
            "Action": PAPER_ACTION_NAMES[ACTION_NAMES.index(name)],
            "Reward": round(reward, 4),
            "Crash": round(crash, 4),
            "Energy": round(energy, 4),
            "Comfort": round(-jerk, 4),
            "Explanation": "; ".join(why),
        })
    out.sort(key=lambda e: -e["Reward"])
    return out


BATCH_PROMPTS_PARAM = "gapl_prompts"
"""``litellm.completion`` argument of a batched request: the prompt texts answered in one call."""


def answers_batches(litellm, provider: str) -> bool:
    """Whether ``provider``'s in-process litellm handler answers batched requests (its
    ``answers_batches`` class attribute; see the module docstring)."""
    return any(p.get("provider") == provider and getattr(p.get("custom_handler"), "answers_batches", False)
               for p in litellm.custom_provider_map)


def _rule_based_answer(prompt: str) -> str:
    """The rule-based backend's answer text to one prompt."""
    from gapl.llm.prompt import extract_online_data

    try:
        data = extract_online_data(prompt)
        effects = rule_based_effects(data)
        wrapped = "{\"effects\"" in prompt or '"effects": [...]' in prompt
        return json.dumps({"effects": effects} if wrapped else effects)
    except (ValueError, KeyError) as err:
        return f"cannot read the online data: {err}"


_REGISTERED = False


def register_backends() -> None:
    """Register gapl's offline providers with litellm (idempotent): ``gapl-rules/v1``."""
    global _REGISTERED
    if _REGISTERED:
        return
    import litellm
    from litellm import CustomLLM
    from litellm.types.utils import Choices, Message, Usage

    class RuleBasedEffectLLM(CustomLLM):
        """litellm provider ``gapl-rules``: answers the GAPL prompt with :func:`rule_based_effects`;
        one prompt per call, or the prompts of a batched request (:data:`BATCH_PROMPTS_PARAM`)."""

        answers_batches = True

        def completion(self, model, messages, api_base, custom_prompt_dict, model_response, print_verbose,
                       encoding, api_key, logging_obj, optional_params, *args, **kwargs):
            prompts = optional_params.get(BATCH_PROMPTS_PARAM) or [messages[-1]["content"]]
            n = int(optional_params.get("n", 1) or 1)
            choices, prompt_tokens, completion_tokens = [], 0, 0
            for k, prompt in enumerate(prompts):
                text = _rule_based_answer(prompt)
                choices += [Choices(index=k * n + i, message=Message(role="assistant", content=text),
                                    finish_reason="stop") for i in range(n)]
                prompt_tokens += len(prompt) // 4
                completion_tokens += len(text) // 4
            model_response.choices = choices
            model_response.model = f"gapl-rules/{model}"
            model_response.usage = Usage(prompt_tokens=prompt_tokens, completion_tokens=completion_tokens,
                                         total_tokens=prompt_tokens + completion_tokens)
            return model_response

        async def acompletion(self, *args, **kwargs):
            return self.completion(*args, **kwargs)

    handlers = [p for p in litellm.custom_provider_map if p.get("provider") != "gapl-rules"]
    litellm.custom_provider_map = handlers + [{"provider": "gapl-rules", "custom_handler": RuleBasedEffectLLM()}]
    _REGISTERED = True
