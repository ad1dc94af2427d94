"""Array layout of the stage functions, and the fusion fence that keeps them fast on CPU.

Layout: every per-vehicle quantity has its component axis first and any batch axes after it:
``eta`` is (6,) for one vehicle and (6, N) for a batch of N (batch last). The stage functions
index components (``eta[3]``) and stack them, so the same code serves one vehicle and a batch
without ``vmap``: every operation is then elementwise over the batch, which XLA compiles into
contiguous, vectorised loops. Per-axis parameters (a gain of shape (6,)) are broadcast against a
batched operand with :func:`columns`.

Fence: XLA:CPU fuses each elementwise result with everything it depends on and *duplicates*
shared producers into every consumer fusion (in the RK4 step, hundreds of sines for the 12 that
are needed). :func:`fence` makes XLA compute a set of intermediates once and store them: it
computes them inside a conditional, a fusion boundary XLA keeps when the predicate is a runtime
value. The taken branch is always the same, so results never depend on it; off CPU, or without a
token, it is a plain call. The rollout's token is the step's time ``k dt``: a runtime value, not
batched when one-vehicle rollouts are ``vmap``ped, so the same fences serve every layout. The
design and its measurements: docs/design/fence.md.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


def columns(p: jax.Array, like: jax.Array) -> jax.Array:
    """``p`` (k,) reshaped to (k, 1, ...) so it broadcasts against ``like`` (k, *batch)."""
    p = jnp.asarray(p)
    return p.reshape(p.shape + (1,) * (jnp.ndim(like) - p.ndim))


def rows(x) -> tuple:
    """The k components of a component-first array ``x`` (k, *batch), each of shape batch.

    ``jnp.unstack`` rather than ``x[i]``: under reverse-mode differentiation it transposes into
    one stack, where k separate indexing operations would transpose into k zero-padded
    (k, *batch) arrays added together (the largest cost of the gradient on CPU). A list or
    tuple of components is returned as a tuple.
    """
    if isinstance(x, (list, tuple)):
        return tuple(x)
    return tuple(jnp.unstack(x))


def sum_rows(x) -> jax.Array:
    """The sum over the component axis of ``x`` (k, *batch), as k - 1 explicit adds.

    XLA:CPU hands a reduction over the short leading axis to a library kernel (YNNPACK) that costs
    as much as a whole right-hand-side evaluation; adds of the rows fuse with their producers
    (docs/performance.md#no-library-reductions-in-the-step).
    """
    r = rows(x)
    out = r[0]
    for a in r[1:]:
        out = out + a
    return out


def block(x: jax.Array, start: int, stop: int) -> jax.Array:
    """``x[start:stop]`` along the component axis, as one ``lax.split`` (its transpose is one
    concatenate, not a zero-padded copy of ``x``; see :func:`rows`)."""
    k = jnp.shape(x)[0]
    sizes = [n for n in (start, stop - start, k - stop) if n]
    parts = jax.lax.split(x, sizes)
    return parts[1] if start else parts[0]


def per_member(fn, *xs: jax.Array):
    """``fn`` of one member's component vectors (k,), mapped over the trailing batch axes of
    ``xs`` (each (k_i, *batch)); every output of ``fn`` gains the batch axes last.

    For what has no elementwise form, such as a draw from each member's own PRNG key (2,):
    mapped, the draws are those of one-vehicle calls, so a member's noise does not depend on
    the layout or the batch it runs in.
    """
    for _ in range(jnp.ndim(xs[0]) - 1):
        fn = jax.vmap(fn, in_axes=-1, out_axes=-1)
    return fn(*xs)


def batch_shape(x: jax.Array) -> tuple[int, ...]:
    """The batch axes of a component-first array: () for one vehicle, (N,) for a batch."""
    return tuple(jnp.shape(x)[1:])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Token:
    """A fence token (see :func:`fence`): ``t`` the runtime scalar, ``by_value`` (static) whether
    the fences pass values computed before them through the conditional (a copy per fence)
    instead of computing them inside it.

    Computed inside is faster to evaluate (no copies). Differentiated it is slower: under
    reverse mode JAX has to carry every intermediate the backward pass needs out of each
    conditional. The rollout's form for gradients (``rollout(..., for_gradient=True)``)
    therefore fences by value, with the stages written out
    (docs/performance.md#a-form-for-gradients).
    """

    t: jax.Array
    by_value: bool = dataclasses.field(default=False, metadata=dict(static=True))


def fences(token) -> bool:
    """True where :func:`fence` with this token is a real fence (a token, on CPU)."""
    return token is not None and jax.default_backend() == "cpu"


def fence(fn, token):
    """``fn()``, computed once and stored before its consumers run (see module doc).

    fn: a function of no arguments (it closes over its inputs); its result is any pytree of
    arrays. The fence is a conditional whose taken branch computes ``fn()``: what ``fn`` traces
    is fused inside the branch and written straight into the conditional's result, while the
    values it closes over are the conditional's operands (computed before it). Fencing a value
    computed outside (a branch that returns its operand) costs a copy of it per fence; a
    :class:`Token` with ``by_value=True`` asks for that form (see there).
    token: None (no fence: plain ``fn()``), a :class:`Token`, or a floating-point array that
    is a runtime value of the enclosing program (the rollout passes the step's time). The
    predicate ``t == t or t != t`` of its first element is always true, yet XLA cannot fold it
    (NaN compares unequal), so the conditional stays; a token known at compile time (a Python
    float ``dt`` inside ``jit``) would be folded away and with it the fence. The other branch,
    never taken, returns zeros of the same shapes (``x + 0 t`` by value): it only keeps XLA
    from merging the two. Under ``vmap`` the token must not be batched: with a batched
    predicate the conditional becomes a select of both branches (correct, but no fence).
    """
    if not fences(token):
        return fn()
    by_value = isinstance(token, Token) and token.by_value
    t = jnp.ravel(token.t if isinstance(token, Token) else token)[0]
    pred = (t == t) | (t != t)
    if by_value:
        return jax.lax.cond(
            pred,
            lambda x: x,
            lambda x: jax.tree.map(lambda a: a + jnp.zeros((), a.dtype) * t.astype(a.dtype), x),
            fn(),
        )
    shapes = jax.eval_shape(fn)

    def never():
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

    return jax.lax.cond(pred, fn, never)
