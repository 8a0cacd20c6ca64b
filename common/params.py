"""Validated, frozen parameter dataclasses.

Every parameter set in the project is a frozen dataclass whose fields are declared with :func:`param`,
which records the unit, a one-line meaning and the admissible range in the field's metadata.
:func:`validate` (called from ``__post_init__`` by :class:`Params`) checks types, finiteness and ranges and
raises :class:`ConfigError` naming the offending field, so that a bad value never reaches a control loop.

The same metadata drives ``teleop scenario keys`` (the generated key reference) and ``--set`` overrides.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from typing import Any


class ConfigError(ValueError):
    """A scenario key, parameter value or user input is invalid. The message names the problem."""


_MISSING = dataclasses.MISSING


def param(
    default: Any = _MISSING,
    *,
    unit: str = "",
    help: str = "",
    min: float | None = None,
    max: float | None = None,
    min_exclusive: bool = False,
    choices: tuple | None = None,
    factory: Any = None,
) -> Any:
    """Declare a parameter field with its unit, meaning and admissible range.

    ``min``/``max`` bound numeric values (``min_exclusive`` makes the lower bound strict); ``choices``
    restricts strings. A nested parameter group is declared with ``factory`` (its dataclass).
    """
    meta = {"unit": unit, "help": help, "min": min, "max": max, "min_exclusive": min_exclusive,
            "choices": choices}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    if default is _MISSING:
        return dataclasses.field(metadata=meta)
    if isinstance(default, (list, dict, set)):
        raise TypeError("mutable defaults are not allowed; use a tuple")
    return dataclasses.field(default=default, metadata=meta)


@functools.lru_cache(maxsize=None)
def _hints(cls: type) -> dict:
    return typing.get_type_hints(cls)


def _type_of(cls: type, name: str) -> Any:
    return _hints(cls)[name]


def _check_scalar(where: str, value: Any, tp: Any, meta: dict) -> Any:
    """Check one scalar value against its declared type and range; return it converted (int -> float)."""
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ConfigError(f"{where}: expected an integer, got {value!r}")
    elif tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(str, choices))}")
        return value
    else:
        return value
    lo, hi = meta.get("min"), meta.get("max")
    unit = f" {meta.get('unit')}" if meta.get("unit") else ""
    if lo is not None:
        if meta.get("min_exclusive") and not value > lo:
            raise ConfigError(f"{where}: must be > {lo}{unit}, got {value!r}")
        if not meta.get("min_exclusive") and not value >= lo:
            raise ConfigError(f"{where}: must be >= {lo}{unit}, got {value!r}")
    if hi is not None and not value <= hi:
        raise ConfigError(f"{where}: must be <= {hi}{unit}, got {value!r}")
    return value


def validate(obj: Any) -> None:
    """Validate every field of a parameter dataclass in place (frozen-safe)."""
    cls = type(obj)
    for f in dataclasses.fields(obj):
        tp = _type_of(cls, f.name)
        value = getattr(obj, f.name)
        where = f"{cls.__name__}.{f.name}"
        origin = typing.get_origin(tp)
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, tp):
                raise ConfigError(f"{where}: expected {tp.__name__}, got {type(value).__name__}")
            continue
        if origin is tuple:
            args = typing.get_args(tp)
            if not isinstance(value, (tuple, list)):
                raise ConfigError(f"{where}: expected a list, got {value!r}")
            inner = args[0] if args else Any
            if inner is not Any and dataclasses.is_dataclass(inner):
                for i, v in enumerate(value):
                    if not isinstance(v, inner):
                        raise ConfigError(f"{where}[{i}]: expected {inner.__name__}")
                conv = tuple(value)
            else:
                conv = tuple(_check_scalar(f"{where}[{i}]", v, inner, f.metadata) for i, v in enumerate(value))
            object.__setattr__(obj, f.name, conv)
            continue
        if origin is typing.Union or isinstance(tp, types.UnionType):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            if value is None:
                continue
            tp = args[0]
        object.__setattr__(obj, f.name, _check_scalar(where, value, tp, f.metadata))


@dataclasses.dataclass(frozen=True)
class Params:
    """Base class: frozen dataclass validated on construction."""

    def __post_init__(self) -> None:
        validate(self)
        self.check()

    def check(self) -> None:
        """Cross-field checks; override and raise :class:`ConfigError`."""

    def replace(self, **changes: Any) -> "Params":
        return dataclasses.replace(self, **changes)


def describe(cls: type, prefix: str = "") -> list[dict]:
    """Flatten a parameter dataclass into rows ``{key, type, unit, default, help}`` for the key reference."""
    rows: list[dict] = []
    for f in dataclasses.fields(cls):
        tp = _type_of(cls, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(tp):
            rows.extend(describe(tp, key + "."))
            continue
        if f.default is not _MISSING:
            default = f.default
        elif f.default_factory is not _MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        else:
            default = None
        tname = getattr(tp, "__name__", str(tp))
        rng = []
        if f.metadata.get("min") is not None:
            rng.append((">" if f.metadata.get("min_exclusive") else ">=") + f" {f.metadata['min']}")
        if f.metadata.get("max") is not None:
            rng.append(f"<= {f.metadata['max']}")
        if f.metadata.get("choices"):
            rng.append("one of " + ", ".join(map(str, f.metadata["choices"])))
        rows.append({"key": key, "type": tname, "unit": f.metadata.get("unit", ""), "default": default,
                     "range": ", ".join(rng), "help": f.metadata.get("help", "")})
    return rows
