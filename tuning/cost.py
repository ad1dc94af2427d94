"""The tuning cost (docs/tuning.md), computed as a rollout Monitor so nothing per step is stored.

For one initial pose and horizon ``T`` the cost is::

    J = w_error  * (2 / T^2) * int_0^T t * sum_i (eb_i(t) / s_e,i)^2 dt
      + w_torque * (1 / T)   * int_0^T sum_i ((tau_i(t) - g_model,i(eta(t))) / s_tau,i)^2 dt

* Convergence term: the time-weighted (ITSE-like) squared pose error. The weight ``t`` discounts the
  initial transient, which no gain can remove (the vehicle starts metres away), and charges the
  error that lingers; ``2 / T^2`` makes the weight ``2 t / T^2`` integrate to one over ``[0, T]``,
  so the term is a weighted *mean* of the scaled squared error (a constant error ``e`` gives
  ``|e / s_e|^2``) and does not change with the horizon or ``dt``. It is squared, not absolute, so
  the cost is smooth at ``eb = 0``. ``s_e`` makes metres and radians commensurate.
* Torque term: the mean square of the control effort beyond gravity compensation,
  ``tau - g_model(eta)`` (the compensation is needed whatever the gains), scaled per axis by
  ``s_tau`` (N, N m), normalised by ``T`` so it too is a time average.

With ``effort = "thrust"`` (a thruster layout is needed) the effort term charges the thrusters
instead of an ideal actuator's force, and a saturation term is added::

    + w_torque     * (1 / T) * int sum_i (f_i(t) / f_lim,i)^2 dt
    + w_saturation * (1 / T) * int sum_i (f_i(t) / f_lim,i)^(2 SATURATION_POWER) dt

where ``f = B^+ tau`` are the least-norm thrusts of the force that acted and ``f_lim,i`` the
larger of thruster i's two limits. The high power is a smooth count of thruster-seconds spent near
a limit (a thruster at its limit adds one per second, one at half its limit adds 0.4 %), so the
term reads as the fraction of the horizon the thrusters spend saturated, summed over thrusters.

With ``w_divergence > 0`` a smooth penalty on the approach to divergence is added::

    + w_divergence * (1 / T) * int (theta(t) / theta_lim)^(2 DIVERGENCE_POWER) dt

``theta`` the pitch and ``theta_lim`` the rollout's divergence limit
(``auvjax.kinematics.PITCH_LIMIT``, just below pi/2, where the Euler kinematics is singular). It
is negligible while the pitch stays in the pose set's range (|theta| = 0.45 rad gives 5e-5 per
second) and steep near the limit (a pitch of 1.3 rad gives 0.25 per second), so the gradient sees
a member approaching divergence before it diverges. With the default ``w_divergence = 0`` the term
is not computed at all and the cost is as above.

Integrals use the rollout's trapezoid weights. A diverged member (non-finite state or pitch at the
singularity) costs ``divergence_cost`` instead, a finite constant: the batch mean stays finite, and
the optimiser computes that member's gradient as zero rather than NaN (see ``optimize``). That
zero gradient is why the penalty exists: a member that has diverged tells the gains nothing, one
that approaches the limit does.
``g_model`` is the controller's model vehicle, captured when the monitor is built (it is the
nominal vehicle in every study here, including robust tuning, where only the plant varies).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from auvjax.analysis import monitors
from auvjax.closed_loop import System, initial_state
from auvjax.config.sections import Settle, Sim as SimTable
from auvjax.dynamics import restoring
from auvjax.kinematics import PITCH_LIMIT
from auvjax.layout import sum_rows
from auvjax.rollouts import Monitor, Sample, Sim, rollout


class CostSettings(NamedTuple):
    """Static settings of the cost (hashable: plain floats, ints and tuples), built by
    :func:`settings_of` from the config's tables (each value is defined there once).

    t_final: T, s.  dt: step, s.  method: integrator.  segment: steps per checkpointed segment.
    w_error, w_torque: weights.  error_scale: (6,) m, m, m, rad, rad, rad.  torque_scale: (6,)
    N, N, N, N m, N m, N m.  divergence_cost: cost of a diverged member.  w_divergence: weight of
    the smooth penalty on the pitch's approach to the divergence limit (0: off, the term is not
    computed).  effort: "torque" (the force beyond gravity compensation) or "thrust" (the thrusts
    and their saturation, see the module docstring).  w_saturation: weight of the saturation
    term (effort "thrust" only).  pos_tol (m), ang_tol (rad): the settling tolerances of
    ``[settle]``.  rtol, atol: tolerances of an adaptive ``method`` (``[sim]``'s; no effect on
    the fixed-step methods).
    """

    t_final: float
    dt: float
    method: str
    segment: int
    w_error: float
    w_torque: float
    error_scale: tuple
    torque_scale: tuple
    divergence_cost: float
    w_divergence: float
    effort: str
    w_saturation: float
    pos_tol: float
    ang_tol: float
    rtol: float
    atol: float

    @property
    def n_steps(self) -> int:
        """Integration steps of the horizon, t_final / dt."""
        return round(self.t_final / self.dt)

    def sim(self, for_gradient: bool, checkpoint: bool = False) -> Sim:
        """The rollouts' :class:`~auvjax.rollouts.Sim`: this integrator and its tolerances; the
        form for gradients or the stage loop (``for_gradient``); ``checkpoint``: segments of
        ``segment`` steps rematerialised under reverse mode."""
        return Sim(
            method=self.method,
            rtol=self.rtol,
            atol=self.atol,
            save_every=self.segment if checkpoint else 1,
            checkpoint=checkpoint,
            for_gradient=for_gradient,
        )


def settings_of(cost, settle=None, sim=None) -> CostSettings:
    """CostSettings of a ``[tuning.cost]`` table, the scenario's ``[settle]`` table (its
    ``pos_tol``, ``ang_tol``) and its ``[sim]`` table (``rtol``, ``atol`` of an adaptive
    ``tuning.cost.method``); None: those tables' defaults."""
    settle = Settle() if settle is None else settle
    sim = SimTable() if sim is None else sim
    return CostSettings(
        **{f.name: getattr(cost, f.name) for f in dataclasses.fields(cost)},
        pos_tol=settle.pos_tol,
        ang_tol=settle.ang_tol,
        rtol=sim.rtol,
        atol=sim.atol,
    )


