"""Locked dataclass configs: strict ``key.sub=value`` overrides and dict round trips.

A misspelt key or a value of the wrong type raises :class:`ConfigError` naming the key and the
closest valid keys; nothing is silently ignored. ``to_dict``/``from_dict`` give the JSON form
written next to every checkpoint.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config key does not exist or a value does not fit its field."""


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def valid_keys(cfg: Any, prefix: str = "") -> list[str]:
    """Every dotted key that can be overridden in ``cfg``."""
    keys = []
    if dataclasses.is_dataclass(cfg):
        for f in dataclasses.fields(cfg):
            if f.name.startswith("_"):
                continue
            keys.append(prefix + f.name)
            keys.extend(valid_keys(getattr(cfg, f.name), prefix + f.name + "."))
    elif isinstance(cfg, dict):
        for k, v in cfg.items():
            keys.append(prefix + str(k))
            keys.extend(valid_keys(v, prefix + str(k) + "."))
    return keys


def _unknown(key: str, root: Any, prefix: str = "") -> ConfigError:
    """The error for ``key`` (shown as ``prefix + key``): its closest valid keys, or where none is
    close (``train.algorithm.lr``), the fields of the deepest section the key did reach."""
    keys = valid_keys(root)
    close = difflib.get_close_matches(key, keys, n=3, cutoff=0.5)
    if close:
        return ConfigError(f"unknown config key {prefix + key!r}; closest valid keys: "
                           + ", ".join(prefix + c for c in close))
    parts = key.split(".")
    reached = (".".join(parts[:n]) for n in range(len(parts) - 1, 0, -1))
    section = next((s for s in reached if s in keys), "")
    below = [k for k in keys if k.rpartition(".")[0] == section]
    where = (f"{prefix + section}'s fields" if section
             else f"the {prefix.rstrip('.') + ' ' if prefix else ''}config's top-level fields")
    return ConfigError(f"unknown config key {prefix + key!r}; {where}: "
                       + ", ".join(k.rpartition(".")[2] for k in below))


def _is_optional(tp: Any) -> tuple[bool, Any]:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return True, args[0]
    return False, tp


def coerce(value: Any, tp: Any, key: str) -> Any:
    """Convert ``value`` (often a command-line string) to type ``tp`` or raise ConfigError."""
    optional, inner = _is_optional(tp)
    if optional:
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            return None
        return coerce(value, inner, key)
    origin = typing.get_origin(tp)
    try:
        if tp is bool:
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("true", "1", "yes", "false", "0", "no"):
                return value.lower() in ("true", "1", "yes")
            raise ValueError
        if tp is int:
            if isinstance(value, bool):
                raise ValueError
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value) if not isinstance(value, str) else int(value, 10)
        if tp is float:
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        if tp is str:
            if not isinstance(value, str):
                raise ValueError
            return value
        if origin in (tuple, list):
            if isinstance(value, str):
                text = value.strip()
                value = json.loads(text) if text.startswith("[") else [v for v in text.strip("()").split(",") if v]
            if not isinstance(value, (list, tuple)):
                raise ValueError
            args = typing.get_args(tp)
            if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
                items = [coerce(v, args[0], key) for v in value]
            elif origin is tuple:
                if len(value) != len(args):
                    raise ValueError
                items = [coerce(v, a, key) for v, a in zip(value, args)]
            else:
                items = [coerce(v, args[0], key) for v in value] if args else list(value)
            return tuple(items) if origin is tuple else items
        if origin is dict:
            if isinstance(value, str):
                value = json.loads(value)
            if not isinstance(value, dict):
                raise ValueError
            kt, vt = typing.get_args(tp)
            return {coerce(k, kt, key): coerce(v, vt, key) for k, v in value.items()}
        if dataclasses.is_dataclass(tp):
            if isinstance(value, tp):
                return value
            if isinstance(value, str) and value.strip().startswith("{"):
                value = json.loads(value)
            if isinstance(value, dict):
                return from_dict(tp, value, key + ".")
            raise ValueError
        if origin is typing.Literal:
            if value in typing.get_args(tp):
                return value
            raise ValueError
        if origin in (typing.Union, types.UnionType):
            for option in typing.get_args(tp):
                try:
                    return coerce(value, option, key)
                except ConfigError:
                    continue
            raise ValueError
        if tp is Any:
            return value
    except ConfigError:
        raise
    except (ValueError, TypeError, json.JSONDecodeError):
        pass
    else:
        raise ConfigError(f"config key {key!r}: unsupported field type {tp!r}")
    raise ConfigError(f"config key {key!r}: {value!r} is not a valid {_type_name(tp)}")


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) is typing.Literal:
        return "value; choose one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def apply_overrides(cfg: T, overrides: dict[str, Any], prefix: str = "") -> T:
    """A copy of ``cfg`` with each dotted ``key: value`` applied; the original is untouched.

    Dict-valued fields (reward terms, terrain levels) take their entries as path segments too:
    ``rewards.collision.weight=-2``; a new reward term needs its whole entry as JSON. Errors
    name each key as ``prefix + key``, the way the user wrote it (``train.`` for runner keys).
    """
    out = copy_cfg(cfg)
    for key, value in overrides.items():
        _set(out, key, value, out, prefix)
    return out


