"""Scenario configuration: TOML files, nested parameter dataclasses and ``--set`` overrides.

A scenario is a tree of frozen :class:`~common.params.Params` dataclasses.  This module moves it between
three forms without losing anything:

* TOML text (:func:`load_toml`, :func:`dump_toml`),
* plain nested dicts (:func:`to_dict`, :func:`from_dict`, :func:`merge`),
* command-line overrides ``KEY=VALUE`` with dotted keys (:func:`apply_overrides`).

Every user mistake raises :class:`~common.params.ConfigError` with a one-line message that names the
full dotted key (``slave.plant.inertia_kgm2: must be > 0 kg·m², got -1.0``), the file, or the override.

Conventions
-----------
* A field typed ``tuple[SomeParams, ...]`` is a TOML array of tables (``[[faults]]``).  In a partial
  update (:func:`merge`, a TOML file over a default scenario) a given array *replaces* the whole tuple;
  a single element can be changed with an indexed override, ``--set faults[1].t_s=2.0``.
* TOML has no null.  An optional field (``float | None``) that is unset is written as the string
  ``"none"``, and the string ``"none"`` (any case) is read back as unset for optional fields.
* Floats are written with ``repr`` so that a dump/load round trip is exact.

Only the standard library is used (``tomllib`` for reading, a small writer of our own for writing).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import os
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Iterable

from common.params import ConfigError, _check_scalar, describe

__all__ = [
    "ConfigError",
    "load_toml",
    "from_dict",
    "merge",
    "apply_overrides",
    "to_dict",
    "dump_toml",
    "key_reference",
]


# ----------------------------------------------------------------------------------------------------
# reading TOML


def load_toml(path: str | os.PathLike) -> dict:
    """Read a TOML file into a dict; :class:`ConfigError` names the file (and line/column) on failure."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{p}: no such file")
    if p.is_dir():
        raise ConfigError(f"{p}: is a directory, expected a TOML file")
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read file ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not valid UTF-8 text (byte {e.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        # tomllib's message already ends with "(at line L, column C)".
        raise ConfigError(f"{p}: invalid TOML: {e}") from None


# ----------------------------------------------------------------------------------------------------
# field type analysis


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_params(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    """``X | None`` -> (X, True); anything else -> (tp, False)."""
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) != len(typing.get_args(tp)):
            return (args[0] if len(args) == 1 else typing.Union[tuple(args)]), True
    return tp, False


def _tuple_inner(tp: Any) -> Any | None:
    """Element type of ``tuple[X, ...]`` (or of ``tuple[X, Y]``: the first); ``None`` if not a tuple."""
    if typing.get_origin(tp) is tuple:
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return args[0] if args else Any
    return None


def _type_name(tp: Any) -> str:
    inner, optional = _unwrap_optional(tp)
    if optional:
        return _type_name(inner) + " | none"
    el = _tuple_inner(tp)
    if el is not None:
        if _is_params(el):
            return f"[[{el.__name__}]]"
        return f"list[{_type_name(el)}]"
    if typing.get_origin(tp) is typing.Literal:
        return "str"
    return getattr(tp, "__name__", str(tp))


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return dataclasses.MISSING


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _all_keys(cls: type, prefix: str = "") -> list[str]:
    """Every dotted key of a parameter class: leaves, sub-tables and array-of-table elements."""
    keys: list[str] = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        tp, _ = _unwrap_optional(hints[f.name])
        key = _join(prefix, f.name)
        keys.append(key)
        if _is_params(tp):
            keys.extend(_all_keys(tp, key))
        else:
            el = _tuple_inner(tp)
            if el is not None and _is_params(el):
                keys.extend(_all_keys(el, key + "[]"))
    return keys


def _unknown_key(cls: type, path: str, key: str, root: type | None, root_path: str) -> ConfigError:
    """An error for an unknown key, suggesting close matches and listing the valid keys at that level."""
    full = _join(path, key)
    names = [f.name for f in dataclasses.fields(cls)]
    suggestions: list[str] = []
    for m in difflib.get_close_matches(key, names, n=3, cutoff=0.6):
        suggestions.append(_join(path, m))
    if root is not None and not suggestions:
        # also catch keys put at the wrong level ("slave.inertia_kgm2" -> "slave.plant.inertia_kgm2")
        cands = [_join(root_path, k) for k in _all_keys(root)]
        generic = re.sub(r"\[\d+\]", "[]", full)
        close = difflib.get_close_matches(generic, cands, n=3, cutoff=0.75)
        same_name = [c for c in cands if c.rsplit(".", 1)[-1] == key and c != full]
        # prefer candidates under the same group as the unknown key
        same_name.sort(key=lambda c: (not c.startswith(path), c))
        for m in close + same_name:
            if m not in suggestions and m != generic:
                suggestions.append(m)
    where = f" in [{path}]" if path else " at top level"
    msg = f"unknown key '{full}'{where} ({cls.__name__})"
    if suggestions:
        msg += "; did you mean " + " or ".join(f"'{s}'" for s in suggestions[:3]) + "?"
    if names:
        msg += "; known keys here: " + ", ".join(names)
    return ConfigError(msg)


# ----------------------------------------------------------------------------------------------------
# dict -> dataclasses


_NONE_WORDS = ("none",)


def _convert(value: Any, tp: Any, meta: dict, key: str, base: Any, ctx: tuple) -> Any:
    """Convert a plain (TOML-level) value for a field of type ``tp`` at dotted ``key``.

    ``base`` is the current value of the field (for partial updates of nested groups), or MISSING.
    """
    inner, optional = _unwrap_optional(tp)
    if optional:
        if value is None or (isinstance(value, str) and value.strip().lower() in _NONE_WORDS):
            return None
        tp = inner
    if _is_params(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table of {tp.__name__} keys, got {_show(value)}")
        if isinstance(base, tp):
            return _build(tp, value, key, base, ctx)
        return _build(tp, value, key, None, ctx)
    el = _tuple_inner(tp)
    if el is not None:
        if isinstance(value, dict) and value and all(isinstance(k, int) for k in value):
            # indexed partial update of a tuple (from "--set faults[1].t_s=2")
            cur = list(base) if isinstance(base, (tuple, list)) else []
            for i, v in sorted(value.items()):
                if not 0 <= i < len(cur):
                    raise ConfigError(f"{key}[{i}]: index out of range (the list has {len(cur)} entries)")
                cur[i] = _convert(v, el, meta, f"{key}[{i}]", cur[i], ctx)
            return tuple(cur)
        if not isinstance(value, (list, tuple)):
            what = "an array of tables" if _is_params(el) else "a list"
            raise ConfigError(f"{key}: expected {what}, got {_show(value)}")
        out = []
        for i, v in enumerate(value):
            ik = f"{key}[{i}]"
            if _is_params(el):
                out.append(_convert(v, el, meta, ik, dataclasses.MISSING, ctx))
            else:
                out.append(_convert_scalar(v, el, meta, ik))
        return tuple(out)
    return _convert_scalar(value, tp, meta, key)


def _convert_scalar(value: Any, tp: Any, meta: dict, key: str) -> Any:
    inner, optional = _unwrap_optional(tp)
    if optional:
        if value is None or (isinstance(value, str) and value.strip().lower() in _NONE_WORDS):
            return None
        tp = inner
    if _tuple_inner(tp) is not None:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {_show(value)}")
        el = _tuple_inner(tp)
        return tuple(_convert_scalar(v, el, meta, f"{key}[{i}]") for i, v in enumerate(value))
    if typing.get_origin(tp) is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{key}: {_show(value)} is not one of {', '.join(map(str, allowed))}")
        return value
    if tp in (float, int, bool, str):
        return _check_scalar(key, value, tp, meta)
    if isinstance(value, list):
        return _freeze(value)
    return value


def _freeze(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_freeze(x) for x in v)
    return v


def _show(v: Any) -> str:
    if isinstance(v, dict):
        return "a table"
    if isinstance(v, list):
        return "a list"
    return repr(v)


def _build(cls: type, data: dict, path: str, base: Any, ctx: tuple) -> Any:
    """Build (``base`` None) or update (``base`` an instance) a parameter dataclass from ``data``."""
    if not isinstance(data, dict):
        raise ConfigError(f"{path or cls.__name__}: expected a table, got {_show(data)}")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    root, root_path = ctx
    for k in data:
        if not isinstance(k, str) or k not in fields:
            raise _unknown_key(cls, path, str(k), root, root_path)
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = _join(path, name)
        if name in data:
            if base is not None:
                cur = getattr(base, name)
            else:
                cur = _field_default(f)
            kwargs[name] = _convert(data[name], hints[name], dict(f.metadata), key, cur, ctx)
        elif base is not None:
            kwargs[name] = getattr(base, name)
        elif _field_default(f) is dataclasses.MISSING:
            raise ConfigError(f"{key}: missing required key ({_type_name(hints[name])})")
    try:
        return cls(**kwargs)
    except ConfigError as e:
        raise _relocate(e, cls, path) from None
    except TypeError as e:  # e.g. a hand-written __init__ rejecting an argument
        raise ConfigError(f"{path or cls.__name__}: {e}") from None


def _relocate(e: ConfigError, cls: type, path: str) -> ConfigError:
    """Rewrite ``ClassName.field: ...`` (from Params validation) into ``dotted.path.field: ...``."""
    msg = str(e)
    head = cls.__name__ + "."
    if msg.startswith(head):
        return ConfigError(_join(path, msg[len(head):]))
    if path and not msg.startswith(path):
        return ConfigError(f"{path}: {msg}")
    return ConfigError(msg)


def from_dict(cls: type, data: dict, where: str = "") -> Any:
    """Build a (nested) parameter dataclass from a plain dict, e.g. one read by :func:`load_toml`.

    Keys absent from ``data`` keep their defaults (a nested group absent or partly given keeps the
    parent's default for that group).  ``where`` is the dotted prefix used in error messages.
    """
    if not _is_params(cls):
        raise TypeError(f"from_dict: {cls!r} is not a parameter dataclass")
    return _build(cls, data, where, None, (cls, where))


def merge(instance: Any, data: dict, where: str = "") -> Any:
    """Apply a partial nested dict over an existing instance and return the new (validated) instance.

    Nested tables update nested groups key by key; a list (array of tables) replaces a tuple field.
    """
    if not dataclasses.is_dataclass(instance) or isinstance(instance, type):
        raise TypeError(f"merge: {instance!r} is not a parameter dataclass instance")
    cls = type(instance)
    return _build(cls, data, where, instance, (cls, where))


# ----------------------------------------------------------------------------------------------------
# overrides


_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_\-]*)((?:\[\d+\])*)$")


def _parse_key(key: str, item: str) -> list[str | int]:
    parts: list[str | int] = []
    if not key:
        raise ConfigError(f"override {item!r}: empty key (expected KEY=VALUE, e.g. slave.plant.mass_kg=1.5)")
    for seg in key.split("."):
        m = _PART.match(seg.strip())
        if not m:
            raise ConfigError(f"override {item!r}: malformed key {key!r}")
        parts.append(m.group(1))
        parts.extend(int(i) for i in re.findall(r"\[(\d+)\]", m.group(2)))
    return parts


def _target_type(cls: type, parts: list[str | int], key: str, item: str) -> Any:
    """The declared type at a key path (raises an unknown-key error if it does not exist)."""
    tp: Any = cls
    path = ""
    for p in parts:
        tp, _ = _unwrap_optional(tp)
        if isinstance(p, int):
            el = _tuple_inner(tp)
            if el is None:
                raise ConfigError(f"override {item!r}: '{path}' is not a list, cannot index it")
            tp = el
            path = f"{path}[{p}]"
            continue
        if not _is_params(tp):
            raise ConfigError(f"override {item!r}: '{path}' is a value, not a table; it has no key '{p}'")
        names = {f.name for f in dataclasses.fields(tp)}
        if p not in names:
            raise ConfigError(f"override {item!r}: " + str(_unknown_key(tp, path, p, cls, "")))
        tp = _hints(tp)[p]
        path = _join(path, p)
    return tp


def _nest(parts: list[str | int], value: Any) -> Any:
    out: Any = value
    for p in reversed(parts):
        out = {p: out}
    return out


def _is_str_type(tp: Any) -> bool:
    inner, _ = _unwrap_optional(tp)
    return inner is str or typing.get_origin(inner) is typing.Literal


def apply_overrides(instance: Any, overrides: Iterable[str]) -> Any:
    """Apply ``KEY=VALUE`` overrides (dotted keys; ``name[i]`` indexes an array of tables).

    VALUE is parsed as a TOML value (``1.5``, ``true``, ``"text"``, ``[1, 2]``, ``{kind = "drop"}``).  For
    a string field an unparsable or non-string VALUE is taken literally (``mode=force``).
    """
    if isinstance(overrides, str):
        overrides = [overrides]
    cls = type(instance)
    for item in overrides:
        if not isinstance(item, str) or "=" not in item:
            raise ConfigError(f"override {item!r}: missing '=' (expected KEY=VALUE, e.g. slave.plant.mass_kg=1.5)")
        key, _, raw = item.partition("=")
        key, raw = key.strip(), raw.strip()
        parts = _parse_key(key, item)
        tp = _target_type(cls, parts, key, item)
        try:
            value = tomllib.loads("v = " + raw)["v"]
            parsed = True
        except tomllib.TOMLDecodeError:
            value, parsed = raw, False
        if not parsed and _unwrap_optional(tp)[1] and raw.lower() in _NONE_WORDS:
            value, parsed = None, True
        if value is None:
            pass
        elif _is_str_type(tp) and (not parsed or not isinstance(value, str)):
            value = raw
        elif not parsed:
            if raw == "":
                raise ConfigError(f"override {item!r}: empty value for key '{key}'")
            raise ConfigError(f"override {item!r}: cannot parse value {raw!r} for key '{key}' "
                              f"(expected {_type_name(tp)}; write strings in quotes)")
        # an indexed update is a dict with int keys, handled by _convert for tuple fields
        patch = _nest(parts, value)
        try:
            instance = _build(cls, patch, "", instance, (cls, ""))
        except ConfigError as e:
            raise ConfigError(f"override {item!r}: {e}") from None
    return instance


# ----------------------------------------------------------------------------------------------------
# dataclasses -> dict -> TOML


def _plain(v: Any) -> Any:
    """numpy scalars/arrays and tuples -> plain Python."""
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return to_dict(v)
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    tolist = getattr(v, "tolist", None)  # numpy arrays and scalars
    if callable(tolist) and not isinstance(v, (int, float)):
        return _plain(tolist())
    if isinstance(v, numbers.Integral):
        return int(v)
    if isinstance(v, numbers.Real):
        return float(v)
    return v


def to_dict(instance: Any) -> dict:
    """A parameter dataclass as a nested plain dict (tuples become lists, groups become dicts)."""
    if not dataclasses.is_dataclass(instance) or isinstance(instance, type):
        raise TypeError(f"to_dict: {instance!r} is not a parameter dataclass instance")
    return {f.name: _plain(getattr(instance, f.name)) for f in dataclasses.fields(instance)}


_BARE = re.compile(r"^[A-Za-z0-9_\-]+$")


def _key(k: Any) -> str:
    k = str(k)
    return k if _BARE.fullmatch(k) else _string(k)


def _string(s: str) -> str:
    out = ['"']
    for ch in s:
        o = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ch == "\r":
            out.append("\\r")
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04X}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _scalar_toml(v: Any, where: str) -> str:
    if v is None:
        return '"none"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, numbers.Integral):
        return str(int(v))
    if isinstance(v, numbers.Real):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return float.__repr__(f)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_scalar_toml(x, where) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_scalar_toml(x, where)}" for k, x in v.items()) + "}"
    pv = _plain(v)
    if pv is not v:
        return _scalar_toml(pv, where)
    raise TypeError(f"dump_toml: {where}: cannot write a value of type {type(v).__name__}")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, dict) for x in v)


