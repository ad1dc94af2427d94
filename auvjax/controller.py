"""Region-reaching controller without velocity measurement (paper eqs. (12)-(14); docs/model.md).

Pure functions: :func:`init` gives the filter state, :func:`update` gives the generalised force and
the filter's time derivative. Nothing is stored between calls; the filter state lives in the
rollout's scan carry.

Filter (paper eq. (14)) ``eps' = -alpha K eps + K eb'`` is realised without differentiating the
measured pose: ``eps = zf + K eb``, ``zf' = -alpha K eps``, with ``eps(0) = 0``.

``Controller.comp`` (None by default: the paper's controller, unchanged) adds the compensation of
unknown weight, buoyancy and centre of gravity of :mod:`auvjax.compensation`; its state ``xc``
rides in the scan carry beside the filter's.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import compensation, kinematics, regions, schedules
from auvjax.dynamics import restoring
from auvjax.layout import block, columns, fence, rows
from auvjax.vehicle import Vehicle

Law = Literal["passive", "printed", "measured"]
LAWS = get_args(Law)

#: Default velocity-feedback gain of the measured-velocity comparison law (not in the seed).
DEFAULT_K_NU = 100.0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Gains:
    """Diagonal gains, each a (6,) array over [x, y, z, phi, theta, psi] except ``alpha`` ().

    k_d: position feedback K_d (N, N m).  lam: Lambda, 1/m, 1/rad.  k_v: filtered feedback K_v
    (N, N m).
    delta: Delta.  k_filt: the filter's K.  alpha: filter pole factor.  k_nu: velocity gain of the
    measured-velocity law only.
    """

    k_d: jax.Array
    k_v: jax.Array
    lam: jax.Array
    delta: jax.Array
    k_filt: jax.Array
    alpha: jax.Array
    k_nu: jax.Array


GAIN_KEYS = ("k_d", "k_v", "lam", "delta", "k_filt", "alpha", "k_nu")


def make_gains(
    k_d: Any = 300.0,
    k_v: Any = 400.0,
    lam: Any = 1.0,
    delta: Any = 1.0,
    k_filt: Any = 1.0,
    alpha: Any = 0.5,
    k_nu: Any = DEFAULT_K_NU,
    dtype: Any = None,
) -> Gains:
    """Validated gains (defaults: the seed's Section V values); scalars broadcast to 6 axes."""
    dt = jnp.result_type(float) if dtype is None else dtype
    out = {}
    for key, val in dict(k_d=k_d, k_v=k_v, lam=lam, delta=delta, k_filt=k_filt, k_nu=k_nu).items():
        arr = np.asarray(val, dtype=np.float64)
        if arr.ndim == 0:
            arr = np.full(6, float(arr))
        if arr.shape != (6,):
            raise ValueError(f"{key}: expected a scalar or 6 values, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise ValueError(f"{key}: gains must be positive and finite, got {arr.tolist()}")
        out[key] = jnp.asarray(arr, dt)
    a = np.asarray(alpha, dtype=np.float64)
    if a.shape != () or not np.isfinite(a) or a <= 0:
        raise ValueError(f"alpha: must be a positive scalar, got {alpha!r}")
    return Gains(alpha=jnp.asarray(a, dt), **out)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Controller:
    """Static controller description: gains, regions, target and law.

    eta_d: (6,) target pose (NED, rad), at rest.  regions: tuple of regions (see ``regions``).
    law: "passive" (tau = g - J^T u, the law Theorem 1 is about), "printed" (paper eq. (13) as
    printed) or "measured" (paper eq. (12) plus velocity damping, needs nu).
    comp: a :class:`auvjax.compensation.Compensation` ("integral" or "adaptive"), or None (no
    compensation: the nominal g(eta), the paper's controller).
    schedule: a :class:`auvjax.schedules.Schedule` (K_d, K_v, Lambda, Delta as functions of the
    pose error; its gains replace those of ``gains``), or None (constant gains).
    """

    gains: Gains
    regions: tuple
    eta_d: jax.Array
    law: str = dataclasses.field(default="passive", metadata=dict(static=True))
    comp: compensation.Compensation | None = None
    schedule: schedules.Schedule | None = None


def make_controller(
    gains: Gains, region_set, eta_d, law: Law = "passive", dtype=None, comp=None, schedule=None
) -> Controller:
    """Validated :class:`Controller`.

    gains: :class:`Gains`.  region_set: iterable of regions (``auvjax.regions``).  eta_d: (6,)
    target NED pose, m and rad, |theta| < pi/2.  law: "passive", "printed" or "measured".
    comp: None or a :class:`auvjax.compensation.Compensation`
    (``compensation.make_compensation``).  schedule: None or a
    :class:`auvjax.schedules.Schedule` (``schedules.make_schedule``; not with compensation).
    """
    if law not in LAWS:
        raise ValueError(f"law: unknown control law {law!r} (expected one of {LAWS})")
    eta_d = kinematics.check_pose(eta_d, field="target")
    if eta_d.shape != (6,):
        raise ValueError(f"target: expected 6 values, got shape {eta_d.shape}")
    dt = jnp.result_type(float) if dtype is None else dtype
    if comp is not None and not isinstance(comp, compensation.Compensation):
        raise ValueError(f"compensation: expected a Compensation or None, got {comp!r}")
    if schedule is not None:
        if not isinstance(schedule, schedules.Schedule):
            raise ValueError(f"schedule: expected a Schedule or None, got {schedule!r}")
        if comp is not None:
            # the compensated loops' functions (W, the integral's iota) are not written for gains
            # that vary with the state (docs/schedules.md)
            raise ValueError("schedule: gain schedules do not combine with compensation")
    return Controller(gains, tuple(region_set), jnp.asarray(eta_d, dt), law, comp, schedule)


PAPER_TARGET = (8.0, 0.0, 5.0, 0.2, 0.15, 0.2)


def paper_controller(law: Law = "passive", inner: regions.InnerForm = "printed", dtype=None):
    """The paper's Section V controller (docs/paper.md): K_d = 300, K_v = 400,
    Lambda = Delta = K = 1, alpha = 0.5, k1 = 18, k2 = 9.4, r1 = r2 = 1 m,
    target [8, 0, 5, 0.2, 0.15, 0.2]."""
    return make_controller(
        make_gains(dtype=dtype),
        regions.paper_regions(PAPER_TARGET, inner=inner, dtype=dtype),
        PAPER_TARGET,
        law,
        dtype,
    )


def pose_error(ctrl: Controller, eta: jax.Array) -> jax.Array:
    """eb = eta - eta_d, (6, *batch) m and rad; eta: (6, *batch) NED pose, m and rad."""
    return eta - columns(ctrl.eta_d, eta)


def init(ctrl: Controller, eta0: jax.Array) -> jax.Array:
    """Filter state zf(0) = -K eb(0), so that eps(0) = 0. eta0: (6, *batch) initial NED pose, m
    and rad. Returns (6, *batch)."""
    return -columns(ctrl.gains.k_filt, eta0) * pose_error(ctrl, eta0)


def filtered_error(ctrl: Controller, eta: jax.Array, zf: jax.Array) -> jax.Array:
    """eps = zf + K eb: the high-pass-filtered pose error (paper eq. (14)), (6, *batch). eta:
    (6, *batch) NED pose, m and rad; zf: (6, *batch) filter state."""
    return zf + columns(ctrl.gains.k_filt, eta) * pose_error(ctrl, eta)


def gains_at(ctrl: Controller, eb: jax.Array) -> tuple[jax.Array, ...]:
    """(K_d, K_v, Lambda, Delta) at the pose error ``eb`` (6, *batch), each broadcasting against
    it: the constant gains as columns, a scheduled gain (``ctrl.schedule``) evaluated at eb."""
    g = ctrl.gains
    sched = {} if ctrl.schedule is None else schedules.gains_at(ctrl.schedule, eb)
    return tuple(sched.get(n, columns(getattr(g, n), eb)) for n in schedules.SCHEDULED)


def feedback(ctrl: Controller, eta: jax.Array, zf: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The three feedback pieces in earth/Euler coordinates: (region force u_r (3, *batch) NED,
    N; the tanh terms K_d tanh(Lambda eb) + K_v tanh(Delta eps) (6, *batch), N and N m). eta:
    (6, *batch) NED pose, m and rad; zf: (6, *batch) filter state."""
    eb = pose_error(ctrl, eta)
    eps = filtered_error(ctrl, eta, zf)
    u_r = regions.force(ctrl.regions, block(eta, 0, 3))
    k_d, k_v, lam, delta = gains_at(ctrl, eb)
    return u_r, k_d * jnp.tanh(lam * eb) + k_v * jnp.tanh(delta * eps)


def update(
    ctrl: Controller,
    model: Vehicle,
    eta: jax.Array,
    zf: jax.Array,
    nu: jax.Array | None = None,
    tr: kinematics.Trig | None = None,
    token=None,
    xc: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Control force and filter derivative from the measured pose.

    model: the vehicle the controller believes in (its g(eta) is compensated; with adaptive
    compensation it gives the nominal theta and the projection box).
    eta: (6, *batch) measured pose.  zf: (6, *batch) filter state.  nu: (6, *batch) measured
    velocity, used only by the "measured" law.  tr: ``kinematics.trig(eta)`` if already
    computed.  token: see :func:`auvjax.layout.fence` (the feedback and control forces are
    computed once).  xc: the compensation state (``State.comp``) when ``ctrl.comp`` is set:
    "adaptive" applies Y(eta) theta_app instead of the model's g(eta), "integral" adds iota to
    the tanh terms.
    Returns (tau (6, *batch) body frame, N and N m; zf' (6, *batch)).
    """
    g = ctrl.gains
    tr = kinematics.trig(eta) if tr is None else tr
    comp = ctrl.comp
    if comp is not None and xc is None:
        raise ValueError("compensation: the compensated controller needs its state xc")
    integral = comp is not None and comp.mode == "integral"

    def grav():
        if comp is not None and comp.mode == "adaptive":
            return compensation.restoring_estimate(comp, model, eta, xc, tr)
        return restoring(model, eta, tr)

    def feedback_terms():
        u_r, tanh_terms = feedback(ctrl, eta, zf)
        return u_r, (tanh_terms + xc if integral else tanh_terms)

    # The region force acts on the three position rows only. Assembled row by row and fenced
    # (computed once, before J^T): a concatenate with zero rows is a pad in XLA, and fused into
    # the forward-mode tangents' consumers it made three of the slowest kernels of the bench
    # gradient; unfenced, the rows (with their tanh) were copied into each row of J^T u.
    if ctrl.law == "passive":
        u = fence(lambda: jnp.stack(_add_to_position_rows(*feedback_terms())), token)
        tau = fence(lambda: grav() - kinematics.jacobian_transpose_apply(eta, u, tr), token)
    elif ctrl.law == "printed":

        def printed():
            u_r, tanh_terms = feedback_terms()
            ub, gr, tt = (
                rows(kinematics.rotation_transpose_apply(eta, u_r, tr)),
                rows(grav()),
                rows(tanh_terms),
            )
            return jnp.stack(
                [gr[i] - ub[i] - tt[i] for i in range(3)] + [gr[i] - tt[i] for i in range(3, 6)]
            )

        tau = fence(printed, token)
    else:
        if nu is None:
            raise ValueError("law: the 'measured' law needs the measured velocity nu")

        def u_fn():
            eb = pose_error(ctrl, eta)
            u_r = regions.force(ctrl.regions, block(eta, 0, 3))
            k_d, _, lam, _ = gains_at(ctrl, eb)
            tanh_terms = k_d * jnp.tanh(lam * eb)
            if integral:
                tanh_terms = tanh_terms + xc
            return jnp.stack(_add_to_position_rows(u_r, tanh_terms))

        u = fence(u_fn, token)
        tau = fence(
            lambda: (
                grav() - kinematics.jacobian_transpose_apply(eta, u, tr) - columns(g.k_nu, nu) * nu
            ),
            token,
        )
    return tau, filter_rate(ctrl, eta, zf)


def filter_rate(ctrl: Controller, eta: jax.Array, zf: jax.Array) -> jax.Array:
    """zf' = -alpha K_filt eps, (6, *batch): the filter state's derivative (eta the measured
    pose)."""
    g = ctrl.gains
    eps = filtered_error(ctrl, eta, zf)
    return -g.alpha * columns(g.k_filt, eps) * eps


def compensation_rate(
    ctrl: Controller,
    model: Vehicle,
    eta: jax.Array,
    xc: jax.Array | None,
    tr: kinematics.Trig | None = None,
) -> jax.Array | None:
    """The compensation state's derivative (``compensation.rate``) from the measured pose eta
    (6, *batch); None without compensation."""
    if ctrl.comp is None:
        return None
    eb = pose_error(ctrl, eta)
    s = jnp.tanh(columns(ctrl.gains.lam, eb) * eb)
    return compensation.rate(ctrl.comp, model, eta, s, xc, tr, ctrl.eta_d)


def _add_to_position_rows(f3: jax.Array, u6: jax.Array) -> tuple:
    """The six rows of ``u6`` (6, *batch) with ``f3`` (3, *batch) added to the first three."""
    f, u = rows(f3), rows(u6)
    return (f[0] + u[0], f[1] + u[1], f[2] + u[2], u[3], u[4], u[5])