#: Power of the saturation term: ``(f / f_lim)^(2 SATURATION_POWER)``.
SATURATION_POWER = 4
#: Power of the divergence penalty: ``(theta / PITCH_LIMIT)^(2 DIVERGENCE_POWER)``.
DIVERGENCE_POWER = 4


def divergence_ratio(eta: jax.Array) -> jax.Array:
    """``theta / PITCH_LIMIT`` (*batch): the pitch of the poses ``eta`` (6, *batch) over the
    rollout's divergence limit (``auvjax.kinematics.PITCH_LIMIT``)."""
    return eta[4] / PITCH_LIMIT


def divergence_integrand(eta: jax.Array) -> jax.Array:
    """``(theta / PITCH_LIMIT)^(2 DIVERGENCE_POWER)`` (*batch), the penalty's integrand."""
    r = divergence_ratio(eta)
    return (r * r) ** DIVERGENCE_POWER


class Terms(NamedTuple):
    """Running integrals: error () = int t |eb/s_e|^2 dt, torque () = int |(tau-g)/s_tau|^2 dt
    (effort "thrust": int |f/f_lim|^2 dt), saturation () = int sum (f/f_lim)^8 dt (0 for effort
    "torque"), divergence () = int (theta/theta_lim)^8 dt (0 when w_divergence = 0)."""

    error: jax.Array
    torque: jax.Array
    saturation: jax.Array = 0.0
    divergence: jax.Array = 0.0


def combine(cs: CostSettings, terms: Terms) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(error, effort, divergence) terms of the cost from the monitor's integrals, weighted and
    normalised (the module docstring); their sum is the cost of a member that did not diverge.
    The effort term includes the saturation term (effort "thrust"); the divergence term is
    zero when ``w_divergence = 0``."""
    t_final = cs.n_steps * cs.dt
    err = cs.w_error * 2.0 / t_final**2 * terms.error
    tq = cs.w_torque / t_final * terms.torque
    if cs.effort == "thrust":
        tq = tq + cs.w_saturation / t_final * terms.saturation
    pen = jnp.zeros_like(err)
    if cs.w_divergence:
        pen = cs.w_divergence / t_final * terms.divergence
    return err, tq, pen


def thrust_ratio(thrusters, tau: jax.Array) -> jax.Array:
    """``B^+ tau / f_lim`` (n, *batch): the least-norm thrusts of the force tau (6, *batch)
    over each thruster's larger limit."""
    f_lim = jnp.maximum(jnp.abs(thrusters.f_min), jnp.abs(thrusters.f_max))
    f = jnp.einsum("ij,j...->i...", thrusters.b_pinv, tau)
    return f / f_lim.reshape(f_lim.shape + (1,) * (tau.ndim - 1))


