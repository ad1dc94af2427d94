"""Interrupting a run and resuming it gives the uninterrupted run's results: ``auvjax
montecarlo`` (Ctrl-C and SIGKILL), and every tuning method and worst-case search (SIGKILL between
a checkpoint's two files), without compiling again what the uninterrupted run compiled.

The Monte-Carlo interruption is made deterministic by letting the chunk runner raise
KeyboardInterrupt (what Ctrl-C raises) on its second call; a tuning run is killed while it is
held between its checkpoint files.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import holding
import jax
import montecarlo_files
import numpy as np
import pytest
import tuning_cases

from auvjax import cli
from auvjax.experiments import montecarlo

N, CHUNK = 24, 8
ARGS = [
    "montecarlo",
    "--n",
    str(N),
    "--chunk",
    str(CHUNK),
    "--save-every",
    "10",
    "--set",
    "sim.t_final=2.0",
    "--set",
    "sim.dt=0.05",
    "--x64",
    "--quiet",
    "--no-figures",
]


def _args(out, *extra):
    return [*ARGS, "--out", str(out), *extra]


def _interrupt_on(monkeypatch, call: int):
    """Make the ``call``-th chunk (1-based) raise KeyboardInterrupt; returns the call counter."""
    real = montecarlo._run_chunk
    calls = []

    def runner(*a, **k):
        calls.append(1)
        if len(calls) == call:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(montecarlo, "_run_chunk", runner)
    return calls


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    assert cli.main(_args(out)) == 0
    assert not (out / "partial").exists()  # removed after the final write
    with np.load(out / "montecarlo.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads((out / "summary.json").read_text())


@pytest.mark.slow
@pytest.mark.xdist_group("resume-uninterrupted")  # one worker builds uninterrupted
@pytest.mark.parametrize("cut_at", [1, 2, 3])
def test_interrupt_then_resume_equals_uninterrupted(
    uninterrupted, tmp_path, monkeypatch, capsys, cut_at
):
    out = tmp_path / "cut"
    _interrupt_on(monkeypatch, cut_at)
    assert cli.main(_args(out)) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert f"{cut_at - 1} of {N // CHUNK} chunks are done" in err[0]
    command = err[0].split("resume with: ", 1)[1]
    assert command.startswith("auvjax montecarlo ") and "--resume" in command
    assert f"--out {out}" in command
    chunks = sorted(p.name for p in (out / "partial").glob("chunk_*.npz"))
    assert chunks == [f"chunk_{i:05d}.npz" for i in range(cut_at - 1)]
    assert not (out / "montecarlo.npz").exists()

    # resume with exactly the printed command; the finished chunks are not run again
    calls = _interrupt_on(monkeypatch, 0)
    argv = command.split()[1:]
    assert cli.main(argv) == 0
    assert len(calls) == N // CHUNK - (cut_at - 1)
    assert not (out / "partial").exists()
    full, full_summary = uninterrupted
    with np.load(out / "montecarlo.npz") as z:
        assert sorted(z.files) == sorted(full)
        for k in z.files:
            if k == "metadata":
                continue  # holds the creation time
            # bit-identical: the same chunk programs on the same members, each chunk's results
            # stored exactly, whether or not the run stopped between chunks
            assert np.array_equal(z[k], full[k]), k
    summary = json.loads((out / "summary.json").read_text())
    assert summary["statistics"] == full_summary["statistics"]
    assert summary["settings"] == full_summary["settings"]


def test_resume_with_other_settings_is_refused(tmp_path, monkeypatch, capsys):
    out = tmp_path / "cut"
    _interrupt_on(monkeypatch, 2)
    assert cli.main(_args(out)) == 130
    capsys.readouterr()
    args = _args(out, "--resume")
    args[args.index("--n") + 1] = "32"
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("auvjax: error: --resume:")
    assert "n 24 -> 32" in err[0]
    # starting over without --resume would lose the finished chunk: refused too
    assert cli.main(_args(out)) == 2
    assert "--resume" in capsys.readouterr().err
    assert (out / "partial" / "chunk_00000.npz").exists()


def test_resume_without_interrupted_run_is_refused(tmp_path, capsys):
    assert cli.main(_args(tmp_path, "--resume")) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("auvjax: error: --resume: no interrupted run")


@pytest.mark.slow
def test_sigint_in_a_real_process_then_resume(tmp_path):
    """Ctrl-C as a real SIGINT to the console script, sent once the first chunk is on disk; the
    printed command resumes it, and the result equals an uninterrupted run's."""
    import os
    import shutil
    import signal
    import subprocess
    import sys
    import time

    exe = shutil.which("auvjax", path=os.path.dirname(sys.executable)) or shutil.which("auvjax")
    assert exe, "console script auvjax not installed"
    # chunks of 8 poses over 20 s at dt 0.01 take about a second each: the signal lands mid-run
    base = [exe, "montecarlo", "--n", "16", "--chunk", "8", "--set", "sim.t_final=20.0"]
    base += ["--quiet", "--no-figures"]
    cut, full = tmp_path / "cut", tmp_path / "full"
    proc = subprocess.Popen([*base, "--out", str(cut)], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (cut / "partial" / "chunk_00000.npz").exists():
        assert proc.poll() is None and time.monotonic() < deadline, "no chunk was written"
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    line = err.strip().splitlines()[-1]
    # normally mid-way through the second chunk; a Ctrl-C that lands in a garbage-collection
    # callback (where Python drops the exception) takes effect once that chunk is saved
    assert re.search(r"\b[12] of 2 chunks are done", line) and line.endswith("--resume"), line
    argv = line.split("resume with: ", 1)[1].split()
    assert argv[0] == "auvjax"
    subprocess.run([exe, *argv[1:]], check=True, capture_output=True, timeout=120)
    subprocess.run([*base, "--out", str(full)], check=True, capture_output=True, timeout=120)
    assert not (cut / "partial").exists()
    montecarlo_files.same_results(full, cut)


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_damaged_chunk_is_one_line_error(tmp_path, monkeypatch, capsys, damage):
    out = tmp_path / "cut"
    _interrupt_on(monkeypatch, 2)
    assert cli.main(_args(out)) == 130
    capsys.readouterr()
    chunk = out / "partial" / "chunk_00000.npz"
    data = chunk.read_bytes()
    chunk.write_bytes(b"not an npz" if damage == "garbage" else data[: len(data) // 2])
    assert cli.main(_args(out, "--resume")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "chunk_00000.npz" in err[0] and "remove it" in err[0], err


def test_ctrl_c_swallowed_in_a_gc_callback_still_interrupts(tmp_path, monkeypatch, capsys):
    """A SIGINT whose KeyboardInterrupt is raised inside a garbage-collection callback (where
    Python drops the exception) stops the run once the chunk in hand is saved, instead of being
    lost."""
    import gc
    import signal
    import sys
    import threading

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be set in the main thread")
    real = montecarlo._run_chunk
    calls = []

    def runner(*a, **k):
        calls.append(1)
        out = real(*a, **k)
        if len(calls) == 1:

            def callback(phase, info):
                gc.callbacks.remove(callback)
                signal.raise_signal(signal.SIGINT)

            gc.callbacks.append(callback)
            gc.collect()  # the handler's KeyboardInterrupt is raised, and dropped, in there
        return out

    monkeypatch.setattr(montecarlo, "_run_chunk", runner)
    dropped = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: dropped.append(u.exc_type))
    out = tmp_path / "cut"
    assert cli.main(_args(out)) == 130
    assert KeyboardInterrupt in dropped  # Python did drop it
    err = capsys.readouterr().err
    assert f"1 of {N // CHUNK} chunks are done" in err.strip().splitlines()[-1]
    assert len(calls) == 1


# ---- SIGKILL: no handler runs, nothing is flushed -----------------------------------------------

#: A real console-script run of 5 chunks; each later run is killed and resumed.
KILL_ARGS = ["montecarlo", "--n", "20", "--chunk", "4", "--set", "sim.t_final=10.0"]
KILL_ARGS += ["--quiet", "--no-figures"]
#: Runs the command with os.replace slowed for one chunk file: the process then sits between the
#: temporary file's last byte and its rename, so a SIGKILL lands in the middle of a chunk write.
SLOW_RENAME = """
import os, sys, time
from pathlib import Path
from auvjax.io import results
real_replace, target = os.replace, sys.argv[1]
def replace(src, dst):
    if Path(dst).name == target:
        Path(dst).with_suffix(".writing").touch()  # the announcement the test waits for
        time.sleep(600)
    real_replace(src, dst)
results.os.replace = replace
from auvjax.cli import main
sys.argv = ["auvjax", *sys.argv[2:]]
sys.exit(main())
"""


def _console(*args, **kw):
    import os
    import shutil
    import subprocess
    import sys

    exe = shutil.which("auvjax", path=os.path.dirname(sys.executable)) or shutil.which("auvjax")
    assert exe, "console script auvjax not installed"
    return subprocess.run([exe, *args], check=True, capture_output=True, timeout=300, **kw)


@pytest.fixture(scope="module")
def uninterrupted_console(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    _console(*KILL_ARGS, "--out", str(out))
    return out


def _kill_when(proc, path, deadline_s=300):
    import signal
    import time

    deadline = time.monotonic() + deadline_s
    while not path.exists():
        assert proc.poll() is None, "the run ended before the kill point"
        assert time.monotonic() < deadline, f"{path.name} never appeared"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL


@pytest.mark.xdist_group("resume-console")  # one worker builds uninterrupted_console
@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_sigkill_at_a_random_chunk_then_resume(tmp_path, uninterrupted_console, seed):
    """SIGKILL right after a randomly chosen chunk reached the disk (the run is then inside the
    next chunk's rollout), then --resume: the results equal the uninterrupted run's."""
    import random
    import shutil
    import subprocess
    import sys

    k = random.Random(seed).randrange(4)  # chunks 0-3 of 5: at least one is still to run
    cut = tmp_path / "cut"
    exe = shutil.which("auvjax", path=__import__("os").path.dirname(sys.executable))
    proc = subprocess.Popen([exe, *KILL_ARGS, "--out", str(cut)], stderr=subprocess.PIPE)
    _kill_when(proc, cut / "partial" / f"chunk_{k:05d}.npz")
    assert not (cut / "montecarlo.npz").exists()
    _console(*KILL_ARGS, "--out", str(cut), "--resume")
    assert not (cut / "partial").exists()
    montecarlo_files.same_results(cut, uninterrupted_console)


@pytest.mark.xdist_group("resume-console")  # one worker builds uninterrupted_console
@pytest.mark.slow
def test_sigkill_during_a_chunk_write_then_resume(tmp_path, uninterrupted_console):
    """SIGKILL while chunk 2's file is half made (its temporary file written, not yet renamed):
    the half-made file is never taken for a finished chunk, --resume runs that chunk again, and
    the results equal the uninterrupted run's."""
    import subprocess
    import sys

    cut = tmp_path / "cut"
    target = "chunk_00002.npz"
    proc = subprocess.Popen(
        [sys.executable, "-c", SLOW_RENAME, target, *KILL_ARGS, "--out", str(cut)],
        stderr=subprocess.PIPE,
    )
    _kill_when(proc, cut / "partial" / "chunk_00002.writing")
    partial = sorted(p.name for p in (cut / "partial").iterdir())
    assert target not in partial and any(n.startswith(f".{target}.") for n in partial), partial
    _console(*KILL_ARGS, "--out", str(cut), "--resume")
    montecarlo_files.same_results(cut, uninterrupted_console)


# ---- SIGKILL of every tuning method between its two checkpoint files ---------------------------

#: A real `auvjax tune` run, small: six iterations of the smoke preset.
TUNE_ARGS = ["tune", "--preset", "smoke", "--set", "tuning.iterations=6", "--no-progress"]
TUNE_ARGS += ["--set", "tuning.eval_every=2"]  # checkpoints at 2, 4, 6
#: The tuning tests' cases (problems and one run of each method), also run as a script.
CASES = Path(__file__).with_name("tuning_cases.py")
#: History keys that hold timings (they differ between runs).
TIMINGS = ("wall_s", "split")


def _checkpoint(out):
    with np.load(out / "checkpoint.npz") as z:
        record = json.loads(str(z["record_json"]))
        arrays = {k: z[k] for k in z.files if k != "record_json"}
    kinds = record["state_kinds"] + record["best_kinds"]
    # a library's own state object is compared through the results it gives, not its pickle
    names = [f"state__{i:03d}" for i in range(len(record["state_kinds"]))]
    names += [f"best__{i:03d}" for i in range(len(record["best_kinds"]))]
    arrays = {n: arrays[n] for n, kind in zip(names, kinds, strict=True) if kind != "pickle"}
    return record, arrays


def _untimed(history):
    return [{k: v for k, v in h.items() if k not in TIMINGS} for h in history]


def _same_run(a, b):
    """Two runs' results equal bit for bit: points, history, budget."""
    # bit-identical: the same programs continue from the checkpoint's exact (stored) state
    for field in a._fields:
        x, y = getattr(a, field), getattr(b, field)
        if field in ("wall_s", "compile_s"):
            continue
        if field == "history":
            assert _untimed(x) == _untimed(y)
        elif isinstance(x, dict):
            assert sorted(x) == sorted(y), field
            for k in x:
                np.testing.assert_array_equal(np.asarray(x[k]), np.asarray(y[k]), err_msg=k)
        else:
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=field)


#: The longest compilation a resumed run may do: the session cache keeps every program (a
#: ``JAX_COMPILATION_CACHE_DIR`` of the user's own may keep fewer, and a program under its
#: threshold compiles again: at 1.0 s a loaded machine's 3-fold slowdown of one failed a run);
#: the min-max case's steps took 5 s and 8 s.
RECOMPILE_S = 2.5
#: Seconds of XLA compilation while :func:`_compiling` measures (one listener for the module).
#: JAX times a program loaded from the persistent cache under the same event as a compilation
#: (one of the L-BFGS case's loads took 0.56 s alone and 4.1 s in the whole suite): a load,
#: announced by a cache-hit event just before, is not counted.
_COMPILE_S: list[float] = []
_LOADED = [False]


def _on_event(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _LOADED[0] = True


def _on_duration(event: str, s: float, **_) -> None:
    if event != "/jax/core/compile/backend_compile_duration":
        return
    if _LOADED[0]:
        _LOADED[0] = False
    else:
        _COMPILE_S.append(s)


jax.monitoring.register_event_listener(_on_event)
jax.monitoring.register_event_duration_secs_listener(_on_duration)


def _compiling(fn):
    """(fn(), the seconds of each XLA compilation during the call)."""
    before = len(_COMPILE_S)
    out = fn()
    return out, _COMPILE_S[before:]


@pytest.mark.slow
@pytest.mark.parametrize("name", [*tuning_cases.METHODS, *tuning_cases.WORST])
def test_every_method_resumes_after_sigkill_to_the_uninterrupted_results(tmp_path, name):
    """A run of the method stopped after its second checkpoint's npz reached the disk and before
    its readable copy did, then resumed from what a SIGKILL there leaves (the files on disk then,
    ``holding.snapshot_at``; a real process is killed so by the command's test below and by the
    Monte-Carlo ones above): its result, history and final checkpoint equal the uninterrupted
    run's bit for bit, and the resumed run (in the same process) compiles next to nothing: its
    state comes back as the programs saw it (a leaf restored committed to a device where the
    run's was not made the min-max run compile its steps again, 30 s). The stopped run writes
    into a folder of its own, which the resumed run never reads."""
    full = tuning_cases.run_method(name, tmp_path / "full")
    cut = tmp_path / "cut"
    with holding.snapshot_at(2, cut):
        tuning_cases.run_method(name, tmp_path / "stopped")
    record, _ = _checkpoint(cut)
    readable = json.loads((cut / "checkpoint.json").read_text())
    assert readable["iteration"] < record["iteration"]  # the kill fell between the two files
    assert record["iteration"] < full.history[-1]["iteration"]  # and before the end
    resumed, compiled_s = _compiling(lambda: tuning_cases.run_method(name, cut, resume=True))
    _same_run(full, resumed)
    # what is left to compile: at most programs under a cache threshold (none in the session's
    # cache, tests/conftest.py; ~0.05 s each under the 0.3 s of an earlier one), never one of
    # the run's steps (the min-max case's took 5 s and 8 s when they compiled again)
    assert max(compiled_s, default=0.0) < RECOMPILE_S, sorted(compiled_s)[-3:]
    (ra, xa), (rb, xb) = _checkpoint(tmp_path / "full"), _checkpoint(cut)
    assert sorted(xa) == sorted(xb) and xa
    for k in xa:
        # bit-identical: the same programs from the same stored state
        np.testing.assert_array_equal(xa[k], xb[k], err_msg=k)
    assert _untimed(ra.pop("history")) == _untimed(rb.pop("history")) and ra == rb


@pytest.mark.slow
def test_sigkill_between_the_tuning_checkpoint_files_then_resume_the_command(tmp_path):
    """The same for ``auvjax tune`` as a real process (its default method, on two host
    devices): the resumed command's gains, history and checkpoint equal the uninterrupted
    command's."""
    import subprocess
    import sys

    full = tmp_path / "full"
    _console(*TUNE_ARGS, "--out", str(full))
    cut = tmp_path / "cut"
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD_CHECKPOINT_JSON, "2", *TUNE_ARGS, "--out", str(cut)],
        stderr=subprocess.PIPE,
    )
    _kill_when(proc, cut / "held")
    record, _ = _checkpoint(cut)
    readable = json.loads((cut / "checkpoint.json").read_text())
    assert readable["iteration"] < record["iteration"]  # the kill fell between the two files
    assert not (cut / "gains.json").exists()
    _console(*TUNE_ARGS, "--out", str(cut), "--resume")
    a, b = (json.loads((d / "gains.json").read_text()) for d in (full, cut))
    assert a == b
    ha, hb = (json.loads((d / "history.json").read_text())["iterations"] for d in (full, cut))
    assert _untimed(ha) == _untimed(hb)
    (_, xa), (_, xb) = _checkpoint(full), _checkpoint(cut)
    assert sorted(xa) == sorted(xb)
    for k in xa:
        # bit-identical: the same programs from the same stored state
        np.testing.assert_array_equal(xa[k], xb[k], err_msg=k)


#: Runs the command with the rename of checkpoint.json held at its ``n``-th write: the process
#: then sits after checkpoint.npz of that iteration reached the disk and before checkpoint.json
#: did, so a SIGKILL lands between the two files.
HOLD_CHECKPOINT_JSON = f"""
import sys
sys.path.insert(0, {str(CASES.parent)!r})
import holding
holding.hold_at(int(sys.argv[1]))
from auvjax.cli import main
sys.argv = ["auvjax", *sys.argv[2:]]
sys.exit(main())
"""