def _set(node: Any, key: str, value: Any, root: Any, prefix: str = "", start: int = 0) -> None:
    """Set the field that ``key``'s parts from ``start`` on name below ``node``; errors name the
    whole key, so that a misspelling under a dict entry reads as the user wrote it."""
    parts = key.split(".")
    for depth in range(start, len(parts)):
        part = parts[depth]
        if not dataclasses.is_dataclass(node):
            raise _unknown(key, root, prefix)
        fields = {f.name for f in dataclasses.fields(node) if not f.name.startswith("_")}
        if part not in fields:
            raise _unknown(key, root, prefix)
        hint = _hints(type(node))[part]
        if depth == len(parts) - 1:
            setattr(node, part, coerce(value, hint, prefix + key))
            return
        child = getattr(node, part)
        if isinstance(child, dict):
            _set_in_dict(child, key, depth + 1, value, typing.get_args(hint)[1], root, prefix)
            return
        node = child


def _set_in_dict(mapping: dict, key: str, depth: int, value: Any, value_type: Any, root: Any, prefix: str) -> None:
    parts = key.split(".")
    name = parts[depth]
    if depth == len(parts) - 1:
        mapping[name] = coerce(value, value_type, prefix + key)
        return
    if name not in mapping or not dataclasses.is_dataclass(mapping[name]):
        raise _unknown(key, root, prefix)
    _set(mapping[name], key, value, root, prefix, depth + 1)


def copy_cfg(cfg: T) -> T:
    import copy

    return copy.deepcopy(cfg)


def to_dict(cfg: Any) -> Any:
    """Plain JSON-able form of a config (tuples become lists)."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg) if not f.name.startswith("_")}
    if isinstance(cfg, dict):
        return {str(k): to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    return cfg


def from_dict(cls: type[T], data: dict, prefix: str = "") -> T:
    """Rebuild a config of class ``cls`` from ``to_dict`` output; unknown keys are errors."""
    if not isinstance(data, dict):
        raise ConfigError(f"config section {prefix.rstrip('.') or cls.__name__!r} must be a mapping")
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if not f.name.startswith("_")}
    unknown = set(data) - names
    if unknown:
        key = prefix + sorted(unknown)[0]
        close = difflib.get_close_matches(sorted(unknown)[0], names, n=3, cutoff=0.5)
        hint = f"; closest valid keys: {', '.join(prefix + c for c in close)}" if close else ""
        raise ConfigError(f"unknown config key {key!r}{hint}")
    kwargs = {name: coerce(value, hints[name], prefix + name) for name, value in data.items()}
    return cls(**kwargs)
