"""The config schema: sections of typed keys, merging and TOML output.

A config is a nested ``dict`` of sections (``[vehicle]``, ``[controller]``, ...). Each section is
registered once with its defaults, the kind of each key, a line of documentation per key and an
optional ``apply(section, system) -> system`` hook used by ``build_system``. Every value is
type-checked against its kind; unknown sections and keys are rejected; every error is a
``ValueError`` that names ``section.key``. Nothing here builds arrays, so ``--x64`` can still take
effect after a config is read.
"""

from __future__ import annotations

import copy
import math
import textwrap
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from auvjax.kinematics import PITCH_LIMIT

#: Kinds of value a config key can hold. "number" accepts ints and floats (stored as float),
#: "vector" a list of numbers, "gain" a number or a list of 6 numbers, "tables" a list of tables.
KINDS = ("bool", "int", "number", "string", "vector", "gain", "tables")


@dataclass(frozen=True)
class Section:
    """A registered config section: defaults, kinds, documentation and optional apply hook."""

    name: str
    defaults: dict[str, Any]
    doc: str
    kinds: dict[str, str]
    key_docs: dict[str, str]
    apply: Callable[[dict[str, Any], Any], Any] | None


_SECTIONS: dict[str, Section] = {}


def _infer_kind(key: str, value: Any) -> str:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        if value and all(isinstance(v, dict) for v in value):
            return "tables"
        return "vector"
    raise ValueError(f"{key}: cannot infer the kind of default {value!r}")


def register_section(
    name: str,
    defaults: dict[str, Any],
    doc: str,
    apply: Callable[[dict[str, Any], Any], Any] | None = None,
    *,
    kinds: Mapping[str, str] | None = None,
    key_docs: Mapping[str, str] | None = None,
) -> None:
    """Add (or replace) a config section.

    defaults: key -> default value (TOML types); each key's kind is inferred from its default
    unless given in ``kinds`` (one of :data:`KINDS`; e.g. "gain" for a scalar-or-6-list, "tables"
    for a list of tables whose default is empty).  doc: one line shown by ``config show``.
    apply: optional ``apply(section_dict, system) -> system`` used by :func:`build_system`, in
    registration order, after the core system is built.  key_docs: key -> one-line comment.
    """
    kinds = dict(kinds or {})
    for key, value in defaults.items():
        kinds.setdefault(key, _infer_kind(f"{name}.{key}", value))
        if kinds[key] not in KINDS:
            raise ValueError(f"{name}.{key}: unknown kind {kinds[key]!r} (expected {KINDS})")
        _check_value(f"{name}.{key}", kinds[key], value)
    unknown = set(kinds) - set(defaults)
    if unknown:
        raise ValueError(f"{name}.{sorted(unknown)[0]}: kind given for a key without a default")
    _SECTIONS[name] = Section(
        name, copy.deepcopy(dict(defaults)), doc, kinds, dict(key_docs or {}), apply
    )


def sections() -> dict[str, Section]:
    """The registered sections, in registration order."""
    return dict(_SECTIONS)


def defaults() -> dict[str, dict[str, Any]]:
    """A fresh copy of every section's defaults (the built-in paper scenario)."""
    return {name: copy.deepcopy(s.defaults) for name, s in _SECTIONS.items()}


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_value(where: str, kind: str, value: Any) -> Any:
    """Validate one value of ``kind``; returns it normalised (ints to float for numbers)."""
    if kind == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if kind == "number":
        if not _is_number(value):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if kind == "string":
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    if kind == "vector":
        if not isinstance(value, list) or not all(_is_number(v) for v in value):
            raise ValueError(f"{where}: expected a list of numbers, got {value!r}")
        return [float(v) for v in value]
    if kind == "gain":
        if _is_number(value):
            return float(value)
        if isinstance(value, list) and len(value) == 6 and all(_is_number(v) for v in value):
            return [float(v) for v in value]
        raise ValueError(f"{where}: expected a number or a list of 6 numbers, got {value!r}")
    if kind == "tables":
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise ValueError(f"{where}: expected a list of tables, got {value!r}")
        return copy.deepcopy(value)
    raise ValueError(f"{where}: unknown kind {kind!r}")


