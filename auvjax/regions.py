"""Regions defined by potential energy (paper Section III, eqs. (6)-(11); docs/model.md).

Every region is a scalar function ``f(p)`` of the NED position ``p`` and a gain ``k``. Its potential
is ``P = k/2 max(0, f)^2`` (zero on the desired side, where ``f <= 0``) and its force, the gradient
of ``P`` with respect to the position error, is ``k max(0, f) df/dp`` (3-vector; the angular rows
are zero). Regions compose by summation: a tuple of regions is itself a valid region set.

Squared distances are used throughout (no norms), so nothing is singular at the centre.
Positions are (3,) for one vehicle or (3, *batch) for a batch (component axis first, see
``layout``); region parameters are shared by the batch.
``jnp.maximum(0, f)`` splits its derivative 1/2-1/2 at ``f = 0``, which matches a central finite
difference there.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

import jax
import jax.numpy as jnp

from auvjax.layout import columns, rows

SphereMode = Literal["attract", "repel"]
InnerForm = Literal["printed", "repulsive"]
INNER_FORMS = get_args(InnerForm)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Sphere:
    """Ball of ``radius`` () m about ``center`` (3,) NED, m; ``k`` () gain of its penalty
    k/2 max(0, f)^2 (force k max(0, f) df/dp, N, so k is in N/m^3).

    mode "attract": desired set is inside (f = |p-c|^2 - r^2, active outside; paper eq. (6), (9)).
    mode "repel": desired set is outside (f = r^2 - |p-c|^2, active inside): the inner region as the
    seed's text describes it, or an exclusion ball around an obstacle.
    """

    center: jax.Array
    radius: jax.Array
    k: jax.Array
    mode: str = dataclasses.field(default="attract", metadata=dict(static=True))

    def f(self, p: jax.Array) -> jax.Array:
        """Region function f(p), () m^2, at the NED position p (3,) m; the desired set is
        f <= 0."""
        d = rows(p - columns(self.center, p))
        val = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] - self.radius * self.radius
        return val if self.mode == "attract" else -val

    def grad_f(self, p: jax.Array) -> jax.Array:
        """df/dp (3,) m in NED at the position p (3,) m."""
        g = 2.0 * (p - columns(self.center, p))
        return g if self.mode == "attract" else -g


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Band:
    """Slab ``lo <= p[axis] <= hi`` (axis 2 = depth band z_min <= z <= z_max, NED z down).

    f = (p_a - mid)^2 - half^2, active outside the slab. Three bands make a box.
    lo, hi: () bounds, m.  k: () penalty gain as for :class:`Sphere`.  axis: static, 0, 1 or 2.
    """

    lo: jax.Array
    hi: jax.Array
    k: jax.Array
    axis: int = dataclasses.field(default=2, metadata=dict(static=True))

    def f(self, p: jax.Array) -> jax.Array:
        """Region function f(p), () m^2, at the NED position p (3,) m; f <= 0 inside the slab."""
        mid, half = 0.5 * (self.lo + self.hi), 0.5 * (self.hi - self.lo)
        d = rows(p)[self.axis] - mid
        return d * d - half * half

    def grad_f(self, p: jax.Array) -> jax.Array:
        """df/dp (3,) m in NED at the position p (3,) m (non-zero along ``axis`` only)."""
        mid = 0.5 * (self.lo + self.hi)
        return jnp.zeros_like(p).at[self.axis].set(2.0 * (p[self.axis] - mid))


Region = Sphere | Band


def _as(x, dtype=None):
    return jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))


def sphere(center, radius, k, mode: SphereMode = "attract", dtype=None) -> Sphere:
    """Validated :class:`Sphere` constructor (ValueError names the field)."""
    if mode not in ("attract", "repel"):
        raise ValueError(f"mode: unknown sphere mode {mode!r} (expected 'attract' or 'repel')")
    c = jnp.asarray(center)
    if c.shape != (3,):
        raise ValueError(f"center: expected 3 values, got shape {c.shape}")
    if not float(radius) > 0:
        raise ValueError(f"radius: must be positive, got {radius!r}")
    if not float(k) >= 0:
        raise ValueError(f"k: must be >= 0, got {k!r}")
    return Sphere(_as(c, dtype), _as(radius, dtype), _as(k, dtype), mode)


def band(lo, hi, k, axis: int = 2, dtype=None) -> Band:
    """Validated :class:`Band` constructor; ``axis`` 0, 1, 2 = x, y, z (depth)."""
    if axis not in (0, 1, 2):
        raise ValueError(f"axis: must be 0, 1 or 2, got {axis!r}")
    if not float(hi) > float(lo):
        raise ValueError(f"hi: must exceed lo, got lo={lo!r}, hi={hi!r}")
    if not float(k) >= 0:
        raise ValueError(f"k: must be >= 0, got {k!r}")
    return Band(_as(lo, dtype), _as(hi, dtype), _as(k, dtype), axis)


def box(lo, hi, k, dtype=None) -> tuple[Band, Band, Band]:
    """Axis-aligned box lo <= p <= hi (3-vectors) as three composed bands."""
    return tuple(band(lo[a], hi[a], k, axis=a, dtype=dtype) for a in range(3))


def paper_regions(
    target, k1=18.0, k2=9.4, r1=1.0, r2=1.0, inner: InnerForm = "printed", dtype=None
) -> tuple[Sphere, Sphere]:
    """The seed's two spheres about the target position (eqs. (6)-(9)).

    inner "printed": eq. (9) as printed (a second attractive term, active outside r2);
    inner "repulsive": the inner region as the text describes it (active inside r2).
    """
    if inner not in INNER_FORMS:
        raise ValueError(f"inner: unknown inner-region form {inner!r} (expected {INNER_FORMS})")
    c = jnp.asarray(target)[:3]
    mode = "attract" if inner == "printed" else "repel"
    return (sphere(c, r1, k1, "attract", dtype), sphere(c, r2, k2, mode, dtype))


def potential(regions, p: jax.Array) -> jax.Array:
    """Sum of k/2 max(0, f)^2 over the regions. p: (3, *batch) NED position, m. Returns batch."""
    total = jnp.zeros(p.shape[1:], p.dtype)
    for r in regions:
        a = jnp.maximum(0.0, r.f(p))
        total = total + 0.5 * r.k * a * a
    return total


def force(regions, p: jax.Array) -> jax.Array:
    """Sum of k max(0, f) df/dp over the regions (paper eqs. (10)-(11) times k): (3, *batch), N.
    p: (3, *batch) NED position, m."""
    total = jnp.zeros_like(p)
    for r in regions:
        total = total + r.k * jnp.maximum(0.0, r.f(p)) * r.grad_f(p)
    return total
