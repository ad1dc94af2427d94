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

#: State steps on a held-out log's initial state (``problem.state_step``, which takes the best
#: of its damped steps and so converges linearly at first): 4 left it short, 8 settle it
#: (docs/identify.md#closed-loop-logs).
HOLDOUT_STEPS = 8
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
    guesses = [equation_error.velocities(log, equation_error.GUESS_WINDOW_S)[0] for log in logs]
    segs = prob.cut(logs, forces, guesses, L)
    s0 = np.concatenate([segs.eta[:, 0], segs.nu[:, 0]], axis=1).astype(dtype)
    velocities = any(log.nu is not None for log in logs)
    n_res = int(np.sum(segs.w)) * 6 + (
        int(np.sum(segs.w * segs.has_nu[:, None])) * 6 if velocities else 0
    )
    names = tuple(str(log.path) for log in logs)
    return prob.Problem(model, alloc, segs, s0, settings, names, n_res, velocities, tuple(logs))


class Fit(NamedTuple):
    """values: (P,) the fitted parameters.  se: (P,) their standard errors (inf: not
    determined at all).  corr: (P, P) correlations.  determined: (P,) bool.  at_bound: (P,)
    bool.  s: (S, 12) the segments' states.  cost: the fit cost.  result: the driver's
    :class:`~tuning.loop.Result`.  sigma: the weighted residuals' standard deviation.
    compile_s: seconds of each program's compilation.  programs: the fit's compiled
    :class:`~tuning.methods.identify.Programs`.  excess: ``sigma`` over the noise the logs show
    alone (:func:`expected_sigma`): about 1 at the minimum of a model that explains them."""

    values: np.ndarray
    se: np.ndarray
    corr: np.ndarray
    determined: np.ndarray
    at_bound: np.ndarray
    s: np.ndarray
    cost: float
    result: Any
    sigma: float
    compile_s: dict
    programs: Any
    excess: float = float("nan")


def _statistics(problem: prob.Problem, progs, x: np.ndarray, s: np.ndarray) -> tuple:
    """(se, corr, sigma) at the fit ``x`` from its Gauss-Newton matrix (module docstring)."""
    lin = jax.device_get(progs.linearise(x, s, prob.device_segments(problem.segs, s.dtype), s, s))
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
    """The diagonal of dv/dx (P,) at ``x`` (:func:`~tuning.identify.model.values` is
    elementwise, so one tangent of ones gives it)."""
    xj = jnp.asarray(x)
    return np.asarray(jax.jvp(lambda y: mdl.values(model, y), (xj,), (jnp.ones_like(xj),))[1])


def fit(problem: prob.Problem, out=None, progress: bool = True, x0=None) -> Fit:
    """Fit ``problem`` (the driver's checkpoints and history in ``out``, if given)."""
    progs, compile_s = method.compiled(method.programs(problem), problem)
    plan = method.build(problem, x0, progs)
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
    s = polish(problem, progs, x, np.asarray(best["s"]))
    values = np.asarray(mdl.values(problem.model, jnp.asarray(x)), np.float64)
    se, corr, sigma = _statistics(problem, progs, x, s)
    z = 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))
    at_bound = (z < AT_BOUND) | (z > 1.0 - AT_BOUND)
    scale = mdl.scales(problem.model, values)
    excess = sigma / expected_sigma(problem)
    # a fit whose residuals stay above the logs' own noise has not found the model (a local
    # minimum, a missing term): its standard errors describe nothing, nothing is determined
    determined = (se <= st.determined * scale) & ~at_bound & (excess <= st.max_excess)
    cost = float(best["cost"])
    return Fit(
        values, se, corr, determined, at_bound, s, cost, result, sigma, compile_s, progs, excess
    )


