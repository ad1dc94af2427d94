"""Seeded draws of the tuning: its streams, start poses and perturbed plants.

Every draw is a pure function of a seed, so a run is reproduced from its seed alone and a resumed
run draws exactly the poses the uninterrupted one would have drawn. The stream is split once into
independent purposes (training poses, held-out poses, training models, held-out models, baseline)
and the training stream is keyed with the iteration number as well.

Poses (``auvjax.sampling``, the tuning's ``[tuning.poses]``) and plants
(``auvjax.mismatch.perturb``, spreads ``[tuning.perturb]``) are drawn with NumPy on the host: a
draw made by a JAX program would be a program of its own to compile at the start of every run,
and the draws are small next to the rollouts they feed. A method that draws on the device
(evosax's CMA-ES) takes its JAX key from :func:`device_key`.
"""

from __future__ import annotations

import jax
import numpy as np

from auvjax import mismatch, sampling as poses_
from auvjax.vehicle import Vehicle

#: Purposes of the seeded stream (the index enters every draw's seed).
STREAMS = ("train_poses", "heldout_poses", "train_models", "heldout_models", "baseline")
#: The factors of ``[tuning.perturb]`` in the order a draw takes them.
FACTORS = ("mass", "added_mass", "damping", "volume")


def stream(seed: int, purpose: str) -> np.random.Generator:
    """Generator of one purpose; independent of every other purpose."""
    return np.random.default_rng([seed, STREAMS.index(purpose)])


def iteration_key(seed: int, purpose: str, iteration: int) -> np.random.Generator:
    """Generator of one iteration's draw (the same whether or not the run was resumed)."""
    return np.random.default_rng([seed, STREAMS.index(purpose), 1, int(iteration)])


def device_key(seed: int, purpose: str) -> jax.Array:
    """JAX PRNG key of one purpose, for a method that draws on the device (evosax's CMA-ES)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), STREAMS.index(purpose))


def poses(rng: np.random.Generator, n: int, eta_d, table, dtype=None) -> np.ndarray:
    """n start poses (n, 6), a NumPy array in ``dtype`` (default float64), about the target
    ``eta_d`` (6,), drawn as the ``[tuning.poses]`` table ``table`` says."""
    eta = poses_.poses(rng, n, eta_d, table.distance, table.angle, table.kind)
    return eta.astype(np.float64 if dtype is None else dtype)


def factors(rng: np.random.Generator, n: int, spreads) -> np.ndarray:
    """(n, 4) plant factors, column j uniform in ``[1 - x_j, 1 + x_j]`` for the spread x_j of
    ``FACTORS[j]`` in ``spreads`` (a ``[tuning.perturb]`` table), float64."""
    x = np.asarray([getattr(spreads, name) for name in FACTORS])
    return 1.0 + rng.uniform(-1.0, 1.0, (n, 4)) * x


def perturbed_plant(nominal: Vehicle, f) -> Vehicle:
    """The plant of the factors ``f`` (4,) or (n, 4) in :data:`FACTORS` order
    (``auvjax.mismatch.perturb``; with (n, 4) every leaf of ``nominal`` must carry the leading
    axis n). Traceable; NumPy in, NumPy out."""
    by = dict(zip(FACTORS, (f[..., j] for j in range(4)), strict=True))
    return mismatch.perturb(
        nominal,
        mass=by["mass"],
        volume=by["volume"],
        added_mass=by["added_mass"],
        damping=by["damping"],
    )


def perturbed_vehicles(rng: np.random.Generator, n: int, nominal: Vehicle, spreads) -> Vehicle:
    """n perturbed copies of ``nominal`` stacked along a leading axis (for vmap), as NumPy arrays
    in the nominal's dtype; the factors of :func:`factors`."""
    stacked = jax.tree.map(lambda a: np.broadcast_to(np.asarray(a), (n, *np.shape(a))), nominal)
    return perturbed_plant(stacked, factors(rng, n, spreads))
