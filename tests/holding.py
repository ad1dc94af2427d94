"""Stopping a run at a chosen checkpoint write, for the tests that kill it there: imports nothing
heavy, so that the process it is loaded into runs as it would without it.

:func:`hold_at` holds a real process there for a SIGKILL; :func:`snapshot_at` copies, in the
test's own process, the files a SIGKILL there would leave (the files on disk at that moment: a
kill loses only what the process had not written) and stops the run, so that every method's case
resumes from a kill's leftovers without a process of its own to start (tests/test_resume.py).
"""

from __future__ import annotations

import contextlib
from pathlib import Path


class Stopped(BaseException):
    """Raised by :func:`snapshot_at`'s hold: a BaseException, so that no handler of the run's
    for ordinary errors takes it for one of its own."""


def _at_rename(n: int, then) -> None:
    """Call ``then(folder)`` at the ``n``-th rename of ``checkpoint.json`` into place, before it
    (the checkpoint's npz is on disk and its readable copy is not); returns the undo."""
    import os

    from auvjax.io import results

    real, seen = os.replace, []

    def replace(src, dst):
        if Path(dst).name == "checkpoint.json":
            seen.append(1)
            if len(seen) == n:
                then(Path(dst).parent)
        real(src, dst)

    results.os.replace = replace
    return lambda: setattr(results.os, "replace", real)


def hold_at(n: int) -> None:
    """Sit for good at the ``n``-th rename of ``checkpoint.json`` into place (a SIGKILL then
    lands between the two files); a file ``held`` in the run's folder announces it."""
    import time

    def hold(folder):
        (folder / "held").touch()  # the announcement the test waits for
        time.sleep(600)

    _at_rename(n, hold)


@contextlib.contextmanager
def snapshot_at(n: int, dst: Path):
    """Within the block: at the ``n``-th rename of ``checkpoint.json`` into place, copy the run's
    folder to ``dst`` as it is on disk and raise :class:`Stopped` (taken here: the block ends).
    ``dst`` then holds what a SIGKILL at that point would have left."""
    import shutil

    def stop(folder):
        shutil.copytree(folder, dst)
        raise Stopped

    undo = _at_rename(n, stop)
    try:
        yield
    except Stopped:
        pass
    finally:
        undo()
    if not Path(dst).exists():
        raise AssertionError(f"the run ended before its checkpoint write {n}")
