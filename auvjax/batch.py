"""Batches: the same rollout over many initial conditions and, optionally, over systems (vehicle
parameters, gains): one batch-last rollout for a shared system (ideal or not), a ``vmap`` of
one-vehicle rollouts for one system per member, split over the local devices."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp

from auvjax import integrators, sharding
from auvjax.closed_loop import State, System, initial_state
from auvjax.kinematics import check_pose
from auvjax.rollouts import DEFAULT_SIM, Sim, rollout


def initial_states(system: System, eta0: jax.Array, nu0: jax.Array | None = None) -> State:
    """Batched initial states (N, ...) at rest (or nu0 (N, 6)) with eps(0) = 0.

    Concrete poses are validated first (ValueError naming the first bad member).
    """
    if not isinstance(eta0, jax.core.Tracer):
        eta0 = check_pose(eta0, field="eta0")
        if eta0.ndim != 2:
            raise ValueError(f"eta0: expected a batch of poses (N, 6), got shape {eta0.shape}")
        eta0 = jnp.asarray(eta0, system.ctrl.eta_d.dtype)
    return _initial_states(system, eta0, nu0)


@jax.jit
def _initial_states(system: System, eta0: jax.Array, nu0: jax.Array | None) -> State:
    # one program (not one per operation): a new gain set or batch of the same shapes reuses it
    if nu0 is None:
        return jax.vmap(lambda e: initial_state(system, e))(eta0)
    return jax.vmap(lambda e, n: initial_state(system, e, n))(eta0, nu0)


#: The static arguments of a jitted rollout.
ROLLOUT_STATIC = ("n_steps", "sim", "store", "monitors")

#: One vehicle's rollout (``auvjax.rollouts.rollout``), jitted: the jitted rollout of every
#: command that runs one vehicle (``monitors`` may build themselves from the traced gains).
rollout_jit = jax.jit(rollout, static_argnames=ROLLOUT_STATIC)


@partial(jax.jit, static_argnames=(*ROLLOUT_STATIC, "batched_system", "shard"))
def rollout_batch(
    system: System,
    x0: State,
    dt,
    n_steps: int,
    *,
    sim: Sim = DEFAULT_SIM,
    store: bool = True,
    monitors: tuple | Callable = (),
    batched_system: bool = False,
    shard: bool | str = "auto",
):
    """:func:`auvjax.rollouts.rollout` of every member of ``x0`` (leading batch axis), jitted.

    One shared system (the ideal closed loop, or with actuators, sensor and current) runs as
    one batch-last rollout (every stage elementwise over the members, the fastest form on CPU;
    docs/realistic-performance.md); one system per member is a ``vmap`` of one-vehicle
    rollouts. Both give the results of one-vehicle rollouts to round-off; inputs and outputs
    have the batch axis first either way. ``sim``, ``store`` and ``monitors`` are the
    rollout's (``monitors`` may be a function of the system, built inside the program from
    the traced gains: a new gain set of the same shapes does not recompile).

    With ``batched_system=True`` every leaf of ``system`` also carries the leading batch axis (one
    vehicle or gain set per member: robust and model-mismatch studies). Outputs gain the same
    leading axis. Changing ``x0`` or the system's arrays (same shapes) does not recompile.

    With ``shard=True`` the batch is split over every local device (one mesh axis, see
    :mod:`auvjax.sharding`): padded with copies of the last member to a multiple of the device
    count, each device rolling out its own members (``sharding.map_members``), and trimmed
    back, so results do not depend on the device count beyond float round-off.
    An adaptive ``sim.method`` runs as a ``vmap`` of one-vehicle rollouts, so each member's
    substeps are chosen by its own error alone.
    ``shard="auto"`` (default) does the same except on CPU host devices when a device would get
    fewer than ``sharding.MIN_MEMBERS_PER_HOST_DEVICE`` members (small batches ran slower split
    than on one device). On one device all three are the plain batch.
    """
    kw = dict(sim=sim, store=store, monitors=monitors)
    per_member_steps = integrators.is_adaptive(sim.method)

    def members(shared, per_member):
        (dt, shared_system), (member_system, x0) = shared, per_member
        if not batched_system and not per_member_steps:
            x_last = jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), x0)
            out = rollout(shared_system, x_last, dt, n_steps, **kw)
            return jax.tree.map(lambda a: jnp.moveaxis(a, -1, 0), out)

        def one(sys, x):
            return rollout(sys, x, dt, n_steps, **kw)

        if batched_system:
            return jax.vmap(one)(member_system, x0)
        return jax.vmap(one, in_axes=(None, 0))(shared_system, x0)

    shared_system, member_system = (None, system) if batched_system else (system, None)
    return sharding.map_members(
        members, (jnp.asarray(dt), shared_system), (member_system, x0), shard
    )


def stack_systems(systems: list[System]) -> System:
    """Stack systems of equal structure along a new leading axis (for ``batched_system=True``)."""
    return jax.tree.map(lambda *a: jnp.stack(a), *systems)
