"""What the fit moves: named scalar parameters of a vehicle, each bounded by its parametrisation.

Each parameter is the sigmoid of an unconstrained ``x`` placed in a box about its start::

    log:     v = lo (hi / lo) ** sigmoid(x),   [lo, hi] = [start / range, start * range]
    linear:  v = lo + (hi - lo) sigmoid(x),    [lo, hi] = start -+ span

so positivity (added mass, drag, inertia, thrust gains) and the bounds hold by construction, as
for the tuned gains (``tuning.params``). The restoring group is the four parameters of
``auvjax.compensation``: ``theta = [W - B, x_G W - x_B B, y_G W - y_B B, z_G W - z_B B]``. The
weight and the centre of gravity are measured (known), so ``theta`` moves the buoyancy and its
centre: ``B = W - theta_0``, ``r_b = (W r_g - theta_1..3) / B``; the rigid-body inertia does not
change. A parameter's ``scale`` is what its error and standard error are measured against:
``|value|`` for a positive one, ``max(|start|, floor)`` for a signed one (a zero moment is
measured against ``W x 1 cm``).
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax.vehicle import FORCE_AXES, Vehicle

#: Where a signed parameter's scale stops shrinking: W - B against 1 % of W, a moment against
#: W x 1 cm.
SCALE_FLOOR = {"w_minus_b": 0.01, "moment": 0.01}
#: The restoring parameters' names.
RESTORING = ("w_minus_b", "moment_x", "moment_y", "moment_z")
#: Off-diagonal added-mass entries (i < j), named by their two axes, fitted within this share of
#: the geometric mean of their two diagonal entries (also their scale).
OFFDIAG = tuple(itertools.combinations(range(6), 2))
OFFDIAG_SHARE = 0.2


class Param(NamedTuple):
    """One fitted scalar: ``name`` (``group.entry``), ``group``, ``index`` (its place in the
    group's array), ``kind`` ("log" | "linear"), ``start``, box ``lo``, ``hi``, ``floor`` (the
    least scale of a signed parameter; 0 for a positive one)."""

    name: str
    group: str
    index: int
    kind: str
    start: float
    lo: float
    hi: float
    floor: float


class Model(NamedTuple):
    """The fitted parameters (static; hashable by its tuple of :class:`Param`) and the vehicle
    whose other numbers are known. ``n_thrusters``: columns of the thrust gains (0: none)."""

    params: tuple
    base: Vehicle
    n_thrusters: int = 0

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    @property
    def size(self) -> int:
        return len(self.params)


def restoring_of(vehicle: Vehicle) -> np.ndarray:
    """``theta`` (4,) of ``vehicle``, N and N m (``auvjax.compensation``)."""
    f = lambda a: np.asarray(a, np.float64)  # noqa: E731  (concrete even inside a program)
    w = float(f(vehicle.mass) * f(vehicle.gravity))
    b = float(f(vehicle.rho) * f(vehicle.gravity) * f(vehicle.volume))
    rg, rb = np.asarray(vehicle.r_g, np.float64), np.asarray(vehicle.r_b, np.float64)
    return np.concatenate([[w - b], rg * w - rb * b])


def _group_values(vehicle: Vehicle, group: str, n_thrusters: int) -> list[tuple[str, float]]:
    """(entry name, current value) of every scalar of ``group``."""
    if group in ("added_mass", "d_lin", "d_quad"):
        arr = np.diag(vehicle.m_a) if group == "added_mass" else getattr(vehicle, group)
        return [(a, float(v)) for a, v in zip(FORCE_AXES, np.asarray(arr), strict=True)]
    if group == "restoring":
        return list(zip(RESTORING, restoring_of(vehicle).tolist(), strict=True))
    if group == "added_mass_offdiag":
        m = np.asarray(vehicle.m_a)
        return [(f"{FORCE_AXES[i]}_{FORCE_AXES[j]}", float(m[i, j])) for i, j in OFFDIAG]
    if group == "inertia":
        return [(a, float(v)) for a, v in zip("xyz", np.diag(np.asarray(vehicle.i_g)), strict=True)]
    if group == "thrust_gain":
        return [(str(k + 1), 1.0) for k in range(n_thrusters)]
    raise ValueError(f"identify.fit: unknown group {group!r}")


def _param(group, index, entry, start, weight, range_, span) -> Param:
    name = f"{group}.{entry}"
    if group in ("restoring", "added_mass_offdiag"):
        key = "w_minus_b" if entry == "w_minus_b" else "moment"
        floor = SCALE_FLOOR[key] * weight if group == "restoring" else span
        half = max(abs(start) * (range_ - 1.0), span)
        return Param(name, group, index, "linear", start, start - half, start + half, floor)
    if not start > 0.0:
        raise ValueError(
            f"identify.fit: {name} starts at {start:g}; a positive parameter needs a positive "
            "start (set it in the vehicle file)"
        )
    return Param(name, group, index, "log", start, start / range_, start * range_, 0.0)


def make_model(
    vehicle: Vehicle, groups, range_: float = 4.0, span: float = 0.05, n_thrusters: int = 0
) -> Model:
    """The :class:`Model` of ``groups`` (``identify.fit``) started at ``vehicle``'s values;
    ``span``: the restoring box half-width as a share of W (N) and of W x 1 m (N m)."""
    weight = float(np.asarray(vehicle.mass) * np.asarray(vehicle.gravity))
    m_a = np.asarray(vehicle.m_a)
    out = []
    for group in groups:
        if group == "thrust_gain" and n_thrusters == 0:
            raise ValueError("identify.fit: thrust_gain needs logs of thruster forces f_1 ...")
        for index, (entry, start) in enumerate(_group_values(vehicle, group, n_thrusters)):
            s = span * weight
            if group == "added_mass_offdiag":
                # a coupling within a fifth of the two axes' geometric-mean added mass
                i, j = OFFDIAG[index]
                s = OFFDIAG_SHARE * float(np.sqrt(max(m_a[i, i] * m_a[j, j], 0.0)))
            out.append(_param(group, index, entry, start, weight, range_, s))
    return Model(tuple(out), vehicle, n_thrusters)


def _bounds(model: Model, dtype):
    lo = jnp.asarray([p.lo for p in model.params], dtype)
    hi = jnp.asarray([p.hi for p in model.params], dtype)
    is_log = np.array([p.kind == "log" for p in model.params])
    return lo, hi, is_log


def values(model: Model, x: jax.Array) -> jax.Array:
    """The parameters' values (P,) from the unconstrained ``x`` (P,)."""
    lo, hi, is_log = _bounds(model, x.dtype)
    z = jax.nn.sigmoid(x)
    safe_lo = jnp.where(is_log, lo, 1.0)
    safe_hi = jnp.where(is_log, hi, 2.0)
    logv = safe_lo * jnp.exp(z * jnp.log(safe_hi / safe_lo))
    return jnp.where(is_log, logv, lo + (hi - lo) * z)