def _merge_section(cfg: dict, name: str, table: Any, source: str) -> None:
    if name not in _SECTIONS:
        known = ", ".join(_SECTIONS)
        raise ValueError(f"{name}: unknown section in {source} (known: {known})")
    if not isinstance(table, dict):
        raise ValueError(f"{name}: expected a table [{name}] in {source}")
    sec = _SECTIONS[name]
    for key, value in table.items():
        if key not in sec.defaults:
            known = ", ".join(sec.defaults)
            raise ValueError(f"{name}.{key}: unknown key in {source} (known: {known})")
        cfg[name][key] = _check_value(f"{name}.{key}", sec.kinds[key], value)


def parse_override(text: str) -> tuple[str, str, Any]:
    """Parse ``section.key=value`` (value in TOML syntax; a bare word is taken as a string).

    Returns ``(section, key, value)``; ValueError for a malformed override.
    """
    if "=" not in text:
        raise ValueError(f"--set {text!r}: expected section.key=value")
    lhs, rhs = text.split("=", 1)
    lhs, rhs = lhs.strip(), rhs.strip()
    parts = lhs.split(".")
    if len(parts) != 2 or not all(parts):
        raise ValueError(f"--set {text!r}: expected section.key=value, got key {lhs!r}")
    try:
        value = tomllib.loads(f"v = {rhs}")["v"]
    except tomllib.TOMLDecodeError:
        if not rhs or any(c in rhs for c in "[]{}\"'=,"):
            raise ValueError(f"{lhs}: cannot parse value {rhs!r} as TOML") from None
        value = rhs
    return parts[0], parts[1], value


def merge(base: Mapping[str, Any], data: Mapping[str, Any], source: str = "config") -> dict:
    """``data`` (section -> table) merged over ``base``, validated key by key."""
    cfg = copy.deepcopy(dict(base))
    for name in _SECTIONS:
        cfg.setdefault(name, copy.deepcopy(_SECTIONS[name].defaults))
    for name, table in data.items():
        _merge_section(cfg, name, table, source)
    return cfg


# ---- TOML output -------------------------------------------------------------------------------


def _toml_key(key: str) -> str:
    if key and all(c.isalnum() or c in "_-" for c in key):
        return key
    return _toml_string(key)


def _toml_string(s: str) -> str:
    out = s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
    return f'"{out}"'


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise ValueError(f"cannot write {v!r} as TOML")


def config_to_toml(cfg: Mapping[str, Mapping[str, Any]], comments: bool = True) -> str:
    """The config as TOML text that :func:`load_config` reads back to the same dict."""
    lines: list[str] = []
    for name, table in cfg.items():
        sec = _SECTIONS.get(name)
        if lines:
            lines.append("")
        if comments and sec is not None and sec.doc:
            lines.extend(f"# {line}" for line in textwrap.wrap(sec.doc, 96))
        lines.append(f"[{_toml_key(name)}]")
        for key, value in table.items():
            if comments and sec is not None and key in sec.key_docs:
                lines.extend(f"# {line}" for line in textwrap.wrap(sec.key_docs[key], 96))
            lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _check_choice(where: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{where}: unknown value {value!r} (expected one of {', '.join(choices)})")


def _check_len(where: str, value: list, n: int) -> None:
    if len(value) != n:
        raise ValueError(f"{where}: expected {n} values, got {len(value)}")


def _check_finite(where: str, value: Any) -> None:
    vals = value if isinstance(value, list) else [value]
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{where}: values must be finite, got {value!r}")


def _check_positive(where: str, value: Any, strict: bool = True) -> None:
    vals = value if isinstance(value, list) else [value]
    _check_finite(where, value)
    if not all((v > 0) if strict else (v >= 0) for v in vals):
        word = "positive" if strict else "non-negative"
        raise ValueError(f"{where}: must be {word}, got {value!r}")


def _check_pose(where: str, value: list) -> None:
    _check_len(where, value, 6)
    _check_finite(where, value)
    if abs(value[4]) >= PITCH_LIMIT:
        raise ValueError(
            f"{where}: |theta| must be below pi/2 (Euler singularity; limit {PITCH_LIMIT:.4f} "
            f"rad), got {value[4]!r}"
        )
