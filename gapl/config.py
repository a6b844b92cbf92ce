"""Small helpers for configuration: deep merging and validation with clear errors.

Every check raises :class:`ConfigError` naming the field and the allowed values, so a bad
override fails before any work starts.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping
from typing import Any


class ConfigError(ValueError):
    """A configuration value is invalid. The message names the field and what is allowed."""


def deep_merge(base: Mapping[str, Any], delta: Mapping[str, Any] | None) -> dict[str, Any]:
    """Return a copy of ``base`` with ``delta`` merged in recursively.

    highway-env's ``configure`` is a shallow ``dict.update``: passing ``{"action": {...}}``
    replaces the whole action dict and silently drops, e.g., intersection's target speeds.
    Merging nested dicts key by key keeps them.
    """
    out = copy.deepcopy(dict(base))
    for key, value in (delta or {}).items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def check_choice(field: str, value: Any, allowed: Iterable[Any]) -> Any:
    allowed = list(allowed)
    if value not in allowed:
        raise ConfigError(f"{field}={value!r} is not allowed; allowed values: {allowed}")
    return value


def check_int(field: str, value: Any, *, min_value: int | None = None, max_value: int | None = None) -> int:
    lo = "-inf" if min_value is None else min_value
    hi = "inf" if max_value is None else max_value
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{field}={value!r} must be an integer; allowed values: integers in [{lo}, {hi}]")
    if (min_value is not None and value < min_value) or (max_value is not None and value > max_value):
        raise ConfigError(f"{field}={value!r} is out of range; allowed values: integers in [{lo}, {hi}]")
    return value


def check_float(
    field: str, value: Any, *, min_value: float | None = None, max_value: float | None = None,
    min_inclusive: bool = True,
) -> float:
    lo = "-inf" if min_value is None else min_value
    hi = "inf" if max_value is None else max_value
    bracket = "[" if min_inclusive else "("
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{field}={value!r} must be a number; allowed values: numbers in {bracket}{lo}, {hi}]")
    value = float(value)
    lo_ok = min_value is None or (value >= min_value if min_inclusive else value > min_value)
    hi_ok = max_value is None or value <= max_value
    if not (lo_ok and hi_ok) or value != value:
        raise ConfigError(f"{field}={value!r} is out of range; allowed values: numbers in {bracket}{lo}, {hi}]")
    return value


def check_keys(field: str, given: Mapping[str, Any], allowed: Iterable[str]) -> None:
    allowed = sorted(allowed)
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise ConfigError(f"{field}: unknown key(s) {unknown}; allowed keys: {allowed}")


def flatten_keys(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings to dotted keys (``{"env": {"vehicles_count": 5}}`` -> ``{"env.vehicles_count": 5}``);
    an empty mapping stays one value."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping) and v:
            out.update(flatten_keys(v, key))
        else:
            out[key] = v
    return out
