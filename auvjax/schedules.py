"""Gain schedules: K_d, K_v, Lambda and Delta as piecewise-linear functions of the pose error
(docs/schedules.md).

Each scheduled gain is, per axis i, a function g_i(s_i) of a scheduling variable: the distance
to the target ``d = |eb[0:3]|`` (m) for the three position axes, the attitude error ``a =
|eb[3:6]|`` (rad) for the three attitude axes. ``knots`` (6, K) holds the breakpoints (rows 0-2
the distance knots, rows 3-5 the attitude knots, increasing), ``values`` of a gain (6, K, *batch)
its value at each one; between knots g is linear, below the first and beyond the last it keeps
the end value. A gain the schedule leaves out (``None``) is the constant of ``Gains``.

Written as ramps, ``g(s) = v_0 + sum_j (v_j - v_{j-1}) clip((s - k_{j-1}) / (k_j - k_{j-1}),
0, 1)``: K - 1 elementwise terms, no gather, so a batch-last rollout (members last) stays one
elementwise program, and a member axis on ``values`` (one schedule per member, tuning) costs
nothing more. The controller is the paper's law with these gains at the measured pose; what
Theorem 1's argument still gives is in docs/schedules.md (``lyapunov.schedule_terms``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from auvjax.layout import rows

#: The gains a schedule may set, in the order of :func:`stacked`.
SCHEDULED = ("k_d", "k_v", "lam", "delta")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Schedule:
    """knots: (6, K) breakpoints per axis (rows 0-2: distance to the target, m; rows 3-5: attitude
    error, rad), increasing along K.  k_d, k_v, lam, delta: (6, K, *batch) values at the knots, or
    None (that gain not scheduled)."""

    knots: jax.Array
    k_d: jax.Array | None = None
    k_v: jax.Array | None = None
    lam: jax.Array | None = None
    delta: jax.Array | None = None

    @property
    def n_knots(self) -> int:
        """K, the knots per axis."""
        return self.knots.shape[1]

    @property
    def names(self) -> tuple[str, ...]:
        """The scheduled gains."""
        return tuple(n for n in SCHEDULED if getattr(self, n) is not None)


def knot_table(distance: Any, attitude: Any) -> np.ndarray:
    """(6, K) knots from the distance knots (m) and the attitude knots (rad), each (K,) increasing
    from >= 0; ValueError naming ``schedule.distance`` / ``schedule.attitude`` otherwise."""
    out = []
    for name, k in (("distance", distance), ("attitude", attitude)):
        a = np.asarray(k, np.float64)
        if a.ndim != 1 or a.size < 2 or not np.all(np.isfinite(a)):
            raise ValueError(f"schedule.{name}: expected 2 or more finite knots, got {k!r}")
        if a[0] < 0 or np.any(np.diff(a) <= 0):
            raise ValueError(f"schedule.{name}: knots must increase from >= 0, got {a.tolist()}")
        out.append(a)
    if out[0].size != out[1].size:
        raise ValueError(
            f"schedule: distance and attitude need as many knots ({out[0].size} against "
            f"{out[1].size})"
        )
    return np.stack([out[0]] * 3 + [out[1]] * 3)


def make_schedule(knots: Any, dtype: Any = None, **values: Any) -> Schedule:
    """Validated :class:`Schedule`: ``knots`` (6, K) as :func:`knot_table` gives; each of
    ``k_d``, ``k_v``, ``lam``, ``delta`` given (6, K) positive finite values (or None)."""
    dt = jnp.result_type(float) if dtype is None else dtype
    kn = np.asarray(knots, np.float64)
    if kn.ndim != 2 or kn.shape[0] != 6 or kn.shape[1] < 2 or np.any(np.diff(kn, axis=1) <= 0):
        raise ValueError(f"schedule.knots: expected (6, K >= 2) increasing, got {kn.tolist()}")
    unknown = set(values) - set(SCHEDULED)
    if unknown:
        raise ValueError(f"schedule: unknown gains {sorted(unknown)} (known: {SCHEDULED})")
    out = {}
    for name, v in values.items():
        if v is None:
            continue
        a = np.asarray(v, np.float64)
        if a.shape != kn.shape:
            raise ValueError(
                f"schedule.{name}: expected {kn.shape[0] * kn.shape[1]} values (6 axes x "
                f"{kn.shape[1]} knots), got shape {a.shape}"
            )
        if not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise ValueError(f"schedule.{name}: values must be positive and finite")
        out[name] = jnp.asarray(a, dt)
    if not out:
        raise ValueError("schedule: no gain is scheduled")
    return Schedule(jnp.asarray(kn, dt), **out)


def variable(eb: jax.Array) -> jax.Array:
    """The scheduling variable per axis, (6, *batch): [d, d, d, a, a, a] with d = |eb[0:3]| and
    a = |eb[3:6]| (eb: (6, *batch) pose error, m and rad). Zero where the error is; its
    derivative there is zero, not NaN."""
    e = rows(eb)
    out = []
    for part in (e[:3], e[3:]):
        sq = part[0] * part[0] + part[1] * part[1] + part[2] * part[2]
        pos = sq > 0
        out.append(jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0))
    return jnp.stack([out[0]] * 3 + [out[1]] * 3)


def _lift(a: jax.Array, ndim: int) -> jax.Array:
    """``a`` (6, *b) with ones appended so that it broadcasts against a (6, *batch) of ``ndim``."""
    return a.reshape(a.shape + (1,) * (ndim - a.ndim))


def evaluate(knots: jax.Array, values: jax.Array, s: jax.Array) -> jax.Array:
    """The piecewise-linear gain at ``s`` (6, *batch): (6, *batch). knots (6, K); values (6, K)
    or (6, K, *batch) (one schedule per member)."""
    n = knots.shape[1]
    out = None
    for j in range(n):
        vj = _lift(values[:, j], s.ndim)
        if j == 0:
            out = vj + jnp.zeros_like(s)
            continue
        lo, hi = _lift(knots[:, j - 1], s.ndim), _lift(knots[:, j], s.ndim)
        ramp = jnp.clip((s - lo) / (hi - lo), 0.0, 1.0)
        out = out + (vj - _lift(values[:, j - 1], s.ndim)) * ramp
    return out


def gains_at(sched: Schedule, eb: jax.Array) -> dict[str, jax.Array]:
    """The scheduled gains at the pose error ``eb`` (6, *batch): ``{name: (6, *batch)}`` for the
    gains the schedule sets."""
    s = variable(eb)
    return {n: evaluate(sched.knots, getattr(sched, n), s) for n in sched.names}


def knots_from_values(values: Any, n_knots: int) -> list[list[float]]:
    """A config's flat list of 6 K values (axis by axis: the K knot values of x, then y, ...) as
    (6, K) nested lists; ValueError on a wrong count."""
    a = [float(v) for v in values]
    if len(a) != 6 * n_knots:
        raise ValueError(f"expected {6 * n_knots} values (6 axes x {n_knots} knots), got {len(a)}")
    return [a[i * n_knots : (i + 1) * n_knots] for i in range(6)]
