"""Lyapunov function of Theorem 1 (paper eq. (16), written out in docs/model.md).

V = 1/2 nu^T M nu + sum_i (kd_i/lam_i) ln cosh(lam_i eb_i)
    + sum_i (kv_i/(k_i delta_i)) ln cosh(delta_i eps_i) + sum of region potentials.
For the "passive" law, V' = -nu^T D(nu) nu - alpha sum_i kv_i eps_i tanh(delta_i eps_i) <= 0.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from auvjax import controller, regions
from auvjax.dynamics import damping_force, mass_matrix, matvec
from auvjax.layout import block, columns, rows, sum_rows
from auvjax.vehicle import Vehicle

_LOG2 = math.log(2.0)
#: Beyond this |x|, ln cosh x = |x| - ln 2 to within 1e-19 relative (exp(-2|x|) < 5e-18).
_LOG_COSH_LINEAR = 20.0


def log_cosh(x: jax.Array) -> jax.Array:
    """ln cosh(x), cannot overflow and keeps full relative accuracy near 0 (also in float32).

    With a = |x| and e = expm1(a): cosh(a) - 1 = e^2 / (2 (e + 1)), so ln cosh x =
    log1p(e^2 / (2 (e + 1))), a sum of positive terms (no cancellation near 0, where the form
    a + log1p(exp(-2a)) - ln 2 would lose all relative accuracy, amplified by K_d in V). For
    a >= 20 it is a - ln 2 to full precision, and e^2 would overflow float32 past a ~ 44.
    One expm1 and one log1p per element (the step's V is evaluated at every step).
    """
    a = jnp.abs(x)
    e = jnp.expm1(jnp.minimum(a, _LOG_COSH_LINEAR))
    small = jnp.log1p(e * e / (2.0 * (e + 1.0)))
    return jnp.where(a < _LOG_COSH_LINEAR, small, a - _LOG2)


def lyapunov(
    vehicle: Vehicle,
    ctrl: controller.Controller,
    eta: jax.Array,
    nu: jax.Array,
    zf: jax.Array,
    m: jax.Array | None = None,
) -> jax.Array:
    """V(eta, nu, zf) in J (paper eq. (16)), shape batch. eta: (6, *batch) NED pose, m and rad;
    nu: (6, *batch) body velocity, m/s and rad/s; zf: (6, *batch) filter state. m: (6, 6)
    precomputed M = M_RB + M_A (optional)."""
    m = mass_matrix(vehicle) if m is None else m
    g = ctrl.gains
    eb = controller.pose_error(ctrl, eta)
    eps = controller.filtered_error(ctrl, eta, zf)
    v = rows(nu)
    mnu = matvec(m, v)
    kinetic = 0.5 * sum(v[i] * mnu[i] for i in range(6))
    pos = sum_rows(columns(g.k_d / g.lam, eb) * log_cosh(columns(g.lam, eb) * eb))
    filt_gain = g.k_v / (g.k_filt * g.delta)
    filt = sum_rows(columns(filt_gain, eps) * log_cosh(columns(g.delta, eps) * eps))
    return kinetic + pos + filt + regions.potential(ctrl.regions, block(eta, 0, 3))


def lyapunov_rate(
    vehicle: Vehicle, ctrl: controller.Controller, eta: jax.Array, nu: jax.Array, zf: jax.Array
) -> jax.Array:
    """The passive law's V' = -nu^T D(nu) nu - alpha sum kv eps tanh(delta eps) (paper eq. (19)),
    in W, shape batch. eta, nu, zf: (6, *batch) as in :func:`lyapunov`."""
    g = ctrl.gains
    eps = controller.filtered_error(ctrl, eta, zf)
    drag = sum_rows(nu * damping_force(vehicle, nu))
    filt = sum_rows(columns(g.k_v, eps) * eps * jnp.tanh(columns(g.delta, eps) * eps))
    return -drag - g.alpha * filt
