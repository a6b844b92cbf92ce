"""LLMEffectTransform: writes the LLM's effect estimates o^LLM for the 5 actions at every step."""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from gapl.actions import N_ACTIONS
from gapl.effects.functions import N_EFFECTS

LLM_EFFECTS_KEY = ("gapl", "llm_effects")
"""``[..., 5, 4]`` float: o^LLM per action (env index order), gapl signs (comfort = discomfort)."""
LLM_VALID_KEY = ("gapl", "llm_valid")
"""``[...]`` bool: False where the answer failed validation after retries (effects are then 0)."""
LLM_CANDIDATES_KEY = ("gapl", "llm_candidates")
"""``[..., 5]`` bool: the top-n actions by the LLM's reward (all True when invalid)."""

SCENE_KEYS = ("ego_position", "ego_heading", "speed", "ego_lane", "lanes_count", "can_lane_left", "can_lane_right")


def _ensure_parent(spec: Composite, key) -> None:
    parent = spec
    for k in key[:-1]:
        if k not in parent.keys():
            parent[k] = Composite(shape=spec.shape, device=spec.device)
        parent = parent[k]


class LLMEffectTransform(Transform):
    """LLM Effect Evaluator as a TorchRL transform (one structured prompt per env and step).

    Args:
        scenario: the env's scenario; with ``env_knobs`` it gives the road metadata for the prompt. On a
            grid env (:class:`gapl.envs.grid.GridEnvWrapper`: the td has ``grid_lanes_count``) each state's
            metadata has that state's lanes count (the range that converts its ``y`` back to metres).
        llm: an :class:`gapl.llm.evaluator.LLMConfig` (default: the offline ``gapl-rules/v1``).
        horizon: rollout horizon L stated in the prompt.
        top_n: size of the candidate set (``llm_candidates``); 5 keeps every action.
        evaluator: an existing :class:`LLMEffectEvaluator` to share (counters, cache, threads).
    """

    def __init__(
        self,
        scenario: str,
        llm: Any = None,
        *,
        horizon: int = 10,
        top_n: int = N_ACTIONS,
        env_knobs: dict[str, Any] | None = None,
        evaluator: Any = None,
        in_key="observation",
    ):
        from gapl.config import check_int
        from gapl.envs import scenario_metadata
        from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator

        super().__init__(in_keys=[in_key, *SCENE_KEYS],
                         out_keys=[LLM_EFFECTS_KEY, LLM_VALID_KEY, LLM_CANDIDATES_KEY])
        self.horizon = check_int("horizon", horizon, min_value=1)
        self.top_n = check_int("top_n", top_n, min_value=1, max_value=N_ACTIONS)
        self.scenario, self.env_knobs = scenario, dict(env_knobs or {})
        self.metadata = scenario_metadata(scenario, **self.env_knobs)
        self._metadata_by_lanes = {self.metadata["lanes_count"]: self.metadata}
        self.evaluator = evaluator if evaluator is not None else LLMEffectEvaluator(llm or LLMConfig())

    @property
    def counters(self):
        return self.evaluator.counters

    def metadata_for(self, lanes_count: int) -> dict[str, Any]:
        """The prompt's road metadata with ``lanes_count`` lanes (a grid env's cell; cached per count)."""
        from gapl.envs import scenario_metadata

        lanes_count = int(lanes_count)
        if lanes_count not in self._metadata_by_lanes:
            self._metadata_by_lanes[lanes_count] = scenario_metadata(
                self.scenario, **{**self.env_knobs, "lanes_count": lanes_count})
        return self._metadata_by_lanes[lanes_count]

    def online_data(self, td: TensorDictBase) -> list[dict[str, Any]]:
        """The online data of every state in ``td`` (flattened batch order), as the prompts show them."""
        from gapl.llm.prompt import render_online_data

        obs = td.get(self.in_keys[0])
        batch = obs.shape[:-2]
        flat_obs = obs.reshape(-1, *obs.shape[-2:]).cpu().numpy()
        scene = {k: td.get(k).reshape(-1, *td.get(k).shape[len(batch):]).cpu().numpy() for k in SCENE_KEYS}
        grid_lanes = td.get("grid_lanes_count", None)  # a grid env: the lanes count of each state's cell
        grid_lanes = None if grid_lanes is None else grid_lanes.reshape(-1).tolist()
        return [
            render_online_data(flat_obs[i], {k: v[i] for k, v in scene.items()},
                               self.metadata if grid_lanes is None else self.metadata_for(grid_lanes[i]),
                               self.horizon, quantize=self.evaluator.config.quantize)
            for i in range(flat_obs.shape[0])
        ]

    def _evaluate(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get(self.in_keys[0])
        batch = obs.shape[:-2]
        datas = self.online_data(td)
        cache = self.evaluator.cache
        with cache.batched() if cache is not None else contextlib.nullcontext():  # one sqlite commit per call
            effects, valid = self.evaluator.evaluate(datas, self.horizon)
        effects_t = torch.as_tensor(effects, device=obs.device).reshape(*batch, N_ACTIONS, N_EFFECTS)
        valid_t = torch.as_tensor(valid, device=obs.device).reshape(batch)
        order = effects_t[..., 0].argsort(dim=-1, descending=True)
        cand = torch.zeros(*batch, N_ACTIONS, dtype=torch.bool, device=obs.device)
        cand.scatter_(-1, order[..., : self.top_n], True)
        cand = torch.where(valid_t.unsqueeze(-1), cand, torch.ones_like(cand))
        td.set(LLM_EFFECTS_KEY, effects_t)
        td.set(LLM_VALID_KEY, valid_t)
        td.set(LLM_CANDIDATES_KEY, cand)
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._evaluate(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._evaluate(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = observation_spec.shape
        device = observation_spec.device
        for key in self.out_keys:
            _ensure_parent(observation_spec, key)
        observation_spec[LLM_EFFECTS_KEY] = Unbounded((*shape, N_ACTIONS, N_EFFECTS), dtype=torch.float32, device=device)
        observation_spec[LLM_VALID_KEY] = Unbounded(shape, dtype=torch.bool, device=device)
        observation_spec[LLM_CANDIDATES_KEY] = Unbounded((*shape, N_ACTIONS), dtype=torch.bool, device=device)
        return observation_spec
