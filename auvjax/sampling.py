"""Start poses about a target, the one place every draw of them is made: NumPy on the host (from a
``numpy.random.Generator``) and JAX inside programs (from a PRNG key).

The position is the target's plus a distance ``r`` in ``[lo, hi]`` m along a uniformly random
direction (normalised standard normals); two kinds (:data:`KINDS`) spread ``r`` and the angles:

* ``ball``: ``r`` uniform in the volume of the shell ``lo <= r <= hi`` (a ball for ``lo = 0``:
  ``r = hi u^(1/3)``), each Euler angle uniform in ``[-angle, angle]`` rad (absolute): the Monte
  Carlo's starts (``[poses]``);
* ``shell``: ``r`` uniform in ``[lo, hi]``, each Euler angle the target's plus an offset uniform
  in ``[-angle, angle]``: the tuning's starts (``[tuning.poses]``), which weigh near and far
  starts alike.

Each kind draws its uniforms in one fixed order (the NumPy front end: the directions, then for
``ball`` the radii and then the angles, for ``shell`` one (n, 4) block), so a seed gives the same
starts in every version that keeps it. Poses come back at rest-ready float64 (NumPy) or in the
key's requested dtype (JAX).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

Kind = Literal["ball", "shell"]
KINDS = get_args(Kind)


def _check(n: int, distance: Sequence[float], angle: float, kind: str) -> tuple[float, float]:
    if n < 1:
        raise ValueError(f"n: need at least one pose, got {n}")
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    lo, hi = (float(v) for v in distance)
    if not (0.0 <= lo <= hi) or not np.isfinite(hi) or not (0.0 <= angle):
        raise ValueError(
            f"distance: expected 0 <= lo <= hi and angle >= 0, got {[lo, hi]}, {angle}"
        )
    return lo, hi


def _ball_radius(xp, u, lo: float, hi: float):
    """Radii uniform in the volume of the shell [lo, hi] from uniforms u: hi (f + (1 - f) u)^(1/3)
    with f = (lo / hi)^3, which is exactly ``hi u^(1/3)`` for a ball (lo = 0)."""
    f = (lo / hi) ** 3 if hi > 0 else 0.0
    return hi * (f + (1.0 - f) * u) ** (1.0 / 3.0)


def poses(
    rng: np.random.Generator,
    n: int,
    eta_d: Sequence[float],
    distance: Sequence[float],
    angle: float,
    kind: Kind = "ball",
) -> np.ndarray:
    """n start poses (n, 6), float64 NumPy, about the target ``eta_d`` (6,) (see the module
    docstring for ``kind``)."""
    lo, hi = _check(n, distance, angle, kind)
    eta_d = np.asarray(eta_d, np.float64)
    direction = rng.normal(size=(n, 3))
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-300)
    if kind == "ball":
        r = _ball_radius(np, rng.uniform(size=(n, 1)), lo, hi)
        angles = rng.uniform(-angle, angle, size=(n, 3))
    else:
        u = rng.uniform(size=(n, 4))
        r = lo + (hi - lo) * u[:, :1]
        angles = eta_d[3:] + angle * (2.0 * u[:, 1:] - 1.0)
    return np.concatenate([eta_d[:3] + r * direction, angles], axis=1)


def poses_jax(
    key: jax.Array,
    n: int,
    eta_d: Sequence[float],
    distance: Sequence[float],
    angle: float,
    kind: Kind = "shell",
    dtype=jnp.float32,
) -> jax.Array:
    """n start poses (n, 6) in ``dtype``, distributed as :func:`poses` draws them, drawn with a
    JAX key (for programs that draw inside themselves: the worst-case searches). Traceable."""
    lo, hi = _check(n, distance, angle, kind)
    u = jax.random.uniform(key, (n, 7), dtype)
    # standard normals of the direction from uniforms (u in (-1, 1) kept off -1)
    v = jnp.maximum(2.0 * u[:, :3] - 1.0, jnp.nextafter(jnp.asarray(-1.0, dtype), 0.0))
    d = jnp.sqrt(jnp.asarray(2.0, dtype)) * jax.scipy.special.erfinv(v)
    d = d / jnp.linalg.norm(d, axis=1, keepdims=True)
    eta_d = jnp.asarray(eta_d, dtype)
    offset = angle * (2.0 * u[:, 4:] - 1.0)
    if kind == "ball":
        r, angles = _ball_radius(jnp, u[:, 3:4], lo, hi), offset
    else:
        r, angles = lo + (hi - lo) * u[:, 3:4], eta_d[3:] + offset
    return jnp.concatenate([eta_d[:3] + r * d, angles], axis=1)
