"""The identification fit as a method of the driver: the tuning's Levenberg-Marquardt
(``tuning.methods.solvers.lm``) on the output-error cost of ``tuning.identify.problem``.

The state is the LM state, the point of the next linearisation, and the segments' states at
the accepted point (their warm start); a step linearises at the point (one program call:
the segments' Gauss-Newton steps, then the Schur-complement curvature), and hands it to the
LM update, which accepts or rejects it and proposes the next point. The segments' states move
with an accepted step only, so a step is a pure function of the state, as the driver needs.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import jax
import numpy as np

from tuning import members
from tuning.identify import model as mdl, problem as prob
from tuning.methods import solvers
from tuning.methods.base import Evaluator, Method, Plan, fingerprint_of


class FitState(NamedTuple):
    """lm: :class:`~tuning.methods.solvers.LMState`.  point: (P,) where the next step
    linearises.  s: (S, 12) the segments' states at ``lm.x``.  ds0, ds_dx: how they follow a
    step from ``lm.x`` (:class:`~tuning.identify.problem.Linearised`).  fresh: the next step
    is the first (it linearises at the start without comparing)."""

    lm: Any
    point: np.ndarray
    s: np.ndarray
    ds0: np.ndarray
    ds_dx: np.ndarray
    fresh: bool


def program(problem: prob.Problem):
    """The jitted linearisation ``(x, s, segs, s_pred, s_guess) -> Linearised`` of
    ``problem`` (the segments' states: the accepted ones, or per segment the predicted ones or
    the first guesses where they fit better)."""
    return jax.jit(
        lambda x, s, segs, s_pred, s_guess: prob.linearise(problem, x, s, segs, (s_pred, s_guess))
    )


def state_program(problem: prob.Problem):
    """The jitted Gauss-Newton step of the segments' states ``(v, s, segs, s_guess) -> s``."""
    return jax.jit(lambda v, s, segs, s_guess: prob.state_step(problem, v, s, segs, s_guess))


def build(problem: prob.Problem, x0=None) -> Plan:
    """The :class:`~tuning.methods.base.Plan` of the fit of ``problem`` from ``x0`` (P,)
    unconstrained (default: the model's start)."""
    settings = problem.settings
    dtype = problem.s0.dtype
    solver = solvers.lm(settings.damping)
    lin_fn = program(problem)
    segs = prob.device_segments(problem.segs, dtype)
    x0 = mdl.unconstrained(problem.model, mdl.start(problem.model)) if x0 is None else x0
    x0 = np.asarray(x0, dtype)
    n_seg = problem.segs.eta.shape[0]

    p = x0.shape[0]

    state_fn = state_program(problem)
    guess = jax.numpy.asarray(problem.s0, dtype)

    def init():
        # the segments' states first fitted to the starting parameters
        v0 = mdl.values(problem.model, jax.numpy.asarray(x0))
        s0 = jax.numpy.asarray(problem.s0, dtype)
        for _ in range(settings.inner):
            s0 = state_fn(v0, s0, segs, guess)
        s0 = np.asarray(s0)
        zeros = np.zeros(s0.shape, dtype), np.zeros(s0.shape + (p,), dtype)
        return FitState(solver.init(x0), x0.copy(), s0, *zeros, True)

    def trial_states(state):
        dx = np.asarray(state.point, np.float64) - np.asarray(state.lm.x, np.float64)
        lin = prob.Linearised(*([None] * 6), state.ds0, state.ds_dx, state.s)
        return prob.states_after(state.s, lin, dx).astype(dtype)

    def step(state, k):
        s_pred = trial_states(state)
        out = jax.device_get(lin_fn(state.point, state.s, segs, s_pred, guess))
        lin = members.Linearisation(*out[:6])
        lm, info, point = solver.update(state.lm, lin, state.fresh, False)
        new = state._replace(lm=lm, point=np.asarray(point, dtype), fresh=False)
        if info["accepted"]:
            new = new._replace(s=out.s, ds0=np.asarray(out.ds0), ds_dx=np.asarray(out.ds_dx))
        return new, dict(info, rollouts=n_seg)

    def point(state):
        return dict(x=state.lm.x, cost=np.asarray(state.lm.cost), s=state.s)

    def prepare(state, k):
        t0 = time.perf_counter()
        lin_fn.lower(state.point, state.s, segs, state.s, guess).compile()
        return {"linearise": time.perf_counter() - t0}

    evaluator = Evaluator(lambda p: {"fit_cost": float(p["cost"])}, key="fit_cost")
    describe = lambda p: {}  # noqa: E731
    fingerprint = fingerprint_of(
        "identify", problem.model.names, problem.names, settings, np.asarray(x0).tolist()
    )
    method = Method("identify", init, step, point, prepare)
    return Plan(method, evaluator, describe, lambda p: p["x"], fingerprint)