def unconstrained(model: Model, v) -> np.ndarray:
    """The ``x`` (P,) of values ``v`` (P,), float64 (inverse of :func:`values`); a value on or
    outside its box is placed just inside it."""
    v = np.asarray(v, np.float64)
    lo = np.array([p.lo for p in model.params])
    hi = np.array([p.hi for p in model.params])
    is_log = np.array([p.kind == "log" for p in model.params])
    with np.errstate(all="ignore"):
        z_log = np.log(v / lo) / np.log(hi / lo)
    z = np.where(is_log, z_log, (v - lo) / (hi - lo))
    z = np.clip(z, 1e-6, 1.0 - 1e-6)
    return np.log(z) - np.log1p(-z)


def start(model: Model) -> np.ndarray:
    """The parameters' starting values (P,), float64."""
    return np.array([p.start for p in model.params])


def scales(model: Model, v) -> np.ndarray:
    """What each parameter's error is measured against (P,): ``|v|``, at least its floor."""
    floor = np.array([p.floor for p in model.params])
    return np.maximum(np.abs(np.asarray(v, np.float64)), floor)


def apply(model: Model, v: jax.Array) -> Vehicle:
    """``model.base`` with the parameters ``v`` (P,) in place (traceable); ``v`` (P, *batch)
    gives one vehicle per member, its changed fields with the trailing batch axes
    (``auvjax.open_loop``'s layout)."""
    veh = model.base
    dtype = veh.m_a.dtype
    v = jnp.asarray(v, dtype)
    batch = v.shape[1:]

    def spread(a):
        return jnp.broadcast_to(a.reshape(a.shape + (1,) * len(batch)), a.shape + batch)

    groups = {p.group for p in model.params}
    out = {}
    if groups & {"added_mass", "added_mass_offdiag"}:
        out["m_a"] = spread(veh.m_a)
    for name, field in (("d_lin", "d_lin"), ("d_quad", "d_quad"), ("inertia", "i_g")):
        if name in groups:
            out[field] = spread(getattr(veh, field))
    theta = spread(jnp.asarray(restoring_of(veh), dtype)) if "restoring" in groups else None
    for k, p in enumerate(model.params):
        if p.group == "added_mass":
            out["m_a"] = out["m_a"].at[p.index, p.index].set(v[k])
        elif p.group == "added_mass_offdiag":
            i, j = OFFDIAG[p.index]
            out["m_a"] = out["m_a"].at[i, j].set(v[k]).at[j, i].set(v[k])
        elif p.group in ("d_lin", "d_quad"):
            out[p.group] = out[p.group].at[p.index].set(v[k])
        elif p.group == "inertia":
            out["i_g"] = out["i_g"].at[p.index, p.index].set(v[k])
        elif p.group == "restoring":
            theta = theta.at[p.index].set(v[k])
    if theta is not None:
        # in the vehicle's dtype: a float64 scalar would make a float32 vehicle mixed
        w = jnp.asarray(np.asarray(veh.mass, np.float64) * np.asarray(veh.gravity), dtype)
        rho_g = jnp.asarray(np.asarray(veh.rho, np.float64) * np.asarray(veh.gravity), dtype)
        b = w - theta[0]
        r_g = jnp.asarray(veh.r_g, dtype).reshape((3,) + (1,) * len(batch))
        out.update(volume=b / rho_g, r_b=(r_g * w - theta[1:]) / b)
    return dataclasses.replace(veh, **out)


def thrust_gains(model: Model, v: jax.Array) -> jax.Array | None:
    """The thrust gains (k, *batch) in ``v`` (P, *batch) (1 where not fitted), or None
    without thrusters."""
    if model.n_thrusters == 0:
        return None
    gains = jnp.ones((model.n_thrusters,) + v.shape[1:], v.dtype)
    for k, p in enumerate(model.params):
        if p.group == "thrust_gain":
            gains = gains.at[p.index].set(v[k])
    return gains
