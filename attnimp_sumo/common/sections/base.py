"""Dataclass sections <-> plain dicts (what a TOML file holds): :func:`to_dict`, :func:`from_dict` (an
unknown key or a bad value is one ValueError naming ``section.key``). No file I/O."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


# --------------------------------------------------------------------------------------------- TOML I/O


def to_dict(cfg: Any) -> dict[str, Any]:
    """A dataclass as a TOML-ready dict (tuples become lists, None values are dropped)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v) if getattr(v, f.name) is not None}
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items() if x is not None}
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        return v

    return conv(cfg)


def from_dict(cls: type[T], data: dict[str, Any], where: str = "") -> T:
    """Build dataclass ``cls`` from ``data``, refusing unknown keys with one clear line."""
    if not isinstance(data, dict):
        raise ValueError(f"{where or cls.__name__}: expected a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where or cls.__name__}: unknown key(s) {unknown}; expected some of {sorted(fields)}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        f = fields[name]
        default = f.default if f.default is not dataclasses.MISSING else None
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = from_dict(type(default), value, f"{where}.{name}" if where else name)
        elif isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ValueError(f"{where or cls.__name__}: {e}") from None


# ------------------------------------------------------------------------ the one check of every value

def _value_error(where: str, want: str, value: Any) -> ValueError:
    return ValueError(f"{where}: expected {want}, got {value!r}")


def check_value(value: Any, hint: Any, where: str) -> Any:
    """``value`` checked against the field type ``hint`` (float, int, bool, str, tuple[X, ...], X | None,
    a config dataclass); a float must be finite (NaN and infinity are refused), an int must be an integer
    (3.5 is refused), a bool a bool. Returns the value, an int made float for a float field and a list
    made a tuple. One ValueError line naming ``where``."""
    import numbers
    import types
    import typing

    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return check_value(value, a, where)
            except ValueError as e:
                # a list given for "str | tuple[str, ...]" is told what is wrong inside it, not "expected a string"
                errors.insert(0 if isinstance(value, tuple | list) and typing.get_origin(a) is tuple else len(errors), e)
        raise errors[0]
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise _value_error(where, "a number", value)
        value = float(value)
        if value != value or value in (float("inf"), float("-inf")):
            raise _value_error(where, "a finite number", value)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise _value_error(where, "an integer", value)
        return int(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise _value_error(where, "true or false", value)
        return value
    if hint is str:
        if not isinstance(value, str):
            raise _value_error(where, "a string", value)
        return value
    if origin is tuple:
        if not isinstance(value, tuple | list):
            raise _value_error(where, "a list", value)
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(check_value(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        return tuple(value)
    return value  # a config dataclass (checked by its own __post_init__) or a type not checked here


_HINTS: dict[type, dict[str, Any]] = {}


def check_fields(cfg: Any, section: str) -> None:
    """Every field of config dataclass ``cfg`` through :func:`check_value` (values normalised in place)."""
    import typing

    cls = type(cfg)
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        new = check_value(v, _HINTS[cls].get(f.name, Any), f"{section}.{f.name}")
        if new is not v:
            object.__setattr__(cfg, f.name, new)


def checked(section: str) -> Any:
    """Class decorator (below ``@dataclasses.dataclass``): :func:`check_fields` runs before the class's own
    ``__post_init__`` range checks, so every value of every config is checked for type and finiteness in
    this one place, however the config is made (a TOML file, a command-line option, code)."""

    def wrap(cls: type[T]) -> type[T]:
        own = cls.__dict__.get("__post_init__")

        def __post_init__(self: Any) -> None:
            check_fields(self, section)
            if own is not None:
                own(self)

        cls.__post_init__ = __post_init__  # type: ignore[attr-defined]
        return cls

    return wrap
