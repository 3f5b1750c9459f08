"""Typed, nested configuration dataclasses built from plain values (JSON, presets, ``--set a.b=c``).

Every field is checked against its annotation: ``int``, ``float``, ``bool``, ``str``, ``X | None``,
``tuple[X, ...]`` / ``tuple[X, Y]``, ``dict`` (free form) and nested dataclasses. One number for a
tuple of numbers of one kind stands for that number repeated (``k=8`` -> ``(8, 8, 8)``; ``(8,)`` for
``tuple[int, ...]``). An unknown or ill-typed key is a ``ValueError`` naming its dotted path.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing

__all__ = ["build", "parse_override", "merge"]


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _convert(value, kind, where: str):
    """``value`` as the annotation ``kind``; ValueError naming ``where`` otherwise."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        errors = []
        for option in options:
            try:
                return _convert(value, option, where)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0])
    if dataclasses.is_dataclass(kind):
        if isinstance(value, kind):
            return value
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected a mapping of {kind.__name__} fields, got {value!r}")
        return build(kind, value, f"{where}.")
    if origin is tuple:
        variable = len(args) == 2 and args[1] is Ellipsis
        if isinstance(value, (int, float)) and not isinstance(value, bool) and (variable or len(set(args)) == 1):
            value = [value] * (1 if variable else len(args))  # one number for a tuple of one kind: repeated
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        if variable:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ValueError(f"{where}: expected {len(args)} values, got {len(value)} ({value!r})")
        return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if kind is dict or origin is dict:
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if kind is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"{where}: annotation {kind!r} is not supported by warpgs.utils.typed_config")


def build(cls, values: dict, where: str = ""):
    """An instance of the dataclass ``cls`` from ``values`` (missing fields take their defaults)."""
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        names = ", ".join(f"{where}{k}" for k in unknown)
        raise ValueError(f"config: unknown {cls.__name__} field(s) {names} (known: {', '.join(sorted(fields))})")
    hints = _hints(cls)
    return cls(**{k: _convert(v, hints[k], f"{where}{k}") for k, v in values.items()})


def merge(base: dict, over: dict) -> dict:
    """``base`` updated by ``over``, recursing into nested mappings."""
    out = dict(base)
    for key, value in over.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _parse_text(text: str, kind, where: str):
    """A ``--set`` value as ``kind``: JSON where it parses, else the bare text (strings, comma lists)."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType) and text.lower() in ("none", "null"):
        return None
    if kind is str or (origin in (typing.Union, types.UnionType) and str in args):
        return text
    if kind is bool:
        lowered = text.lower()
        if lowered in ("true", "1", "yes", "on"):
            return True
        if lowered in ("false", "0", "no", "off"):
            return False
        raise ValueError(f"{where}: expected true or false, got {text!r}")
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        if origin is tuple:
            items = [t.strip() for t in text.split(",") if t.strip()]
            item_kind = args[0] if args else str
            return [_parse_text(t, item_kind, f"{where}[{i}]") for i, t in enumerate(items)]
        raise ValueError(f"{where}: cannot read {text!r} as {getattr(kind, '__name__', kind)}") from None


def parse_override(cls, pair: str) -> dict:
    """``"a.b=value"`` as a nested mapping ``{"a": {"b": value}}``, the value read by the field's type."""
    if "=" not in pair:
        raise ValueError(f"--set: expected key=value, got {pair!r}")
    path, text = pair.split("=", 1)
    keys = path.strip().split(".")
    kind = cls
    for depth, key in enumerate(keys):
        where = ".".join(keys[:depth + 1])
        if not dataclasses.is_dataclass(kind):
            raise ValueError(f"--set {path}: {'.'.join(keys[:depth])} has no fields")
        fields = {f.name for f in dataclasses.fields(kind) if f.init}
        if key not in fields:
            raise ValueError(f"--set {path}: unknown {kind.__name__} field {where!r} "
                             f"(known: {', '.join(sorted(fields))})")
        kind = _hints(kind)[key]
        origin, args = typing.get_origin(kind), typing.get_args(kind)
        if origin in (typing.Union, types.UnionType) and depth < len(keys) - 1:
            kind = next(a for a in args if a is not type(None))
    value = _parse_text(text, kind, path)
    _convert(value, kind, path)  # the type error names the --set key, not a later merge
    for key in reversed(keys):
        value = {key: value}
    return value