def _write_table(lines: list[str], d: dict, path: list[str]) -> None:
    """Write the key/value lines of ``d`` (already under its header), then its sub-tables."""
    subs = []
    for k, v in d.items():
        if isinstance(v, dict) or _is_table_array(v):
            subs.append((k, v))
        else:
            lines.append(f"{_key(k)} = {_scalar_toml(v, '.'.join(path + [str(k)]))}")
    for k, v in subs:
        sub = path + [_key(k)]
        if isinstance(v, dict):
            lines.append("")
            lines.append("[" + ".".join(sub) + "]")
            _write_table(lines, v, sub)
        else:
            for el in v:
                lines.append("")
                lines.append("[[" + ".".join(sub) + "]]")
                _write_table(lines, el, sub)


def dump_toml(d: dict, header: str | None = None) -> str:
    """Write a nested dict as TOML: tables, arrays of tables, strings, numbers, bools, arrays.

    Floats are written with ``repr`` (exact round trip), ``None`` as the string ``"none"``.  ``header``
    (optional) is written first as ``#`` comment lines.
    """
    if not isinstance(d, dict):
        raise TypeError("dump_toml: expected a dict")
    lines: list[str] = []
    if header:
        lines.extend("# " + h if h else "#" for h in header.splitlines())
    _write_table(lines, d, [])
    while lines and lines[0] == "":
        lines.pop(0)
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------
# key reference


