"""Dynamics: M nu' + C(nu) nu + D(nu) nu + g(eta) = tau (paper eq. (3), Fossen (2021) eq. 7.190).

Force forms take one vehicle's state (6,) or a batch (6, N) (component axis first, see
``layout``); the vehicle's parameters are shared by the batch (``vmap`` for one vehicle per
member). Matrix forms (``rigid_body_mass``,
``coriolis``, ``damping``) are for inspection and tests; the right-hand side uses the force forms
(``coriolis_force``, ``damping_force``), written out component by component.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from auvjax import kinematics
from auvjax.layout import columns, fence, rows
from auvjax.vehicle import Vehicle


def skew(a: jax.Array) -> jax.Array:
    """S(a) with S(a) b = a x b. a: (3,). Returns (3, 3)."""
    z = jnp.zeros_like(a[0])
    return jnp.array([[z, -a[2], a[1]], [a[2], z, -a[0]], [-a[1], a[0], z]])


def cross(a, b) -> list:
    """a x b for 3-sequences, as a list of components (fuses better than jnp.cross)."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def matvec(a: jax.Array, x) -> list:
    """A x for a small dense A (n, k), or one A per member (n, k, *batch), written out as
    scalar multiply-adds (list of components)."""
    n, k = a.shape[:2]
    x = rows(x)
    return [sum(a[i, j] * x[j] for j in range(1, k)) + a[i, 0] * x[0] for i in range(n)]


def rigid_body_mass(vehicle: Vehicle) -> jax.Array:
    """M_RB about the body origin CO (Fossen (2021) eq. 3.44), (6, 6)."""
    m, s = vehicle.mass, skew(vehicle.r_g)
    eye = jnp.eye(3, dtype=s.dtype)
    return jnp.block([[m * eye, -m * s], [m * s, vehicle.i_g - m * s @ s]])


def mass_matrix(vehicle: Vehicle) -> jax.Array:
    """M = M_RB + M_A, (6, 6), symmetric positive definite (seed Property 1)."""
    return rigid_body_mass(vehicle) + vehicle.m_a


def coriolis(inertia: jax.Array, nu: jax.Array) -> jax.Array:
    """C(nu) from any symmetric 6x6 inertia A (Fossen (2021) Theorem 3.2), (6, 6); nu: (6,)
    body velocity, m/s and rad/s.

    With a = A11 nu1 + A12 nu2, b = A21 nu1 + A22 nu2: C = [[0, -S(a)], [-S(a), -S(b)]].
    """
    h = inertia @ nu
    sa, sb = skew(h[:3]), skew(h[3:])
    return jnp.block([[jnp.zeros((3, 3), nu.dtype), -sa], [-sa, -sb]])


def coriolis_force(inertia: jax.Array, nu) -> list:
    """C(nu) nu (6,), N and N m, for a symmetric inertia (6, 6) and body velocity nu (6,):
    [-(a x w); -(a x v) - (b x w)].

    Skew-symmetric by construction, so nu^T C(nu) nu = 0.
    """
    nu = rows(nu)
    h = matvec(inertia, nu)
    a, b, v, w = h[:3], h[3:], nu[:3], nu[3:]
    aw, av, bw = cross(a, w), cross(a, v), cross(b, w)
    return [-aw[0], -aw[1], -aw[2], -av[0] - bw[0], -av[1] - bw[1], -av[2] - bw[2]]


def damping(vehicle: Vehicle, nu: jax.Array) -> jax.Array:
    """D(nu) = D_lin + diag(d_quad |nu|), (6, 6), positive definite (seed Property 3).
    nu: (6,) body (or relative) velocity, m/s and rad/s."""
    return jnp.diag(vehicle.d_lin + vehicle.d_quad * jnp.abs(nu))


def damping_force(vehicle: Vehicle, nu: jax.Array) -> jax.Array:
    """D(nu) nu, (6, *batch) body-frame drag force and moment, N and N m; nu: (6, *batch) m/s
    and rad/s."""
    return (columns(vehicle.d_lin, nu) + columns(vehicle.d_quad, nu) * jnp.abs(nu)) * nu


