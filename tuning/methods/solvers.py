"""The gradient optimisers' update rules, each a pure ``(init, update)`` pair over the flat
unknowns (``tuning.methods.gradient`` makes them methods of the driver's shape).

Every method works on ``x``, the flat vector of the unconstrained parameters
(``jax.flatten_util.ravel_pytree(theta)``), and its state lives in the carry (JAX arrays, or
NumPy ones for a host solver, ``Solver.host``): ``init(x0)`` gives the state, ``update(state,
lin, fresh, fresh_next) -> (state, info, point)`` makes one iteration from the linearisation
``lin`` of the training batch (:class:`Solver`; L-BFGS is one ``step`` program instead).
``fresh`` is True when the batch differs from the previous iteration's (a refreshed
common-random-number batch, the first iteration, a change of fidelity): values remembered from
the previous batch are then not compared with the new one. ``info`` is a dict of scalars for the
history. Nothing is stored anywhere else, so a run resumes bit for bit from a saved state.

* ``adam``: ``optax.apply_if_finite(optax.chain(optax.clip_by_global_norm, optax.adam))`` on
  the batch gradient (one forward-mode linearisation per iteration, ``members.linearise``).
* ``lbfgs``: ``optax.lbfgs`` with its zoom line search (strong Wolfe conditions) on a fixed
  batch; the line search evaluates cost and gradient through the same forward-mode program,
  wrapped as a ``jax.custom_vjp`` so that the line search's ``jax.value_and_grad`` needs no
  reverse pass through the rollout.
* ``lm``: Levenberg-Marquardt on the residual form of the cost (``cost.residuals``): the step
  solves ``(H + mu diag(H)) dz = -g`` with the Gauss-Newton matrix ``H = 2 J^T J`` and the
  gradient ``g`` of one linearisation, taken in the box coordinates ``z = sigmoid(x)`` of the
  unknowns (each gain's place in its log-scaled range, ``tuning.params``) with an active set
  for the bounds (:func:`box_step`); the trial point's linearisation is the iteration's one
  evaluation (its cost decides acceptance, its Jacobian the next step), so an iteration costs
  one program call whether or not the step is accepted. The update itself is NumPy on the host
  (:func:`lm`): no program to compile. optimistix's ``LevenbergMarquardt``
  would linearise the rollout itself (``jax.linearize`` and a ``vmap`` of tangents, a second,
  larger program); here the Jacobian comes from the member program that the other methods use.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tuning import members, params
from tuning.config import GRADIENT_METHODS

#: Global L2 norm of a pytree (``optax.tree.norm`` in recent optax, ``global_norm`` before).
_norm = getattr(getattr(optax, "tree", None), "norm", None) or optax.global_norm

#: Bounds of the Levenberg-Marquardt damping mu.
LM_MU_MIN = 1e-7
LM_MU_MAX = 1e7
#: Ridge added to the damped Gauss-Newton matrix, relative to its largest diagonal entry: keeps
#: the solve regular where a parameter sits at its bound (its sigmoid saturated, its column ~0).
LM_RIDGE = 1e-6
#: The most mu falls after an accepted step (Nielsen's rule), as a divisor.
LM_DOWN = 3.0
#: Factor and bound of the stretch of the LM step after steps that gained more than predicted.
LM_STRETCH = 2.0
LM_STRETCH_MAX = 4.0


class Solver(NamedTuple):
    """One optimiser as pure functions of its state (the carry).

    init(x0) -> state; the first iteration linearises at x0.
    update(state, lin, fresh, fresh_next) -> (state, info, point): ``lin`` is the
    :class:`members.Linearisation` at this iteration's point on its batch; ``point`` is where
    the next iteration linearises (``fresh_next``: whether its batch is fresh), so that the
    proposal and the update are one small program and the point rides in the carry.
    x(state) -> the current iterate.  step: None, or ``step(state, batch, fresh) -> (state,
    info)`` for a method that evaluates inside its own update (the line search of ``lbfgs``),
    which is then one program.  residual_form: whether its linearisation needs the residual
    form (the Gauss-Newton matrix).  host: the update is NumPy on the host (its state NumPy
    arrays, ``lin`` NumPy, ``fresh`` Python bools; no program), else a jitted program.
    """

    name: str
    init: Callable[[jax.Array], Any]
    update: Callable[..., tuple[Any, dict, jax.Array]] | None
    x: Callable[[Any], jax.Array]
    step: Callable[[Any, tuple, jax.Array], tuple[Any, dict]] | None = None
    residual_form: bool = False
    host: bool = False


def make_adam(
    learning_rate: float, clip_norm: float, decay_to: float = 1.0, steps: int = 1
) -> optax.GradientTransformation:
    """Adam after global-norm clipping; a step with a non-finite gradient is skipped. With
    ``decay_to`` < 1 the step size falls by a cosine from ``learning_rate`` to ``decay_to``
    times it over ``steps`` updates (then stays there); 1: constant (the step size as given)."""
    lr = (
        learning_rate
        if decay_to >= 1.0
        else optax.cosine_decay_schedule(learning_rate, max(steps, 1), alpha=decay_to)
    )
    return optax.apply_if_finite(
        optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(lr)),
        max_consecutive_errors=5,
    )


def _info(lin, grad, cost=None) -> dict:
    return dict(
        train_cost=lin.cost if cost is None else cost,
        grad_norm=_norm(grad),
        skipped=~jnp.all(jnp.isfinite(grad)),
        train_diverged=jnp.sum(lin.diverged.astype(jnp.int32)),
        evaluations=jnp.ones((), jnp.int32),
    )


def adam(learning_rate: float, clip_norm: float, decay_to: float = 1.0, steps: int = 1) -> Solver:
    """Adam (optax) on the batch gradient (:func:`make_adam`); ``fresh`` plays no part (it keeps
    no costs)."""
    opt = make_adam(learning_rate, clip_norm, decay_to, steps)

    def update(state, lin, fresh, fresh_next):
        x, opt_state = state
        updates, opt_state = opt.update(lin.grad, opt_state, x)
        x = optax.apply_updates(x, updates)
        return (x, opt_state), _info(lin, lin.grad), x

    return Solver("adam", lambda x0: (x0, opt.init(x0)), update, lambda s: s[0])


def _value_fn(problem, unravel):
    """Mean batch cost ``f(x, eta0, plants)`` whose reverse-mode derivative is the forward-mode
    gradient of :func:`members.linearise` (a ``jax.custom_vjp``), so optax's line search can
    call ``jax.value_and_grad`` on it."""

    def lin(x, eta0, plants):
        mem = members.tangent_members(eta0, plants, x.shape[0], x.dtype)
        return members.linearise(problem, x, unravel, *mem)

    @jax.custom_vjp
    def f(x, eta0, plants):
        return lin(x, eta0, plants).cost

    def fwd(x, eta0, plants):
        out = lin(x, eta0, plants)
        return out.cost, (out.grad, eta0, plants)

    def bwd(res, ct):
        grad, eta0, plants = res
        return (ct * grad, *jax.tree.map(jnp.zeros_like, (eta0, plants)))

    f.defvjp(fwd, bwd)
    return f


def lbfgs(problem, unravel, memory: int) -> Solver:
    """optax.lbfgs (zoom line search) on the batch; ``fresh`` drops the stored value and
    gradient, which belong to the previous batch (the curvature pairs are kept)."""
    opt = optax.lbfgs(memory_size=memory)
    value_fn = _value_fn(problem, unravel)
    value_and_grad = optax.value_and_grad_from_state(value_fn)

    def step(state, batch, fresh):
        x, opt_state = state
        stored = optax.tree.get(opt_state, "value")
        recompute = fresh | ~jnp.isfinite(stored)
        opt_state = optax.tree.set(opt_state, value=jnp.where(fresh, jnp.inf, stored))
        eta0, plants = batch
        value, grad = value_and_grad(x, eta0, plants, state=opt_state)
        updates, opt_state = opt.update(
            grad, opt_state, x, value=value, grad=grad, value_fn=value_fn, eta0=eta0, plants=plants
        )
        steps = optax.tree.get(opt_state, "num_linesearch_steps")
        info = dict(
            train_cost=value,
            grad_norm=_norm(grad),
            skipped=~jnp.all(jnp.isfinite(grad)),
            train_diverged=jnp.zeros((), jnp.int32),
            evaluations=steps.astype(jnp.int32) + recompute.astype(jnp.int32),
        )
        return (optax.apply_updates(x, updates), opt_state), info

    return Solver("lbfgs", lambda x0: (x0, opt.init(x0)), None, lambda s: s[0], step=step)


class LMState(NamedTuple):
    """x: (P,) the accepted iterate.  cost: () its batch cost.  grad: (P,).  gn: (P, P) the
    Gauss-Newton matrix at x.  mu: () damping.  nu: () Nielsen's growth factor of mu.
    scale: () the factor the next step is stretched by (1: the plain LM step).  step: (P,) the
    proposed step in the box coordinates (:func:`box_step`), unscaled; the trial point is x
    moved by ``scale * step``.  predicted: () the model's decrease for ``step``."""

    x: jax.Array
    cost: jax.Array
    grad: jax.Array
    gn: jax.Array
    mu: jax.Array
    nu: jax.Array
    scale: jax.Array
    step: jax.Array
    predicted: jax.Array


