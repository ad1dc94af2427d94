"""Lyapunov function of Theorem 1 (paper eq. (16), written out in docs/model.md).

V = 1/2 nu^T M nu + sum_i (kd_i/lam_i) ln cosh(lam_i eb_i)
    + sum_i (kv_i/(k_i delta_i)) ln cosh(delta_i eps_i) + sum of region potentials.
For the "passive" law, V' = -nu^T D(nu) nu - alpha sum_i kv_i eps_i tanh(delta_i eps_i) <= 0.

With adaptive compensation (``auvjax.compensation``) the function of the closed loop is
:func:`lyapunov_adaptive`, W = V + Q(theta_hat) + beta (J^-1 s)^T M nu (docs/compensation.md).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from auvjax import compensation, controller, kinematics, regions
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
    eb = controller.pose_error(ctrl, eta)
    eps = controller.filtered_error(ctrl, eta, zf)
    k_d, k_v, lam, delta = controller.gains_at(ctrl, eb)
    v = rows(nu)
    mnu = matvec(m, v)
    kinetic = 0.5 * sum(v[i] * mnu[i] for i in range(6))
    pos = sum_rows(k_d / lam * log_cosh(lam * eb))
    filt_gain = k_v / (columns(ctrl.gains.k_filt, eps) * delta)
    filt = sum_rows(filt_gain * log_cosh(delta * eps))
    return kinetic + pos + filt + regions.potential(ctrl.regions, block(eta, 0, 3))


def schedule_terms(
    ctrl: controller.Controller, eta: jax.Array, zf: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(g, dV/dg): K_d, K_v, Lambda, Delta at the pose (4, 6, *batch), in the order of
    ``schedules.SCHEDULED``, and the partial derivatives of :func:`lyapunov` with respect to
    each at fixed state (4, 6, *batch). With gains that vary along a run V' = (Theorem 1's V' at
    the frozen gains, <= 0) + sum dV/dg g'; every partial is >= 0 (x tanh x >= ln cosh x), so V
    cannot rise while no gain grows (docs/schedules.md). eta, zf: (6, *batch)."""
    eb = controller.pose_error(ctrl, eta)
    eps = controller.filtered_error(ctrl, eta, zf)
    k_d, k_v, lam, delta = (jnp.broadcast_to(a, eb.shape) for a in controller.gains_at(ctrl, eb))
    k = columns(ctrl.gains.k_filt, eps)
    x, y = lam * eb, delta * eps
    lx, ly = log_cosh(x), log_cosh(y)
    d_kd = lx / lam
    d_lam = k_d / (lam * lam) * (x * jnp.tanh(x) - lx)
    d_kv = ly / (k * delta)
    d_delta = k_v / (k * delta * delta) * (y * jnp.tanh(y) - ly)
    return jnp.stack([k_d, k_v, lam, delta]), jnp.stack([d_kd, d_kv, d_lam, d_delta])


def lyapunov_rate(
    vehicle: Vehicle, ctrl: controller.Controller, eta: jax.Array, nu: jax.Array, zf: jax.Array
) -> jax.Array:
    """The passive law's V' = -nu^T D(nu) nu - alpha sum kv eps tanh(delta eps) (paper eq. (19)),
    in W, shape batch. eta, nu, zf: (6, *batch) as in :func:`lyapunov`."""
    g = ctrl.gains
    eps = controller.filtered_error(ctrl, eta, zf)
    _, k_v, _, delta = controller.gains_at(ctrl, controller.pose_error(ctrl, eta))
    drag = sum_rows(nu * damping_force(vehicle, nu))
    filt = sum_rows(k_v * eps * jnp.tanh(delta * eps))
    return -drag - g.alpha * filt