def _fmt_default(v: Any, limit: int = 28) -> str:
    if v is dataclasses.MISSING:
        return "(required)"
    if v is None:
        return "none"
    if isinstance(v, (tuple, list)) and v and all(dataclasses.is_dataclass(x) for x in v):
        return f"[{len(v)} {'entry' if len(v) == 1 else 'entries'}]"
    try:
        s = _scalar_toml(_plain(v), "")
    except TypeError:
        s = repr(v)
    return s if len(s) <= limit else s[: limit - 1] + "…"


def _rows(cls: type, prefix: str = "") -> list[dict]:
    """Rows from :func:`describe`, with readable types; arrays of tables are expanded as ``key[].sub``.

    Defaults are read from a default-constructed instance where possible, so that a group whose parent
    declares a customised default (``factory=lambda: Side(mass_kg=2.0)``) shows the value actually used.
    """
    try:
        inst: Any = cls()
    except Exception:  # required fields or a failing cross-check: fall back to describe()'s defaults
        inst = None
    rows = []
    for r in describe(cls, prefix):
        rel = r["key"][len(prefix):]
        tp = _resolve_dotted(cls, rel)
        r = dict(r)
        r["type"] = _type_name(tp)
        if inst is not None:
            v: Any = inst
            for p in rel.split("."):
                v = getattr(v, p)
            r["default"] = v
        rows.append(r)
        inner, _ = _unwrap_optional(tp)
        el = _tuple_inner(inner)
        if el is not None and _is_params(el):
            rows.extend(_rows(el, r["key"] + "[]."))
    return rows