def restoring(vehicle: Vehicle, eta: jax.Array, tr: kinematics.Trig | None = None) -> jax.Array:
    """g(eta): gravity and buoyancy in the body frame (paper eq. (5)), (6, *batch), N and N m.
    eta: (6, *batch) NED pose, m, rad (only the angles matter); tr: ``kinematics.trig(eta)`` if
    already computed."""
    w, b = vehicle.weight, vehicle.buoyancy
    xg, yg, zg = vehicle.r_g[0], vehicle.r_g[1], vehicle.r_g[2]
    xb, yb, zb = vehicle.r_b[0], vehicle.r_b[1], vehicle.r_b[2]
    tr = kinematics.trig(eta) if tr is None else tr
    wb = w - b
    if tr.rot is not None:
        # the third row of R(q) = [-s(th), c(th) s(phi), c(th) c(phi)], exact at any attitude
        r31, ctsf, ctcf = rows(rows(tr.rot)[2])
        st = -r31
        return jnp.stack(
            [
                wb * st,
                -wb * ctsf,
                -wb * ctcf,
                -(yg * w - yb * b) * ctcf + (zg * w - zb * b) * ctsf,
                (zg * w - zb * b) * st + (xg * w - xb * b) * ctcf,
                -(xg * w - xb * b) * ctsf - (yg * w - yb * b) * st,
            ]
        )
    sf, cf, st, ct, _, _ = tr.entries()
    return jnp.stack(
        [
            wb * st,
            -wb * ct * sf,
            -wb * ct * cf,
            -(yg * w - yb * b) * ct * cf + (zg * w - zb * b) * ct * sf,
            (zg * w - zb * b) * st + (xg * w - xb * b) * ct * cf,
            -(xg * w - xb * b) * ct * sf - (yg * w - yb * b) * st,
        ]
    )


class InertiaTerms(NamedTuple):
    """Per-vehicle constants of the right-hand side, computed once per rollout (not per step)."""

    m_rb: jax.Array  # (6, 6)
    m_inv: jax.Array  # (6, 6) inverse of M = M_RB + M_A


def inertia_terms(vehicle: Vehicle) -> InertiaTerms:
    """Factor the constant inertia once so each step is a matrix-vector product."""
    m_rb = rigid_body_mass(vehicle)
    return InertiaTerms(m_rb=m_rb, m_inv=jnp.linalg.inv(m_rb + vehicle.m_a))


def net_force(
    vehicle: Vehicle,
    eta: jax.Array,
    nu: jax.Array,
    tau: jax.Array,
    nu_c: jax.Array | None = None,
    terms: InertiaTerms | None = None,
    tr: kinematics.Trig | None = None,
    token=None,
) -> jax.Array:
    """tau - C(nu) nu - D(nu) nu - g(eta), (6, *batch): the force that M accelerates.

    Arguments as in :func:`nu_dot`. token: see :func:`auvjax.layout.fence` (computed once, not
    once per row of M^-1).
    """
    terms = inertia_terms(vehicle) if terms is None else terms

    def net():
        nu_r = nu if nu_c is None else nu - nu_c
        c_rb = coriolis_force(terms.m_rb, nu)
        c_a = coriolis_force(vehicle.m_a, nu_r)
        d, g, t = rows(damping_force(vehicle, nu_r)), rows(restoring(vehicle, eta, tr)), rows(tau)
        return jnp.stack([t[i] - c_rb[i] - c_a[i] - d[i] - g[i] for i in range(6)])

    return fence(net, token)


def acceleration(terms: InertiaTerms, force: jax.Array) -> jax.Array:
    """M^-1 force, (6, *batch), from :func:`net_force`."""
    return jnp.stack(matvec(terms.m_inv, force))


def nu_dot(
    vehicle: Vehicle,
    eta: jax.Array,
    nu: jax.Array,
    tau: jax.Array,
    nu_c: jax.Array | None = None,
    terms: InertiaTerms | None = None,
    tr: kinematics.Trig | None = None,
    token=None,
) -> jax.Array:
    """nu' = M^-1 (tau - C(nu) nu - D(nu) nu - g(eta)), (6, *batch) body-frame acceleration.

    eta, nu, tau: (6, *batch). nu_c: (6, *batch) optional body-frame current velocity;
    added-mass Coriolis and damping then act on the relative velocity nu_r = nu - nu_c (Fossen
    (2021) eq. 10.13). terms: precomputed :func:`inertia_terms` (computed here if omitted).
    tr: ``kinematics.trig(eta)`` if already computed. token: see :func:`auvjax.layout.fence`.
    """
    terms = inertia_terms(vehicle) if terms is None else terms
    return acceleration(terms, net_force(vehicle, eta, nu, tau, nu_c, terms, tr, token))
