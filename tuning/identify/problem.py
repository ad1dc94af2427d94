"""The output-error problem over multiple shooting segments, and its linearisation.

Each log is cut into segments of ``segment_s`` seconds (the last one padded, its padding
weighted 0). Segment ``i`` starts from its own unknown state ``s_i = (eta_i, nu_i)`` (12,),
first guessed from the log (the pose at its start, the velocity from smoothed differences,
``tuning.identify.equation_error.velocities``, or the logged velocity), and is simulated
open-loop under the log's force (``auvjax.open_loop``) with the vehicle of the parameters ``v``.
The residuals are the simulated poses against the logged ones, each divided by its noise
(``position_std``, ``attitude_std``; logged velocities too where a log has them)::

    cost(v) = min over s of  sum_i |r_i(v, s_i)|^2 / n

The inner minimum is taken with the step: one linearisation at ``(v, s)`` gives each
segment's Gauss-Newton step as a function of the step of ``v`` (``ds_i = ds0_i + K_i dv``), so
a step of the fit moves both, as a joint Gauss-Newton step over ``(v, s)`` would; a segment
whose predicted state fits worse than its last one (or than its first guess) keeps that one
instead (:func:`best_of`). The Gauss-Newton matrix of ``cost(v)`` is the Schur complement of
the segments' blocks, ``H = sum_i (Jx^T Jx - Jx^T Js (Js^T Js)^-1 Js^T Jx)`` (the curvature
left after each segment's state has taken what it can explain); its inverse, scaled by the
residual variance, gives the standard errors. Each segment's part is formed from its QR
factors, ``H_i = Jx'^T Jx'`` with ``Jx' = (I - Q Q^T) Jx`` (:func:`_state_lstsq`), never from
``Js^T Js``, whose condition is the square of ``Js``'s.

Layout: every segment is a member of one batch, component axis first and the segments last
(``auvjax.layout``); the forward-mode pass simulates each segment in ``12 + P`` copies, one per
tangent, so that the whole Jacobian is one ``jax.jvp`` of batch-last arrays.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import open_loop
from tuning.identify import model as mdl
from tuning.identify.config import Identify

#: A segment's triangular pivot at most this share of its largest counts as zero (a state
#: direction the segment does not determine): eight times float32's unit rounding, below which
#: a pivot of unit-norm columns is rounding, not information.
PIVOT_FLOOR = 1e-6
#: Components of a segment's state: pose then velocity.
N_STATE = 12


class Segments(NamedTuple):
    """The logs cut into S segments of L intervals (arrays; a pytree).

    eta: (S, L + 1, 6) logged poses.  nu: (S, L + 1, 6) logged velocities (0 without).
    has_nu: (S,) 1.0 where the segment's log has velocities.  force: (S, L, F) the logged force
    and moment (F = 6) or thrust (F = k), held over each interval.  dt: (S, L) interval lengths,
    s (0 for padding).  w: (S, L + 1) sample weights (1, or 0 for padding).  log: (S,) index of
    the log.  first: (S,) index of the segment's first sample in its log."""

    eta: np.ndarray
    nu: np.ndarray
    has_nu: np.ndarray
    force: np.ndarray
    dt: np.ndarray
    w: np.ndarray
    log: np.ndarray
    first: np.ndarray


class Problem(NamedTuple):
    """model: :class:`~tuning.identify.model.Model`.  allocation: (6, k) thruster allocation
    matrix for thrust logs, or None.  segs: :class:`Segments`.  s0: (S, 12) the segments' first
    guesses.  settings: :class:`~tuning.identify.config.Identify`.  names: the logs' paths.
    n_res: the number of weighted residuals.  velocities: whether any log has velocities.
    logs: the training logs (``auvjax.io.logs.Log``)."""

    model: mdl.Model
    allocation: np.ndarray | None
    segs: Segments
    s0: np.ndarray
    settings: Identify
    names: tuple
    n_res: int
    velocities: bool
    logs: tuple = ()


