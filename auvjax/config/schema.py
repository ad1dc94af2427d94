"""The config schema: each section one frozen dataclass whose fields carry their default, doc and
check; merging, dotted overrides, renamed keys and TOML output.

A section is declared once, as a class::

    @schema.table("Time integration.")
    class Sim:
        dt: float = schema.number(0.01, "fixed step, s", schema.positive)
        ...

and registered under its name (:func:`register`). A field is made by one of :func:`flag`,
:func:`integer`, :func:`number`, :func:`text`, :func:`vector`, :func:`gain`, :func:`names`,
:func:`tables` (its kind) or :func:`sub` (a nested table, ``[tuning.minmax]``). Its checks are
callables ``check(value)`` that raise ``ValueError`` with a message; a table's ``check(self)``
method checks its fields together and raises ``ValueError("key: message")``. Parsing
(:func:`parse`) checks every value's kind, then the field checks, then the table checks, and every
error names the key's whole dotted path (``tuning.minmax.q: ...``). The defaults, ``auvjax config
show``, the docs' key table and validation all read the same fields (:func:`keys`), so a field
added to a class appears in all of them.

A value in a table is a plain Python value: numbers are ``float``, vectors and gains of six are
tuples (the tables are hashable where they hold no list of tables), names are tuples of strings.
Nothing here builds arrays, so ``--x64`` can still take effect after a config is read.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import textwrap
import tomllib
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, NamedTuple

from auvjax.kinematics import PITCH_LIMIT

#: Kinds of value a key can hold: "number" accepts ints and floats (stored as float), "vector" a
#: list of numbers, "gain" a number or 6 numbers, "names" names separated by spaces or commas (or
#: a list of strings), "tables" a list of tables.
KINDS = ("bool", "int", "number", "string", "vector", "gain", "names", "tables")

_DOC, _KIND, _CHECKS, _TABLE = "auvjax_doc", "auvjax_kind", "auvjax_checks", "auvjax_table"


class RenamedKey(UserWarning):
    """A config key written by an earlier version, read at its new place (the message names
    both)."""


class Rename(NamedTuple):
    """An earlier key of a table (``old``, relative to the table) and its place now (``new``,
    dotted, relative to the table); ``convert`` maps the old value to the new one (None: the
    same value); ``when``: only values it accepts are renamed (a key that is both a value and a
    table in different versions); ``also``: more keys the old value implies (a dict of dotted
    keys, merged under what the table sets itself). ``new = ""``: the key is gone, and ``note``
    says why."""

    old: str
    new: str
    convert: Callable[[Any], Any] | None = None
    when: Callable[[Any], bool] | None = None
    also: Callable[[Any], Mapping[str, Any]] | None = None
    note: str = ""


# ---- fields ------------------------------------------------------------------------------------


def _field(kind: str, default: Any, doc: str, checks: Sequence[Callable]) -> Any:
    meta = {_DOC: doc, _KIND: kind, _CHECKS: tuple(checks)}
    return dataclasses.field(default=default, metadata=meta)


def flag(default: bool, doc: str, *checks: Callable) -> Any:
    """A boolean key."""
    return _field("bool", default, doc, checks)


def integer(default: int, doc: str, *checks: Callable) -> Any:
    """An integer key."""
    return _field("int", default, doc, checks)


def number(default: float, doc: str, *checks: Callable) -> Any:
    """A number key (an int is taken as a float)."""
    return _field("number", float(default), doc, checks)


def text(default: str, doc: str, *checks: Callable) -> Any:
    """A string key."""
    return _field("string", default, doc, checks)


def vector(default: Sequence[float], doc: str, *checks: Callable) -> Any:
    """A list of numbers (a tuple of floats in the table)."""
    return _field("vector", tuple(float(v) for v in default), doc, checks)


def gain(default: float | Sequence[float], doc: str, *checks: Callable) -> Any:
    """A number or 6 numbers (a float or a tuple of 6 floats in the table)."""
    value = float(default) if _is_number(default) else tuple(float(v) for v in default)
    return _field("gain", value, doc, checks)


def names(default: str | Sequence[str], doc: str, *checks: Callable) -> Any:
    """Names separated by spaces or commas, or a list of strings (a tuple in the table)."""
    return _field("names", split_names(default), doc, checks)


def tables(doc: str, *checks: Callable) -> Any:
    """A list of tables (default empty; a tuple of dicts in the table)."""
    return _field("tables", (), doc, checks)


def sub(cls: type) -> Any:
    """A nested table of class ``cls`` (a :func:`table` class): ``[parent.name]`` in TOML."""
    return dataclasses.field(default_factory=cls, metadata={_TABLE: cls})


def table(doc: str, renamed: Sequence[Rename] = ()) -> Callable[[type], type]:
    """Class decorator: a frozen dataclass whose fields are made by the functions above; ``doc``
    is the table's line in ``config show`` and the docs; ``renamed`` its earlier keys."""

    def wrap(cls: type) -> type:
        cls = dataclasses.dataclass(frozen=True)(cls)
        cls.__config_doc__ = doc
        cls.__config_renamed__ = tuple(renamed)
        for f in dataclasses.fields(cls):
            if _TABLE not in f.metadata and _KIND not in f.metadata:
                raise TypeError(f"{cls.__name__}.{f.name}: not a config field")
        return cls

    return wrap


