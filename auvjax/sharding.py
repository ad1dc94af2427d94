"""Devices: one mesh over every local device, and the batch axis split across it.

A batch of rollouts is embarrassingly parallel, so the only layout needed is a one-dimensional
mesh over the batch (member) axis: ``NamedSharding(Mesh(devices, ("batch",)), P("batch"))``.
The same code runs on one CPU, on many host "devices" (one per core), on one GPU or on several.

On CPU, XLA may split a large fused kernel over threads of one device, but the cores are used far
better by splitting the batch over several host devices (one per core), which XLA only creates if
``--xla_force_host_platform_device_count`` is in ``XLA_FLAGS`` *before* JAX initialises its
backend. :func:`configure_host_devices` does that (the command line calls it first thing); a
user's own ``XLA_FLAGS`` always win. :func:`map_members` runs a function of the members with
each device on its own members.

Batch sizes that do not divide the device count are padded with copies of the last member and
trimmed afterwards (:func:`pad_batch`, :func:`trim_batch`), so every member's result is exactly
what it would be unsharded.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

try:  # private API: where it moved, assume the backend is up (see backend_initialised)
    from jax._src import xla_bridge as _xla_bridge
except ImportError:  # pragma: no cover
    _xla_bridge = None

#: Name of the mesh axis the batch is split over.
BATCH_AXIS = "batch"

_FLAG = "--xla_force_host_platform_device_count"
_WIDTH_FLAG = "--xla_cpu_prefer_vector_width"
#: The flags this module put into XLA_FLAGS (whatever else is there is the user's).
_ADDED: list[str] = []


def _user_flags() -> str:
    """XLA_FLAGS without the flags this module added: the user's own."""
    return " ".join(w for w in os.environ.get("XLA_FLAGS", "").split() if w not in _ADDED)


def _add_flag(flag: str) -> None:
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()
    _ADDED.append(flag)


def cpu_count() -> int:
    """Cores this process may run on (the affinity mask, not the machine's total)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def backend_initialised() -> bool:
    """True once JAX has created its backends (after that XLA_FLAGS are no longer read)."""
    try:
        return bool(_xla_bridge.backends_are_initialized())
    except AttributeError:  # private API moved (or missing): assume the worst
        return True


def configure_host_devices(n: int | None = None) -> int | None:
    """Ask XLA for ``n`` host (CPU) devices, default one per available core.

    Must run before JAX initialises its backend (the first array, ``jax.devices()``, ...).
    Does nothing when the user has set ``XLA_FLAGS`` (their choice wins; a vector width asked
    for by :func:`configure_vector_width` is not theirs), when the backend is already up, or
    when only one core is available. Harmless on GPU: the host devices exist but arrays go to
    the accelerator. Returns the count requested, or None when nothing was changed.
    """
    if _user_flags() or backend_initialised():
        return None
    n = cpu_count() if n is None else int(n)
    if n < 1:
        raise ValueError(f"devices: host device count must be >= 1, got {n}")
    if n == 1:
        return None
    _add_flag(f"{_FLAG}={n}")
    return n


def cpu_vector_width(cpuinfo: str | None = None) -> int | None:
    """512 where the CPU has AVX-512 (``avx512f`` among the flags of ``/proc/cpuinfo``, or of
    the text given), else None: XLA's own choice is kept."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
                cpuinfo = f.read()
        except OSError:  # not Linux
            return None
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            return 512 if "avx512f" in line.split() else None
    return None


def configure_vector_width() -> int | None:
    """Ask XLA:CPU for the CPU's widest vectors (512-bit on AVX-512; XLA prefers 256 there),
    as ``import auvjax`` does: the rollout runs faster (docs/performance.md#vector-width).
    Does nothing when ``XLA_FLAGS`` already name a vector width (the user's choice wins) or the
    backend is up. Returns the width asked for, or None."""
    if _WIDTH_FLAG in os.environ.get("XLA_FLAGS", "") or backend_initialised():
        return None
    width = cpu_vector_width()
    if width is None:
        return None
    _add_flag(f"{_WIDTH_FLAG}={width}")
    return width


#: ``shard="auto"`` splits a batch over CPU host devices only when each gets at least this many
#: members: below that one device ran faster than two; above it a device per core beat XLA's
#: own threading of a kernel. The threshold depends on the machine
#: (docs/performance.md#host-devices-one-program-each).
MIN_MEMBERS_PER_HOST_DEVICE = 16


def use_mesh(shard: bool | str, n: int, devices=None) -> bool:
    """Whether a batch of ``n`` members is split over the devices, for ``shard`` True, False or
    "auto" (see ``batch.rollout_batch``)."""
    if shard not in (True, False, "auto"):
        raise ValueError(f"shard: expected True, False or 'auto', got {shard!r}")
    devs = list(jax.local_devices() if devices is None else devices)
    if not shard or len(devs) < 2:
        return False
    if shard == "auto" and devs[0].platform == "cpu":
        return n >= MIN_MEMBERS_PER_HOST_DEVICE * len(devs)
    return True


