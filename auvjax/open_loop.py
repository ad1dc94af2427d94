"""The plant alone under a given force: the motion a logged run's force and moment produce.

    eta' = J(eta) nu,      M nu' = tau - C(nu) nu - D(nu) nu - g(eta)       (paper eqs. (2), (3))

``tau`` is sampled (a log's rows) and held between samples (zero-order hold), and each interval
``[t_k, t_k+1]`` is integrated by ``substeps`` classical RK4 steps, so non-uniform sample times
are followed exactly. Component axis first like every stage: ``eta``, ``nu`` (6,) for one run
or (6, *batch) for many; the vehicle's parameters may carry the same trailing batch axes (one
vehicle per member: ``m_a`` (6, 6, *batch), ``d_lin`` (6, *batch), ``volume`` (*batch), ...).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from auvjax import dynamics, integrators, kinematics
from auvjax.layout import fence
from auvjax.vehicle import Vehicle


def inertia_terms(vehicle: Vehicle) -> dynamics.InertiaTerms:
    """:func:`auvjax.dynamics.inertia_terms` of a vehicle whose ``m_a`` (6, 6, *batch) or
    ``i_g`` (3, 3, *batch) may differ per member."""
    if vehicle.m_a.ndim == 2 and vehicle.i_g.ndim == 2:
        return dynamics.inertia_terms(vehicle)
    batch = jnp.broadcast_shapes(vehicle.m_a.shape[2:], vehicle.i_g.shape[2:])
    m_dtype = vehicle.m_a.dtype
    ones = (1,) * len(batch)
    # M_RB is affine in I_g: its value at I_g = 0 plus I_g in the lower-right block
    m0 = dynamics.rigid_body_mass(dataclasses.replace(vehicle, i_g=jnp.zeros((3, 3), m_dtype)))
    i_g = vehicle.i_g.reshape(vehicle.i_g.shape + (1,) * (len(batch) + 2 - vehicle.i_g.ndim))
    m_rb = jnp.broadcast_to(m0.reshape((6, 6) + ones), (6, 6) + batch)
    m_rb = m_rb.at[3:, 3:].add(jnp.broadcast_to(i_g, (3, 3) + batch))
    m_a = vehicle.m_a.reshape(vehicle.m_a.shape + (1,) * (len(batch) + 2 - vehicle.m_a.ndim))
    m = (m_rb + m_a).reshape(6, 6, -1)
    m_inv = jnp.moveaxis(jnp.linalg.inv(jnp.moveaxis(m, -1, 0)), 0, -1).reshape((6, 6) + batch)
    return dynamics.InertiaTerms(m_rb=m_rb, m_inv=m_inv)


def rhs(
    vehicle: Vehicle, terms: dynamics.InertiaTerms, x: tuple, tau: jax.Array, token=None
) -> tuple:
    """(eta', nu') of the state ``x = (eta, nu)`` (6, *batch) each under the body-frame force
    ``tau`` (6, *batch), N and N m; ``terms``: :func:`inertia_terms` of ``vehicle``; ``token``:
    see :func:`auvjax.layout.fence` (the trig and the derivative are computed once each)."""
    eta, nu = x

    def derivative():
        tr = kinematics.trig(eta, token)
        eta_dot = kinematics.eta_dot(eta, nu, tr)
        return eta_dot, dynamics.nu_dot(vehicle, eta, nu, tau, terms=terms, tr=tr, token=token)

    return fence(derivative, token)


def simulate(
    vehicle: Vehicle,
    eta0: jax.Array,
    nu0: jax.Array,
    tau: jax.Array,
    dt: jax.Array,
    substeps: int = 1,
    reverse: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """The poses and velocities at the samples of a run from ``(eta0, nu0)`` (6, *batch).

    tau: (n, 6, *batch) force and moment held over interval k, N and N m.  dt: (n,) or
    (n, *batch) interval lengths, s (``diff(t)``; 0 leaves the state as it is).  substeps:
    static number of RK4 steps per interval.  reverse: static; the form for reverse-mode
    derivatives (no fusion fences, whose conditionals reverse mode must carry every
    intermediate out of; the RK4 stages as a loop): it compiles in a fraction of the time.
    Returns ``(eta, nu)``, (n + 1, 6, *batch) each: the state at every sample, the first the
    initial one.
    """
    terms = inertia_terms(vehicle)

    def interval(x, inp):
        tau_k, dt_k = inp
        h = dt_k / substeps
        # a runtime value: the fences stay (auvjax.layout.fence)
        token = None if reverse else jnp.ravel(dt_k)[0]
        f = lambda y: rhs(vehicle, terms, y, tau_k, token)  # noqa: E731
        if reverse:
            x = jax.lax.fori_loop(0, substeps, lambda i, y: integrators.rk4(f, y, h), x)
        else:
            for _ in range(substeps):
                x = integrators.rk4_unrolled(f, x, h)
        return x, x

    x0 = (jnp.asarray(eta0), jnp.asarray(nu0))
    _, (eta, nu) = jax.lax.scan(interval, x0, (tau, dt))
    return jnp.concatenate([x0[0][None], eta]), jnp.concatenate([x0[1][None], nu])


#: :func:`simulate` compiled, ``substeps`` and ``reverse`` static: one program per shape for
#: every caller, traced once (a ``jax.jit`` made at each call traced the run again every time).
#: The one-off runs (a design played, a held-out log) take ``reverse=True``, the stage loop,
#: whose program compiles in a fraction of the time of the written-out stages.
simulate_jit = jax.jit(simulate, static_argnums=(5, 6))