def derived(cls: type, doc: str, **new_defaults: Any) -> type:
    """A table class with the fields, docs and checks of ``cls`` and other defaults (the same
    keys in another place: ``[tuning.poses]`` is ``[poses]`` with the tuning's defaults)."""
    fields = []
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if _TABLE in meta:
            made = sub(meta[_TABLE])
        else:
            value = f.default
            if f.name in new_defaults:
                value = _of_kind(meta[_KIND], new_defaults.pop(f.name))
            made = _field(meta[_KIND], value, meta[_DOC], meta[_CHECKS])
        fields.append((f.name, Any, made))
    if new_defaults:
        raise TypeError(f"{cls.__name__}: no field {sorted(new_defaults)[0]!r}")
    made = dataclasses.make_dataclass(cls.__name__, fields, bases=(cls,), frozen=True)
    made.__config_doc__ = doc
    made.__config_renamed__ = cls.__config_renamed__
    made.__module__ = cls.__module__
    return made


def split_names(value: Any) -> tuple[str, ...]:
    """Names from a string separated by spaces and/or commas (or from a list of strings)."""
    if isinstance(value, str):
        return tuple(v for v in value.replace(",", " ").split() if v)
    return tuple(value)


class Key(NamedTuple):
    """One key of a table: its dotted path below the section, kind, default, doc and field."""

    path: str
    kind: str
    default: Any
    doc: str


def subtables(cls: type) -> dict[str, type]:
    """name -> class of the nested tables of ``cls``, in field order."""
    return {f.name: f.metadata[_TABLE] for f in dataclasses.fields(cls) if _TABLE in f.metadata}


def keys(cls: type, prefix: str = "") -> Iterator[Key]:
    """Every key of ``cls`` and of its nested tables (the table's own keys first), in order."""
    for f in dataclasses.fields(cls):
        if _KIND in f.metadata:
            yield Key(prefix + f.name, f.metadata[_KIND], f.default, f.metadata[_DOC])
    for name, sub_cls in subtables(cls).items():
        yield from keys(sub_cls, f"{prefix}{name}.")


def tables_of(cls: type, prefix: str = "") -> Iterator[tuple[str, type]]:
    """(dotted path, class) of ``cls`` and of every table nested in it, depth first."""
    yield prefix.rstrip("."), cls
    for name, sub_cls in subtables(cls).items():
        yield from tables_of(sub_cls, f"{prefix}{name}.")


# ---- checks ------------------------------------------------------------------------------------


def _values(value: Any) -> list:
    return list(value) if isinstance(value, (list, tuple)) else [value]


def finite(value: Any) -> None:
    """Every value finite."""
    if not all(math.isfinite(v) for v in _values(value)):
        raise ValueError(f"values must be finite, got {_shown(value)}")


