"""Verification of Monte-Carlo members: which results a fixed step cannot vouch for, and when a
re-run confirms one.

A member is *flagged* when any of these holds (``flag``):

- it diverged (non-finite state, or in Euler attitude |theta| reached the pitch limit);
- its V rose beyond the V-check tolerance at some step (Theorem 1 says V never rises), where
  the theorem applies: the paper's closed loop (no actuator, sensor or current, and the model
  that compensates g is the plant). Elsewhere V may rise in the exact solution (a saturated
  thruster does not exert the law's force), so a rise says nothing about the step;
- in Euler attitude, its largest |theta| came within ``pitch_margin`` of pi/2, where the Euler
  rates T(eta) and the law's J^T grow as 1/cos(theta) (the cause is then *the singularity*);
- it turned too fast for the step: its largest body angular speed times ``dt`` exceeds
  ``max_rotation`` rad, beyond which a fixed step's truncation error on the attitude is no longer
  small.

A flagged member is re-run with an adaptive integrator at tightening tolerances (in quaternion
attitude when the singularity is a cause) until two successive tolerances *agree*
(:func:`agree`): the same divergence status, final positions within ``tol`` m and settling times
within 1.5 ``dt`` of each other (or both never settled). The result of the tighter one then
replaces the member's; a member whose tolerances never agree is *unresolved*: reported, and not
counted as a success. The re-runs themselves are in :mod:`auvjax.experiments.montecarlo`; what
they find over the paper's pose ball: docs/attitude.md#findings.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

#: Per-member verification status stored as ``verification`` in ``montecarlo.npz``.
NOT_FLAGGED, RESOLVED, UNRESOLVED = 0, 1, 2


class Flags(NamedTuple):
    """Boolean masks (N,): ``flagged`` (any cause) and ``singular`` (the Euler singularity is a
    cause: re-run in quaternion attitude)."""

    flagged: np.ndarray
    singular: np.ndarray


def flag(
    res: dict[str, np.ndarray],
    dt: float,
    attitude: str,
    pitch_margin: float,
    max_rotation: float,
    theorem_applies: bool = True,
) -> Flags:
    """The members of the batch ``res`` to verify (criteria: module doc).

    res: per-member arrays ``diverged``, ``v_increase_count``, ``pitch_max`` (rad) and
    ``rate_max`` (rad/s) of a Monte-Carlo batch; dt: the step, s; attitude: the run's attitude;
    theorem_applies: whether a rise of V flags a member (Theorem 1's closed loop).
    """
    diverged = np.asarray(res["diverged"], bool)
    v_rise = (np.asarray(res["v_increase_count"]) > 0) & theorem_applies
    pitch = np.asarray(res["pitch_max"], float)
    fast = np.asarray(res["rate_max"], float) * dt > max_rotation
    euler = attitude == "euler"
    singular = euler & ((pitch >= math.pi / 2 - pitch_margin) | diverged)
    return Flags(diverged | v_rise | singular | fast, singular)


def agree(a: dict[str, np.ndarray], b: dict[str, np.ndarray], dt: float, tol: float) -> np.ndarray:
    """(K,) bool: runs ``a`` and ``b`` of the same K members agree (module doc). Each holds
    ``diverged``, ``eta_final`` (K, 6) and ``settle_time`` (K,) (``inf``: never settled)."""
    same_div = np.asarray(a["diverged"], bool) == np.asarray(b["diverged"], bool)
    pa, pb = np.asarray(a["eta_final"], float), np.asarray(b["eta_final"], float)
    close = np.linalg.norm(pa[:, :3] - pb[:, :3], axis=1) <= tol
    ta, tb = np.asarray(a["settle_time"], float), np.asarray(b["settle_time"], float)
    both_never = ~np.isfinite(ta) & ~np.isfinite(tb)
    with np.errstate(invalid="ignore"):
        times = both_never | (np.abs(ta - tb) <= 1.5 * dt)
    return same_div & close & times


def summary(status: np.ndarray, limit: int = 1000) -> dict:
    """``statistics.verification`` of ``summary.json`` from the per-member status (N,):
    ``flagged``, ``resolved``, ``unresolved`` counts and the first ``limit``
    ``unresolved_indices``."""
    status = np.asarray(status)
    unresolved = np.flatnonzero(status == UNRESOLVED)
    return {
        "flagged": int(np.sum(status != NOT_FLAGGED)),
        "resolved": int(np.sum(status == RESOLVED)),
        "unresolved": int(unresolved.size),
        "unresolved_indices": unresolved[:limit].tolist(),
    }
