"""Bounded disturbances over time: an NED current profile and a body force and moment, each
piecewise linear in time between knots ``knot_dt`` seconds apart.

``Disturbance(knots, knot_dt)``: row j of ``knots`` (K, 9) holds, at ``t_j = j knot_dt``, the NED
current ``knots[j, :3]`` (m/s) and the body wrench ``knots[j, 3:]`` [X, Y, Z, K, M, N] (N, N m).
Between knots every entry is linear in time; after the last knot it keeps the last value. The
closed loop (``closed_loop.rhs``) adds the current to the vehicle's own current (none: zero) and
the wrench to the force acting on the body, ``M nu' = tau + w - C nu - D nu - g`` (Fossen (2021)
eq. 6.1 with an external force), the current through the relative velocity as in ``currents``.
The controller never sees it: an unmodelled disturbance (waves, a tether, a current gust).

The rollout evaluates it at each step's start time and holds it over the step, a zero-order
hold like the current's ``Held`` value: within a step the NED current is constant, as
``currents.rotation_force`` assumes. The knots are the pytree's one leaf, so rollouts are
differentiable with respect to them; ``knot_dt`` is static.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

#: Entries per knot: the NED current (3) and the body force and moment (6).
WIDTH = 9


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Disturbance:
    """knots: (K, 9) [current N, E, D (m/s), X, Y, Z (N), K, M, N (N m)] at ``j knot_dt``,
    K >= 2.  knot_dt (static): s between knots."""

    knots: jax.Array
    knot_dt: float = dataclasses.field(metadata=dict(static=True))

    @property
    def n_knots(self) -> int:
        """K, the number of knots."""
        return self.knots.shape[-2]


def n_knots(t_final: float, knot_dt: float) -> int:
    """Knots that cover ``[0, t_final]`` at ``knot_dt`` (the last at or after ``t_final``)."""
    return math.ceil(round(t_final / knot_dt, 9)) + 1


def make_disturbance(knots: Any, knot_dt: float, dtype: Any = None) -> Disturbance:
    """Validated :class:`Disturbance`: ``knots`` (K, 9) finite, K >= 2; ``knot_dt`` > 0 s."""
    kd = float(knot_dt)
    if not math.isfinite(kd) or kd <= 0:
        raise ValueError(f"disturbance.knot_dt: must be positive, got {knot_dt!r}")
    a = np.asarray(knots, np.float64)
    if a.ndim != 2 or a.shape[1] != WIDTH or a.shape[0] < 2 or not np.all(np.isfinite(a)):
        raise ValueError(
            f"disturbance.knots: expected (K >= 2, {WIDTH}) finite values, got shape {a.shape}"
        )
    dt = jnp.result_type(float) if dtype is None else dtype
    return Disturbance(jnp.asarray(a, dt), kd)


def evaluate(dist: Disturbance, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(current (3,) NED m/s, wrench (6,) body N, N m) at time ``t`` () s: linear between the
    knots, the first knot's value before 0 and the last's after the last knot."""
    k = dist.n_knots
    s = jnp.clip(t / dist.knot_dt, 0.0, k - 1)
    j = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, k - 2)
    a = (s - j).astype(dist.knots.dtype)
    v = (1.0 - a) * dist.knots[j] + a * dist.knots[j + 1]
    return v[:3], v[3:]