def positive(value: Any) -> None:
    """Every value finite and > 0."""
    finite(value)
    if not all(v > 0 for v in _values(value)):
        raise ValueError(f"must be positive, got {_shown(value)}")


def nonneg(value: Any) -> None:
    """Every value finite and >= 0."""
    finite(value)
    if not all(v >= 0 for v in _values(value)):
        raise ValueError(f"must be non-negative, got {_shown(value)}")


def at_least(lo: float) -> Callable[[Any], None]:
    """A check: every value >= ``lo``."""

    def check(value: Any) -> None:
        if not all(v >= lo for v in _values(value)):
            raise ValueError(f"must be >= {lo}, got {_shown(value)}")

    return check


def below(hi: float, why: str = "") -> Callable[[Any], None]:
    """A check: every value < ``hi`` (``why`` says what the limit is)."""

    def check(value: Any) -> None:
        if not all(v < hi for v in _values(value)):
            raise ValueError(f"must be below {hi:g}{why}, got {_shown(value)}")

    return check


def one_of(choices: Sequence[str]) -> Callable[[Any], None]:
    """A check: the value (or each name) is one of ``choices``."""

    def check(value: Any) -> None:
        for v in _values(value):
            if v not in choices:
                raise ValueError(f"unknown value {v!r} (expected one of {', '.join(choices)})")

    return check


def length(n: int) -> Callable[[Any], None]:
    """A check: a list of ``n`` values."""

    def check(value: Any) -> None:
        if len(value) != n:
            raise ValueError(f"expected {n} values, got {len(value)}")

    return check


def interval(value: Any) -> None:
    """Two finite values [lo, hi] with lo <= hi."""
    length(2)(value)
    finite(value)
    if value[1] < value[0]:
        raise ValueError(f"hi must be >= lo, got {_shown(value)}")


def distinct(value: Any) -> None:
    """No name repeated."""
    if len(set(value)) != len(value):
        raise ValueError(f"repeated name in {_shown(value)}")


def pose(value: Any) -> None:
    """Six finite values with the pitch away from the Euler singularity."""
    length(6)(value)
    finite(value)
    if abs(value[4]) >= PITCH_LIMIT:
        raise ValueError(
            f"|theta| must be below pi/2 (Euler singularity; limit {PITCH_LIMIT:.4f} rad), "
            f"got {value[4]!r}"
        )


def whole_steps(t_final: float, dt: float, t_name: str, dt_name: str) -> int:
    """``t_final / dt`` as a whole number of steps that fits an int32; :class:`Invalid` naming
    the key ``t_name`` (or ``dt_name`` when there are too many steps) of the table."""
    if not t_final / dt <= MAX_STEPS:  # also inf: the scan's step count must fit an int32
        raise Invalid(dt_name, f"{dt} gives more than {MAX_STEPS} steps up to {{table}}.{t_name}")
    n = round(t_final / dt)
    if n < 1 or abs(n * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise Invalid(t_name, f"must be a whole number of steps {dt_name} ({dt}), got {t_final}")
    return n


#: Most integration steps of one run.
MAX_STEPS = 2**31 - 1


def _shown(value: Any) -> str:
    return repr(list(value) if isinstance(value, tuple) else value)


# ---- parsing -----------------------------------------------------------------------------------


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _of_kind(kind: str, value: Any) -> Any:
    """``value`` as the table keeps a value of ``kind``; ValueError (without the key) if it is
    not of that kind."""
    if kind == "bool" and isinstance(value, bool):
        return value
    if kind == "int" and isinstance(value, int) and not isinstance(value, bool):
        return value
    if kind == "number" and _is_number(value):
        return float(value)
    if kind == "string" and isinstance(value, str):
        return value
    if kind == "vector" and isinstance(value, (list, tuple)) and all(map(_is_number, value)):
        return tuple(float(v) for v in value)
    if kind == "gain":
        if _is_number(value):
            return float(value)
        if isinstance(value, (list, tuple)) and len(value) == 6 and all(map(_is_number, value)):
            return tuple(float(v) for v in value)
    if kind == "names":
        ok = isinstance(value, str) or (
            isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)
        )
        if ok:
            return split_names(value)
    if kind == "tables" and isinstance(value, (list, tuple)):
        if all(isinstance(v, Mapping) for v in value):
            return tuple(copy.deepcopy(dict(v)) for v in value)
    raise ValueError(f"expected {_EXPECTED[kind]}, got {value!r}")


