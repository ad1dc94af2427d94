"""Vehicle presets as text: each preset as TOML, and a one-line description (``auvjax vehicles``).

A preset shipped as a file is printed verbatim (with its ``[source]`` table and citations); the
ODIN-derived preset, which is computed from the formulas of docs/model.md, is printed as the TOML
``[vehicle]`` table those formulas give. Either output can be saved and loaded back with
``[vehicle] file = "..."`` or :func:`auvjax.vehicle.load_vehicle_toml`.
"""

from __future__ import annotations

import math
import tomllib
from typing import Any

from auvjax import vehicle

ODIN_HEADER = """\
# ODIN-derived preset (the vehicle of "Region Reaching Controller for Autonomous Underwater
# Vehicle without Velocity Measurement"), modelled as the sphere its numbers imply (docs/model.md).
# Stated in the paper: m = 125 kg, r_G = [0, 0, 0.05] m, rho = 1000 kg/m^3, vehicle density
# 965 kg/m^3, g = 9.81 m/s^2. Derived: V = m / rho_v, a = (3 V / (4 pi))^(1/3),
# I_g = (2/5) m a^2 I3, M_A = rho V / 2 on the translational axes (potential flow around a
# sphere), d_quad = rho Cd pi a^2 / 2 with Cd = 0.5 (translation).
# ASSUMED (no published table): d_quad = 4 on the rotational axes, d_lin = [5, 5, 5, 1, 1, 1].
"""


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    x = float(v)
    if not math.isfinite(x):
        raise ValueError(f"vehicle: cannot write the non-finite value {v!r} as TOML")
    return repr(x)


def odin_toml() -> str:
    """The ODIN-derived preset as TOML text (a ``[vehicle]`` table)."""
    spec = vehicle.odin_spec()
    lines = [ODIN_HEADER, "[vehicle]"]
    lines += [f"{k} = {_value(v)}" for k, v in spec.items()]
    return "\n".join(lines) + "\n"


def preset_toml(name: str) -> str:
    """TOML text of a preset (ValueError listing the known names)."""
    if name == "odin":
        return odin_toml()
    path = vehicle.PRESET_DIR / f"{name}.toml"
    if not path.is_file():
        known = ", ".join(vehicle.preset_names())
        raise ValueError(f"vehicles: unknown preset {name!r} (known: {known})")
    return path.read_text()


def describe(name: str) -> str:
    """One line about a preset: its mass, weight and buoyancy, and its description."""
    v = vehicle.preset(name)
    if name == "odin":
        desc = "the paper's vehicle as a sphere (docs/model.md; drag partly assumed)"
    else:
        table = tomllib.loads(preset_toml(name)).get("vehicle", {})
        desc = table.get("description", "").split(". ")[0]
    return (
        f"{name:14s} m = {float(v.mass):7.2f} kg, W = {float(v.weight):8.2f} N, "
        f"B = {float(v.buoyancy):8.2f} N  {desc}"
    )


def vehicle_spec(v: vehicle.Vehicle) -> dict[str, Any]:
    """The ``[vehicle]`` table of ``v`` as plain numbers (what :func:`vehicle.make_vehicle`
    takes): every key of the vehicle-file format, matrices as lists of rows."""

    def plain(a):
        return [float(x) for x in a] if a.ndim == 1 else [[float(x) for x in r] for r in a]

    return dict(
        name=v.name,
        mass=float(v.mass),
        r_g=plain(v.r_g),
        r_b=plain(v.r_b),
        inertia=plain(v.i_g),
        added_mass=plain(v.m_a),
        d_lin=plain(v.d_lin),
        d_quad=plain(v.d_quad),
        volume=float(v.volume),
        rho=float(v.rho),
        gravity=float(v.gravity),
    )


def vehicle_toml(
    v: vehicle.Vehicle, header: str = "", description: str = "", source: dict | None = None
) -> str:
    """A vehicle file (docs/vehicles.md) for ``v``: ``header`` as comment lines, the
    ``[vehicle]`` table, and ``source`` as the ``[source]`` table (plain values, and dicts as
    its sub-tables ``[source.NAME]``), which loading ignores."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    spec = vehicle_spec(v)
    if description:
        spec["description"] = description
    lines += ["", "[vehicle]"] + [f"{k} = {_value(x)}" for k, x in spec.items()]
    source = dict(source or {})
    tables = {k: x for k, x in source.items() if isinstance(x, dict)}
    lines += ["", "[source]"]
    lines += [f"{_key(k)} = {_value(x)}" for k, x in source.items() if k not in tables]
    for name, table in tables.items():
        lines += ["", f"[source.{_key(name)}]"]
        lines += [f"{_key(k)} = {_value(x)}" for k, x in table.items()]
    return "\n".join(lines) + "\n"


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _value(k)