def segment_length(dt: float, segment_s: float) -> int:
    """Intervals per segment at sample spacing ``dt``: ``segment_s / dt``, at least 2."""
    return max(2, int(round(segment_s / dt)))


def cut(logs, forces, guesses, L: int) -> Segments:
    """The :class:`Segments` of ``logs`` (``auvjax.io.logs.Log``), their ``forces`` ((n, F)
    each) and first-guess velocities ``guesses`` ((n, 6) each), L intervals per segment."""
    parts = {k: [] for k in Segments._fields}
    for j, (log, f, g) in enumerate(zip(logs, forces, guesses, strict=True)):
        n = log.t.shape[0]
        for a in range(0, n - 1, L):
            b = min(a + L, n - 1)
            m = b - a
            pad = L - m
            idx = np.concatenate([np.arange(a, b + 1), np.full(pad, b)])
            parts["eta"].append(log.eta[idx])
            nu = log.nu if log.nu is not None else g
            parts["nu"].append(nu[idx])
            parts["has_nu"].append(float(log.nu is not None))
            parts["force"].append(f[idx[:-1]])
            parts["dt"].append(np.concatenate([np.diff(log.t[a : b + 1]), np.zeros(pad)]))
            parts["w"].append(np.concatenate([np.ones(m + 1), np.zeros(pad)]))
            parts["log"].append(j)
            parts["first"].append(a)
    return Segments(*(np.asarray(parts[k]) for k in Segments._fields))


def device_segments(segs: Segments, dtype) -> Segments:
    """``segs`` as JAX arrays, the float ones in ``dtype`` (a program's argument)."""
    return jax.tree.map(lambda a: jnp.asarray(a, dtype if a.dtype.kind == "f" else jnp.int32), segs)


def _std(settings: Identify, dtype) -> tuple[jax.Array, jax.Array]:
    pose = [settings.position_std] * 3 + [settings.attitude_std] * 3
    return jnp.asarray(pose, dtype), jnp.asarray(settings.velocity_std, dtype)


def simulate_segments(problem: Problem, v, s, segs: Segments) -> tuple[jax.Array, jax.Array]:
    """Every segment simulated from its state: ``v`` (P, *b) and ``s`` (12, S, *b) give
    ``(eta, nu)``, (L + 1, 6, S, *b) each (``b``: copies of each segment, e.g. one per
    tangent; ``v`` may also be (P,), shared)."""
    extra = s.shape[2:]
    veh = mdl.apply(problem.model, v)
    force = jnp.moveaxis(segs.force, 0, -1)  # (L, F, S)
    force = force.reshape(force.shape + (1,) * len(extra))
    if problem.allocation is not None:
        gains = mdl.thrust_gains(problem.model, v)
        gains = gains.reshape(gains.shape + (1,) * (force.ndim - 1 - gains.ndim))
        alloc = jnp.asarray(problem.allocation, force.dtype)
        force = jnp.einsum("fk,lk...->lf...", alloc, force * gains[None])
    dt = segs.dt.T.reshape(segs.dt.shape[::-1] + (1,) * len(extra))
    return open_loop.simulate(veh, s[:6], s[6:], force, dt, problem.settings.substeps)


def _weighted(problem: Problem, segs: Segments, eta, nu, dtype, centred: bool):
    """The weighted residual rows (R, S, *b) of simulated ``eta``, ``nu`` (L + 1, 6, S, *b),
    or of their tangents (``centred=False``: nothing subtracted)."""
    pose_std, vel_std = _std(problem.settings, dtype)
    extra = eta.ndim - 3
    shape = lambda a: a.reshape(a.shape + (1,) * extra)  # noqa: E731
    sw = shape(jnp.sqrt(segs.w.T)[:, None, :])  # (L + 1, 1, S)
    obs = lambda a: shape(jnp.moveaxis(a, 0, -1)) if centred else 0.0  # noqa: E731
    parts = [(eta - obs(segs.eta)) / shape(pose_std[None, :, None]) * sw]
    if problem.velocities:
        has = shape(segs.has_nu[None, None, :])
        parts.append((nu - obs(segs.nu)) / shape(vel_std[None, :, None]) * sw * has)
    r = jnp.concatenate(parts, axis=0)
    return r.reshape((-1,) + r.shape[2:])


