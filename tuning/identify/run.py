"""Identification runs: logs and a config to a :class:`Problem`, the fit through the one driver,
its standard errors and what the logs leave undetermined, held-out logs simulated open-loop.

The standard errors come from the Gauss-Newton curvature at the fit: with the weighted
residuals' variance ``sigma^2 = RSS / (n - P - 12 S)`` (the segments' states are unknowns too),
``Cov(x) = sigma^2 (J^T J)^-1`` in the unconstrained coordinates, mapped to the parameters by the
diagonal ``dv/dx``. A parameter is *determined* when its standard error is at most
``identify.determined`` of its scale (``tuning.identify.model``) and it is not on its box; the
others are named in one warning line.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import open_loop
from auvjax.io import logs as logio
from tuning import loop
from tuning.identify import equation_error, model as mdl, problem as prob
from tuning.identify.config import Identify
from tuning.methods import identify as method

#: Gauss-Newton steps on a held-out log's initial state.
HOLDOUT_STEPS = 4
#: A parameter within this share of its box's width from an edge is reported on its bound.
AT_BOUND = 1e-3


def force_of(log, allocation) -> np.ndarray:
    """The log's force and moment (n, 6), or its thrust (n, k) when ``allocation`` is given."""
    if log.tau is not None:
        return np.asarray(log.tau, np.float64)
    if allocation is None:
        logio.force(log, None)  # raises the one-line error naming the file
    return np.asarray(log.thrust, np.float64)


def make_problem(
    vehicle, logs, settings: Identify, allocation=None, dtype=jnp.float32
) -> prob.Problem:
    """The :class:`~tuning.identify.problem.Problem` of ``logs`` (``auvjax.io.logs.Log``) with
    the known numbers and starting values of ``vehicle``; ``allocation``: the (6, k) matrix of
    ``[actuators] thrusters`` for logs of thruster forces."""
    thrust = [log.tau is None for log in logs]
    if any(thrust) and not all(thrust):
        raise ValueError("identify: mix of tau_* and f_* logs; give one kind")
    alloc = np.asarray(allocation, np.float64) if any(thrust) else None
    if alloc is not None:
        for log in logs:
            logio.force(log, alloc)  # the one-line error of a wrong thruster count
    n_thr = alloc.shape[1] if alloc is not None else 0
    model = mdl.make_model(vehicle, settings.fit, settings.range, settings.span, n_thr)
    dt = float(np.median(np.concatenate([np.diff(log.t) for log in logs])))
    L = prob.segment_length(dt, settings.segment_s)
    for log in logs:
        if log.t.shape[0] < L + 1:
            raise ValueError(
                f"{log.path}: {log.t.shape[0]} samples, fewer than one segment of "
                f"identify.segment_s = {settings.segment_s:g} s ({L + 1} samples)"
            )
    forces = [force_of(log, alloc) for log in logs]
    guesses = [equation_error.velocities(log)[0] for log in logs]
    segs = prob.cut(logs, forces, guesses, L)
    s0 = np.concatenate([segs.eta[:, 0], segs.nu[:, 0]], axis=1).astype(dtype)
    velocities = any(log.nu is not None for log in logs)
    n_res = int(np.sum(segs.w)) * 6 + (
        int(np.sum(segs.w * segs.has_nu[:, None])) * 6 if velocities else 0
    )
    names = tuple(str(log.path) for log in logs)
    return prob.Problem(model, alloc, segs, s0, settings, names, n_res, velocities)


class Fit(NamedTuple):
    """values: (P,) the fitted parameters.  se: (P,) their standard errors (inf: not
    determined at all).  corr: (P, P) correlations.  determined: (P,) bool.  at_bound: (P,)
    bool.  s: (S, 12) the segments' states.  cost: the fit cost.  result: the driver's
    :class:`~tuning.loop.Result`.  sigma: the weighted residuals' standard deviation."""

    values: np.ndarray
    se: np.ndarray
    corr: np.ndarray
    determined: np.ndarray
    at_bound: np.ndarray
    s: np.ndarray
    cost: float
    result: Any
    sigma: float