def polish(problem: prob.Problem, progs, x: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The segments' states after ``inner`` more Gauss-Newton steps at the fit ``x``: a step
    of the fit moves them by a linear prediction only, so the last ones may not have settled."""
    dtype = s.dtype
    segs = prob.device_segments(problem.segs, dtype)
    v = mdl.values(problem.model, jnp.asarray(x))
    guess = jnp.asarray(problem.s0, dtype)
    return np.asarray(method.refit_states(progs, problem.settings.inner, v, s, segs, guess))


def expected_sigma(problem: prob.Problem) -> float:
    """The weighted residuals' standard deviation a model that explains the logs would leave:
    the logs' own noise (``equation_error.noise_std``, from the training logs of ``problem``)
    in the units of ``position_std`` and ``attitude_std``."""
    st = problem.settings
    noise = equation_error.noise_std(problem.logs)
    std = np.array([st.position_std] * 3 + [st.attitude_std] * 3)
    return float(np.sqrt(np.mean((noise / std) ** 2)))


def converged(problem: prob.Problem, fitted: Fit) -> bool:
    """Whether the fit's residuals come down to the logs' own noise
    (``excess <= identify.max_excess``)."""
    return bool(fitted.excess <= problem.settings.max_excess)


def convergence_warning(problem: prob.Problem, fitted: Fit) -> str | None:
    """One line when the fit did not come down to the logs' noise, or None."""
    if converged(problem, fitted):
        return None
    return (
        f"warning: the fit's residuals are {fitted.excess:.3g} times the noise the logs show "
        f"alone (identify.max_excess = {problem.settings.max_excess:g}): the fit stopped in a "
        "local minimum or the model lacks a term the logs need; no parameter is reported as "
        "determined"
    )


def undetermined_warning(model: mdl.Model, fitted: Fit) -> str | None:
    """One line naming the parameters the logs do not determine, or None."""
    bad = [p.name for p, ok in zip(model.params, fitted.determined, strict=True) if not ok]
    if not bad:
        return None
    return (
        f"warning: the logs do not determine {', '.join(bad)} (standard error above "
        "identify.determined of the value, on its bound, or the fit not converged); their "
        "values are not to be trusted"
    )


def _window(log, seconds: float):
    """The first ``seconds`` of ``log`` (at least 2 intervals)."""
    n = prob.segment_length(float(np.median(np.diff(log.t))), seconds) + 1
    cut = lambda a: None if a is None else a[:n]  # noqa: E731
    return log._replace(
        t=log.t[:n], eta=log.eta[:n], tau=cut(log.tau), thrust=cut(log.thrust), nu=cut(log.nu)
    )


def holdout_errors(
    problem: prob.Problem, values: list, logs, programs: method.Programs | None = None
) -> list[list[dict]]:
    """Each held-out log simulated open-loop over its whole length, for each parameter set of
    ``values`` ((P,) each): its state at the first sample fitted to the first
    ``holdout_init_s`` seconds (pose and velocity from the log and smoothed differences, then
    Gauss-Newton steps with the parameters); the RMS position error (m, over the 3 axes) and
    attitude error (rad, over the 3 angles), and the simulated poses. One list per parameter
    set, one entry per log.

    ``programs``: the fit's (:class:`~tuning.methods.identify.Programs`, compiled for
    ``problem``'s segments). Where the window fits in one of the fit's segments (and brings no
    velocities the fit left out), it goes through the fit's state step as such a segment, the
    rest of it weighted zero with zero time steps (the state stays), copied to the fit's
    segment count: nothing compiles for it (a state step of its own compiled for some 15 s).
    Otherwise, or without ``programs``, one state step is compiled per window length."""
    dtype = problem.s0.dtype
    out = [[] for _ in values]
    steps = {}
    n_fit, L_fit = problem.segs.eta.shape[0], problem.segs.eta.shape[1] - 1
    for log in logs:
        short = _window(log, problem.settings.holdout_init_s)
        guess = equation_error.velocities(short, equation_error.GUESS_WINDOW_S)[0]
        L = short.t.shape[0] - 1
        force = [force_of(short, problem.allocation)]
        shared = programs is not None and L <= L_fit and (problem.velocities or short.nu is None)
        if shared:
            seg = prob.cut([short], force, [guess], L_fit)  # one segment, padded to L_fit
            segs = prob.Segments(*(np.repeat(a[:1], n_fit, axis=0) for a in seg))
            step = programs.state_step
        else:
            segs = prob.cut([short], force, [guess], L)
            if L not in steps:  # one program per window length, for every log and parameter set
                one = problem._replace(segs=segs, velocities=short.nu is not None)
                steps[L] = jax.jit(
                    lambda v, s, dsegs, g, one=one: prob.state_step(one, v, s, dsegs, g),
                    **method.compile_options(problem.settings),
                )
            step = steps[L]
        s0 = jnp.asarray(np.concatenate([segs.eta[:, 0], segs.nu[:, 0]], axis=1), dtype)
        dsegs = prob.device_segments(segs, dtype)
        f = jnp.asarray(force_of(log, problem.allocation), dtype)
        for k, vk in enumerate(values):
            v = jnp.asarray(vk, dtype)
            s = s0
            for _ in range(HOLDOUT_STEPS):
                s = step(v, s, dsegs, s0)
            s = s[0]
            tau = f
            if problem.allocation is not None:
                gains = mdl.thrust_gains(problem.model, v)
                tau = (f * gains) @ jnp.asarray(problem.allocation, dtype).T
            veh = mdl.apply(problem.model, v)
            eta, _ = open_loop.simulate_jit(
                veh,
                s[:6],
                s[6:],
                tau[:-1],
                jnp.asarray(np.diff(log.t), dtype),
                problem.settings.substeps,
                True,
            )
            err = np.asarray(eta, np.float64) - log.eta
            out[k].append(
                dict(
                    log=str(log.path),
                    duration_s=float(log.t[-1] - log.t[0]),
                    position_rms=float(np.sqrt(np.mean(err[:, :3] ** 2))),
                    attitude_rms=float(np.sqrt(np.mean(err[:, 3:] ** 2))),
                    eta=np.asarray(eta, np.float64),
                )
            )
    return out


def simulated_poses(problem: prob.Problem, fitted: Fit) -> np.ndarray:
    """Every segment's simulated poses (S, L + 1, 6) at the fit."""
    dtype = problem.s0.dtype
    segs = prob.device_segments(problem.segs, dtype)
    v = jnp.asarray(fitted.values, dtype)
    return np.asarray(fitted.programs.simulate(v, jnp.asarray(fitted.s, dtype), segs)[0])


def residual_rms(problem: prob.Problem, fitted: Fit) -> list[dict]:
    """Per training log: the RMS position and attitude residual of the fit (m, rad)."""
    eta = simulated_poses(problem, fitted)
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
