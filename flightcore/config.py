"""Build frozen dataclasses from TOML tables, refusing unknown keys by name.

Types are taken from each dataclass's annotations: ``float`` accepts ints and floats,
``int``, ``bool`` and ``str`` must match, ``tuple[float, ...]``-like annotations accept
lists of numbers, nested dataclasses accept tables. Every error names the dotted key.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import tomllib
import typing
from typing import Any

from .errors import ConfigError


def toml_text(value: Any) -> str:
    """``value`` as TOML writes it (``true``, ``"abc"``, ``[1, 2]``), for error messages."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_text(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {toml_text(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (datetime.date, datetime.time)):  # TOML's dates and times (datetime is a date)
        return value.isoformat()
    return repr(value)


def finite(value) -> bool:
    """``math.isfinite``, False (not OverflowError) for an integer too large for a float."""
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def coerce(value: Any, tp, key: str):
    """Check/convert ``value`` to annotation ``tp``; raise ConfigError naming ``key``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        if value is None and type(None) in args:
            return None
        others = [a for a in args if a is not type(None)]
        last = None
        for a in others:
            try:
                return coerce(value, a, key)
            except ConfigError as exc:
                last = exc
        raise last if last else ConfigError(f"{key}={toml_text(value)} has the wrong type")
    if tp is Any:
        return value
    if tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a table, got {toml_text(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}={toml_text(value)} must be a number")
        if not finite(value):
            raise ConfigError(f"{key}={toml_text(value)} must be finite")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}={toml_text(value)} must be a whole number")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}={toml_text(value)} must be true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}={toml_text(value)} must be a string")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}={toml_text(value)} must be a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], f"{key}[{k}]") for k, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}={toml_text(value)} must have {len(args)} entries")
        return tuple(coerce(v, a, f"{key}[{k}]") for k, (v, a) in enumerate(zip(value, args)))
    if dataclasses.is_dataclass(tp):
        return build(tp, value, key)
    raise ConfigError(f"{key}: unsupported setting type {_type_name(tp)}")  # pragma: no cover


def refuse_unknown_keys(cls, table: Any, section: str, noun: str, error: type[Exception]) -> None:
    """Raise ``error`` naming the first key of ``table`` that is not a field of dataclass
    ``cls`` ("radio.foo is not a radio setting; accepted: ..."), for the ``from_dict`` of
    a setting table that checks its own values in ``__post_init__``."""
    names = [f.name for f in dataclasses.fields(cls)]
    for key in table:
        if key not in names:
            raise error(f"{section}.{key} is not {noun}; accepted: {', '.join(names)}")


def build(cls, table: Any, prefix: str):
    """Instantiate dataclass ``cls`` from dict ``table``; unknown keys are refused by name."""
    if isinstance(table, cls):
        return table
    if not isinstance(table, dict):
        raise ConfigError(f"{prefix} must be a table, got {toml_text(table)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    def dotted(k):
        return f"{prefix}.{k}" if prefix else k

    unknown = [k for k in table if k not in fields]
    if unknown:
        where = f"[{prefix}]" if prefix else "at the top level"
        raise ConfigError(
            f"unknown key(s) {', '.join(dotted(k) for k in unknown)}; "
            f"accepted {where}: {', '.join(sorted(fields))}")
    kwargs = {k: coerce(v, hints[k], dotted(k)) for k, v in table.items()}
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        if prefix.endswith("]"):  # an entry of a list of tables: which one ("faults[1]: faults.until=...")
            raise ConfigError(f"{prefix}: {exc}") from None
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"[{prefix or 'scenario'}]: {exc}") from exc


def parse_value(text: str, key: str = "KEY"):
    """Parse a ``--set`` value as a TOML value; bare words become strings."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
    except ValueError as exc:  # (tomllib's own: an integer beyond Python's 4300-digit conversion limit)
        raise ConfigError(f"--set {key}: the value is not a usable TOML value ({exc})") from None


def set_dotted(table: dict, dotted: str, value) -> None:
    """``set_dotted(d, 'formation.radius', 2.0)`` creating sub-tables as needed."""
    parts = dotted.split(".")
    if not all(parts):
        raise ConfigError(f"--set key {dotted!r} is not a dotted name like formation.radius")
    cur = table
    for p in parts[:-1]:
        nxt = cur.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"--set {dotted}: {p} is a value, not a table")
        cur = nxt
    cur[parts[-1]] = value


def deep_merge(base: dict, over: dict) -> dict:
    """Return ``base`` with ``over`` merged in (tables merged key by key, values replaced)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out