def soft_clip_integral(x: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    """H(x) with H' = ``compensation.soft_clip`` (H = x^2 / 2 inside [a, b] = [lo + m, hi - m],
    m = SOFT_BAND (hi - lo) / 2)."""
    m = compensation.SOFT_BAND * 0.5 * (hi - lo)
    a, b = lo + m, hi - m
    up = 0.5 * b * b + b * (x - b) + m * m * log_cosh((jnp.maximum(x, b) - b) / m)
    down = 0.5 * a * a + a * (x - a) + m * m * log_cosh((jnp.minimum(x, a) - a) / m)
    return jnp.where(x > b, up, jnp.where(x < a, down, 0.5 * x * x))


def soft_clip_inverse(y: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    """The inverse of ``compensation.soft_clip`` on (lo, hi) (NaN outside)."""
    m = compensation.SOFT_BAND * 0.5 * (hi - lo)
    a, b = lo + m, hi - m
    up = b + m * jnp.arctanh((jnp.maximum(y, b) - b) / m)
    down = a + m * jnp.arctanh((jnp.minimum(y, a) - a) / m)
    return jnp.where(y > b, up, jnp.where(y < a, down, y))


def estimation_term(
    comp: compensation.Compensation, model: Vehicle, theta_hat: jax.Array, theta: jax.Array
) -> jax.Array:
    """Q = sum_i (1 / Gamma_i) integral from t*_i to theta_hat_i of (soft_clip(x) - theta_i) dx,
    t*_i = soft_clip^-1(theta_i), shape batch. theta_hat: (4, *batch) estimate; theta: (4,)
    true parameters (inside the box, else NaN). Q >= 0, zero where theta_app = theta; Q' =
    (theta_app - theta)^T Gamma^-1 theta_hat'."""
    _, lo, hi = compensation.box(comp, model)
    lo, hi = columns(lo, theta_hat), columns(hi, theta_hat)
    th = columns(theta, theta_hat)
    star = soft_clip_inverse(th, lo, hi)
    q = (
        soft_clip_integral(theta_hat, lo, hi)
        - soft_clip_integral(star, lo, hi)
        - th * (theta_hat - star)
    )
    return sum_rows(q / columns(comp.gamma, theta_hat))


def lyapunov_adaptive(
    plant: Vehicle,
    model: Vehicle,
    ctrl: controller.Controller,
    eta: jax.Array,
    nu: jax.Array,
    zf: jax.Array,
    chi: jax.Array,
    m: jax.Array | None = None,
) -> jax.Array:
    """W = V + Q(theta_hat) + beta (J(eta)^-1 s)^T M nu of the adaptive loop, J, shape batch
    (docs/compensation.md).

    V: :func:`lyapunov` of the plant; Q: :func:`estimation_term` with the plant's true theta;
    s = tanh(Lambda eb); the cross term has no part in the law (it makes W' <= 0 under the
    conditions stated there). eta, nu, zf: (6, *batch); chi: (4, *batch) compensation state;
    model: the controller's vehicle (nominal theta and box); m: (6, 6) plant M (optional)."""
    m = mass_matrix(plant) if m is None else m
    comp = ctrl.comp
    tr = kinematics.trig(eta)
    v = lyapunov(plant, ctrl, eta, nu, zf, m)
    theta_hat = compensation.estimate(comp, eta, chi, tr)
    q = estimation_term(comp, model, theta_hat, compensation.theta_of(plant))
    eb = controller.pose_error(ctrl, eta)
    s = rows(jnp.tanh(columns(ctrl.gains.lam, eb) * eb))
    sf, cf, st, ct, _, _ = tr.entries()
    w_p = rows(kinematics.rotation_transpose_apply(eta, jnp.stack(s[:3]), tr))
    w_a = (s[3] - st * s[5], cf * s[4] + ct * sf * s[5], -sf * s[4] + ct * cf * s[5])
    w = (*w_p, *w_a)
    mnu = matvec(m, rows(nu))
    cross = sum(w[i] * mnu[i] for i in range(6))
    return v + q + comp.beta * cross
