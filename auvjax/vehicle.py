"""Vehicle parameters: one validated constructor for every vehicle (presets and user files).

A vehicle is data, never a class of its own. :func:`make_vehicle` takes plain numbers (from Python,
NumPy or a TOML file), validates them and returns a :class:`Vehicle` pytree of JAX arrays that can
be ``vmap``-ped over (robust studies) and differentiated through.

Frames and units follow SNAME/Fossen: body frame with origin CO, SI units throughout.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from auvjax._toml import read_toml

PRESET_DIR = Path(__file__).parent / "presets"

#: Components of the pose eta (and of every pose error), in order: NED position, ZYX Euler angles.
AXES = ("x", "y", "z", "phi", "theta", "psi")
#: Components of the generalised force tau, in order: body-frame forces, then moments.
FORCE_AXES = ("surge", "sway", "heave", "roll", "pitch", "yaw")

#: Seed paper, Section V: the ODIN numbers the paper states.
ODIN_MASS = 125.0  # kg
ODIN_R_G = (0.0, 0.0, 0.05)  # m
ODIN_RHO_WATER = 1000.0  # kg/m^3
ODIN_RHO_VEHICLE = 965.0  # kg/m^3
GRAVITY = 9.81  # m/s^2

#: docs/model.md modelling assumptions for ODIN (no public coefficient table exists).
ODIN_DRAG_COEFFICIENT = 0.5  # sphere drag coefficient Cd, translational quadratic drag
ODIN_ROTATIONAL_QUAD_DRAG = 4.0  # N m s^2/rad^2, assumed (appendages, thrusters)
ODIN_LINEAR_DRAG = (5.0, 5.0, 5.0, 1.0, 1.0, 1.0)  # N s/m, N m s/rad, assumed

#: Relative tolerance used when checking that inertia matrices are symmetric.
SYMMETRY_RTOL = 1e-9


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Vehicle:
    """Rigid-body and hydrodynamic parameters of one vehicle (Fossen's 6-DOF model).

    Fields (all JAX arrays, float):
      mass: () kg.  r_g, r_b: (3,) centres of gravity and buoyancy in the body frame, m.
      i_g: (3, 3) inertia about the CG, kg m^2.  m_a: (6, 6) added mass, symmetric (kg, kg m,
      kg m^2 blocks).  d_lin: (6,) linear drag, N s/m and N m s/rad.  d_quad: (6,) quadratic
      drag, N s^2/m^2 and N m s^2/rad^2 (D(nu) = diag(d_lin) + diag(d_quad |nu|)).
      volume: () displaced volume, m^3.  rho: () water density, kg/m^3.  gravity: () m/s^2.
      name: static label (not an array).
    """

    mass: jax.Array
    r_g: jax.Array
    r_b: jax.Array
    i_g: jax.Array
    m_a: jax.Array
    d_lin: jax.Array
    d_quad: jax.Array
    volume: jax.Array
    rho: jax.Array
    gravity: jax.Array
    name: str = dataclasses.field(default="vehicle", metadata=dict(static=True))

    @property
    def weight(self) -> jax.Array:
        """W = m g, N."""
        return self.mass * self.gravity

    @property
    def buoyancy(self) -> jax.Array:
        """B = rho g V, N."""
        return self.rho * self.gravity * self.volume


VEHICLE_KEYS = (
    "mass",
    "r_g",
    "r_b",
    "inertia",
    "added_mass",
    "d_lin",
    "d_quad",
    "volume",
    "rho",
    "gravity",
)
OPTIONAL_VEHICLE_KEYS = ("name", "description")


def _vector(field: str, value: Any, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{field}: expected {n} values, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{field}: values must be finite, got {arr.tolist()}")
    return arr


def _positive(field: str, value: Any) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{field}: expected a number, got {value!r}") from None
    if not math.isfinite(x) or x <= 0.0:
        raise ValueError(f"{field}: must be positive and finite, got {value!r}")
    return x


def _symmetric(field: str, value: Any, n: int, definite: bool) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape == (n,):
        arr = np.diag(arr)
    if arr.shape != (n, n):
        raise ValueError(
            f"{field}: expected a {n}x{n} matrix or {n} diagonal values, got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{field}: values must be finite")
    scale = max(float(np.max(np.abs(arr))), 1.0)
    if np.max(np.abs(arr - arr.T)) > SYMMETRY_RTOL * scale:
        raise ValueError(f"{field}: matrix must be symmetric")
    arr = 0.5 * (arr + arr.T)
    eig = np.linalg.eigvalsh(arr)
    if definite and eig.min() <= 0.0:
        raise ValueError(
            f"{field}: matrix must be positive definite (smallest eigenvalue {eig.min():g})"
        )
    if not definite and eig.min() < -SYMMETRY_RTOL * scale:
        raise ValueError(
            f"{field}: matrix must be positive semi-definite (smallest eigenvalue {eig.min():g})"
        )
    return arr


def make_vehicle(
    *,
    mass: float,
    r_g: Any,
    r_b: Any,
    inertia: Any,
    added_mass: Any,
    d_lin: Any,
    d_quad: Any,
    volume: float,
    rho: float,
    gravity: float = GRAVITY,
    name: str = "vehicle",
    dtype: Any = None,
) -> Vehicle:
    """Validate plain numbers and build a :class:`Vehicle`.

    inertia: (3, 3) or (3,) diagonal, kg m^2 about the CG.  added_mass: (6, 6) or (6,) diagonal.
    d_lin, d_quad: (6,) or scalar, >= 0, with d_lin > 0 so that D(nu) is positive definite
    (seed Property 3).  Raises ValueError naming the offending field.
    """
    mass_ = _positive("mass", mass)
    vol = _positive("volume", volume)
    rho_ = _positive("rho", rho)
    grav = _positive("gravity", gravity)
    rg = _vector("r_g", r_g, 3)
    rb = _vector("r_b", r_b, 3)
    ig = _symmetric("inertia", inertia, 3, definite=True)
    ma = _symmetric("added_mass", added_mass, 6, definite=False)
    dl = _vector("d_lin", d_lin, 6)
    dq = _vector("d_quad", d_quad, 6)
    if np.any(dl <= 0.0):
        raise ValueError(
            f"d_lin: every entry must be > 0 (D(nu) positive definite), got {dl.tolist()}"
        )
    if np.any(dq < 0.0):
        raise ValueError(f"d_quad: every entry must be >= 0, got {dq.tolist()}")
    m_rb = _rigid_body_mass_np(mass_, rg, ig)
    if np.linalg.eigvalsh(m_rb + ma).min() <= 0.0:
        raise ValueError("inertia: M = M_RB + M_A is not positive definite")
    if not isinstance(name, str) or not name:
        raise ValueError(f"name: expected a non-empty string, got {name!r}")
    dt = jnp.result_type(float) if dtype is None else dtype
    arr = lambda x: jnp.asarray(x, dtype=dt)  # noqa: E731
    return Vehicle(
        mass=arr(mass_),
        r_g=arr(rg),
        r_b=arr(rb),
        i_g=arr(ig),
        m_a=arr(ma),
        d_lin=arr(dl),
        d_quad=arr(dq),
        volume=arr(vol),
        rho=arr(rho_),
        gravity=arr(grav),
        name=name,
    )


def _rigid_body_mass_np(mass: float, r_g: np.ndarray, i_g: np.ndarray) -> np.ndarray:
    s = np.array([[0, -r_g[2], r_g[1]], [r_g[2], 0, -r_g[0]], [-r_g[1], r_g[0], 0]])
    return np.block([[mass * np.eye(3), -mass * s], [mass * s, i_g - mass * s @ s]])


def odin_spec() -> dict[str, Any]:
    """The ODIN-derived sphere of docs/model.md as plain numbers, every derived value computed."""
    volume = ODIN_MASS / ODIN_RHO_VEHICLE
    radius = (3.0 * volume / (4.0 * math.pi)) ** (1.0 / 3.0)
    i_cg = 0.4 * ODIN_MASS * radius**2
    added = ODIN_RHO_WATER * volume / 2.0  # potential flow around a sphere
    q = ODIN_RHO_WATER * ODIN_DRAG_COEFFICIENT * math.pi * radius**2 / 2.0
    rq = ODIN_ROTATIONAL_QUAD_DRAG
    return dict(
        name="odin",
        mass=ODIN_MASS,
        r_g=list(ODIN_R_G),
        r_b=[0.0, 0.0, 0.0],
        inertia=[i_cg, i_cg, i_cg],
        added_mass=[added, added, added, 0.0, 0.0, 0.0],
        d_lin=list(ODIN_LINEAR_DRAG),
        d_quad=[q, q, q, rq, rq, rq],
        volume=volume,
        rho=ODIN_RHO_WATER,
        gravity=GRAVITY,
    )


def odin(dtype: Any = None) -> Vehicle:
    """ODIN-derived preset (the paper's vehicle modelled as a sphere, docs/model.md)."""
    return make_vehicle(**odin_spec(), dtype=dtype)


def vehicle_from_mapping(
    table: dict[str, Any], where: str = "vehicle", dtype: Any = None
) -> Vehicle:
    """Build a vehicle from a TOML-like mapping; unknown or missing keys raise ValueError."""
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table of vehicle parameters")
    unknown = sorted(set(table) - set(VEHICLE_KEYS) - set(OPTIONAL_VEHICLE_KEYS))
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(VEHICLE_KEYS)})")
    missing = [k for k in VEHICLE_KEYS if k not in table and k != "gravity"]
    if missing:
        raise ValueError(f"{where}.{missing[0]}: missing key")
    kwargs = {k: table[k] for k in VEHICLE_KEYS if k in table}
    try:
        return make_vehicle(**kwargs, name=table.get("name", "vehicle"), dtype=dtype)
    except ValueError as e:
        raise ValueError(f"{where}.{e}") from None


def load_vehicle_toml(path: str | Path, dtype: Any = None) -> Vehicle:
    """Read a vehicle TOML file (a ``[vehicle]`` table; an optional ``[source]`` is ignored)."""
    path = Path(path)
    data = read_toml(path, "vehicle file")
    unknown = sorted(set(data) - {"vehicle", "source"})
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown table in {path} (expected [vehicle], [source])")
    if "vehicle" not in data:
        raise ValueError(f"vehicle: missing table in {path}")
    return vehicle_from_mapping(data["vehicle"], dtype=dtype)


def preset_names() -> list[str]:
    """Names of the built-in presets (ODIN plus every TOML file shipped in ``presets/``)."""
    return ["odin"] + sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def preset(name: str, dtype: Any = None) -> Vehicle:
    """A built-in vehicle by name; ValueError lists the known names."""
    if name == "odin":
        return odin(dtype)
    path = PRESET_DIR / f"{name}.toml"
    if not path.is_file():
        raise ValueError(f"vehicle: unknown preset {name!r} (known: {', '.join(preset_names())})")
    return load_vehicle_toml(path, dtype)