def _resolve_dotted(cls: type, key: str) -> Any:
    tp: Any = cls
    for p in key.split("."):
        tp, _ = _unwrap_optional(tp)
        tp = _hints(tp)[p]
    return tp


def key_reference(cls: type, width: int | None = None) -> str:
    """Every scenario key as a block that fits ``width`` columns (default: the terminal's, at least 60)::

        KEY = DEFAULT  (type, unit, range)
            meaning

    (A table with one column per field was 423-602 columns wide.)"""
    import shutil
    import textwrap
    if width is None:
        width = shutil.get_terminal_size(fallback=(100, 24)).columns
    width = max(60, int(width))
    out = ["KEY = DEFAULT  (type, unit, range)", "    meaning", ""]
    for r in _rows(cls):
        head = f"{r['key']} = {_fmt_default(r['default'])}"
        about = "(" + ", ".join(x for x in (r["type"], r["unit"], r["range"]) if x) + ")"
        if len(head) + 2 + len(about) <= width:
            out.append(f"{head}  {about}")
        else:
            out.extend(textwrap.wrap(head, width, subsequent_indent="    ", break_on_hyphens=False) or [head])
            out.extend(textwrap.wrap(about, width, initial_indent="    ", subsequent_indent="    "))
        if r["help"]:
            out.extend(textwrap.wrap(r["help"], width, initial_indent="    ", subsequent_indent="    "))
    return "\n".join(out) + "\n"
