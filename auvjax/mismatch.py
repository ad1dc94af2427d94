"""Model mismatch: the plant's parameters differ from the nominal ones the controller uses.

The controller compensates ``g(eta)`` of ``System.model`` (the nominal vehicle: its W, B, r_G),
while the plant integrates a perturbed vehicle. A :class:`Mismatch` gives either one fixed
perturbation (``scale`` and ``offset`` fields: a single run) or a distribution to sample from
(``*_std`` fields: a Monte-Carlo study, ``vmap`` over parameters with
``auvjax.batch.rollout_batch(..., batched_system=True)``).

The one perturbation of a plant (:func:`perturb`), used by the mismatch study, robust tuning and
the worst case's plant search alike:
  mass            m -> f m and I_G -> f I_G (the same shape, another density: W = m g, M_RB)
  volume          V -> f V                  (buoyancy B = rho g V)
  r_g             r_G -> r_G + offset (m, each axis)
  added mass      M_A -> f M_A              (one factor for the whole matrix, stays PSD)
  damping         D_lin, d_quad -> f times  (one factor for both)
The Monte-Carlo spreads of :class:`Mismatch` are log-normal (``f = exp(s n)``, n ~ N(0, 1)
independent), so that the parameters stay positive and the inertia positive definite.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from auvjax.closed_loop import System
from auvjax.vehicle import Vehicle

SCALE_KEYS = ("mass_scale", "volume_scale", "added_mass_scale", "damping_scale")
STD_KEYS = ("mass_std", "volume_std", "r_g_std", "added_mass_std", "damping_std")


@dataclasses.dataclass(frozen=True)
class Mismatch:
    """Plain-number description of a perturbation (fixed part and random spread).

    mass_scale, volume_scale, added_mass_scale, damping_scale: fixed factors (1 = nominal).
    r_g_offset: (3,) fixed offset of the CG, m.  *_std: log-normal spreads (dimensionless) and
    r_g_std, m, of the Monte-Carlo distribution (0 = none).
    """

    mass_scale: float = 1.0
    volume_scale: float = 1.0
    added_mass_scale: float = 1.0
    damping_scale: float = 1.0
    r_g_offset: tuple = (0.0, 0.0, 0.0)
    mass_std: float = 0.0
    volume_std: float = 0.0
    r_g_std: float = 0.0
    added_mass_std: float = 0.0
    damping_std: float = 0.0

    def __post_init__(self):
        for key in SCALE_KEYS:
            v = getattr(self, key)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"mismatch.{key}: must be positive, got {v!r}")
        for key in STD_KEYS:
            v = getattr(self, key)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"mismatch.{key}: must be >= 0, got {v!r}")
        off = np.asarray(self.r_g_offset, dtype=np.float64)
        if off.shape != (3,) or not np.all(np.isfinite(off)):
            raise ValueError(f"mismatch.r_g_offset: expected 3 finite values, got {off}")

    @property
    def is_nominal(self) -> bool:
        """True when every scale is 1 and every offset and spread 0 (the plant is nominal)."""
        return (
            all(getattr(self, k) == 1.0 for k in SCALE_KEYS)
            and not np.any(np.asarray(self.r_g_offset))
            and all(getattr(self, k) == 0.0 for k in STD_KEYS)
        )


def _as_leaf(a: Any, f: Any) -> Any:
    # the factor in the leaf's dtype and array module (NumPy stays NumPy: no device program)
    return (np if isinstance(a, np.ndarray) else jnp).asarray(f, a.dtype)


def _times(a: Any, f: Any) -> Any:
    # a factor per member (leading axis) broadcast over the rest of a batched leaf
    f = _as_leaf(a, f)
    return a * f.reshape(f.shape + (1,) * (a.ndim - f.ndim))


def perturb(
    vehicle: Vehicle,
    mass: Any = 1.0,
    volume: Any = 1.0,
    r_g_offset: Any = 0.0,
    added_mass: Any = 1.0,
    damping: Any = 1.0,
) -> Vehicle:
    """The vehicle with its parameters scaled and offset (see the module docstring): the mass
    factor scales the mass and the inertia I_G together. Traceable; with NumPy leaves and
    factors it stays NumPy (a draw on the host). A factor may be one per member (leading axis n)
    of a ``vehicle`` whose leaves all have that leading axis; ``r_g_offset``: (3,) or (n, 3)."""
    return dataclasses.replace(
        vehicle,
        mass=_times(vehicle.mass, mass),
        i_g=_times(vehicle.i_g, mass),
        volume=_times(vehicle.volume, volume),
        r_g=vehicle.r_g + _as_leaf(vehicle.r_g, r_g_offset),
        m_a=_times(vehicle.m_a, added_mass),
        d_lin=_times(vehicle.d_lin, damping),
        d_quad=_times(vehicle.d_quad, damping),
    )


def fixed_plant(nominal: Vehicle, mm: Mismatch) -> Vehicle:
    """The single perturbed plant of ``mm``'s fixed factors (its spreads are ignored)."""
    return perturb(
        nominal,
        mm.mass_scale,
        mm.volume_scale,
        np.asarray(mm.r_g_offset),
        mm.added_mass_scale,
        mm.damping_scale,
    )


def sample_plants(nominal: Vehicle, mm: Mismatch, key: jax.Array, n: int) -> Vehicle:
    """n perturbed plants (every leaf with a leading axis n): the fixed part of ``mm`` times the
    log-normal spreads."""
    dt = nominal.mass.dtype
    ks = jax.random.split(key, 5)
    z = lambda k, shape=(n,): jax.random.normal(k, shape, dt)  # noqa: E731
    base = fixed_plant(nominal, mm)
    one = lambda s, k: jnp.exp(s * z(k))  # noqa: E731
    factors = dict(
        mass=one(mm.mass_std, ks[0]),
        volume=one(mm.volume_std, ks[1]),
        r_g_offset=mm.r_g_std * z(ks[2], (n, 3)),
        added_mass=one(mm.added_mass_std, ks[3]),
        damping=one(mm.damping_std, ks[4]),
    )

    def member(mass, volume, r_g_offset, added_mass, damping):
        return perturb(base, mass, volume, r_g_offset, added_mass, damping)

    # m_a (6, 6) times a per-member scalar needs the broadcast that vmap provides
    return jax.vmap(member)(**factors)


def batched_systems(system: System, plants: Vehicle) -> System:
    """A batch of systems (leading axis n, for ``batched_system=True``) whose plants are
    ``plants`` and whose controller model stays the nominal ``system.model``."""
    n = plants.mass.shape[0]
    tile = lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a)))  # noqa: E731
    batch = jax.tree.map(tile, system)
    return dataclasses.replace(batch, plant=plants)