_EXPECTED = {
    "bool": "true or false",
    "int": "an integer",
    "number": "a number",
    "string": "a string",
    "vector": "a list of numbers",
    "gain": "a number or a list of 6 numbers",
    "names": "names separated by spaces",
    "tables": "a list of tables",
}


class Invalid(ValueError):
    """A table's check failing on its key ``key`` (a field name, or a dotted path below the
    table): :func:`parse` reports it as ``table.key: message``, with ``{table}`` in the message
    replaced by the table's path (to name a sibling key)."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key, self.message = key, message


def checked(key: str, check: Callable[[Any], None], value: Any) -> None:
    """``check(value)``, its ValueError as an :class:`Invalid` of ``key`` (in a table's
    ``check``)."""
    try:
        check(value)
    except ValueError as e:
        raise Invalid(key, str(e)) from None


def _prefixed(where: str, fn: Callable[[], Any]) -> Any:
    """``fn()``; a ValueError's message gets the key's path ``where`` in front (an
    :class:`Invalid` of a key of the table: ``where.key``), unless it names it already."""
    try:
        return fn()
    except Invalid as e:
        raise ValueError(f"{where}.{e.key}: {e.message.replace('{table}', where)}") from None
    except ValueError as e:
        msg = str(e)
        raise ValueError(msg if msg.startswith(where) else f"{where}: {msg}") from None


def _renamed(cls: type, data: dict, where: str, source: str) -> dict:
    """``data`` with every earlier key of ``cls`` moved to its new place (a
    :class:`RenamedKey` warning for each, naming both)."""
    out = dict(data)
    for r in cls.__config_renamed__:
        if r.old not in out or (r.when is not None and not r.when(out[r.old])):
            continue
        old = out.pop(r.old)
        if not r.new:
            warnings.warn(RenamedKey(f"{where}.{r.old} ({source}) is gone: {r.note}"), stacklevel=2)
            continue
        value = old if r.convert is None else r.convert(old)
        _set_path(out, r.new, value)
        said = [f"{where}.{r.new}" + ("" if r.convert is None else f" = {_toml_value(value)}")]
        for key, implied in (r.also(old) if r.also is not None else {}).items():
            if key not in out:
                _set_path(out, key, implied)
                said.append(f"{where}.{key} = {_toml_value(implied)}")
        warnings.warn(
            RenamedKey(f"{where}.{r.old} ({source}) is now {' and '.join(said)}"), stacklevel=2
        )
    return out


def _set_path(data: dict, path: str, value: Any) -> None:
    *parents, last = path.split(".")
    node = data
    for p in parents:
        child = node.get(p)
        node[p] = dict(child) if isinstance(child, Mapping) else {}
        node = node[p]
    node[last] = value


def parse(cls: type, data: Mapping[str, Any], where: str, source: str = "config") -> Any:
    """An instance of ``cls`` from ``data`` (a table; missing keys take their defaults), every
    value checked; ValueError naming ``where.key`` (``source`` is where the data came from)."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{where}: expected a table [{where}] in {source}")
    data = _renamed(cls, dict(data), where, source)
    known = [f.name for f in dataclasses.fields(cls)]
    for key in data:
        if key not in known:
            raise ValueError(f"{where}.{key}: unknown key in {source} (known: {', '.join(known)})")
    values = {}
    for f in dataclasses.fields(cls):
        path = f"{where}.{f.name}"
        if _TABLE in f.metadata:
            values[f.name] = parse(f.metadata[_TABLE], data.get(f.name, {}), path, source)
            continue
        value = data.get(f.name, f.default)
        value = _prefixed(path, lambda value=value, f=f: _of_kind(f.metadata[_KIND], value))
        for check in f.metadata[_CHECKS]:
            _prefixed(path, lambda check=check, value=value: check(value))
        values[f.name] = value
    obj = cls(**values)
    if hasattr(obj, "check"):
        _prefixed(where, obj.check)
    return obj


