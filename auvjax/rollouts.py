"""Rollouts: one ``lax.scan`` over time of a fixed-step integrator applied to the closed loop.

The scan carry holds the closed-loop state, the step index, the divergence flag and the states of
the monitors (running statistics computed on the fly, so a long rollout need not be stored). The
stacked scan outputs are the (optionally decimated) trajectory.

A monitor is a pair of pure functions ``Monitor(init, update)``: ``init(sample)`` gives its state
from a template sample, ``update(state, sample, w)`` folds in one sample, where ``w`` is the
sample's trapezoidal quadrature weight (dt/2 at both ends, dt inside), so integrals come out as
``sum w * value`` and extrema ignore ``w``. Every step's start sample and the final sample are seen.

Discrete parts of the closed loop (``State.held``: sensor sampling with zero-order hold, noise
draws, Gauss-Markov current increments) are updated here, between integration steps: the sensor
samples at the start of step k, the integrator then sees the held values as constants, and the
current advances to its value at step k + 1. Without a sensor or a current there is no ``held``
and the step is the ideal closed loop's. A disturbance over time (``System.disturbance``) is
evaluated at the start of step k and held over it in the same way.

A rollout also runs a whole batch at once: a state with component axis first and the batch last
(eta (6, N), thrust (n, N), held measurement (6, N), current (3, N), PRNG keys (2, N); see
``layout``). Every stage is then elementwise over the batch, the fastest form on CPU
(``batch.rollout_batch`` uses it for every closed loop with one shared system): the thruster
allocation solves its small systems written out, the sensor and the current draw from each
member's own key (``layout.per_member``), so a member's noise is that of its one-vehicle
rollout. The results keep that layout (every leaf ends with the batch axis, ``t`` included) and
equal those of one-vehicle rollouts to round-off (docs/realistic-performance.md). Monitors are
still written for one vehicle: the rollout maps them over the batch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from auvjax import controller, currents, dynamics, integrators, kinematics, sensing
from auvjax.closed_loop import State, System, project, rhs
from auvjax.layout import Token, batch_shape
from auvjax.lyapunov import lyapunov, lyapunov_adaptive, schedule_terms

#: The two ways a rollout is differentiated: reverse mode (``jax.grad`` through the checkpointed
#: scan) and forward mode (``jax.jacfwd``, one tangent per unknown).
GRAD_MODES = ("reverse", "forward")

#: The right-hand side as its own jitted function: traced once per rollout trace (not once per
#: Runge-Kutta stage), and its transformed versions (vmap, jvp, linearisation) are cached the same
#: way. XLA inlines the call: the same arithmetic (its fusion may move results by round-off).
_rhs = jax.jit(rhs)


class Sample(NamedTuple):
    """What a rollout reports at one instant: t (), eta (6,), nu (6,), tau (6,) body control force,
    eps (6,) filtered error, v () Lyapunov function (V of Theorem 1; with adaptive compensation
    the adaptive loop's W, ``lyapunov.lyapunov_adaptive``); current (3,) the NED ocean current
    acting during the step that starts here, m/s (None without a current); quat (4,) the attitude's
    unit quaternion [w, x, y, z] in quaternion attitude (None in Euler attitude); comp: the
    compensation state (``closed_loop.State.comp``; None without compensation); sched: with a gain
    schedule, ``lyapunov.schedule_terms`` at this instant, (gains, dV/dgains) each (4, 6) (None
    without one), which the V check needs (docs/schedules.md)."""

    t: jax.Array
    eta: jax.Array
    nu: jax.Array
    tau: jax.Array
    eps: jax.Array
    v: jax.Array
    current: jax.Array | None = None
    quat: jax.Array | None = None
    comp: jax.Array | None = None
    sched: tuple | None = None


class Monitor(NamedTuple):
    """Running statistic: ``init(sample) -> state``, ``update(state, sample, w) -> state``.

    ``w`` () is the sample's trapezoidal weight in s (dt/2 at both ends, dt inside), so
    ``sum w * value`` integrates over time; the state is any pytree carried by the scan.
    """

    init: Callable[[Sample], Any]
    update: Callable[[Any, Sample, jax.Array], Any]


@dataclasses.dataclass(frozen=True)
class Sim:
    """How a rollout integrates and what its program keeps: static and hashable, built once
    (from a config's ``[sim]``: ``auvjax.config.sim_of``) and passed to every rollout.

    method: integrator (``integrators.METHODS``).  rtol, atol: tolerances of an adaptive
    ``method`` (``integrators.adaptive``), which integrates each step of ``dt`` in as many
    substeps as they need; no effect on the fixed-step methods.  save_every: a stored sample
    every n steps (the final time always).  checkpoint: rematerialise each saved segment, and
    each step within it, under reverse-mode differentiation (memory grows with the segments
    plus one segment's steps).  for_gradient: the program's form (None: as ``checkpoint``):
    True writes RK4's stages out and fences by value (``integrators.rk4_unrolled``,
    ``layout.Token``), which compiles more slowly but differentiates faster; False runs the
    stages as a loop, which compiles and evaluates faster.
    """

    method: str = "rk4"
    rtol: float = integrators.DEFAULT_RTOL
    atol: float = integrators.DEFAULT_ATOL
    save_every: int = 1
    checkpoint: bool = False
    for_gradient: bool | None = None

    def __post_init__(self):
        if self.method not in integrators.METHODS:
            raise ValueError(
                f"method: expected one of {', '.join(integrators.METHODS)}, got {self.method!r}"
            )
        tolerances = [v for v in (self.rtol, self.atol) if isinstance(v, (int, float))]
        if not all(v > 0 for v in tolerances):  # traced tolerances (one program for many) pass
            raise ValueError(f"rtol, atol: must be positive, got {self.rtol}, {self.atol}")
        if self.save_every < 1:
            raise ValueError(f"save_every: must be >= 1, got {self.save_every}")

    @property
    def grad_form(self) -> bool:
        """Whether the program takes the form written out for gradients."""
        return self.checkpoint if self.for_gradient is None else bool(self.for_gradient)


#: The default :class:`Sim`: RK4, every step stored, no checkpointing.
DEFAULT_SIM = Sim()


class Summary(NamedTuple):
    """Per-rollout results that need no stored trajectory.

    diverged: () bool, non-finite state or (Euler attitude only) |theta| >= PITCH_LIMIT at some
    step (the state is then frozen at the last good value).  diverged_step: () int, first bad
    step, -1 if none.
    v_max_increase: () largest V(k+1) - V(k) between consecutive steps (W's with adaptive
    compensation).  peak_tau: (6,) max |tau|.
    final: the final Sample.  monitors: tuple of the extra monitors' final states.
    """

    diverged: jax.Array
    diverged_step: jax.Array
    v_max_increase: jax.Array
    peak_tau: jax.Array
    final: Sample
    monitors: tuple


def _v_increase_monitor() -> Monitor:
    def init(s):
        # prev = +inf so the first update (the same sample again) cannot count as an increase
        return (jnp.full_like(s.v, jnp.inf), jnp.full_like(s.v, -jnp.inf))

    def update(state, s, w):
        prev, worst = state
        return (s.v, jnp.maximum(worst, s.v - prev))

    return Monitor(init, update)


def _peak_tau_monitor() -> Monitor:
    return Monitor(lambda s: jnp.zeros_like(s.tau), lambda m, s, w: jnp.maximum(m, jnp.abs(s.tau)))


def _finite(x: State) -> jax.Array:
    """Per member: every component of every leaf finite (leaves are component-first)."""
    ok = [jnp.all(jnp.isfinite(leaf), axis=0) for leaf in jax.tree.leaves(x)]
    out = ok[0]
    for o in ok[1:]:
        out = out & o
    return out


def _per_member(mon: Monitor, n_batch: int) -> Monitor:
    """A one-vehicle monitor mapped over ``n_batch`` trailing batch axes of its state and
    sample (the quadrature weight is shared)."""
    init, update = mon.init, mon.update
    for _ in range(n_batch):
        init = jax.vmap(init, in_axes=-1, out_axes=-1)
        update = jax.vmap(update, in_axes=(-1, -1, None), out_axes=-1)
    return Monitor(init, update)


def _sample(system: System, m: jax.Array, t: jax.Array, batch, x: State, tau) -> Sample:
    """The :class:`Sample` of state ``x`` at time ``t`` with the force ``tau`` at it; ``m`` the
    plant's M, ``batch`` the batch shape ``t`` is broadcast to."""
    eps = controller.filtered_error(system.ctrl, x.eta, x.zf)
    if system.ctrl.comp is not None and system.ctrl.comp.mode == "adaptive":
        # the adaptive loop's function W (V plus the estimation and cross terms)
        v = lyapunov_adaptive(
            system.plant, system.model, system.ctrl, x.eta, x.nu, x.zf, x.comp, m=m
        )
    else:
        v = lyapunov(system.plant, system.ctrl, x.eta, x.nu, x.zf, m=m)
    current = None if x.held is None else x.held.current
    sched = None if system.ctrl.schedule is None else schedule_terms(system.ctrl, x.eta, x.zf)
    return Sample(
        jnp.broadcast_to(t, batch), x.eta, x.nu, tau, eps, v, current, x.quat, x.comp, sched
    )


def _segment(inner: Callable, save_every: int, store: bool) -> Callable:
    """One scan step of a rollout: ``save_every`` calls of ``inner`` (one step, checkpointed or
    not), giving the segment's first sample where ``store``."""

    def segment(carry, _):
        if save_every == 1:
            carry, s = inner(carry, None)
            return carry, (s if store else None)
        if not store:
            # one loop over the segment: half the code of first-step-then-the-rest, which
            # roughly halves compile time under autodiff (same steps, same results)
            carry, _ = jax.lax.scan(lambda c, u: (inner(c, u)[0], None), carry, length=save_every)
            return carry, None
        carry, s = inner(carry, None)
        if save_every > 1:
            carry, _ = jax.lax.scan(
                lambda c, u: (inner(c, u)[0], None), carry, length=save_every - 1
            )
        return carry, (s if store else None)

    return segment


def _advancer(system: System, step_fn: Callable, f: Callable, dt: jax.Array) -> Callable:
    """``advance(x, k)`` of a rollout: one integration step of ``step_fn`` on the closed loop
    ``f(x, k)``, with the discrete parts (sensor hold, current increment) updated around it."""

    def advance(x, k):
        """(x with this step's measurement, x at k + 1, force at the step's start)."""
        if x.held is None:
            return (x, *step_fn(lambda y: f(y, k), x, dt, has_aux=True))
        held = x.held
        if system.sensor is not None:
            eta_m, nu_m = sensing.sample(
                system.sensor, held.key, k, dt, x.eta, x.nu, held.eta, held.nu
            )
            held = held._replace(eta=eta_m, nu=nu_m)
        x_next, tau = step_fn(
            lambda y: f(y._replace(held=held), k),
            x._replace(held=None),
            dt,
            True,
        )
        x = x._replace(held=held)
        if system.current is not None:
            v_next = currents.step(system.current, held.key, k, dt, held.current)
            held = held._replace(current=v_next)
        return x, x_next._replace(held=held), tau

    return advance


def _closed_loop(system: System, terms, dt: jax.Array, grad_form: bool) -> Callable:
    """``f(x, k) -> (x', tau)``: the closed loop's right-hand side at step ``k``."""

    def f(x, k):
        # the fence token (layout.fence): the step's time, a runtime scalar that stays unbatched
        # when one-vehicle rollouts are vmapped, so every layout is fenced alike; by value in
        # the form for gradients (layout.Token)
        t = k.astype(dt.dtype) * dt
        # a disturbance over time is held at the step's start (zero-order hold)
        held_t = {} if system.disturbance is None else {"t": t}
        return _rhs(system, x, terms, token=Token(t, grad_form), **held_t)

    return f


def _stepper(
    system: System, advance: Callable, sample_of: Callable, monitors: tuple, dt: jax.Array
) -> Callable:
    """``step(carry, _)`` of a rollout's scan: one step advanced (:func:`_advancer`), its start
    sampled and folded into the monitors (trapezoid weights), and a member whose next state is
    not finite (or, in Euler angles, near the singularity) frozen at its last good state, its
    step recorded. The carry: (x, k, diverged, step of divergence, monitor states)."""

    def step(carry, _):
        x, k, div, div_k, ms = carry
        x, x_next, tau = advance(x, k)
        x_next = project(system, x_next)
        s = sample_of(k, x, tau)
        w = jnp.where(k == 0, 0.5 * dt, dt)
        ms = tuple(mon.update(st, s, w) for mon, st in zip(monitors, ms, strict=True))
        bad = ~_finite(x_next)
        if system.attitude == "euler":
            bad = bad | kinematics.near_singular(x_next.eta)
        keep = bad | div
        x_next = jax.tree.map(lambda a, b: jnp.where(keep, a, b), x, x_next)
        div_k = jnp.where(bad & ~div, k + 1, div_k)
        return (x_next, k + 1, div | bad, div_k, ms), s

    return step


def rollout(
    system: System,
    x0: State,
    dt: float,
    n_steps: int,
    *,
    sim: Sim = DEFAULT_SIM,
    store: bool = True,
    monitors: tuple[Monitor, ...] | Callable[[System], tuple[Monitor, ...]] = (),
) -> tuple[Sample | None, Summary]:
    """Simulate one closed loop for ``n_steps`` steps of ``dt`` seconds from ``x0``, integrated
    as ``sim`` says (:class:`Sim`).

    Returns ``(trajectory, summary)``. ``trajectory`` is a Sample with a leading time axis of
    ``n_steps // sim.save_every + 1`` entries at t = 0, save_every*dt, ..., n_steps*dt (the
    final time is always included), or None when ``store=False``. ``n_steps`` must be a multiple
    of ``sim.save_every``. ``monitors``: running statistics folded in (:class:`Monitor`), or a
    function of the system that builds them (so that monitors of traced gains are built inside
    the program that traces them; hashable, as it is static). ``n_steps``, ``sim``, ``store``
    and ``monitors`` are static.
    In quaternion attitude (``System.attitude``) the quaternion is renormalised after every step
    and ``eta``'s angles are recomputed from it (``closed_loop.project``); a member then counts as
    diverged only where its state is non-finite.

    x0: one vehicle's state (eta (6,)), or a batch with the batch axes last (eta (6, N), every
    other leaf likewise); every output leaf then ends with the batch axes (``t`` is broadcast).
    """
    save_every, checkpoint, grad_form = sim.save_every, sim.checkpoint, sim.grad_form
    if n_steps < 1 or n_steps % save_every:
        raise ValueError(
            f"save_every: n_steps ({n_steps}) must be a positive multiple of "
            f"save_every ({save_every})"
        )
    if callable(monitors):
        monitors = monitors(system)
    batch = batch_shape(x0.eta)
    # for gradients: the stages written out and the fences by value, the fast form to
    # differentiate (integrators.rk4_unrolled, layout.Token)
    step_fn = integrators.get(
        sim.method, unrolled=grad_form, rtol=sim.rtol, atol=sim.atol, reverse=checkpoint
    )
    terms = dynamics.inertia_terms(system.plant)
    m = terms.m_rb + system.plant.m_a
    dt = jnp.asarray(dt, x0.eta.dtype)
    all_monitors = (_v_increase_monitor(), _peak_tau_monitor()) + tuple(monitors)
    all_monitors = tuple(_per_member(mon, len(batch)) for mon in all_monitors)

    f = _closed_loop(system, terms, dt, grad_form)
    advance = _advancer(system, step_fn, f, dt)

    def sample_of(k, x, tau):
        return _sample(system, m, k * dt, batch, x, tau)

    step = _stepper(system, advance, sample_of, all_monitors, dt)

    # Checkpoint each step inside a checkpointed segment: otherwise the segment's recomputation
    # stacks every step's intermediates for the backward pass
    # (docs/performance.md#reverse-mode-components-by-unstack-steps-checkpointed).
    inner = jax.checkpoint(step) if checkpoint and save_every > 1 else step

    segment = _segment(inner, save_every, store)

    if checkpoint:
        segment = jax.checkpoint(segment)

    k0 = jnp.zeros((), jnp.int32)
    _, tau0 = f(x0, k0)
    s0 = sample_of(k0, x0, tau0)
    ms0 = tuple(mon.init(s0) for mon in all_monitors)
    div0, div_k0 = jnp.zeros(batch, bool), jnp.full(batch, -1, jnp.int32)
    carry0 = (x0, k0, div0, div_k0, ms0)
    (x_f, k_f, div, div_k, ms), traj = jax.lax.scan(segment, carry0, length=n_steps // save_every)
    # the final sample: the monitors' last trapezoid half-weight, the trajectory's last entry
    _, tau_f = f(x_f, k_f)
    s_f = sample_of(k_f, x_f, tau_f)
    ms = tuple(mon.update(st, s_f, 0.5 * dt) for mon, st in zip(all_monitors, ms, strict=True))
    if store:
        traj = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), traj, s_f)
    (_, v_inc), peak = ms[0], ms[1]
    return traj, Summary(div, div_k, v_inc, peak, s_f, ms[2:])
