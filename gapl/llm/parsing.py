"""Strict validation of the LLM's effect answer (pydantic).

Accepted: a JSON array of 5 objects (the Appendix B format) or an object wrapping it (``{"effects":
[...]}``, what JSON-object response modes produce), anywhere in the text (prose, code fences and
``<think>`` blocks around it are skipped). Rules:

* each of the 5 actions exactly once; names map to env indices via :func:`gapl.actions.action_index`
  (the paper's ``IDLE``, ``Turn-Left``, ``Turn-Right``, ``Acceleration``, ``Deceleration`` and
  highway-env's names, any case);
* ``Reward``, ``Crash``, ``Energy``, ``Comfort`` are finite numbers (numeric strings such as
  ``"2.5"`` are accepted, words are not); ``|value| <= 1e6``;
* ``Crash`` must lie in ``[0, 1]``: values outside are **rejected**, not clipped (a model that
  answers 30 for 30 % is miscalibrated and gets a retry instead of a silently wrong number);
* ``Energy`` must be ``>= 0`` (a sum of squares);
* ``Comfort`` follows the prompt's sign (a negative sum); it is converted to gapl's convention
  (positive discomfort, see :mod:`gapl.effects`) as ``o_C = -Comfort``, whatever its sign;
* ``Explanation`` is optional text, kept only for logs and never interpreted.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from gapl.actions import ACTION_NAMES, N_ACTIONS, action_index

MAX_ABS = 1e6


class ParseError(ValueError):
    """The answer is not a valid effect table; the message says why."""


class ActionEffect(BaseModel):
    model_config = ConfigDict(extra="ignore", populate_by_name=True)

    action: str = Field(alias="Action")
    reward: float = Field(alias="Reward")
    crash: float = Field(alias="Crash")
    energy: float = Field(alias="Energy")
    comfort: float = Field(alias="Comfort")
    explanation: str = Field(default="", alias="Explanation")

    @field_validator("reward", "crash", "energy", "comfort", mode="before")
    @classmethod
    def _number(cls, v: Any) -> float:
        if isinstance(v, bool) or v is None:
            raise ValueError("must be a number")
        if isinstance(v, str):
            v = v.strip()
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"must be a numeric literal, got {v!r}") from None
        if not math.isfinite(f) or abs(f) > MAX_ABS:
            raise ValueError(f"must be finite and within +-{MAX_ABS:g}, got {v!r}")
        return f

    @field_validator("crash")
    @classmethod
    def _probability(cls, v: float) -> float:
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"Crash must be a probability in [0, 1], got {v}")
        return v

    @field_validator("energy")
    @classmethod
    def _energy(cls, v: float) -> float:
        if v < 0:
            raise ValueError(f"Energy is a sum of squares and must be >= 0, got {v}")
        return v

    @field_validator("explanation", mode="before")
    @classmethod
    def _text(cls, v: Any) -> str:
        return v if isinstance(v, str) else json.dumps(v)[:500]


def _json_candidates(text: str):
    """Yield every JSON value that starts at a '[' or '{' in ``text``, in order."""
    decoder = json.JSONDecoder()
    for i, ch in enumerate(text):
        if ch in "[{":
            try:
                value, _ = decoder.raw_decode(text, i)
            except json.JSONDecodeError:
                continue
            yield value


def _as_rows(value: Any) -> list | None:
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        return value
    if isinstance(value, dict):
        for v in value.values():
            if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                return v
    return None


def parse_effects(text: str) -> tuple[np.ndarray, list[str]]:
    """Parse an answer into ``effects [5, 4]`` (env action order; gapl signs) and explanations.

    Raises :class:`ParseError` with the reason.
    """
    if not isinstance(text, str) or not text.strip():
        raise ParseError("empty answer")
    errors = []
    for value in _json_candidates(text):
        rows = _as_rows(value)
        if rows is None:
            continue
        try:
            return _validate(rows)
        except ParseError as err:
            errors.append(str(err))
    if errors:
        raise ParseError(errors[0])
    raise ParseError("no JSON array of action objects found in the answer")


def _validate(rows: list[dict]) -> tuple[np.ndarray, list[str]]:
    if len(rows) != N_ACTIONS:
        raise ParseError(f"expected {N_ACTIONS} action objects, got {len(rows)}")
    effects = np.full((N_ACTIONS, 4), np.nan)
    explanations = [""] * N_ACTIONS
    for row in rows:
        try:
            item = ActionEffect.model_validate(row)
        except ValidationError as err:
            first = err.errors()[0]
            loc = ".".join(str(p) for p in first["loc"])
            raise ParseError(f"invalid field {loc!r}: {first['msg']}") from None
        try:
            idx = action_index(item.action)
        except ValueError as err:
            raise ParseError(str(err)) from None
        if not np.isnan(effects[idx, 0]):
            raise ParseError(f"action {ACTION_NAMES[idx]} appears more than once")
        effects[idx] = [item.reward, item.crash, item.energy, -item.comfort]
        explanations[idx] = item.explanation
    return effects, explanations