def _sigmoid(x: np.ndarray) -> np.ndarray:
    """1 / (1 + exp(-x)), without overflow at either end: exp(-log(1 + exp(-x)))."""
    return np.exp(-np.logaddexp(0.0, -x))


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a^-1 b``; NaN where ``a`` or ``b`` is not finite or ``a`` is singular (the caller keeps
    its point then)."""
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return np.full_like(b, np.nan)
    try:
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        return np.full_like(b, np.nan)


def lm_direction(grad: np.ndarray, gn: np.ndarray, mu) -> np.ndarray:
    """The Levenberg-Marquardt step ``-(gn + mu diag(gn) + ridge I)^-1 grad`` (Marquardt's
    scaling: each unknown damped in proportion to its own curvature), in float64."""
    grad, gn = np.asarray(grad, np.float64), np.asarray(gn, np.float64)
    d = np.diag(gn)
    ridge = LM_RIDGE * max(float(np.max(d)), np.finfo(np.float64).tiny)
    return -_solve(gn + np.diag(mu * d + ridge), grad)


#: The box coordinates of the LM step keep this far inside (0, 1): the unknown x = logit(z)
#: stays finite (|x| < 14), the gains within 1e-6 of their log-range of their bounds, where a
#: start from them also begins (``tuning.params.EDGE``).
LM_BOX_EPS = params.EDGE
#: The most passes of the active set of :func:`box_step` (each fixes the unknowns whose step
#: left the box, and solves again for the rest).
LM_BOX_PASSES = 4


def to_box(x: np.ndarray, grad: np.ndarray, gn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradient and Gauss-Newton matrix with respect to z = sigmoid(x) (the position of each
    gain in its log-scaled box, ``tuning.params``) from those with respect to x:
    dz/dx = sigmoid(x) sigmoid(-x). In float64."""
    x = np.asarray(x, np.float64)
    d = _sigmoid(x) * _sigmoid(-x)
    return np.asarray(grad, np.float64) / d, np.asarray(gn, np.float64) / np.outer(d, d)


