"""Seeded draws of initial poses and of perturbed vehicles.

Every draw is a pure function of a JAX PRNG key, so a run is reproduced from its seed alone and a
resumed run draws exactly the poses the uninterrupted one would have drawn. The stream is split
once into independent purposes (training poses, held-out poses, training models, held-out models,
baseline) and the training stream is folded with the iteration number.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from auvjax.vehicle import Vehicle

#: Purposes of the seeded stream (the index is folded into the root key).
STREAMS = ("train_poses", "heldout_poses", "train_models", "heldout_models", "baseline")


def stream(seed: int, purpose: str) -> jax.Array:
    """Root key of one purpose; independent of every other purpose."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), STREAMS.index(purpose))


def iteration_key(seed: int, purpose: str, iteration: int) -> jax.Array:
    """Key of one iteration's draw (the same whether or not the run was resumed)."""
    return jax.random.fold_in(stream(seed, purpose), iteration)


def poses(key: jax.Array, n: int, eta_d, distance, angle: float, dtype=None) -> jax.Array:
    """n initial poses (n, 6) about the target ``eta_d`` (6,).

    Position offset: a uniformly random direction times a distance uniform in
    ``[distance[0], distance[1]]`` m. Each Euler-angle offset uniform in ``[-angle, angle]`` rad.

    All seven numbers of a pose come from one uniform draw (the direction from three standard
    normals by the inverse error function, as ``jax.random.normal`` makes them): every random
    draw compiles into its own generator code, so one draw keeps the program small.
    """
    dt = jnp.result_type(float) if dtype is None else dtype
    u = jax.random.uniform(key, (n, 7), dt)
    # normals from the open interval (-1, 1), as jax.random.normal draws them
    v = jnp.maximum(2.0 * u[:, :3] - 1.0, jnp.nextafter(jnp.asarray(-1.0, dt), 0.0))
    d = jnp.sqrt(jnp.asarray(2.0, dt)) * jax.scipy.special.erfinv(v)
    d = d / jnp.linalg.norm(d, axis=1, keepdims=True)
    r = distance[0] + (distance[1] - distance[0]) * u[:, 3:4]
    a = angle * (2.0 * u[:, 4:] - 1.0)
    return jnp.asarray(eta_d, dt)[None, :] + jnp.concatenate([r * d, a], axis=1)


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


def perturbed_vehicles(key: jax.Array, n: int, nominal: Vehicle, p: Perturbation) -> Vehicle:
    """n perturbed copies of ``nominal`` stacked along a leading axis (for vmap)."""
    dt = nominal.mass.dtype
    u = jax.random.uniform(key, (n, 4), dt, -1.0, 1.0)
    spread = jnp.asarray([p.mass, p.added_mass, p.drag, p.buoyancy], dt)
    f = 1.0 + u * spread

    def one(fi):
        return dataclasses.replace(
            nominal,
            mass=nominal.mass * fi[0],
            i_g=nominal.i_g * fi[0],
            m_a=nominal.m_a * fi[1],
            d_lin=nominal.d_lin * fi[2],
            d_quad=nominal.d_quad * fi[2],
            volume=nominal.volume * fi[3],
        )

    return jax.vmap(one)(f)