def residuals(problem: Problem, v, s, segs: Segments) -> jax.Array:
    """The weighted residuals (R, S) with parameters ``v`` (P,) from states ``s`` (S, 12)."""
    eta, nu = simulate_segments(problem, v, s.T, segs)
    return _weighted(problem, segs, eta, nu, v.dtype, True)


def _state_lstsq(js, rhs):
    """Per segment, the least-squares solution ``z`` of ``js z = rhs`` and the part of ``rhs``
    it leaves, ``rhs - js z``: ``js`` (S, R, 12), ``rhs`` (S, R, M). By QR of the columns
    scaled to unit norm rather than by the normal equations, whose condition is the square of
    the state Jacobian's (in float32 that leaves a few digits). A triangular pivot below
    :data:`PIVOT_FLOOR` of the largest (a state direction the segment does not see) gets no
    share of the solution."""
    return _lstsq_from_qr(*_scaled_qr(js), rhs)


def _scaled_qr(js):
    """(norms (S, 12), Q (S, R, 12), R (S, 12, 12)): the QR factors of ``js`` (S, R, 12) with
    its columns scaled to unit norm (a zero column left as it is)."""
    norms = jnp.linalg.norm(js, axis=1)
    norms = jnp.where(norms > 0, norms, 1.0)
    q, tri = jnp.linalg.qr(js / norms[:, None, :])
    return norms, q, tri


def _lstsq_from_qr(norms, q, tri, rhs):
    """:func:`_state_lstsq` from the factors of :func:`_scaled_qr`."""
    d = jnp.diagonal(tri, axis1=1, axis2=2)
    weak = jnp.abs(d) <= PIVOT_FLOOR * jnp.max(jnp.abs(d), axis=1, keepdims=True)
    tri = tri + jnp.eye(N_STATE, dtype=tri.dtype) * jnp.where(weak, 1.0 - d, 0.0)[:, None, :]
    qt = jnp.where(weak[..., None], 0.0, jnp.einsum("srk,srm->skm", q, rhs))
    left = rhs - jnp.einsum("srk,skm->srm", q, qt)
    z = jax.scipy.linalg.solve_triangular(tri, qt, lower=False)
    return z / norms[..., None], left


def _pass(problem: Problem, v, dvdx, s, segs: Segments):
    """One forward-mode pass: residuals r (R, S) and their Jacobian J (R, S, D) with respect
    to each segment's state (the first 12 columns) and, when ``dvdx`` (P,) is given, to x."""
    n_seg, dtype = s.shape[0], v.dtype
    n_x = 0 if dvdx is None else v.shape[0]
    d = N_STATE + n_x
    eye = jnp.eye(d, dtype=dtype)
    s_m = jnp.broadcast_to(s.T[:, :, None], (N_STATE, n_seg, d))
    ts = jnp.broadcast_to(eye[:N_STATE, None, :], (N_STATE, n_seg, d))
    if n_x:
        v_m = jnp.broadcast_to(v[:, None, None], (n_x, n_seg, d))
        tv = jnp.broadcast_to((eye[N_STATE:] * dvdx[:, None])[:, None, :], (n_x, n_seg, d))
        fn = lambda s_m, v_m: simulate_segments(problem, v_m, s_m, segs)  # noqa: E731
        out, tan = jax.jvp(fn, (s_m, v_m), (ts, tv))
    else:
        fn = lambda s_m: simulate_segments(problem, v, s_m, segs)  # noqa: E731
        out, tan = jax.jvp(fn, (s_m,), (ts,))
    r = _weighted(problem, segs, out[0][..., 0], out[1][..., 0], dtype, True)
    jac = _weighted(problem, segs, tan[0], tan[1], dtype, False)
    return r, jac


