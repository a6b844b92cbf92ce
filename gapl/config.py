"""Configuration: typed config dataclasses, their one validator, deep merging and value checks.

Every check raises :class:`ConfigError` naming the field and the allowed values, so a bad
override fails before any work starts.

Typed configs are dataclasses whose fields are declared with :func:`option`: the default, a
docstring (``doc``) and the allowed values (``choices``, ``min``/``max``, ``min_inclusive``) in one
place. :func:`from_mapping` builds one (nested dataclasses included) from a plain dict such as the
one Hydra composes, rejecting unknown keys; :func:`check_config` checks every declared field by its
type hint and metadata, then calls the dataclass's own ``check()`` (rules about combinations of
fields), if it has one.

Example:
    >>> from dataclasses import dataclass
    >>> @dataclass(frozen=True)
    ... class Opt:
    ...     lr: float = option(3e-4, "learning rate", min=0.0, max=1.0)
    >>> from_mapping(Opt, {"lr": 1}, prefix="ppo").lr
    1.0
    >>> try:
    ...     from_mapping(Opt, {"lr": 5}, prefix="ppo")
    ... except ConfigError as err:
    ...     print(err)
    ppo.lr=5.0 is out of range; allowed values: numbers in [0.0, 1.0]
"""

from __future__ import annotations

import copy
import dataclasses
import types
import typing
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


RECIPE_SCHEMAS = {"gapl_ppo_schema": "gapl.decision.config", "evaluate_schema": "gapl.evaluation.evaluate",
                  "shaped_return_schema": "gapl.evaluation.shaped_return", "grounder_schema": "gapl.grounder.train",
                  "grounder_report_schema": "gapl.grounder.report", "advice_report_schema": "gapl.evaluation.advice_report",
                  "learning_curves_schema": "gapl.experiments.curves", "warmup_schema": "gapl.effects.warmup",
                  "paper_tables_schema": "gapl.experiments.plan"}
"""Hydra ``ConfigStore`` schemas of the recipes' configs -> the module that registers it on import."""


def load_recipe_config(path: str | Any) -> Any:
    """A recipe's YAML config as Hydra composes it without overrides, as an (unresolved) ``DictConfig``:
    the schemas of its ``defaults:`` list (:data:`RECIPE_SCHEMAS`) with the file's own values merged
    in at ``_self_``. For code that merges overrides itself without Hydra's global state."""
    import importlib

    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    body = OmegaConf.load(path)
    defaults = list(body.pop("defaults", None) or [])
    parts = []
    for entry in defaults or ["_self_"]:
        if entry == "_self_":
            parts.append(body)
            continue
        if entry not in RECIPE_SCHEMAS:
            raise ConfigError(f"{path}: defaults entry {entry!r} is not a known schema; allowed: "
                              f"{sorted(RECIPE_SCHEMAS)} or _self_")
        importlib.import_module(RECIPE_SCHEMAS[entry])
        parts.append(OmegaConf.create(ConfigStore.instance().load(f"{entry}.yaml").node))
    if "_self_" not in defaults and defaults:
        parts.append(body)
    return OmegaConf.merge(*parts)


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


# ----------------------------------------------------------------------------- typed configs
_NO_DEFAULT = dataclasses.MISSING