@functools.cache
def _mesh(devices: tuple) -> Mesh:
    return Mesh(np.asarray(devices, dtype=object), (BATCH_AXIS,))


def batch_mesh(devices=None) -> Mesh:
    """One-dimensional mesh over ``devices`` (default: every local device of the default
    backend), axis name :data:`BATCH_AXIS`."""
    devs = tuple(jax.local_devices() if devices is None else devices)
    if not devs:
        raise ValueError("devices: need at least one device")
    return _mesh(devs)


def batch_spec() -> PartitionSpec:
    """Partition spec of an array whose leading axis is the batch: split over the mesh axis."""
    return PartitionSpec(BATCH_AXIS)


def batch_sharding(mesh: Mesh | None = None) -> NamedSharding:
    """Sharding of an array whose leading axis is the batch: split it over the mesh."""
    return NamedSharding(batch_mesh() if mesh is None else mesh, batch_spec())


def padded_size(n: int, n_devices: int) -> int:
    """Smallest multiple of ``n_devices`` that is >= ``n``."""
    return -(-n // n_devices) * n_devices


def pad_batch(tree, n_to: int):
    """Pad every leaf's leading axis to ``n_to`` with copies of the last member (None leaves are
    kept). Copies, not zeros: a padded member then runs a valid, finite rollout."""

    def pad(a):
        n = a.shape[0]
        if n == n_to:
            return a
        tail = jnp.broadcast_to(a[-1:], (n_to - n, *a.shape[1:]))
        return jnp.concatenate([a, tail], axis=0)

    return jax.tree.map(pad, tree)


def trim_batch(tree, n: int, axis: int = 0):
    """Keep the first ``n`` members along ``axis`` of every leaf (None leaves are kept)."""
    return jax.tree.map(lambda a: jax.lax.slice_in_dim(a, 0, n, axis=axis), tree)


def shard_batch(tree, mesh: Mesh | None = None):
    """Split the leading (batch) axis of every leaf over the mesh.

    Concrete arrays are placed with ``jax.device_put``; inside ``jit`` the same layout is a
    sharding constraint, so XLA partitions the computation that follows. The leading axis must
    divide the device count (see :func:`pad_batch`).
    """
    sharding = batch_sharding(mesh)
    n_dev = sharding.mesh.size
    for leaf in jax.tree.leaves(tree):
        if leaf.shape[0] % n_dev:
            raise ValueError(
                f"batch: size {leaf.shape[0]} is not a multiple of the {n_dev} devices "
                "(pad it with auvjax.sharding.pad_batch)"
            )
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(tree)):
        return jax.lax.with_sharding_constraint(tree, sharding)
    return jax.device_put(tree, sharding)


def map_members(fn, shared, members, shard: bool | str = "auto", devices=None):
    """``fn(shared, members)`` with the members split over the devices.

    members: pytree whose leaves (None allowed) all have the leading member axis; every output
    leaf of ``fn`` must have it too. shared: pytree every device gets whole (gains, a vehicle,
    the step). With ``use_mesh(shard, n)`` the members are padded to a multiple of the device
    count (copies of the last one), each device runs ``fn`` on its own members as a program of
    its own (``jax.shard_map``), and the padding is trimmed off; otherwise this is plain
    ``fn(shared, members)``. Nothing crosses devices inside ``fn``: under reverse mode the
    cotangent of ``shared`` is summed over the devices once, at the end (XLA's partitioning of a
    rollout's whole program summed it across devices at every step of the backward scan,
    an all-reduce per step; docs/scaling.md).
    """
    n = jax.tree.leaves(members)[0].shape[0]
    mesh = batch_mesh(devices) if use_mesh(shard, n, devices) else None
    if mesh is None or mesh.size == 1:
        return fn(shared, members)
    n_pad = padded_size(n, mesh.size)
    run = jax.shard_map(
        fn,
        mesh=mesh,
        in_specs=(PartitionSpec(), batch_spec()),
        out_specs=batch_spec(),
        # the fences' never-taken branches (layout.fence) build zeros that carry no varying
        # mesh axis; the members are independent, so there is nothing to check
        check_vma=False,
    )
    out = run(shared, pad_batch(members, n_pad))
    return out if n_pad == n else trim_batch(out, n)


def describe_devices(devices=None) -> dict:
    """{"count": n, "kind": device kind, "platform": ...} of the local devices used."""
    devs = list(jax.local_devices() if devices is None else devices)
    kinds = sorted({d.device_kind for d in devs})
    return {
        "count": len(devs),
        "kind": ", ".join(kinds),
        "platform": devs[0].platform,
        "processes": jax.process_count(),
    }
