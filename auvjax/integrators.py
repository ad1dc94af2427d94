"""Integrators as pure functions ``x_next = step(f, x, dt)``.

``f`` is any right-hand side ``x -> x'`` over a pytree state. With ``has_aux=True``, ``f`` returns
``(x', aux)`` and the step returns ``(x_next, aux)`` with ``aux`` taken at the step's start (used to
report the control force at each sample without evaluating the controller twice).

Fixed step: explicit Euler and RK4. Adaptive (``tsit5``, ``dopri5``): one step of ``dt`` is
integrated by diffrax with error control (:func:`adaptive`), so a rollout keeps its output grid
while the integration inside each interval takes as many steps as the tolerances need.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Literal, get_args

import jax
import jax.numpy as jnp

Method = Literal["rk4", "euler", "tsit5", "dopri5"]
METHODS = get_args(Method)

#: Default tolerances of the adaptive methods (``sim.rtol``, ``sim.atol``).
DEFAULT_RTOL = 1e-6
DEFAULT_ATOL = 1e-8
#: Most accepted plus rejected steps of an adaptive method within one output step; beyond it
#: the step's result is NaN (and the rollout flags the member as diverged).
MAX_SUBSTEPS = 4096


def _axpy(a, dx, x):
    return jax.tree.map(lambda xi, di: xi + a * di, x, dx)


def euler(f: Callable, x, dt, has_aux: bool = False):
    """Explicit Euler, order 1: x + dt f(x).

    f: right-hand side over the pytree ``x`` (returns ``(x', aux)`` when ``has_aux``).
    dt: step, s. Returns x_next (same structure as x), or ``(x_next, aux)`` with aux at x.
    """
    k1, aux = f(x) if has_aux else (f(x), None)
    x_next = _axpy(dt, k1, x)
    return (x_next, aux) if has_aux else x_next


#: Classical RK4 tableau, one column per stage: row 0 the stage's offset along the previous
#: stage's slope (in units of dt), row 1 its weight in the combination (in units of dt / 6).
_RK4_TABLE = ((0.0, 0.5, 0.5, 1.0), (1.0, 2.0, 2.0, 1.0))


def rk4(f: Callable, x, dt, has_aux: bool = False):
    """Classical fourth-order Runge-Kutta.

    f: right-hand side over the pytree ``x`` (returns ``(x', aux)`` when ``has_aux``).
    dt: step, s. Returns x_next (same structure as x), or ``(x_next, aux)`` with aux taken at
    the step's start (the first stage).

    The four stages run as a loop of four iterations over the tableau, so the compiled program
    holds one copy of ``f`` instead of four: it compiles faster and runs a little slower
    (docs/performance.md#rk4-stages-as-a-loop). Differentiated, the unrolled form is faster
    (:func:`rk4_unrolled`).
    Stage i evaluates ``f(x + c_i dt k_{i-1})`` (c_1 = 0, k_0 = 0, so the first stage sees
    ``x`` itself) and adds ``b_i k_i`` to the sum; the result is ``x + dt/6 sum`` with the
    additions in the order of the textbook formula, so the values are those of the unrolled
    stages. The tableau rides in the loop state and is rotated one column per stage: indexing
    a constant table by the loop counter put a dynamic slice into every fused kernel that used
    the coefficient, and those kernels ran several times slower.
    """
    fa = f if has_aux else (lambda y: (f(y), None))
    dtype = jax.tree.leaves(x)[0].dtype
    k_shape, aux_shape = jax.eval_shape(fa, x)

    def zeros(shapes):
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

    def stage(i, carry):
        k, total, aux, table = carry
        offset, weight = table[0, 0] * dt, table[1, 0]
        k, aux_i = fa(_axpy(offset, k, x))
        total = jax.tree.map(lambda s, ki: s + weight * ki, total, k)
        aux = jax.tree.map(lambda old, new: jnp.where(i == 0, new, old), aux, aux_i)
        return k, total, aux, jnp.roll(table, -1, axis=1)

    carry = (zeros(k_shape), zeros(k_shape), zeros(aux_shape), jnp.asarray(_RK4_TABLE, dtype))
    _, total, aux, _ = jax.lax.fori_loop(0, 4, stage, carry)
    x_next = jax.tree.map(lambda xi, s: xi + (dt / 6.0) * s, x, total)
    return (x_next, aux) if has_aux else x_next


def rk4_unrolled(f: Callable, x, dt, has_aux: bool = False):
    """:func:`rk4` with its four stages written out: the same values, four copies of ``f`` in
    the program. Differentiated it runs faster than the stage loop, whose scan stacks every
    stage's residuals for the backward pass; the rollout's form for gradients uses it
    (docs/performance.md#a-form-for-gradients)."""
    fx = (lambda y: f(y)[0]) if has_aux else f
    k1, aux = f(x) if has_aux else (f(x), None)
    k2 = fx(_axpy(0.5 * dt, k1, x))
    k3 = fx(_axpy(0.5 * dt, k2, x))
    k4 = fx(_axpy(dt, k3, x))
    x_next = jax.tree.map(
        lambda xi, a, b, c, d: xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d), x, k1, k2, k3, k4
    )
    return (x_next, aux) if has_aux else x_next


#: The adaptive methods, by their diffrax solver's name (diffrax is imported where one is used:
#: its import costs a fixed-step run's cold start a third of a second).
_SOLVERS = {"tsit5": "Tsit5", "dopri5": "Dopri5"}


def is_adaptive(method: str) -> bool:
    """True for a method with error control (:func:`adaptive`)."""
    return method in _SOLVERS


def adaptive(
    f: Callable,
    x,
    dt,
    has_aux: bool = False,
    *,
    solver: str = "tsit5",
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    reverse: bool = False,
):
    """One interval of ``dt`` integrated by diffrax's ``solver`` (Tsit5 or Dopri5, order 5 with
    an embedded order-4 error estimate) under a PI step-size controller.

    The first substep tries the whole interval; the controller shrinks it where the local error
    estimate exceeds ``atol + rtol |x|``, measured in the largest component over the whole state
    (a batch-last state is then integrated at the step its hardest member needs). An interval
    that needs more than :data:`MAX_SUBSTEPS` substeps gives NaN. ``aux`` is taken at the
    interval's start. ``reverse``: differentiable in reverse mode (diffrax's checkpointed
    adjoint); otherwise in forward mode (a plain loop, also the faster one to evaluate).
    """
    import diffrax
    import optimistix as optx

    fa = f if has_aux else (lambda y: (f(y), None))
    _, aux = fa(x)
    dt = jnp.asarray(dt)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: fa(y)[0]),
        getattr(diffrax, _SOLVERS[solver])(),
        t0=jnp.zeros_like(dt),
        t1=dt,
        dt0=dt,
        y0=x,
        saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol, norm=optx.max_norm),
        max_steps=MAX_SUBSTEPS,
        throw=False,
        adjoint=diffrax.RecursiveCheckpointAdjoint() if reverse else diffrax.ForwardMode(),
    )
    ok = sol.result == diffrax.RESULTS.successful
    x_next = jax.tree.map(lambda a: jnp.where(ok, a[0], jnp.nan), sol.ys)
    return (x_next, aux) if has_aux else x_next


def get(
    method: str,
    unrolled: bool = False,
    *,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    reverse: bool = False,
) -> Callable:
    """The integrator for a method name (``unrolled``: RK4's stages written out, see
    :func:`rk4_unrolled`; ``rtol``, ``atol``, ``reverse``: of an adaptive method, see
    :func:`adaptive`); ValueError for an unknown one."""
    if is_adaptive(method):
        return functools.partial(adaptive, solver=method, rtol=rtol, atol=atol, reverse=reverse)
    table = {"euler": euler, "rk4": rk4_unrolled if unrolled else rk4}
    if method not in table:
        raise ValueError(f"integrator: unknown method {method!r} (expected one of {METHODS})")
    return table[method]
