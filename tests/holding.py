"""Holding a process at a chosen checkpoint write, for the tests that kill it there: imports
nothing heavy, so that the process it is loaded into runs as it would without it."""

from __future__ import annotations

from pathlib import Path


def hold_at(n: int) -> None:
    """Sit for good at the ``n``-th rename of ``checkpoint.json`` into place: the checkpoint's
    npz is on disk and its readable copy is not (a SIGKILL then lands between the two)."""
    import os
    import time

    from auvjax.io import results

    real, seen = os.replace, []

    def replace(src, dst):
        if Path(dst).name == "checkpoint.json":
            seen.append(1)
            if len(seen) == n:
                (Path(dst).parent / "held").touch()  # the announcement the test waits for
                time.sleep(600)
        real(src, dst)

    results.os.replace = replace