def option(default: Any = _NO_DEFAULT, doc: str = "", *, default_factory: Any = _NO_DEFAULT,
           choices: Iterable[Any] | None = None, min: float | None = None, max: float | None = None,  # noqa: A002
           min_inclusive: bool = True) -> Any:
    """A dataclass field of a typed config: its default, its docstring and its allowed values.

    Args:
        default: the default value (the one place it is written); or ``default_factory``.
        doc: what the field means (units, paper symbol, where it is used).
        choices: the allowed values (any type); checked before the type.
        min, max: the allowed range of an ``int`` or ``float`` field (``max`` inclusive).
        min_inclusive: whether ``min`` itself is allowed (``float`` fields).
    """
    metadata = {"doc": doc, "choices": None if choices is None else tuple(choices), "min": min, "max": max,
                "min_inclusive": min_inclusive}
    if default_factory is not _NO_DEFAULT:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def field_doc(cls: type, name: str) -> str:
    """The ``doc`` of field ``name`` of the typed config ``cls`` (``""`` for a field without one)."""
    return next(f.metadata.get("doc", "") for f in dataclasses.fields(cls) if f.name == name)


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _split_optional(hint: Any) -> tuple[Any, bool]:
    """``(base type, None allowed)`` of a type hint such as ``int | None``."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return (args[0] if len(args) == 1 else hint), len(args) < len(typing.get_args(hint))
    return hint, False


def _section_type(hint: Any) -> type | None:
    base, _ = _split_optional(hint)
    return base if isinstance(base, type) and dataclasses.is_dataclass(base) else None


def _check_value(name: str, value: Any, hint: Any, meta: Mapping[str, Any]) -> Any:
    """The checked value of one declared field (an ``int`` given for a ``float`` becomes a ``float``)."""
    base, optional = _split_optional(hint)
    if value is None and optional:
        return None
    if meta.get("choices") is not None:
        return check_choice(name, value, meta["choices"])
    origin = typing.get_origin(base) or base
    if base is bool:
        return check_choice(name, value, (True, False))
    if base is int:
        return check_int(name, value, min_value=meta.get("min"), max_value=meta.get("max"))
    if base is float:
        return check_float(name, value, min_value=meta.get("min"), max_value=meta.get("max"),
                           min_inclusive=meta.get("min_inclusive", True))
    if base is str:
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{name}={value!r} must be a non-empty string")
        return value
    if origin in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{name}={value!r} must be a mapping")
        return dict(value)
    return value


def check_config(obj: Any, prefix: str = "") -> Any:
    """Check every field of the typed config ``obj`` (nested typed configs included) declared with
    :func:`option`: its type (from the type hint: ``bool``, ``int``, ``float``, ``str``, ``dict``,
    each possibly ``| None``), ``choices`` and range, with the messages of :func:`check_choice`,
    :func:`check_int` and :func:`check_float` and the dotted field name (``ppo.lr``). Then calls
    ``obj.check()`` if the class defines it (rules about combinations of fields). Returns ``obj``."""
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        name = f"{prefix}.{f.name}" if prefix else f.name
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            check_config(value, name)
            continue
        if "doc" not in f.metadata:  # a field of a reused config class that validates itself
            continue
        checked = _check_value(name, value, hints[f.name], f.metadata)
        if checked is not value:
            object.__setattr__(obj, f.name, checked)  # frozen dataclasses too
    hook = getattr(obj, "check", None)
    if callable(hook):
        hook()
    return obj


def from_mapping(cls: type, mapping: Mapping[str, Any], prefix: str = "", *, strict: bool = True) -> Any:
    """The typed config ``cls`` from a plain nested dict (e.g. the one Hydra composes); missing keys get
    the dataclass defaults.

    Args:
        cls: a dataclass; fields whose type is a dataclass are built from the nested mapping.
        mapping: the values; a field's value may also be an instance of its typed config already.
        prefix: the dotted name of ``mapping`` in error messages (``""``: the top level).
        strict: reject unknown keys (``ConfigError`` naming the dotted field and the allowed keys) and
            check every value (:func:`check_config`). ``False`` ignores unknown keys and checks
            nothing: for configs stored by earlier runs, read back as they were written.
    """
    obj = _build(cls, mapping, prefix, strict)
    return check_config(obj, prefix) if strict else obj


def _build(cls: type, mapping: Mapping[str, Any], prefix: str, strict: bool) -> Any:
    where = prefix or "config"
    if isinstance(mapping, cls):
        return mapping
    if not isinstance(mapping, Mapping):
        raise ConfigError(f"{where}={mapping!r} must be a mapping; allowed keys: "
                          f"{sorted(f.name for f in dataclasses.fields(cls) if f.init)}")
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    if strict:
        check_keys(where, mapping, names)
    hints = _hints(cls)
    kwargs = {}
    for name in names:
        if name not in mapping:
            continue
        value, section = mapping[name], _section_type(hints[name])
        if section is not None and value is not None:
            value = _build(section, value, f"{prefix}.{name}" if prefix else name, strict)
        kwargs[name] = value
    return cls(**kwargs)


def to_mapping(obj: Any) -> dict[str, Any]:
    """The plain nested dict of a typed config (the inverse of :func:`from_mapping`)."""
    return dataclasses.asdict(obj)


def interpolate(obj: Any, text: Any) -> Any:
    """``text`` with each ``${key}`` / ``${section.key}`` replaced by that field of the typed config ``obj``
    (as Hydra's interpolation does, for configs built without Hydra); not a string: unchanged."""
    import re

    def value(m: re.Match) -> str:
        node = obj
        try:
            for part in m.group(1).split("."):
                node = getattr(node, part)
        except AttributeError:
            raise ConfigError(f"{text!r}: no config field {m.group(1)!r} to interpolate") from None
        return str(node)

    return re.sub(r"\$\{([\w.]+)\}", value, text) if isinstance(text, str) else text


def describe(cls: type, prefix: str = "") -> list[tuple[str, Any, str]]:
    """``(dotted field, default, doc)`` of every field of the typed config ``cls``, nested ones included
    (reused config classes without docs list their fields with ``""``)."""
    rows = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        name = f"{prefix}.{f.name}" if prefix else f.name
        section = _section_type(hints[f.name])
        if section is not None:
            rows += describe(section, name)
            continue
        default = f.default if f.default is not _NO_DEFAULT else (
            f.default_factory() if f.default_factory is not _NO_DEFAULT else None)
        rows.append((name, default, f.metadata.get("doc", "")))
    return rows
