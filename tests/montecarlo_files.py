"""Comparing the files of two ``auvjax montecarlo`` runs (an interrupted and resumed run, a run
across processes) with those of a plain run of the same settings."""

from __future__ import annotations

import json

import numpy as np


def same_results(a_dir, b_dir) -> dict:
    """Assert that ``b_dir``'s ``montecarlo.npz`` equals ``a_dir``'s in every array, bit for bit
    (the same chunk programs on the same members, chunks stored exactly), and its summary's
    statistics and settings equal; returns ``b_dir``'s summary."""
    with np.load(a_dir / "montecarlo.npz") as a, np.load(b_dir / "montecarlo.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            assert k == "metadata" or np.array_equal(a[k], b[k]), k
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a_dir, b_dir))
    assert sa["statistics"] == sb["statistics"]
    assert sa["settings"] == sb["settings"]
    return sb
