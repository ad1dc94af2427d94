"""Monitors: running statistics folded into a rollout's scan carry (``auvjax.rollouts.Monitor``).

Settling times, the V check of Theorem 1 and the torque chatter need every integration step, so
they are computed on the fly and only a decimated trajectory has to be stored. Each monitor is a
pair of pure functions; the definitions they implement are in :mod:`auvjax.analysis.statistics`.
Monitors are static arguments of jitted rollouts: the cached constructors return the same object
for equal arguments, so a rollout is not recompiled.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax.rollouts import Monitor, Sample


class SettleState(NamedTuple):
    """Times since which a condition has held without a break (``inf`` while it does not hold).

    ball: () pose error in the tolerance ball.  axes: (6,) each |eb_i| within its tolerance.
    region: () position in the target set.
    """

    ball: jax.Array
    axes: jax.Array
    region: jax.Array


def _since(t_in: jax.Array, inside: jax.Array, t: jax.Array) -> jax.Array:
    # t_in stays at the first time of the current unbroken run inside, and resets on leaving
    return jnp.where(inside, jnp.minimum(t_in, t), jnp.inf)


def _in_ball(eb: jax.Array, pos_tol: float, ang_tol: float) -> tuple[jax.Array, jax.Array]:
    """(squared position error, inside the tolerance ball) of the pose error ``eb`` (6,)."""
    d2 = eb[0] * eb[0] + eb[1] * eb[1] + eb[2] * eb[2]
    return d2, (d2 <= pos_tol * pos_tol) & jnp.all(jnp.abs(eb[3:]) <= ang_tol)


@functools.lru_cache(maxsize=64)
def ball_monitor(eta_d: tuple[float, ...], pos_tol: float, ang_tol: float) -> Monitor:
    """Monitor of the settling time alone: the time since which the pose has stayed inside the
    tolerance ball (``inf`` while outside; :class:`SettleState`'s ``ball``). Cached, as
    :func:`settle_monitor`."""
    target = np.asarray(eta_d, float)

    def init(s: Sample) -> jax.Array:
        return jnp.full_like(s.t, jnp.inf)

    def update(t_in: jax.Array, s: Sample, w) -> jax.Array:
        _, inside = _in_ball(s.eta - jnp.asarray(target, s.eta.dtype), pos_tol, ang_tol)
        return _since(t_in, inside, s.t)

    return Monitor(init, update)


@functools.lru_cache(maxsize=64)
def settle_monitor(
    eta_d: tuple[float, ...],
    pos_tol: float,
    ang_tol: float,
    r1: float,
    r2: float,
    inner: str = "printed",
) -> Monitor:
    """Monitor of settling times (definitions: :mod:`auvjax.analysis.statistics`). Its final
    state is a :class:`SettleState` whose entries are the settling times (``inf`` = not settled).

    eta_d: target pose (6 floats); pos_tol m; ang_tol rad; r1, r2 m the paper's sphere radii and
    ``inner`` its inner-region form (they define the target set). Cached, so equal arguments give
    the same monitor object and a jitted rollout is not recompiled.
    """
    target = np.asarray(eta_d, float)
    tol = np.array([pos_tol] * 3 + [ang_tol] * 3)

    def init(s: Sample) -> SettleState:
        inf = jnp.full_like(s.t, jnp.inf)
        return SettleState(inf, jnp.full((6,), jnp.inf, s.t.dtype), inf)

    def update(state: SettleState, s: Sample, w) -> SettleState:
        eb = s.eta - jnp.asarray(target, s.eta.dtype)
        d2, in_ball = _in_ball(eb, pos_tol, ang_tol)
        in_axes = jnp.abs(eb) <= jnp.asarray(tol, s.eta.dtype)
        in_region = d2 <= r1 * r1
        if inner == "repulsive":
            in_region = in_region & (d2 >= r2 * r2)
        return SettleState(
            _since(state.ball, in_ball, s.t),
            _since(state.axes, in_axes, s.t),
            _since(state.region, in_region, s.t),
        )

    return Monitor(init, update)


class VCheckState(NamedTuple):
    """v0 () V at t = 0; prev () last V; count () int steps with V(k+1) - V(k) > tolerance;
    sched: the last sample's ``Sample.sched`` (None without a gain schedule)."""

    v0: jax.Array
    prev: jax.Array
    count: jax.Array
    sched: tuple | None = None


@functools.lru_cache(maxsize=16)
def v_check_monitor(v_rtol: float, v_atol: float = 0.0) -> Monitor:
    """Monitor counting steps whose V increase exceeds ``v_rtol * max(V(0), 1) + v_atol``.

    With a gain schedule (``Sample.sched``) a step's increase is first reduced by what the gains'
    change allows, sum over gains of dV/dg (g(k+1) - g(k)) with dV/dg the mean of its two ends
    (the trapezoid in g: exact where dV/dg is linear in g over the step, so a gain's kink at a
    knot costs nothing); V must not rise beyond that (docs/schedules.md).

    Cached on its (float) arguments. Inside a jitted function whose ``v_atol`` depends on traced
    gains use :func:`v_check_monitor_traced` (see :func:`settling_monitors_of`).
    """
    return v_check_monitor_traced(v_rtol, v_atol)


def v_check_monitor_traced(v_rtol: float, v_atol: Any) -> Monitor:
    """:func:`v_check_monitor` with ``v_atol`` any scalar, a tracer included (not cached)."""

    def init(s: Sample) -> VCheckState:
        return VCheckState(s.v, jnp.full_like(s.v, jnp.inf), jnp.zeros((), jnp.int32), s.sched)

    def update(state: VCheckState, s: Sample, w) -> VCheckState:
        tol = v_rtol * jnp.maximum(state.v0, 1.0) + v_atol
        rise = s.v - state.prev
        if s.sched is not None:
            (g0, d0), (g1, d1) = state.sched, s.sched
            rise = rise - jnp.sum(0.5 * (d0 + d1) * (g1 - g0))
        bad = rise > tol
        return VCheckState(state.v0, s.v, state.count + bad.astype(jnp.int32), s.sched)

    return Monitor(init, update)


def v_tolerance(v0: Any, v_rtol: float, v_atol: float = 0.0) -> np.ndarray:
    """The absolute V-increase tolerance used by :func:`v_check_monitor`."""
    return v_rtol * np.maximum(np.asarray(v0, float), 1.0) + v_atol


def fold(monitor: Monitor, samples: Sample, dt: float | None = None):
    """Fold a monitor over a stacked Sample (leading time axis) the way a rollout does: ``init``
    on the first sample, then ``update`` on every sample in order with trapezoidal weights.
    For checking monitors on hand-built trajectories."""
    n = samples.t.shape[0]
    first = jax.tree.map(lambda a: a[0], samples)
    if dt is None:
        dt = float(samples.t[1] - samples.t[0]) if n > 1 else 0.0
    w = jnp.full((n,), dt, samples.t.dtype).at[0].set(0.5 * dt).at[-1].set(0.5 * dt)

    def body(state, xs):
        s, wk = xs
        return monitor.update(state, s, wk), None

    state, _ = jax.lax.scan(body, monitor.init(first), (samples, w))
    return state


class MonitorSpec(NamedTuple):
    """The gain-independent part of the settling and V-check monitors: hashable, so it can be a
    static argument of a jitted rollout while the gains stay traced data. Called with a system
    (``spec(system)``, what a rollout's ``monitors`` may be) it builds the monitors inside the
    program, from the system's gains (:func:`settling_monitors_of`).

    settle: the arguments of :func:`settle_monitor`.  v_rtol: relative V tolerance.
    v_atol_per_scale: ``v_ulps * eps``; the absolute tolerance is this times S of the gains.
    extra: monitors that follow those two (hashable: the cached constructors' monitors).
    """

    settle: tuple
    v_rtol: float
    v_atol_per_scale: float
    extra: tuple = ()

    def __call__(self, system) -> tuple[Monitor, ...]:
        return (*settling_monitors_of(self, system), *self.extra)


def gain_scale(gains, schedule=None) -> jax.Array:
    """S = sum(k_d / lam + k_v / (k_filt delta)) of a :class:`~auvjax.controller.Gains` (traced
    or concrete): the size of V's log-cosh terms, which sets their rounding error. With a
    :class:`~auvjax.schedules.Schedule`, a scheduled k_d, k_v at its largest knot value and lam,
    delta at its smallest (a bound along the run)."""

    def pick(name, reduce):
        v = None if schedule is None else getattr(schedule, name)
        return getattr(gains, name) if v is None else reduce(v, axis=1)

    k_d, k_v, lam, delta = (
        pick("k_d", jnp.max),
        pick("k_v", jnp.max),
        pick("lam", jnp.min),
        pick("delta", jnp.min),
    )
    return jnp.sum(k_d / lam) + jnp.sum(k_v / (gains.k_filt * delta))


def settling_monitors_of(spec: MonitorSpec, system) -> tuple[Monitor, Monitor]:
    """(settle monitor, V-check monitor) for ``system``, built inside a jitted function: the V
    check's absolute tolerance is computed from the system's (traced) gains, so a new gain set
    of the same shapes reuses the compiled rollout."""
    atol = spec.v_atol_per_scale * gain_scale(system.ctrl.gains, system.ctrl.schedule)
    return settle_monitor(*spec.settle), v_check_monitor_traced(spec.v_rtol, atol)


class AttitudeState(NamedTuple):
    """pitch () the largest |theta| seen, rad; rate () the largest body angular speed
    sqrt(p^2 + q^2 + r^2) seen, rad/s."""

    pitch: jax.Array
    rate: jax.Array


@functools.lru_cache(maxsize=1)
def attitude_monitor() -> Monitor:
    """Monitor of the largest |pitch| and the largest angular speed over every sample: what
    Monte-Carlo verification reads to flag a member that came near the Euler singularity or
    turned too fast for its step (:mod:`auvjax.analysis.verification`)."""

    def init(s: Sample) -> AttitudeState:
        z = jnp.zeros_like(s.t)
        return AttitudeState(z, z)

    def update(state: AttitudeState, s: Sample, w) -> AttitudeState:
        w_sq = s.nu[3] * s.nu[3] + s.nu[4] * s.nu[4] + s.nu[5] * s.nu[5]
        return AttitudeState(
            jnp.maximum(state.pitch, jnp.abs(s.eta[4])), jnp.maximum(state.rate, jnp.sqrt(w_sq))
        )

    return Monitor(init, update)


class ChatterState(NamedTuple):
    """prev (6,) last force; sq (6,) running sum of (d tau)^2 / dt; t () elapsed time."""

    prev: jax.Array
    sq: jax.Array
    t: jax.Array


@functools.lru_cache(maxsize=16)
def chatter_monitor(dt: float, t_start: float = 0.0) -> Monitor:
    """Running integral of |d tau/dt|^2 per axis over consecutive steps (finite differences at
    the integration step) from ``t_start`` on; ``t`` counts the window's length.

    Final ``sqrt(sq / t)`` is the RMS of the force's rate of change, N/s and N m/s. A window
    after the transient (the study uses the second half of the horizon) measures the chatter that
    the sensor noise causes rather than the approach manoeuvre.
    """
    return chatter_monitor_traced(dt, t_start)


def chatter_monitor_traced(dt: Any, t_start: float = 0.0) -> Monitor:
    """:func:`chatter_monitor` with ``dt`` any scalar, a tracer included (not cached)."""

    def init(s):
        return ChatterState(s.tau, jnp.zeros_like(s.tau), jnp.zeros_like(s.t))

    def update(state, s, w):
        d = s.tau - state.prev
        on = s.t > t_start
        return ChatterState(
            s.tau, state.sq + jnp.where(on, d * d / dt, 0.0), state.t + jnp.where(on, w, 0.0)
        )

    return Monitor(init, update)


@functools.lru_cache(maxsize=16)
def tail_error_monitor(
    eta_d: tuple[float, ...], pos_tol: float, ang_tol: float, t_from: float
) -> Monitor:
    """Monitor of the largest normalised squared pose error over the samples at ``t >= t_from``:
    ``max(|p - p_d|^2 / pos_tol^2, max_i (eb_i / ang_tol)^2)`` over the angles i (0 before
    ``t_from``). It is <= 1 exactly when every such sample is in the tolerance ball (the
    settling-time condition of :func:`settle_monitor` over that window), and continuous in the
    start, so its logarithm is the smooth margin of ``auvjax basin``'s Newton steps (no square
    root: no NaN gradient at zero error). Cached, as :func:`settle_monitor`."""
    target = np.asarray(eta_d, float)

    def init(s: Sample) -> jax.Array:
        return jnp.zeros_like(s.t)

    def update(worst: jax.Array, s: Sample, w) -> jax.Array:
        eb = s.eta - jnp.asarray(target, s.eta.dtype)
        d2, _ = _in_ball(eb, pos_tol, ang_tol)
        e2 = jnp.maximum(d2 / (pos_tol * pos_tol), jnp.max(eb[3:] * eb[3:]) / (ang_tol * ang_tol))
        return jnp.where(s.t >= t_from, jnp.maximum(worst, e2), worst)

    return Monitor(init, update)
