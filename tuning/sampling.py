"""Seeded draws of initial poses and of perturbed vehicles.

Every draw is a pure function of a seed, so a run is reproduced from its seed alone and a resumed
run draws exactly the poses the uninterrupted one would have drawn. The stream is split once into
independent purposes (training poses, held-out poses, training models, held-out models, baseline)
and the training stream is keyed with the iteration number as well.

Poses and plants are drawn with NumPy on the host (``numpy.random.SeedSequence`` of seed, purpose
and index): a draw made by a JAX program would be a program of its own to compile at the start of
every run, and the draws are small next to the rollouts they feed. The baseline's CMA-ES, which
runs on the device, takes its JAX key from :func:`device_key`.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from auvjax.vehicle import Vehicle

#: Purposes of the seeded stream (the index enters every draw's seed).
STREAMS = ("train_poses", "heldout_poses", "train_models", "heldout_models", "baseline")


def stream(seed: int, purpose: str) -> np.random.Generator:
    """Generator of one purpose; independent of every other purpose."""
    return np.random.default_rng([seed, STREAMS.index(purpose)])


def iteration_key(seed: int, purpose: str, iteration: int) -> np.random.Generator:
    """Generator of one iteration's draw (the same whether or not the run was resumed)."""
    return np.random.default_rng([seed, STREAMS.index(purpose), 1, int(iteration)])


def device_key(seed: int, purpose: str) -> jax.Array:
    """JAX PRNG key of one purpose, for a method that draws on the device (evosax's CMA-ES)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), STREAMS.index(purpose))


def poses(rng: np.random.Generator, n: int, eta_d, distance, angle: float, dtype=None):
    """n initial poses (n, 6), a NumPy array, about the target ``eta_d`` (6,).

    Position offset: a uniformly random direction (normalised standard normals) times a distance
    uniform in ``[distance[0], distance[1]]`` m. Each Euler-angle offset uniform in
    ``[-angle, angle]`` rad. Drawn in float64, returned in ``dtype`` (default float64).
    """
    d = rng.standard_normal((n, 3))
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    u = rng.uniform(size=(n, 4))
    r = distance[0] + (distance[1] - distance[0]) * u[:, :1]
    a = angle * (2.0 * u[:, 1:] - 1.0)
    eta = np.asarray(eta_d, np.float64)[None, :] + np.concatenate([r * d, a], axis=1)
    return eta.astype(np.float64 if dtype is None else dtype)


@dataclasses.dataclass(frozen=True)
class Perturbation:
    """Relative spreads (fractions): each factor is uniform in [1 - x, 1 + x].

    mass: rigid-body mass and inertia together (same shape, different density).  added_mass: M_A.
    drag: linear and quadratic drag together.  buoyancy: displaced volume, hence B = rho g V.
    """

    mass: float = 0.02
    added_mass: float = 0.2
    drag: float = 0.3
    buoyancy: float = 0.02


def perturbation_from_config(section) -> Perturbation:
    """Relative spreads (fractions) of mass, added mass, drag and buoyancy from ``[tuning]``."""
    return Perturbation(
        mass=float(section["perturb_mass"]),
        added_mass=float(section["perturb_added_mass"]),
        drag=float(section["perturb_drag"]),
        buoyancy=float(section["perturb_buoyancy"]),
    )


def perturbed_vehicles(rng: np.random.Generator, n: int, nominal: Vehicle, p: Perturbation):
    """n perturbed copies of ``nominal`` stacked along a leading axis (for vmap), as NumPy
    arrays in the nominal's dtype."""
    f = 1.0 + rng.uniform(-1.0, 1.0, (n, 4)) * np.asarray(
        [p.mass, p.added_mass, p.drag, p.buoyancy]
    )
    stacked = jax.tree.map(lambda a: np.broadcast_to(np.asarray(a), (n, *np.shape(a))), nominal)

    def scaled(name, col):
        a = np.asarray(getattr(nominal, name))
        return (a[None] * f[:, col].reshape((n,) + (1,) * a.ndim)).astype(a.dtype)

    return dataclasses.replace(
        stacked,
        mass=scaled("mass", 0),
        i_g=scaled("i_g", 0),
        m_a=scaled("m_a", 1),
        d_lin=scaled("d_lin", 2),
        d_quad=scaled("d_quad", 2),
        volume=scaled("volume", 3),
    )