def to_table(obj: Any) -> dict[str, Any]:
    """The table of an instance as plain TOML values (lists, nested dicts); names as one
    string, as earlier versions wrote them."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if _TABLE in f.metadata:
            out[f.name] = to_table(v)
        elif f.metadata[_KIND] == "names":
            out[f.name] = " ".join(v)
        elif f.metadata[_KIND] == "tables":
            out[f.name] = [copy.deepcopy(dict(t)) for t in v]
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def deep_merge(base: Mapping[str, Any], data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` over ``base``: nested tables merged key by key, anything else replaced; a dotted
    key (``"minmax.every"``) is the path of a nested key."""
    out = copy.deepcopy(dict(base))
    for key, value in data.items():
        head, _, rest = key.partition(".")
        if rest:
            value, key = {rest: value}, head
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def replace(obj: Any, data: Mapping[str, Any] | None = None, where: str = "", **kw: Any) -> Any:
    """``obj`` with the keys of ``data`` and ``kw`` (nested tables or dotted keys) replaced, all
    checked again (``where``: the table's path in errors)."""
    merged = deep_merge(to_table(obj), {**(data or {}), **kw})
    return parse(type(obj), merged, where or _section_name(type(obj)), "arguments")


def _section_name(cls: type) -> str:
    return next((n for n, s in _SECTIONS.items() if s.cls is cls), cls.__name__.lower())


# ---- the registry of sections ------------------------------------------------------------------


class Section(NamedTuple):
    """A registered section: its name, class and optional ``apply(section, system) -> system``
    hook of :func:`~auvjax.config.build_system`."""

    name: str
    cls: type
    apply: Callable[[Any, Any], Any] | None = None

    @property
    def doc(self) -> str:
        """The section's one line of documentation."""
        return self.cls.__config_doc__


_SECTIONS: dict[str, Section] = {}


def register(name: str, cls: type, apply: Callable[[Any, Any], Any] | None = None) -> None:
    """Add (or replace) the section ``name`` of class ``cls`` (a :func:`table` class); ``apply``
    runs in :func:`~auvjax.config.build_system`, in registration order, after the core system
    is built. Its defaults are checked here."""
    parse(cls, {}, name, "its defaults")
    _SECTIONS[name] = Section(name, cls, apply)


def sections() -> dict[str, Section]:
    """The registered sections, in registration order."""
    return dict(_SECTIONS)