def _statistics(problem: prob.Problem, x: np.ndarray, s: np.ndarray) -> tuple:
    """(se, corr, sigma) at the fit ``x`` from its Gauss-Newton matrix (module docstring)."""
    lin = jax.device_get(
        method.program(problem)(x, s, prob.device_segments(problem.segs, s.dtype), s, s)
    )
    n, p = problem.n_res, problem.model.size
    dof = max(n - p - prob.N_STATE * problem.segs.eta.shape[0], 1)
    rss = float(np.sum(lin.costs))
    sigma2 = rss / dof
    jtj = 0.5 * n * np.asarray(lin.gn, np.float64)
    dvdx = _dvdx(problem.model, np.asarray(x, np.float64))
    d = np.sqrt(np.maximum(np.diag(jtj), 0.0))
    d = np.where(d > 0, d, 1.0)
    try:
        inv = np.linalg.inv(jtj / np.outer(d, d)) / np.outer(d, d)
    except np.linalg.LinAlgError:
        inv = np.full((p, p), np.inf)
    cov_x = sigma2 * inv
    var = np.diag(cov_x)
    se = np.where(var > 0, np.sqrt(np.abs(var)), np.inf) * np.abs(dvdx)
    sd = np.sqrt(np.abs(var))
    with np.errstate(all="ignore"):
        corr = cov_x / np.outer(sd, sd)
    return se, corr, float(np.sqrt(sigma2))


def _dvdx(model: mdl.Model, x: np.ndarray) -> np.ndarray:
    """The diagonal of dv/dx (P,) at ``x``, float64."""
    z = 1.0 / (1.0 + np.exp(-x))
    dz = z * (1.0 - z)
    lo = np.array([p.lo for p in model.params])
    hi = np.array([p.hi for p in model.params])
    is_log = np.array([p.kind == "log" for p in model.params])
    ratio = np.where(is_log, hi / np.where(is_log, lo, 1.0), np.e)
    v = np.where(is_log, lo * ratio**z, lo + (hi - lo) * z)
    return np.where(is_log, v * np.log(ratio), hi - lo) * dz


def fit(problem: prob.Problem, out=None, progress: bool = True, x0=None) -> Fit:
    """Fit ``problem`` (the driver's checkpoints and history in ``out``, if given)."""
    plan = method.build(problem, x0)
    st = problem.settings
    settings = loop.Settings(st.iterations, 1, st.patience, st.min_delta)
    result = loop.run(
        plan.method,
        plan.evaluator,
        settings,
        out=out,
        progress=progress,
        fingerprint=plan.fingerprint,
        describe=plan.describe,
    )
    best = result.best
    x = np.asarray(best["x"])
    s = polish(problem, x, np.asarray(best["s"]))
    values = np.asarray(mdl.values(problem.model, jnp.asarray(x)), np.float64)
    se, corr, sigma = _statistics(problem, x, s)
    z = 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))
    at_bound = (z < AT_BOUND) | (z > 1.0 - AT_BOUND)
    scale = mdl.scales(problem.model, values)
    determined = (se <= st.determined * scale) & ~at_bound
    return Fit(values, se, corr, determined, at_bound, s, float(best["cost"]), result, sigma)


