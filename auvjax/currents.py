"""Ocean current: constant or first-order Gauss-Markov, irrotational, in NED.

The current is a velocity ``v_c`` (3,) in NED (m/s); the vehicle sees the body-frame current
``nu_c = [R(eta)^T v_c; 0, 0, 0]`` (irrotational: no angular part). Added-mass Coriolis and damping
act on the relative velocity ``nu_r = nu - nu_c`` (Fossen (2021) eq. 10.13, via
``dynamics.nu_dot``'s ``nu_c``); the rigid-body terms act on ``nu``.

Time derivative of the current (Fossen (2021) Sec. 10.3, Property 10.1): the added-mass inertia
term is ``M_A nu_r' = M_A (nu' - nu_c')``. For an NED current that is constant within a step,
``nu_c' = [-omega x v_c^b; 0]`` (only the rotation of the body frame changes it), so the right-hand
side adds ``-M_A [omega x v_c^b; 0]`` to the force. The Gauss-Markov drift of ``v_c`` between steps
is treated as piecewise constant (its white-noise derivative is not fed into ``M_A``).

Gauss-Markov model (Fossen (2021) eq. 10.1, per NED axis): ``v' = -(v - mean) / t_c + w``, sampled
exactly at the step: ``v_{k+1} = mean + a (v_k - mean) + sigma sqrt(1 - a^2) n_k``,
``a = exp(-dt / t_c)``, ``n_k ~ N(0, I)``, so ``sigma`` is the stationary standard deviation.
With ``sigma = 0`` the current stays exactly at ``mean`` (a constant current).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import kinematics
from auvjax.dynamics import matvec
from auvjax.layout import block, columns, per_member, rows


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Current:
    """NED current. mean: (3,) m/s.  sigma: (3,) stationary std, m/s.  t_c: () time constant, s."""

    mean: jax.Array
    sigma: jax.Array
    t_c: jax.Array


def make_current(mean: Any = 0.0, sigma: Any = 0.0, t_c: float = 60.0, dtype: Any = None):
    """Validated :class:`Current`: ``mean`` and ``sigma`` scalars or 3-vectors (NED, m/s)."""

    def vec(name, v, nonneg):
        a = np.asarray(v, dtype=np.float64)
        a = np.full(3, float(a)) if a.ndim == 0 else a
        if a.shape != (3,) or not np.all(np.isfinite(a)) or (nonneg and np.any(a < 0)):
            raise ValueError(f"current.{name}: expected a scalar or 3 finite values, got {a}")
        return a

    m = vec("velocity", mean, False)
    s = vec("sigma", sigma, True)
    tc = float(t_c)
    if not np.isfinite(tc) or tc <= 0:
        raise ValueError(f"current.time_constant: must be positive, got {t_c!r}")
    dt = jnp.result_type(float) if dtype is None else dtype
    return Current(jnp.asarray(m, dt), jnp.asarray(s, dt), jnp.asarray(tc, dt))


def step(cur: Current, key: jax.Array, k: jax.Array, dt: jax.Array, v: jax.Array) -> jax.Array:
    """Exact Gauss-Markov update of the NED current v (3, *batch) over one step of dt seconds.

    key: the members' raw keys (2, *batch); k: () step index. The normal draws are made only
    when some ``sigma`` is non-zero (a conditional): a constant current then costs no draws, with
    the same values (``sigma * n`` is zero either way; docs/realistic-performance.md).
    """
    a = jnp.exp(-dt / cur.t_c)

    def draw(key):
        # fold_in with a tag so these draws never coincide with the sensor's draws at the same
        # step
        return jax.random.normal(jax.random.fold_in(jax.random.fold_in(key, k), 7), (3,), v.dtype)

    n = jax.lax.cond(
        jnp.any(cur.sigma != 0), lambda: per_member(draw, key), lambda: jnp.zeros_like(v)
    )
    mean = columns(cur.mean, v)
    return mean + a * (v - mean) + columns(cur.sigma, v) * jnp.sqrt(1.0 - a * a) * n


def body_velocity(eta: jax.Array, v_ned: jax.Array, tr: kinematics.Trig | None = None) -> jax.Array:
    """nu_c (6, *batch): the irrotational NED current v_ned (3, *batch) in body coordinates
    (eta: (6, *batch); tr: ``kinematics.trig(eta)`` if already computed)."""
    v_b = kinematics.rotation_transpose_apply(eta, v_ned, tr)
    return jnp.concatenate([v_b, jnp.zeros_like(v_b)])


def rotation_force(m_a: jax.Array, nu: jax.Array, nu_c: jax.Array) -> jax.Array:
    """M_A nu_c' = -M_A [omega x v_c^b; 0] (6, *batch): the extra force for a current constant
    in NED. nu, nu_c: (6, *batch)."""
    w, v = rows(block(nu, 3, 6)), rows(block(nu_c, 0, 3))
    wxv = [w[1] * v[2] - w[2] * v[1], w[2] * v[0] - w[0] * v[2], w[0] * v[1] - w[1] * v[0]]
    return -jnp.stack(matvec(m_a[:, :3], wxv))