def segment_costs(problem: Problem, v, s, segs: Segments) -> jax.Array:
    """Each segment's sum of squared weighted residuals (S,); inf where not finite."""
    c = jnp.sum(residuals(problem, v, s, segs) ** 2, axis=0)
    return jnp.where(jnp.isfinite(c), c, jnp.inf)


def best_of(problem: Problem, v, candidates, segs: Segments) -> jax.Array:
    """Per segment, the candidate state (each (S, 12)) of least cost with ``v`` (P,); the
    first wins ties. Primal evaluations only (no tangents)."""
    stack = jnp.stack(candidates)
    costs = jax.vmap(lambda c: segment_costs(problem, v, c, segs))(stack)
    pick = jnp.argmin(costs, axis=0)
    return jnp.take_along_axis(stack, pick[None, :, None], axis=0)[0]


#: The Levenberg damping of the segments' steps that :func:`state_step` tries, relative to the
#: unit diagonal of each segment's column-scaled ``Js^T Js``: 0 is the Gauss-Newton step; the
#: larger ones bend it towards the gradient and shorten it, which a segment far from its
#: optimum over a fast manoeuvre needs (its Gauss-Newton step, or any half of it, overshoots).
STATE_DAMPING = (0.0, 1e-3, 1e-2, 0.1, 1.0, 10.0)


def _levenberg_steps(js, r, damping) -> list:
    """Per segment, the steps ``-(Js^T Js + lam D)^-1 Js^T r`` (S, 12) for each ``lam`` of
    ``damping`` (``D``: the diagonal of ``Js^T Js``), from the QR factors of the column-scaled
    ``js`` (S, R, 12) and ``r`` (S, R): ``lam = 0`` by the triangular solve
    (:func:`_state_lstsq`), the others from the 12 x 12 ``R^T R + lam I``, whose condition the
    damping bounds."""
    out = []
    norms, q, tri = _scaled_qr(js)  # one factorisation for every damping
    rhs = jnp.einsum("srk,sr->sk", js / norms[:, None, :], r)
    rtr = jnp.einsum("sik,sil->skl", tri, tri)
    eye = jnp.eye(N_STATE, dtype=js.dtype)
    for lam in damping:
        if lam == 0.0:
            z = _lstsq_from_qr(norms, q, tri, r[..., None])[0][..., 0]
        else:
            z = jnp.linalg.solve(rtr + lam * eye, rhs[..., None])[..., 0] / norms
        out.append(-z)
    return out


def state_step(problem: Problem, v, s, segs: Segments, s_guess=None) -> jax.Array:
    """The segments' states (S, 12) after one step with ``v`` (P,) fixed: per segment whichever
    fits best of its state left, its Gauss-Newton step, the damped steps of
    :data:`STATE_DAMPING` and its first guess ``s_guess`` (S, 12). The best, not the least
    damped that lowers the cost (Levenberg's rule): on the closed-loop logs that rule left the
    fast segments' states short of their optimum and the fit above the noise
    (docs/identify.md#closed-loop-logs)."""
    r, jac = _pass(problem, v, None, s, segs)
    steps = _levenberg_steps(jnp.moveaxis(jac, 0, 1), jnp.moveaxis(r, 0, 1), STATE_DAMPING)
    guess = () if s_guess is None else (s_guess,)
    return best_of(problem, v, [s, *(s + d for d in steps), *guess], segs)


