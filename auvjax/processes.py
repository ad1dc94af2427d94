"""The processes of one run across hosts: ``jax.distributed`` started from the command line's
flags or from the cluster's environment, each process's share of a run's chunks, and the
points where the processes wait for each other.

Nothing crosses processes inside a program: each process rolls out its own chunks on its own
devices (``sharding.batch_mesh`` uses the local devices only) and writes them into the shared
output folder, as a one-process run does; process 0 then reads every chunk and writes the merged
results. ``jax.distributed`` gives the processes their index and count and a coordination
service for the barriers (docs/scaling.md#several-processes).
"""

from __future__ import annotations

import os
from typing import NamedTuple

import jax
from jax._src import distributed as _distributed  # the coordination service's client

#: Environment variables whose presence (with more than one task) means a cluster launched this
#: process as one of several: ``jax.distributed.initialize()`` then reads the rest itself.
CLUSTER_SIZE_VARIABLES = ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "PMI_SIZE")
#: How long a barrier waits for the slowest process (the others' chunks can take that long).
BARRIER_TIMEOUT_S = 24 * 3600


class Group(NamedTuple):
    """This process's ``index`` among ``count`` processes (0 of 1: a run on its own)."""

    index: int = 0
    count: int = 1

    def owns(self, chunk: int) -> bool:
        """Whether chunk ``chunk`` is this process's: chunks are dealt round-robin."""
        return chunk % self.count == self.index

    @property
    def writer(self) -> bool:
        """Whether this process writes the merged results (process 0)."""
        return self.index == 0


#: A run on its own: process 0 of 1.
ALONE = Group()


def cluster_size(environ=None) -> int:
    """The number of tasks the cluster's environment names (1 where none is named)."""
    env = os.environ if environ is None else environ
    for name in CLUSTER_SIZE_VARIABLES:
        try:
            n = int(env.get(name, "1"))
        except ValueError:
            continue
        if n > 1:
            return n
    return 1


def check_flags(coordinator: str | None, num_processes: int | None, process_id: int | None):
    """ValueError naming the flag when the three flags do not describe one process of a group:
    all three or none (``--num-processes 1`` alone is a run on its own)."""
    given = {
        "--coordinator": coordinator,
        "--num-processes": num_processes,
        "--process-id": process_id,
    }
    if all(v is None for v in given.values()) or (num_processes == 1 and process_id in (None, 0)):
        return
    missing = [k for k, v in given.items() if v is None]
    if missing:
        raise ValueError(f"{' and '.join(missing)}: needed with the other process flags")
    if ":" not in coordinator:
        raise ValueError(f"--coordinator: expected HOST:PORT, got {coordinator!r}")
    if num_processes < 1:
        raise ValueError(f"--num-processes: must be >= 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id: must be in [0, {num_processes}), got {process_id}")


def start(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> Group:
    """Join the run's group of processes and return this one's place in it.

    With the flags (all three), ``jax.distributed.initialize`` with them; without, where the
    cluster's environment names more than one task (SLURM, Open MPI, PMI), with what JAX reads
    from it; otherwise the run is on its own (0 of 1) and nothing is started. Must run before
    anything starts JAX's backend."""
    check_flags(coordinator, num_processes, process_id)
    flags = coordinator is not None and (num_processes or 1) > 1
    if not flags and cluster_size() == 1:
        return ALONE
    if flags:
        jax.distributed.initialize(
            coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
        )
    else:
        jax.distributed.initialize()
    return Group(jax.process_index(), jax.process_count())


def barrier(group: Group, name: str) -> None:
    """Wait until every process of ``group`` has reached the barrier ``name`` (nothing for a run
    on its own)."""
    if group.count == 1:
        return
    client = _distributed.global_state.client
    if client is None:
        raise RuntimeError("processes.barrier: jax.distributed is not initialised")
    client.wait_at_barrier(f"auvjax:{name}", BARRIER_TIMEOUT_S * 1000)