class Config(Mapping):
    """A scenario config: one validated table per registered section, in registration order.

    ``cfg.sim`` and ``cfg["sim"]`` are the ``[sim]`` table (an instance of its class); build one
    with :func:`~auvjax.config.load_config`, change it with :func:`merge`."""

    __slots__ = ("_tables",)

    def __init__(self, tables: Mapping[str, Any]):
        object.__setattr__(self, "_tables", dict(tables))

    def __getitem__(self, name: str) -> Any:
        return self._tables[name]

    def __getattr__(self, name: str) -> Any:
        try:
            return self._tables[name]
        except KeyError:
            raise AttributeError(f"config has no section {name!r}") from None

    def __setattr__(self, name, value):
        raise AttributeError("a Config is immutable: use auvjax.config.merge")

    def __iter__(self):
        return iter(self._tables)

    def __len__(self) -> int:
        return len(self._tables)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Config) and self._tables == other._tables

    def __hash__(self):
        return hash(tuple(self._tables.items()))

    def __repr__(self) -> str:
        return f"Config({', '.join(self._tables)})"

    def replace(self, **tables: Any) -> Config:
        """The config with the given sections replaced by these tables (instances of their
        classes, already checked)."""
        for name, t in tables.items():
            if name not in self._tables or not isinstance(t, type(self._tables[name])):
                raise ValueError(f"{name}: expected a [{name}] table")
        return Config({**self._tables, **tables})

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Every section as plain TOML values (what ``config show`` writes)."""
        return {name: to_table(t) for name, t in self._tables.items()}


def defaults() -> Config:
    """The defaults of every registered section (the built-in paper scenario)."""
    return Config({name: s.cls() for name, s in _SECTIONS.items()})


def merge(base: Mapping[str, Any], data: Mapping[str, Any], source: str = "config") -> Config:
    """``data`` (section -> table: a dict, nested tables and dotted keys allowed, or a section's
    instance) over ``base`` (a Config, or plain tables), every section checked again; sections
    ``base`` lacks start from their defaults."""
    tables = {n: (s.cls() if n not in base else base[n]) for n, s in _SECTIONS.items()}
    for name, table in data.items():
        head, _, rest = name.partition(".")
        if rest:
            name, table = head, {rest: table}
        if name not in _SECTIONS:
            raise ValueError(f"{name}: unknown section in {source} (known: {', '.join(_SECTIONS)})")
        if dataclasses.is_dataclass(table) and not isinstance(table, type):
            table = to_table(table)
        if not isinstance(table, Mapping):
            raise ValueError(f"{name}: expected a table [{name}] in {source}")
        cls = _SECTIONS[name].cls
        old = tables[name]
        old = to_table(old) if dataclasses.is_dataclass(old) else old
        tables[name] = parse(
            cls, deep_merge(old, _renamed(cls, dict(table), name, source)), name, source
        )
    for name, value in tables.items():
        if not dataclasses.is_dataclass(value):
            tables[name] = parse(_SECTIONS[name].cls, value, name, source)
    return Config(tables)


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``section.key=value`` or ``section.table.key=value`` (value in TOML syntax; a bare
    word is taken as a string). Returns ``(dotted path, value)``; ValueError for a malformed
    override."""
    if "=" not in text:
        raise ValueError(f"--set {text!r}: expected section.key=value")
    lhs, rhs = (s.strip() for s in text.split("=", 1))
    parts = lhs.split(".")
    if len(parts) < 2 or not all(parts):
        raise ValueError(f"--set {text!r}: expected section.key=value, got key {lhs!r}")
    try:
        value = tomllib.loads(f"v = {rhs}")["v"]
    except tomllib.TOMLDecodeError:
        if not rhs or any(c in rhs for c in "[]{}\"'=,"):
            raise ValueError(f"{lhs}: cannot parse value {rhs!r} as TOML") from None
        value = rhs
    return lhs, value


def nested(path: str, value: Any) -> dict[str, Any]:
    """``{"a": {"b": value}}`` of the dotted path ``"a.b"``."""
    head, _, rest = path.partition(".")
    return {head: nested(rest, value) if rest else value}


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


def _table_lines(path: str, cls: type | None, table: Mapping, comments: bool) -> list[str]:
    subs = subtables(cls) if cls is not None else {}
    docs = {k.path: k.doc for k in keys(cls)} if cls is not None else {}
    lines = []
    if comments and cls is not None:
        lines.extend(f"# {line}" for line in textwrap.wrap(cls.__config_doc__, 96))
    lines.append(f"[{'.'.join(_toml_key(p) for p in path.split('.'))}]")
    for key, value in table.items():
        if key in subs or (cls is None and isinstance(value, Mapping)):
            continue
        if comments and docs.get(key):
            lines.extend(f"# {line}" for line in textwrap.wrap(docs[key], 96))
        lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    for key, value in table.items():
        if key in subs or (cls is None and isinstance(value, Mapping)):
            lines.append("")
            lines.extend(_table_lines(f"{path}.{key}", subs.get(key), value, comments))
    return lines


def config_to_toml(cfg: Mapping[str, Any], comments: bool = True) -> str:
    """The config (a :class:`Config`, or section -> plain table) as TOML text that
    :func:`~auvjax.config.load_config` reads back to the same config."""
    lines: list[str] = []
    for name, table in cfg.items():
        sec = _SECTIONS.get(name)
        if dataclasses.is_dataclass(table):
            table = to_table(table)
        if lines:
            lines.append("")
        lines.extend(_table_lines(name, sec.cls if sec else None, table, comments))
    return "\n".join(lines) + "\n"