def box_step(x: np.ndarray, gz: np.ndarray, hz: np.ndarray, mu) -> np.ndarray:
    """The Levenberg-Marquardt step in z = sigmoid(x), kept inside
    ``[LM_BOX_EPS, 1 - LM_BOX_EPS]`` by an active set.

    In x a gain near its bound sits where the sigmoid is flat: its gradient and curvature vanish
    and a Gauss-Newton step there is long and unreliable, so a minimum on a bound (the paper's
    problem has three) is approached over many small steps. In z the bound is at a finite
    distance. Unknowns on a bound whose descent direction points out of the box are held; the
    damped Gauss-Newton model is minimised over the others; an unknown whose step would leave
    the box is then fixed on its bound and the model minimised again over the rest (at most
    ``LM_BOX_PASSES`` passes), so the step minimises the model on the face it ends on rather
    than being a clipped step, which can raise the model where unknowns are correlated."""
    x = np.asarray(x, np.float64)
    z, w = _sigmoid(x), _sigmoid(-x)
    lo, hi = LM_BOX_EPS - z, w - LM_BOX_EPS
    tol = 2.0 * LM_BOX_EPS
    hd = hz + np.diag(mu * np.diag(hz))

    def model(c):
        m = c @ gz + 0.5 * c @ (hd @ c)
        return m if np.isfinite(m) else np.inf

    # the candidate steps; the one of least model value is taken (the zero step first: a step
    # must lower the model to be taken)
    steps = [np.zeros_like(gz)]
    fixed = ((z <= tol) & (gz > 0)) | ((w <= tol) & (gz < 0))
    fixed_dz = np.zeros_like(gz)
    for _ in range(min(gz.shape[0], LM_BOX_PASSES)):
        free = ~fixed
        rhs = gz + hz @ fixed_dz
        h = np.where(free[:, None] & free[None, :], hz, 0.0) + np.diag(np.where(fixed, 1.0, 0.0))
        dz = np.where(fixed, fixed_dz, lm_direction(np.where(free, rhs, 0.0), h, mu))
        # the step clipped to the box, and its free part cut short where it first meets the
        # box (along a descent direction of the model the model decreases up to there)
        steps.append(np.clip(dz, lo, hi))
        move = np.where(fixed, 0.0, dz)
        up = np.where(move > 0, hi / np.where(move > 0, move, 1.0), np.inf)
        down = np.where(move < 0, lo / np.where(move < 0, move, 1.0), np.inf)
        t = float(np.clip(np.min(np.minimum(up, down)), 0.0, 1.0))
        steps.append(np.clip(np.where(fixed, fixed_dz, t * dz), lo, hi))
        out_lo, out_hi = free & (dz < lo), free & (dz > hi)
        fixed_dz = np.where(out_lo, lo, np.where(out_hi, hi, fixed_dz))
        fixed = fixed | out_lo | out_hi
    return min(steps, key=model)