def polish(problem: prob.Problem, x: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The segments' states after ``inner`` more Gauss-Newton steps at the fit ``x``: a step
    of the fit moves them by a linear prediction only, so the last ones may not have settled."""
    dtype = s.dtype
    segs = prob.device_segments(problem.segs, dtype)
    v = mdl.values(problem.model, jnp.asarray(x))
    step = method.state_program(problem)
    s = jnp.asarray(s)
    for _ in range(problem.settings.inner):
        s = step(v, s, segs, jnp.asarray(problem.s0, dtype))
    return np.asarray(s)


def undetermined_warning(model: mdl.Model, fitted: Fit) -> str | None:
    """One line naming the parameters the logs do not determine, or None."""
    bad = [p.name for p, ok in zip(model.params, fitted.determined, strict=True) if not ok]
    if not bad:
        return None
    return (
        f"warning: the logs do not determine {', '.join(bad)} (standard error above "
        "identify.determined of the value, or on its bound); their values are not to be trusted"
    )


def initial_state(problem: prob.Problem, v, log, allocation=None) -> np.ndarray:
    """The state (12,) at a log's first sample that best explains its first
    ``holdout_init_s`` seconds with the parameters ``v``: pose and velocity from its first
    sample and smoothed differences, then the segments' Gauss-Newton steps."""
    st = problem.settings
    dt = float(np.median(np.diff(log.t)))
    L = prob.segment_length(dt, st.holdout_init_s)
    short = log._replace(
        t=log.t[: L + 1],
        eta=log.eta[: L + 1],
        tau=None if log.tau is None else log.tau[: L + 1],
        thrust=None if log.thrust is None else log.thrust[: L + 1],
        nu=None if log.nu is None else log.nu[: L + 1],
    )
    guess = equation_error.velocities(short)[0]
    segs = prob.cut([short], [force_of(short, problem.allocation)], [guess], L)
    one = problem._replace(segs=segs, velocities=short.nu is not None)
    dtype = problem.s0.dtype
    s = jnp.asarray(np.concatenate([segs.eta[:, 0], segs.nu[:, 0]], axis=1), dtype)
    v = jnp.asarray(v, dtype)
    dsegs = prob.device_segments(segs, dtype)
    guess = s
    step = jax.jit(lambda s: prob.state_step(one, v, s, dsegs, guess))
    for _ in range(HOLDOUT_STEPS):
        s = step(s)
    return np.asarray(s[0])


def holdout_errors(problem: prob.Problem, v, logs) -> list[dict]:
    """Each held-out log simulated open-loop from its fitted first state over its whole
    length with parameters ``v``: RMS position error (m, over the 3 axes) and attitude error
    (rad, over the 3 angles), and the simulated poses."""
    dtype = problem.s0.dtype
    veh = mdl.apply(problem.model, jnp.asarray(v, dtype))
    out = []
    for log in logs:
        s = initial_state(problem, v, log)
        f = jnp.asarray(force_of(log, problem.allocation), dtype)
        if problem.allocation is not None:
            gains = mdl.thrust_gains(problem.model, jnp.asarray(v, dtype))
            f = (f * gains) @ jnp.asarray(problem.allocation, dtype).T
        eta, _ = jax.jit(open_loop.simulate, static_argnums=5)(
            veh, s[:6], s[6:], f[:-1], jnp.asarray(np.diff(log.t), dtype), problem.settings.substeps
        )
        err = np.asarray(eta, np.float64) - log.eta
        out.append(
            dict(
                log=str(log.path),
                duration_s=float(log.t[-1] - log.t[0]),
                position_rms=float(np.sqrt(np.mean(err[:, :3] ** 2))),
                attitude_rms=float(np.sqrt(np.mean(err[:, 3:] ** 2))),
                eta=np.asarray(eta, np.float64),
            )
        )
    return out


def residual_rms(problem: prob.Problem, fitted: Fit) -> list[dict]:
    """Per training log: the RMS position and attitude residual of the fit (m, rad)."""
    v = jnp.asarray(fitted.values, problem.s0.dtype)
    eta, _ = prob.simulated(problem, v, jnp.asarray(fitted.s))
    segs = problem.segs
    err = (np.asarray(eta, np.float64) - segs.eta) * np.sqrt(segs.w)[..., None]
    out = []
    for j, name in enumerate(problem.names):
        m = segs.log == j
        n = float(np.sum(segs.w[m]))
        out.append(
            dict(
                log=name,
                position_rms=float(np.sqrt(np.sum(err[m][..., :3] ** 2) / (3 * n))),
                attitude_rms=float(np.sqrt(np.sum(err[m][..., 3:] ** 2) / (3 * n))),
            )
        )
    return out


def timed(fn, *args, **kw):
    """``(fn(*args, **kw), seconds)``."""
    t0 = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0