def cost_monitor(eta_d: jax.Array, model, cs: CostSettings, thrusters=None) -> Monitor:
    """Monitor folding in the integrals of the cost (see the module docstring).

    eta_d: (6,) target pose.  model: the controller's model vehicle (for g_model).  thrusters:
    the layout charged by effort "thrust" (``auvjax.actuators.Thrusters``; needed then).
    """
    dtype = eta_d.dtype
    inv_e = 1.0 / jnp.asarray(cs.error_scale, dtype)
    inv_t = 1.0 / jnp.asarray(cs.torque_scale, dtype)
    if cs.effort == "thrust" and thrusters is None:
        raise ValueError("tuning.effort: 'thrust' needs a thruster layout (actuators.thrusters)")

    def init(s: Sample) -> Terms:
        z = jnp.zeros((), s.t.dtype)
        return Terms(z, z, z, z)

    def update(state: Terms, s: Sample, w: jax.Array) -> Terms:
        e = (s.eta - eta_d) * inv_e
        if cs.effort == "thrust":
            u = thrust_ratio(thrusters, s.tau)
            u2 = u * u
            sat = sum_rows(u2**SATURATION_POWER)
        else:
            u = (s.tau - restoring(model, s.eta)) * inv_t
            u2, sat = u * u, jnp.zeros_like(s.t)
        div = state.divergence
        if cs.w_divergence:  # static: the default cost computes nothing more
            div = div + w * divergence_integrand(s.eta)
        return Terms(
            state.error + w * s.t * sum_rows(e * e),
            state.torque + w * sum_rows(u2),
            state.saturation + w * sat,
            div,
        )

    return Monitor(init, update)


def settle_monitor(eta_d: jax.Array, cs: CostSettings) -> Monitor:
    """Monitor of the settling time: the first time from which the pose stays inside the
    ``[settle]`` tolerance ball (``inf``: outside at the horizon), as the Monte Carlo defines it
    (:func:`auvjax.analysis.monitors.ball_monitor`)."""
    return monitors.ball_monitor(tuple(float(v) for v in eta_d), cs.pos_tol, cs.ang_tol)


class MemberResult(NamedTuple):
    """One rollout's cost and report figures.

    cost: () penalised cost.  error, torque: () the two weighted, normalised terms (finite, also
    for a diverged member, whose state was frozen); with ``w_divergence > 0`` the cost of a
    member that did not diverge is their sum plus the divergence penalty.  diverged: () bool.
    settle_time: () s, the settling time (``inf``: not settled by the horizon).
    settled: () bool, inside the tolerance from settle_time on and not diverged.
    peak_tau: (6,) max |tau|.
    """

    cost: jax.Array
    error: jax.Array
    torque: jax.Array
    diverged: jax.Array
    settle_time: jax.Array
    settled: jax.Array
    peak_tau: jax.Array


def member(
    system: System,
    eta0: jax.Array,
    cs: CostSettings,
    cost_mon: Monitor,
    settle_mon: Monitor,
    checkpoint: bool = True,
    for_gradient: bool = True,
) -> MemberResult:
    """Roll one closed loop out from rest at ``eta0`` (6,) and return its cost and figures.

    ``eta0`` may also be a batch-last batch (6, M) of the ideal closed loop (``auvjax.layout``),
    with gains per member (``params.apply_members``); every field then has a trailing member
    axis. ``for_gradient`` picks the rollout's program form (``auvjax.rollouts.rollout``): the
    form written out for reverse mode, or the stage loop, which compiles faster and serves plain
    evaluation and forward-mode tangents.

    No trajectory is stored. ``checkpoint=True`` (for reverse mode) rematerialises the scan per
    segment of ``cs.segment`` steps, so reverse-mode memory grows with ``n_steps / segment``, not
    with ``n_steps``. Forward mode and plain evaluation keep nothing per step anyway and use
    ``checkpoint=False``: one scan of single steps, a smaller program that compiles faster and
    computes the same numbers.
    """
    x0 = initial_state(system, eta0)
    _, summ = rollout(
        system,
        x0,
        cs.dt,
        cs.n_steps,
        sim=cs.sim(for_gradient, checkpoint),
        store=False,
        monitors=(cost_mon, settle_mon),
    )
    terms, settle_time = summ.monitors
    err, tq, pen = combine(cs, terms)
    raw = err + tq + pen if cs.w_divergence else err + tq
    bad = summ.diverged | ~jnp.isfinite(raw)
    # double where: the unselected branch must not carry a non-finite value into the gradient
    safe = jnp.where(bad, jnp.zeros_like(raw), raw)
    cost = jnp.where(bad, jnp.asarray(cs.divergence_cost, raw.dtype), safe)
    settled = (~summ.diverged) & jnp.isfinite(settle_time)
    return MemberResult(cost, err, tq, summ.diverged, settle_time, settled, summ.peak_tau)