def from_box(x: np.ndarray, dz: np.ndarray) -> np.ndarray:
    """x moved by dz in z = sigmoid(x): logit(z + dz), with 1 - z - dz computed from
    sigmoid(-x) (accurate near the upper bound); in x's dtype."""
    xf = np.asarray(x, np.float64)
    z0, w0 = _sigmoid(xf), _sigmoid(-xf)
    dz = np.clip(dz, LM_BOX_EPS - z0, w0 - LM_BOX_EPS)
    z, w = z0 + dz, w0 - dz
    out = np.log(np.maximum(z, LM_BOX_EPS)) - np.log(np.maximum(w, LM_BOX_EPS))
    return out.astype(np.asarray(x).dtype)


def _lm_propose(state: LMState, fresh: bool) -> tuple[LMState, np.ndarray]:
    """The state with its next step; and the trial point. A fresh batch (or the first
    iteration) relinearises at x without moving."""
    gz, hz = to_box(state.x, state.grad, state.gn)
    dz = box_step(state.x, gz, hz, state.mu)
    if fresh or not np.isfinite(state.cost) or not np.all(np.isfinite(dz)):
        dz = np.zeros_like(dz)
    # the quadratic model's decrease at its minimum dz: -(g dz + dz H dz / 2)
    predicted = np.asarray(-(gz @ dz + 0.5 * dz @ (hz @ dz)), np.float64)
    state = state._replace(step=dz, predicted=predicted)
    return state, from_box(state.x, state.scale * dz)


def _lm_damping(state: LMState, fresh: bool, accept: bool, gain) -> tuple:
    """(mu, nu, scale) after an iteration: Nielsen's rule, and the stretch of the next step."""
    f64 = np.float64
    if fresh:
        return state.mu, f64(2.0), state.scale
    if not accept:
        return state.mu * state.nu, 2.0 * state.nu, f64(1.0)
    shrink = max(1.0 / LM_DOWN, 1.0 - (2.0 * np.clip(gain, 0.0, 1.0) - 1.0) ** 3)
    # a step that gained more than the model's minimum promised: the model is short-sighted
    # along this direction (Gauss-Newton overrates the curvature), so stretch the next one
    if gain >= 1.0:
        scale = min(LM_STRETCH * state.scale, LM_STRETCH_MAX)
    elif gain < 0.25:
        scale = max(state.scale / LM_STRETCH, 1.0)
    else:
        scale = state.scale
    return state.mu * shrink, f64(2.0), scale


