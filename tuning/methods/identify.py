"""The identification fit as a method of the driver: the tuning's Levenberg-Marquardt
(``tuning.methods.solvers.lm``) on the output-error cost of ``tuning.identify.problem``.

The state is the LM state, the point of the next linearisation, and the segments' states at
the accepted point (their warm start). A step predicts the segments' states at the point
(linearly from the last linearisation), takes one state step there (:data:`TRIAL_STEPS`:
the Schur-reduced gradient is the cost's only where every state is at its optimum),
linearises (one program call: the segments' Gauss-Newton steps, then the Schur-complement
curvature), and hands it to the LM update, which accepts or rejects it and proposes the next
point. The segments' states move with an accepted step only, so a step is a pure function of
the state, as the driver needs (docs/identify.md#closed-loop-logs)."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import numpy as np

from tuning import members
from tuning.identify import model as mdl, problem as prob
from tuning.methods import solvers
from tuning.methods.base import Evaluator, Method, Plan, fingerprint_of
from tuning.problem import COMPILE_OPTIONS


class FitState(NamedTuple):
    """lm: :class:`~tuning.methods.solvers.LMState`.  point: (P,) where the next step
    linearises.  s: (S, 12) the segments' states at ``lm.x``.  ds0, ds_dx: how they follow a
    step from ``lm.x`` (:class:`~tuning.identify.problem.Linearised`).  fresh: the next step
    fits the segments' states at ``lm.x`` first, then linearises there without comparing (the
    first step, and a repair after :data:`REPAIR_AFTER` rejected steps).  rejected: steps
    rejected in a row."""

    lm: Any
    point: np.ndarray
    s: np.ndarray
    ds0: np.ndarray
    ds_dx: np.ndarray
    fresh: bool
    rejected: int = 0


#: Rejected steps in a row after which the segments' states are fitted again at the accepted
#: parameters and the fit relinearises there: the reduced model assumes every segment's state
#: at its optimum, and a segment whose Gauss-Newton prediction did not hold leaves the model
#: promising a decrease that no step of the parameters alone delivers.
REPAIR_AFTER = 2


#: State steps at each trial point after the linear prediction (variable projection: the
#: reduced gradient is the cost's only where every segment's state is at its optimum).
TRIAL_STEPS = 1


class Programs(NamedTuple):
    """The fit's programs: ``linearise(x, s, segs, s_pred, s_guess) -> Linearised`` (the
    segments' states: the accepted ones, or per segment the predicted ones or the first
    guesses where they fit better), ``state_step(v, s, segs, s_guess) -> s`` and
    ``simulate(v, s, segs) -> (eta, nu)`` (every segment, for the report). Jitted, or compiled
    ahead of time (:func:`compiled`)."""

    linearise: Any
    state_step: Any
    simulate: Any


def programs(problem: prob.Problem) -> Programs:
    """The jitted :class:`Programs` of ``problem``; the linearisation and the state step at
    ``identify.compile_effort`` (:data:`tuning.problem.COMPILE_OPTIONS`)."""
    kw = compile_options(problem.settings)
    return Programs(
        jax.jit(
            lambda x, s, segs, s_pred, s_guess: prob.linearise(
                problem, x, s, segs, (s_pred, s_guess)
            ),
            **kw,
        ),
        jax.jit(lambda v, s, segs, s_guess: prob.state_step(problem, v, s, segs, s_guess), **kw),
        jax.jit(lambda v, s, segs: prob.simulated(problem, v, s, segs)),
    )


def compile_options(settings) -> dict:
    """``jax.jit``'s keywords for the fit's large programs at ``settings.compile_effort``."""
    options = COMPILE_OPTIONS[settings.compile_effort]
    return {} if options is None else dict(compiler_options=options)


def compiled(progs: Programs, problem: prob.Problem) -> tuple[Programs, dict[str, float]]:
    """``progs`` compiled ahead of time for ``problem``'s shapes, all at once (each on a
    thread: XLA compiles a program on one core), and the seconds each took."""
    dtype = problem.s0.dtype
    segs = prob.device_segments(problem.segs, dtype)
    s = jax.numpy.asarray(problem.s0, dtype)
    x = jax.numpy.zeros(problem.model.size, dtype)

    def timed(fn, *args):
        t0 = time.perf_counter()
        out = fn.lower(*args).compile()
        return out, time.perf_counter() - t0

    v = mdl.values(problem.model, x)
    with ThreadPoolExecutor(max_workers=3) as pool:
        jobs = dict(
            linearise=pool.submit(timed, progs.linearise, x, s, segs, s, s),
            state_step=pool.submit(timed, progs.state_step, v, s, segs, s),
            simulate=pool.submit(timed, progs.simulate, v, s, segs),
        )
        done = {k: job.result() for k, job in jobs.items()}
    return Programs(*(done[k][0] for k in Programs._fields)), {k: d[1] for k, d in done.items()}


def refit_states(progs: Programs, steps: int, v, s, segs, guess):
    """The segments' states after ``steps`` Gauss-Newton steps at parameters ``v`` from ``s``,
    each segment taking instead the first ``guess`` after as many steps of its own where that
    fits better. A segment's state problem is not convex: one that the parameters' path has
    led into another basin (a wrong heading over a fast turn) stays there under steps from
    where it is, and stalls the fit above the noise (docs/identify.md#closed-loop-logs)."""
    g = jax.numpy.asarray(guess)
    for _ in range(steps):
        g = progs.state_step(v, g, segs, guess)
    s = jax.numpy.asarray(s)
    for _ in range(steps):
        s = progs.state_step(v, s, segs, g)
    return s


def build(problem: prob.Problem, x0=None, progs: Programs | None = None) -> Plan:
    """The :class:`~tuning.methods.base.Plan` of the fit of ``problem`` from ``x0`` (P,)
    unconstrained (default: the model's start); ``progs``: its :class:`Programs` (made here
    if not given; ``prepare`` compiles them ahead of time)."""
    settings = problem.settings
    dtype = problem.s0.dtype
    solver = solvers.lm(settings.damping)
    slot = [programs(problem) if progs is None else progs]
    segs = prob.device_segments(problem.segs, dtype)
    x0 = mdl.unconstrained(problem.model, mdl.start(problem.model)) if x0 is None else x0
    x0 = np.asarray(x0, dtype)
    n_seg, p = problem.segs.eta.shape[0], x0.shape[0]
    guess = jax.numpy.asarray(problem.s0, dtype)

    def init():
        s0 = np.asarray(problem.s0, dtype)
        zeros = np.zeros(s0.shape, dtype), np.zeros(s0.shape + (p,), dtype)
        return FitState(solver.init(x0), x0.copy(), s0, *zeros, True)

    def trial_states(state):
        if state.fresh:
            # the segments' states fitted to the parameters where the step linearises, from
            # where they were and, per segment, from the first guess fitted there too
            v0 = mdl.values(problem.model, jax.numpy.asarray(state.point))
            return np.asarray(refit_states(slot[0], settings.inner, v0, state.s, segs, guess))
        dx = np.asarray(state.point, np.float64) - np.asarray(state.lm.x, np.float64)
        lin = prob.Linearised(*([None] * 6), state.ds0, state.ds_dx, state.s)
        s = jax.numpy.asarray(prob.states_after(state.s, lin, dx).astype(dtype))
        v = mdl.values(problem.model, jax.numpy.asarray(state.point))
        for _ in range(TRIAL_STEPS):
            s = slot[0].state_step(v, s, segs, guess)
        return np.asarray(s)

    def step(state, k):
        s_pred = trial_states(state)
        out = jax.device_get(slot[0].linearise(state.point, state.s, segs, s_pred, guess))
        lin = members.Linearisation(*out[:6])
        # the LM's own acceptance rule, known before its update: whether to repair next
        ok = bool(np.isfinite(lin.cost)) and float(lin.cost) < float(state.lm.cost)
        rejected = 0 if (state.fresh or ok) else state.rejected + 1
        repair = rejected >= REPAIR_AFTER
        lm, info, point = solver.update(state.lm, lin, state.fresh, repair)
        new = state._replace(
            lm=lm, point=np.asarray(point, dtype), fresh=repair, rejected=0 if repair else rejected
        )
        if info["accepted"]:
            new = new._replace(s=out.s, ds0=np.asarray(out.ds0), ds_dx=np.asarray(out.ds_dx))
        return new, dict(info, rollouts=n_seg, repair=repair)

    def point(state):
        return dict(x=state.lm.x, cost=np.asarray(state.lm.cost), s=state.s)

    def prepare(state, k):
        if not isinstance(slot[0].linearise, jax.stages.Compiled):
            slot[0], seconds = compiled(slot[0], problem)
            return seconds
        return {}

    evaluator = Evaluator(lambda p: {"fit_cost": float(p["cost"])}, key="fit_cost")
    describe = lambda p: {}  # noqa: E731
    fingerprint = fingerprint_of(
        "identify", problem.model.names, problem.names, settings, np.asarray(x0).tolist()
    )
    method = Method("identify", init, step, point, prepare)
    return Plan(method, evaluator, describe, lambda p: p["x"], fingerprint)