class Residuals(NamedTuple):
    """The cost as a sum of squares: ``cost = sum(r**2)`` for a member that did not diverge.

    r: (n_steps + 1, 12, *batch) weighted residuals per sample: rows 0-5 the convergence term's
    ``sqrt(w_error 2 w_k t_k / T^2) eb_i / s_e,i``, rows 6-11 the effort term's
    ``sqrt(w_torque w_k / T) (tau_i - g_i) / s_tau,i`` (``w_k`` the trapezoid weight of sample
    k), zero for a diverged member. Effort "thrust": (n_steps + 1, 6 + 2 n, *batch), the
    effort rows ``sqrt(w_torque w_k / T) u_i`` and the saturation rows
    ``sqrt(w_saturation w_k / T) u_i^SATURATION_POWER`` of the n thrusters, ``u = f / f_lim``.
    With ``w_divergence > 0`` one more row, ``sqrt(w_divergence w_k / T) r^DIVERGENCE_POWER``,
    ``r = theta / PITCH_LIMIT`` (:func:`divergence_ratio`).
    diverged: (*batch) bool (its cost is ``divergence_cost``).
    """

    r: jax.Array
    diverged: jax.Array


def residuals(system: System, eta0: jax.Array, cs: CostSettings) -> Residuals:
    """The residuals of one rollout from rest at ``eta0`` (6,) or (6, M) batch-last: the same
    samples and trapezoid weights as the monitor's integrals (the module docstring), stored
    instead of summed, so that the cost's Gauss-Newton matrix ``J^T J`` can be formed from
    their tangents. The trajectory is stored (``store=True``), nothing else differs."""
    x0 = initial_state(system, eta0)
    traj, summ = rollout(system, x0, cs.dt, cs.n_steps, sim=cs.sim(for_gradient=False))
    dtype = eta0.dtype
    n, t_final = cs.n_steps, cs.n_steps * cs.dt
    k = jnp.arange(n + 1, dtype=dtype)
    w = jnp.where((k == 0) | (k == n), 0.5 * cs.dt, cs.dt)
    extra = (1,) * (eta0.ndim - 1)
    sw_e = jnp.sqrt(cs.w_error * 2.0 / t_final**2 * w * k * cs.dt).reshape((n + 1, 1) + extra)
    sw_t = jnp.sqrt(cs.w_torque / t_final * w).reshape((n + 1, 1) + extra)
    inv_e = (1.0 / jnp.asarray(cs.error_scale, dtype)).reshape((1, 6) + extra)
    inv_t = (1.0 / jnp.asarray(cs.torque_scale, dtype)).reshape((1, 6) + extra)
    eta_d = system.ctrl.eta_d.reshape((1, 6) + extra)
    if cs.effort == "thrust":
        u = jax.vmap(lambda tau: thrust_ratio(system.actuator.thrusters, tau))(traj.tau)
        sw_s = jnp.sqrt(cs.w_saturation / t_final * w).reshape((n + 1, 1) + extra)
        effort = [sw_t * u, sw_s * u**SATURATION_POWER]
    else:
        g = jax.vmap(lambda e: restoring(system.model, e))(traj.eta)
        effort = [sw_t * (traj.tau - g) * inv_t]
    if cs.w_divergence:
        sw_d = jnp.sqrt(cs.w_divergence / t_final * w).reshape((n + 1, 1) + extra)
        ratio = jax.vmap(divergence_ratio)(traj.eta)[:, None]
        effort.append(sw_d * ratio**DIVERGENCE_POWER)
    r = jnp.concatenate([sw_e * (traj.eta - eta_d) * inv_e, *effort], axis=1)
    bad = summ.diverged | ~jnp.all(jnp.isfinite(r), axis=(0, 1))
    # double where: a diverged member's frozen residuals must carry no tangent
    r = jnp.where(bad, jnp.zeros_like(r), r)
    return Residuals(r, bad)