@np.errstate(all="ignore")  # a first or diverged batch's costs are inf; results are checked
def _lm_update(state: LMState, lin, fresh, fresh_next):
    f64 = np.float64
    lin = members.Linearisation(*(np.asarray(a) for a in lin))
    fresh = bool(fresh) or not np.isfinite(state.cost)
    trial = from_box(state.x, state.scale * state.step)
    cost, grad, gn = f64(lin.cost), lin.grad.astype(f64), lin.gn.astype(f64)
    ok = bool(np.isfinite(cost) and np.all(np.isfinite(grad)))
    gain = f64((state.cost - cost) / max(float(state.predicted), np.finfo(f64).tiny))
    accept = fresh or (ok and cost < state.cost)
    mu, nu, scale = _lm_damping(state, fresh, accept, gain)
    new = state._replace(
        mu=np.asarray(np.clip(mu, LM_MU_MIN, LM_MU_MAX), f64),
        nu=np.asarray(min(nu, LM_MU_MAX), f64),
        scale=np.asarray(scale, f64),
    )
    if accept:
        new = new._replace(x=trial, cost=np.asarray(cost, f64), grad=grad, gn=gn)
    info = dict(
        train_cost=new.cost,
        grad_norm=f64(np.linalg.norm(lin.grad)),
        skipped=not np.all(np.isfinite(lin.grad)),
        train_diverged=int(np.sum(lin.diverged)),
        evaluations=1,
        mu=new.mu,
        accepted=accept,
        scale=new.scale,
        trial_cost=cost,
        gain=gain,
    )
    new, point = _lm_propose(new, bool(fresh_next))
    return new, info, point


def lm(mu0: float) -> Solver:
    """Levenberg-Marquardt on the residual form (see the module docstring), stepping in the box
    coordinates of the unknowns (:func:`box_step`), with Nielsen's update of the damping
    (H. B. Nielsen, IMM-REP-1999-05): after a step with gain ratio ``rho`` (actual over
    predicted decrease) ``mu *= max(1/3, 1 - (2 rho - 1)^3)``; after a rejected step
    ``mu *= nu``, ``nu *= 2``.

    The update runs on the host in NumPy (``host=True``): it is algebra on a P x P matrix
    (P = 5 to 25), which NumPy does in microseconds, while compiling it as a program took a
    second of a core that the linearisation's compile needed at the same time
    (docs/tuning-race.md#compile-time). The state is NumPy arrays: the iterate ``x`` in the
    problem's dtype (the point the program evaluates, exactly), the rest in float64."""
    f64 = np.float64

    def init(x0):
        x0 = np.asarray(x0)
        p = x0.shape[0]
        return LMState(
            x0.copy(),
            np.full((), np.inf, f64),
            np.zeros(p, f64),
            np.zeros((p, p), f64),
            np.full((), mu0, f64),
            np.full((), 2.0, f64),
            np.ones((), f64),
            np.zeros(p, f64),
            np.zeros((), f64),
        )

    return Solver("lm", init, _lm_update, lambda s: s.x, residual_form=True, host=True)


def make(name: str, problem, unravel, settings) -> Solver:
    """The solver ``name`` (one of :data:`GRADIENT_METHODS`) with the ``[tuning]`` table's
    settings (``[tuning.adam]``, ``[tuning.lbfgs]``, ``[tuning.lm]``)."""
    if name == "adam":
        a = settings.adam
        return adam(a.learning_rate, a.clip_norm, a.decay_to, settings.iterations)
    if name == "lbfgs":
        return lbfgs(problem, unravel, settings.lbfgs.memory)
    if name == "lm":
        return lm(settings.lm.damping)
    raise ValueError(
        f"tuning.optimizer: expected one of {', '.join(GRADIENT_METHODS)}, got {name!r}"
    )