class Linearised(NamedTuple):
    """The cost and its derivatives at one ``(x, s)`` (the tuning's
    ``members.Linearisation`` fields first: cost, grad, gn, costs, diverged, usable), and how
    the segments' states follow a step of x.

    cost: () mean square weighted residual.  grad: (P,) the gradient in x of the cost with the
    segments' states at their Gauss-Newton optimum.  gn: (P, P) its Gauss-Newton matrix
    ``2 H / n`` (the Schur complement, module docstring).  costs: (S,) each segment's sum of
    squares.  diverged: (S,) a segment's residuals were not finite.  usable: (S,) the opposite.
    ds0: (S, 12) the segments' Gauss-Newton step at this x.  ds_dx: (S, 12, P) how that step
    changes with a step of x: a step ``dx`` moves the states by ``ds0 + ds_dx dx``.  s: (S, 12)
    the states it was taken at."""

    cost: jax.Array
    grad: jax.Array
    gn: jax.Array
    costs: jax.Array
    diverged: jax.Array
    usable: jax.Array
    ds0: jax.Array
    ds_dx: jax.Array
    s: jax.Array


def linearise(
    problem: Problem, x: jax.Array, s: jax.Array, segs: Segments, candidates=()
) -> Linearised:
    """The :class:`Linearised` cost at unconstrained parameters ``x`` (P,) and segment states
    ``s`` (S, 12), or per segment one of ``candidates`` (each (S, 12): the predicted states,
    the first guesses) where it fits better (:func:`best_of`); ``segs``:
    :func:`device_segments` of ``problem.segs`` (an argument, not a constant of the program).
    One forward-mode pass of 12 + P tangents per segment."""
    values = lambda x: mdl.values(problem.model, x)  # noqa: E731
    v, dvdx = jax.jvp(values, (x,), (jnp.ones_like(x),))  # the map is elementwise
    if candidates:
        s = best_of(problem, v, [s, *candidates], segs)
    r, jac = _pass(problem, v, dvdx, s, segs)
    costs = jnp.sum(r * r, axis=0)
    jac, r_s = jnp.moveaxis(jac, 0, 1), jnp.moveaxis(r, 0, 1)  # (S, R, D), (S, R)
    # the states' least squares of [Jx, r]: corr = Js^+ [Jx, r], and what is left of them
    corr, left = _state_lstsq(
        jac[..., :N_STATE], jnp.concatenate([jac[..., N_STATE:], r_s[..., None]], 2)
    )
    h = jnp.einsum("srp,srq->spq", left[..., :-1], left[..., :-1])
    gx = jnp.einsum("srp,sr->sp", left[..., :-1], r_s)
    bad = ~(jnp.isfinite(costs) & jnp.all(jnp.isfinite(gx), axis=1))
    keep, n = ~bad, problem.n_res
    cost = jnp.where(jnp.any(bad), jnp.inf, jnp.sum(jnp.where(keep, costs, 0.0)) / n)
    grad = 2.0 * jnp.sum(jnp.where(keep[:, None], gx, 0.0), axis=0) / n
    gn = 2.0 * jnp.sum(jnp.where(keep[:, None, None], h, 0.0), axis=0) / n
    return Linearised(cost, grad, gn, costs, bad, keep, -corr[..., -1], -corr[..., :-1], s)


def states_after(s, lin: Linearised, dx) -> np.ndarray:
    """The segments' states (S, 12) after a step ``dx`` (P,) of x from the point of ``lin``
    taken at states ``s``: each segment's Gauss-Newton optimum given the step."""
    return np.asarray(s) + np.asarray(lin.ds0) + np.einsum("sip,p->si", lin.ds_dx, dx)


def simulated(problem: Problem, v, s, segs: Segments) -> tuple[jax.Array, jax.Array]:
    """Every segment's simulated (eta, nu), (S, L + 1, 6) each, with ``v`` (P,) from ``s``
    (S, 12)."""
    eta, nu = simulate_segments(problem, v, s.T, segs)
    return jnp.moveaxis(eta, -1, 0), jnp.moveaxis(nu, -1, 0)
