"""What one call of the simulator computes for a set of members: costs, and their tangents.

A *member* is one rollout: an initial pose, a gain set and (robust tuning) a plant. Every program
of the tuning runs on members with a leading member axis M, each with its own gains
(``theta_m``: theta with a leading M axis on every leaf), so one compiled program serves the
held-out evaluation (one gain set for all members), a gradient-free generation (C candidates times
B poses) and the forward-mode tangents below.

The ideal closed loop on the nominal plant rolls its members out as one batch-last rollout
(``auvjax.layout``; the gains get a trailing member axis, ``params.apply_members``): every stage
is elementwise over the members, the form that runs and compiles fastest on CPU. Perturbed plants
(robust tuning) or a non-ideal loop use a ``vmap`` of one-vehicle rollouts instead.

Forward-mode tangents ride in the member axis: to differentiate with respect to the P scalar
unknowns at B poses, the program rolls out B * P members, member ``b * P + p`` at pose ``b``
with the tangent ``e_p`` on its gains, and takes one ``jax.jvp``. This recomputes each pose's
primal P times, which a ``jax.jacfwd`` (a ``vmap`` of P tangents over one primal) does not, but
primal and tangent then share every array shape, so XLA fuses them into one set of kernels: the
program is smaller and compiles faster, and on CPU it runs no slower (measured on the docs page,
docs/tuning-race.md). Members are split over the devices by pose (``sharding.map_members``),
each device rolling out all P tangents of its own poses; on a CPU host the tuning loop instead
calls the single-device program once per device on its share of the poses, from threads
(``shard=False``, ``tuning.optimize.host_parts``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import sharding
from auvjax.closed_loop import is_ideal
from tuning import cost as cost_mod, params


def _batch_last(problem, plants) -> bool:
    return plants is None and is_ideal(problem.system)


def results(problem, theta_m, eta0: jax.Array, plants=None) -> cost_mod.MemberResult:
    """MemberResult (leading axis M) of M members: gains ``theta_m`` (leading M axis), poses
    ``eta0`` (M, 6), plants None (nominal) or a Vehicle with a leading M axis (traceable)."""
    if _batch_last(problem, plants):
        sys_m = params.apply_members(problem.space, theta_m, problem.system)
        res = cost_mod.member(
            sys_m,
            eta0.T,
            problem.cs,
            problem.cost_mon,
            problem.settle_mon,
            checkpoint=False,
            for_gradient=False,
        )
        return jax.tree.map(lambda a: jnp.moveaxis(a, -1, 0), res)

    def one(th, e, plant):
        sys = params.apply(problem.space, th, problem.system)
        if plant is not None:
            sys = dataclasses.replace(sys, plant=plant)
        return cost_mod.member(
            sys,
            e,
            problem.cs,
            problem.cost_mon,
            problem.settle_mon,
            checkpoint=False,
            for_gradient=False,
        )

    return jax.vmap(one)(theta_m, eta0, plants)


def residuals(problem, theta_m, eta0: jax.Array, plants=None) -> cost_mod.Residuals:
    """Residuals of M members (as :func:`results`): r (M, n_steps + 1, 12), diverged (M,)."""
    if _batch_last(problem, plants):
        sys_m = params.apply_members(problem.space, theta_m, problem.system)
        res = cost_mod.residuals(sys_m, eta0.T, problem.cs)
        return cost_mod.Residuals(jnp.moveaxis(res.r, -1, 0), res.diverged)

    def one(th, e, plant):
        sys = params.apply(problem.space, th, problem.system)
        if plant is not None:
            sys = dataclasses.replace(sys, plant=plant)
        return cost_mod.residuals(sys, e, problem.cs)

    return jax.vmap(one)(theta_m, eta0, plants)


def broadcast(theta, n: int):
    """theta with a leading member axis of n copies on every leaf."""
    return jax.tree.map(lambda v: jnp.broadcast_to(v, (n, *jnp.shape(v))), theta)


def evaluate(problem, theta_m, eta0: jax.Array, plants=None) -> cost_mod.MemberResult:
    """:func:`results` with the members split over the devices (the program of every
    evaluation: held-out sets, gradient-free candidates)."""
    return sharding.map_members(lambda _, m: results(problem, *m), None, (theta_m, eta0, plants))


class Linearisation(NamedTuple):
    """The batch cost and its derivatives at one x, over B poses (means over the poses).

    cost: () mean cost.  grad: (P,) mean gradient (in ``ravel_pytree(theta)`` order; a pose that
    diverged or whose tangents are not finite contributes zero).  gn: (P, P) Gauss-Newton matrix
    ``2 J^T J`` of the mean cost (zeros when the cost was not taken in residual form).
    costs: (M,) every member's cost (P equal copies per pose; a held-out evaluation reads it).
    diverged: (B,) bool.  usable: (B,) bool, the pose's derivatives were kept.
    """

    cost: jax.Array
    grad: jax.Array
    gn: jax.Array
    costs: jax.Array
    diverged: jax.Array
    usable: jax.Array


def _xp(a):
    """The array module of ``a``: NumPy for a host array (no program to compile), else jnp."""
    return np if isinstance(a, np.ndarray) else jnp


def tangent_members(eta0: jax.Array, plants, p: int, dtype):
    """(poses (B P, 6), one-hot tangents (B P, P), plants) of the tangent members of B poses:
    member ``b * P + p`` starts at pose b with the tangent e_p. NumPy inputs give NumPy
    outputs (drawn on the host), traced ones traced outputs."""
    xp = _xp(eta0)
    b = eta0.shape[0]
    tangents = xp.tile(xp.eye(p, dtype=dtype), (b, 1))
    rep = lambda a: xp.repeat(a, p, axis=0)  # noqa: E731
    return rep(eta0), tangents, jax.tree.map(rep, plants)


def primal_members(eta0: jax.Array, plants, n_members: int, p: int, dtype):
    """(poses, zero tangents, plants) filling ``n_members`` members with the poses ``eta0``
    (N <= n_members, padded with copies of the last): a plain evaluation of N poses through the
    linearisation program (its tangents are then zero and its ``costs[:N]`` are the poses').
    NumPy inputs give NumPy outputs, as :func:`tangent_members`."""
    xp = _xp(eta0)
    n = eta0.shape[0]
    if n > n_members:
        raise ValueError(f"heldout: {n} poses do not fit the program's {n_members} members")

    def pad(a):
        tail = xp.broadcast_to(a[-1:], (n_members - n, *a.shape[1:]))
        return xp.concatenate([a, tail], axis=0)

    return pad(eta0), xp.zeros((n_members, p), dtype), jax.tree.map(pad, plants)


def jvp_members(
    problem, x, unravel, eta_m, tangents, plants_m=None, residual_form=False, shard="auto"
):
    """One ``jax.jvp`` over the members (``tangent_members`` or ``primal_members``) at the flat
    unknowns ``x`` (P,), split over the devices (``sharding.map_members``; ``shard=False``: one
    device): ``(out, bad, d_out)`` per member, the cost (or, ``residual_form``, the stored
    residuals), whether it diverged, and the tangent of ``out``. Traceable."""
    m, p = tangents.shape

    def local(xx, mem):
        e, t, pl = mem
        x_m = jnp.broadcast_to(xx, (e.shape[0], p))
        if residual_form:

            def f(z):
                res = residuals(problem, jax.vmap(unravel)(z), e, pl)
                return res.r, res.diverged

        else:

            def f(z):
                res = results(problem, jax.vmap(unravel)(z), e, pl)
                return res.cost, res.diverged

        (out, bad), (d_out, _) = jax.jvp(f, (x_m,), (t,))
        return out, bad, d_out

    return sharding.map_members(
        local, x, (eta_m, tangents, plants_m), shard=bool(shard) and sharding.use_mesh(shard, m)
    )


def linearise(
    problem, x, unravel, eta_m, tangents, plants_m=None, residual_form=False, shard="auto"
):
    """:class:`Linearisation` at the flat unknowns ``x`` (P,) from one ``jax.jvp`` over the
    members (:func:`jvp_members`, with its ``shard``). Traceable.

    residual_form False: the cost from the rollout's monitors and its directional derivative
    per member. True: the stored residuals (``cost.residuals``) and their tangents, which also
    give the Gauss-Newton matrix ``2 J^T J``; cost and gradient are the same quantities.
    """
    m, p = tangents.shape
    b = m // p
    out, bad, d_out = jvp_members(
        problem, x, unravel, eta_m, tangents, plants_m, residual_form, shard
    )
    div_cost = jnp.asarray(problem.cs.divergence_cost, x.dtype)
    if residual_form:
        r = out.reshape(m, -1)
        costs = jnp.where(bad, div_cost, jnp.sum(r * r, axis=-1))
        r0 = r.reshape(b, p, -1)[:, 0]
        dr = d_out.reshape(b, p, -1)
        grads = 2.0 * jnp.einsum("bpk,bk->bp", dr, r0)
        gns = 2.0 * jnp.einsum("bpk,bqk->bpq", dr, dr)
    else:
        costs = out
        grads = d_out.reshape(b, p)
        gns = jnp.zeros((b, p, p), x.dtype)
    bad_b = bad.reshape(b, p)[:, 0]
    usable = ~bad_b & jnp.all(jnp.isfinite(grads), axis=1)
    usable = usable & jnp.all(jnp.isfinite(gns), axis=(1, 2))
    grads = jnp.where(usable[:, None], grads, 0.0)
    gns = jnp.where(usable[:, None, None], gns, 0.0)
    cost = jnp.mean(costs.reshape(b, p)[:, 0])
    return Linearisation(cost, jnp.mean(grads, 0), jnp.mean(gns, 0), costs, bad_b, usable)


def combine(parts) -> Linearisation:
    """One :class:`Linearisation` of the members of ``parts`` (a sequence of Linearisations of
    equal numbers of poses, in member order): means of the means, the per-member and per-pose
    fields concatenated. Traceable, or NumPy for NumPy parts; one part is returned as it is."""
    if len(parts) == 1:
        return parts[0]
    xp = _xp(parts[0].grad)
    mean = lambda *a: sum(a) / len(a)  # noqa: E731
    cat = lambda *a: xp.concatenate(a)  # noqa: E731
    return Linearisation(
        *(mean(*f) for f in zip(*(p[:3] for p in parts), strict=True)),
        *(cat(*f) for f in zip(*(p[3:] for p in parts), strict=True)),
    )
