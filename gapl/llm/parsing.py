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
  (positive discomfort, see :mod:`gapl.effects.functions`) as ``o_C = -Comfort``, whatever its sign;
* ``Explanation`` is optional text, kept only for logs and never interpreted.

Hostile answers: the scan is linear in the answer's length. Candidate values start at a ``[`` or
``{``; each is decoded from a bounded window of the text (grown only while the value runs on, up
to 64 KiB: a longer value is not a table, the arrays in it are examined on their own), a
decoded value's nested arrays and objects are examined without decoding them again, and the
decoder reads at most ``len(answer) + 8 KiB`` characters over at most
:data:`MAX_CANDIDATES` starts before the answer is rejected. Nesting too deep for the decoder,
or anything else that goes wrong while reading an answer, makes it invalid (:class:`ParseError`),
never a crash. Answers longer than ``max_chars`` (``llm.max_answer_chars``) are rejected before
any scan.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from gapl.actions import ACTION_NAMES, N_ACTIONS, action_index

MAX_ABS = 1e6
DEFAULT_MAX_ANSWER_CHARS = 100_000
"""Default of ``llm.max_answer_chars``: ~25k tokens, far above an effect table with prose around it."""
MAX_CANDIDATES = 1000
"""Most ``[`` / ``{`` starts tried per answer (a decoded value's nested values do not count)."""
MAX_TABLES = 64
"""Most arrays of objects validated as an effect table per answer."""
_WINDOW = 4096  # first window decoded from a start; grown x4 while the value runs past its end
MAX_VALUE_CHARS = 65536
"""Longest JSON value decoded as a whole (16x a verbose effect table); a longer one is not a
candidate itself, but the arrays and objects in it are (as starts of their own)."""
# where a JSON array / object can start: "[" before a value or "]", "{" before a key or "}"
_START = re.compile(r'\[(?=\s*[\[{"\]0-9tfn-])|\{(?=\s*["}])')
_RECURSION_COST = 16384  # budget charged for a start nested deeper than the decoder goes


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
        if isinstance(v, str):
            return v
        try:
            return json.dumps(v)[:500]
        except (TypeError, ValueError, RecursionError):
            return "<explanation that is not text>"


def _nested(value: Any):
    """``value`` and every list / dict inside it, in document (pre-)order, without recursion."""
    stack = [value]
    while stack:
        v = stack.pop()
        yield v
        children = v.values() if isinstance(v, dict) else v
        stack.extend(reversed([c for c in children if isinstance(c, (list, dict))]))


class _Scan:
    """Statistics of one :func:`_json_candidates` scan, for the error message."""

    def __init__(self) -> None:
        self.starts = 0
        self.decoded_chars = 0
        self.stopped: str | None = None  # why the scan gave up early, if it did


def _json_candidates(text: str, scan: _Scan | None = None):
    """Yield every JSON array / object of ``text`` that starts at a ``[`` or ``{``, in document order.

    Linear: a start inside an already decoded value is never decoded again (its value comes from
    the outer one), and each start is decoded from a window of the text that grows (x4) only while
    the value runs past the window's end (up to :data:`MAX_VALUE_CHARS`), so a start that fails
    early costs little wherever it is.
    Starts are ``[`` before a value and ``{`` before a key, up to the last ``]`` / ``}`` (found by
    regular expressions, not by Python loops over characters). The decoder reads at most
    ``len(text) + 8 KiB`` characters (a start nested deeper than the decoder goes counts 16 KiB)
    and tries at most :data:`MAX_CANDIDATES` starts; past either bound the scan stops
    (``scan.stopped`` says why).
    """
    scan = scan if scan is not None else _Scan()
    decoder = json.JSONDecoder()
    n = len(text)
    budget = n + 8192
    last_close = max(text.rfind("]"), text.rfind("}"))  # no value can start after it
    pos = 0
    while True:
        m = _START.search(text, pos, last_close + 1)
        if m is None:
            return
        if scan.starts >= MAX_CANDIDATES:
            scan.stopped = f"more than {MAX_CANDIDATES} '[' / '{{' starts"
            return
        if scan.decoded_chars >= budget:
            scan.stopped = f"decoder budget of {budget} characters spent"
            return
        i = m.start()
        scan.starts += 1
        window = _WINDOW
        value, end = None, None
        while True:
            chunk = text[i:i + min(window, MAX_VALUE_CHARS, budget - scan.decoded_chars)]
            try:
                value, end = decoder.raw_decode(chunk)
                scan.decoded_chars += end
            except json.JSONDecodeError as err:
                # the window may have cut the value (the error sits at its end, or in a string
                # that the cut left open): look further, unless the text ends there anyway
                cut = err.pos >= len(chunk) - 16 or err.msg.startswith("Unterminated string")
                scan.decoded_chars += len(chunk) if cut else err.pos + 1
                if cut and i + len(chunk) < n and len(chunk) < MAX_VALUE_CHARS and scan.decoded_chars < budget:
                    window *= 4
                    continue
            except (RecursionError, MemoryError, ValueError, OverflowError):
                # nested deeper than the decoder goes, or an absurd number: not a candidate; the
                # starts nested in it would fail the same way, so this uses up budget quickly
                scan.decoded_chars += max(len(chunk), _RECURSION_COST)
            break
        if end is None or not isinstance(value, (list, dict)):
            pos = i + 1
            continue
        yield from _nested(value)
        pos = i + end


def _as_rows(value: Any) -> list | None:
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        return value
    if isinstance(value, dict):
        for v in value.values():
            if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                return v
    return None


def parse_effects(text: str, max_chars: int | None = None) -> tuple[np.ndarray, list[str]]:
    """Parse an answer into ``effects [5, 4]`` (env action order; gapl signs) and explanations.

    Args:
        text: the model's answer.
        max_chars: longest accepted answer (``llm.max_answer_chars``); None: no limit.

    Raises :class:`ParseError` with the reason, for any answer that is not a valid effect table
    (whatever goes wrong while reading it: nesting too deep, an absurd number, ...).
    """
    if not isinstance(text, str) or not text.strip():
        raise ParseError("empty answer")
    if max_chars is not None and len(text) > max_chars:
        raise ParseError(f"answer of {len(text)} characters is longer than llm.max_answer_chars={max_chars}")
    try:
        return _parse(text)
    except ParseError:
        raise
    except Exception as err:  # noqa: BLE001 - a hostile answer is an invalid answer, never a crash
        raise ParseError(f"unreadable answer ({type(err).__name__})") from None


def _parse(text: str) -> tuple[np.ndarray, list[str]]:
    errors: list[str] = []
    scan = _Scan()
    tables = 0
    for value in _json_candidates(text, scan):
        rows = _as_rows(value)
        if rows is None:
            continue
        tables += 1
        if tables > MAX_TABLES:
            scan.stopped = f"more than {MAX_TABLES} arrays of objects"
            break
        try:
            return _validate(rows)
        except ParseError as err:
            errors.append(str(err))
        except Exception as err:  # noqa: BLE001 - e.g. an explanation nested too deep to print
            errors.append(f"unreadable action table ({type(err).__name__})")
    if errors:
        raise ParseError(errors[0])
    if scan.stopped:
        raise ParseError(f"no JSON array of action objects found (scan stopped: {scan.stopped})")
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
