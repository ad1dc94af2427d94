"""One Monte-Carlo run across processes (``auvjax.processes``, ``auvjax montecarlo
--coordinator``): two local processes under ``jax.distributed`` give the one-process run's files,
per-member arrays bit for bit in float64; a process killed mid-run is resumed with ``--resume``.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import montecarlo_files
import pytest

from auvjax import processes

#: A run of 8 chunks (4 per process) on a short horizon: its programs compile in seconds.
ARGS = [
    "montecarlo",
    *("--n", "4000", "--seed", "3", "--chunk", "500", "--save-every", "50"),
    *("--set", "sim.t_final=10.0", "--x64", "--quiet", "--no-figures", "--no-verify"),
]
N_CHUNKS = 8
TIMEOUT_S = 300


def test_chunks_are_dealt_round_robin_and_the_writer_is_process_0():
    groups = [processes.Group(i, 3) for i in range(3)]
    owners = [[g.index for g in groups if g.owns(c)] for c in range(8)]
    assert owners == [[c % 3] for c in range(8)]
    assert [g.writer for g in groups] == [True, False, False]
    assert processes.Group().owns(5) and processes.Group().writer


@pytest.mark.parametrize(
    "flags, match",
    [
        (("host:1", 2, None), "--process-id"),
        ((None, 2, 1), "--coordinator"),
        (("host:1", None, None), "--num-processes and --process-id"),
        (("host", 2, 0), "HOST:PORT"),
        (("host:1", 2, 2), r"--process-id: must be in \[0, 2\)"),
        (("host:1", 0, 0), "--num-processes: must be >= 1"),
    ],
)
def test_incomplete_or_wrong_process_flags_are_refused(flags, match):
    with pytest.raises(ValueError, match=match):
        processes.check_flags(*flags)


def test_no_flags_or_one_process_is_a_run_on_its_own(monkeypatch):
    for name in processes.CLUSTER_SIZE_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    assert processes.start() == processes.Group()
    assert processes.start(None, 1, None) == processes.Group()
    assert processes.cluster_size({"SLURM_NTASKS": "4"}) == 4
    assert processes.cluster_size({"SLURM_NTASKS": "1", "OMPI_COMM_WORLD_SIZE": "x"}) == 1


def _exe() -> str:
    exe = shutil.which("auvjax", path=os.path.dirname(sys.executable)) or shutil.which("auvjax")
    assert exe, "console script auvjax not installed"
    return exe


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    # one host device per process: the two processes share this machine's cores
    return {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1"}


def _group(out, port, *extra):
    """The two processes of a run into ``out``, started."""
    return [
        subprocess.Popen(
            [_exe(), *ARGS, "--out", str(out), *extra, "--coordinator", f"127.0.0.1:{port}"]
            + ["--num-processes", "2", "--process-id", str(i)],
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]


def _finish(procs) -> list[str]:
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=TIMEOUT_S)
        assert p.returncode == 0, err[-3000:]
        outs.append(out)
    return outs


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    out = tmp_path_factory.mktemp("one")
    subprocess.run(
        [_exe(), *ARGS, "--out", str(out)],
        env=_env(),
        check=True,
        capture_output=True,
        timeout=TIMEOUT_S,
    )
    return out


@pytest.mark.slow
@pytest.mark.xdist_group("processes")
def test_two_processes_give_the_one_process_files(tmp_path, one_process):
    out = tmp_path / "two"
    logs = _finish(_group(out, _port()))
    summary = montecarlo_files.same_results(one_process, out)
    assert summary["chunks"] == {"total": N_CHUNKS, "resumed_from_disk": 0, "processes": 2}
    assert "process 1 of 2 ran 4 of its 4 chunks (of 8)" in logs[1], logs[1]
    assert not (out / "partial").exists()


@pytest.mark.slow
@pytest.mark.xdist_group("processes")
def test_a_process_killed_mid_run_then_resumed_completes_it(tmp_path, one_process):
    """SIGKILL process 1 once one of its chunks is on disk (the run is then inside its next);
    the group ends (JAX's coordination service stops a group that lost a process; here process
    0 is stopped at once instead of after its heartbeat timeout), and the same two commands with
    --resume complete the run with every finished chunk kept."""
    out = tmp_path / "cut"
    procs = _group(out, _port())
    first = out / "partial" / "chunk_00001.npz"  # process 1's first chunk
    deadline = time.monotonic() + TIMEOUT_S
    while not first.exists():
        assert all(p.poll() is None for p in procs), "a process ended before the kill point"
        assert time.monotonic() < deadline, f"{first.name} never appeared"
        time.sleep(0.01)
    procs[1].send_signal(signal.SIGKILL)
    procs[1].wait(timeout=60)
    assert procs[1].returncode == -signal.SIGKILL
    done = sorted(p.name for p in (out / "partial").glob("chunk_*.npz"))
    assert len(done) < N_CHUNKS, done
    procs[0].send_signal(signal.SIGKILL)
    procs[0].communicate(timeout=60)
    assert not (out / "montecarlo.npz").exists()
    _finish(_group(out, _port(), "--resume"))
    summary = montecarlo_files.same_results(one_process, out)
    assert summary["chunks"]["resumed_from_disk"] >= 1
    assert not (out / "partial").exists()
