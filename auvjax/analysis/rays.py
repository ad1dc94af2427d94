"""Crossings along a ray: where the starts evaluated at distances ``s`` along one direction
change from settling (``ok`` True) to not, which of them to bisect or confirm next, and the
grids that find them (the re-search of :mod:`auvjax.experiments.basin`, docs/basin.md). Pure
Python and NumPy on the (s, settled) samples of one ray; no rollouts.
"""

from __future__ import annotations

import math

import numpy as np

#: The scan's grid ratio is ``1 + SCAN_STEP * margin`` (:func:`scan_grid`): below ``1 +
#: margin``, and one bisection of a bracket of two neighbouring grid starts makes it
#: :func:`narrow` (``SCAN_STEP <= 1``).
SCAN_STEP = 0.75


def narrow(lo: float, hi: float, margin: float) -> bool:
    """Whether the bracket [lo, hi] is narrow enough to confirm its midpoint s*: ``hi - lo <=
    margin lo / 2``. Then s* is within ``margin s* / 4`` of the crossing inside the bracket, and
    the confirmation pair (1 -+ margin) s* lies outside [lo, hi], at least ``3/4 margin s*``
    from that crossing: it tests the ray beyond the bracket's ends, not at them, and bisecting
    further would not change which crossing the pair tests (lo = 0 is never narrow)."""
    return hi - lo <= 0.5 * margin * lo


def crossings(s, ok) -> list[tuple[float, float]]:
    """The crossings that the starts evaluated along one ray bracket: every pair (lo, hi) of
    neighbours in the order of ``s`` with lo settling and hi not (``ok``: settled)."""
    pts = sorted({(float(x), bool(y)) for x, y in zip(s, ok, strict=True)})
    pairs = zip(pts[:-1], pts[1:], strict=True)
    return [(a, b) for (a, ya), (b, yb) in pairs if ya and not yb and a < b]


def candidates(s, ok, tried=(), below=None, upto=None) -> list[tuple[float, float]]:
    """The crossings (:func:`crossings`) of the starts ``s`` evaluated along one ray (``ok``:
    settled) still to be confirmed, nearest first: none inside a bracket of ``tried`` (one
    whose pair was simulated; starts evaluated inside it later split it, it is not tried
    again), only those entirely below ``below`` (the lo of the crossing confirmed so far: only
    a nearer one can replace it) and starting below ``upto`` (the scan's end)."""
    out = []
    for a, b in crossings(s, ok):
        if any(t0 <= a and b <= t1 for t0, t1 in tried):
            continue
        if (below is not None and b > below) or (upto is not None and a >= upto):
            continue
        out.append((a, b))
    return out


def scan_grid(s_from: float, s_to: float, margin: float) -> np.ndarray:
    """The scan's starts along a ray, ascending: ``s_to / (1 + SCAN_STEP margin)^j``, j = 0, 1,
    ..., down to ``s_from``. The ratio is below ``1 + margin``: a crossing c around which the
    ray is monotone over [(1 - margin) c, (1 + margin) c] (settled below c, not above) has two
    neighbouring grid starts within that interval, one on each side, so the scan brackets every
    crossing that holds at the margin's scale, and one bisection makes that bracket
    :func:`narrow`."""
    r = 1.0 + SCAN_STEP * margin
    n = int(math.floor(math.log(s_to / s_from) / math.log(r))) + 1
    return s_to / r ** np.arange(n - 1, -1, -1, dtype=float)


def dyadic(lo: float, hi: float, margin: float, limit: int) -> list[float]:
    """Up to ``limit`` points bisecting [lo, hi], coarsest first (the midpoint, the quarters,
    ...), down to the level whose sub-brackets are :func:`narrow`: however many of them a round
    takes, they split the bracket evenly."""
    out, w, level = [], hi - lo, 1
    while len(out) < limit and not narrow(lo, lo + w / 2 ** (level - 1), margin):
        step = w / 2**level
        out += [lo + (2 * j + 1) * step for j in range(2 ** (level - 1))]
        level += 1
    return out[:limit]


def non_monotone(h: list[tuple]) -> bool:
    """Whether a failing s was evaluated below a settling s along the ray of history ``h``."""
    good = [e[0] for e in h if e[1]]
    bad = [e[0] for e in h if not e[1]]
    return bool(good and bad and min(bad) < max(good))


def fill_round(lists: dict, open_: list, slots: int) -> tuple[list, list, list]:
    """One round's starts from each open direction's wanted items ``lists[i]`` (in order,
    each ``(bracket or None, points)``; a bracket ``(lo, hi, s*)`` comes with its pair of
    points): every direction of ``open_`` gets its first item, then the items that still fit in
    ``slots`` points go round the directions, one more each in turn. Returns the direction of
    every point, the points, and per pair taken ``(direction, bracket, index of its first
    point)``."""
    take = dict.fromkeys(open_, 1)
    total = sum(len(lists[i][0][1]) for i in open_)
    grew = True
    while grew:
        grew = False
        for i in open_:
            k = take[i]
            if k < len(lists[i]) and total + len(lists[i][k][1]) <= slots:
                take[i], total, grew = k + 1, total + len(lists[i][k][1]), True
    idx, s, pairs = [], [], []
    for i in open_:
        for br, pts in lists[i][: take[i]]:
            if br is not None:
                pairs.append((i, br, len(s)))
            idx += [i] * len(pts)
            s += pts
    return idx, s, pairs


class Ray:
    """The bookkeeping of one finite direction's re-search: every start evaluated along the
    ray (``hist``: (s, settled, cause, settle time)), the crossing confirmed so far (``best``,
    (lo, hi, s*, inside settles, outside settles), nearest wins), the pairs that failed
    (``failed``), the brackets tried (``tried``) and the scan's grid once started (``grid``).
    ``margin``: the confirmation's; ``s_end``: the scan's end, past ``s_max``."""

    def __init__(self, hist: list, first: tuple, confirmed: bool, margin: float, s_end: float):
        self.hist, self.margin, self.s_end = hist, margin, s_end
        self.best, self.failed, self.tried, self.grid = None, [], [], None
        lo, hi, s_star = first[:3]
        if confirmed:
            self.best = first
        else:
            self.failed.append(first)
            # the search's bracket counts as tried where the pair was that of an s* inside it
            if lo <= s_star <= hi:
                self.tried.append((lo, hi))

    def candidates(self) -> list[tuple[float, float]]:
        """The crossings still to confirm (:func:`candidates`), nearest first."""
        s, ok = [e[0] for e in self.hist], [e[1] for e in self.hist]
        below = None if self.best is None else self.best[0]
        return candidates(s, ok, self.tried, below, self.s_end)

    def scan_left(self) -> list[float]:
        """The scan's starts not yet evaluated (below the crossing confirmed, if any)."""
        if self.grid is None:
            return []
        seen = {e[0] for e in self.hist}
        b = self.best
        return [float(x) for x in self.grid if x not in seen and (b is None or x < b[0])]

    def pending(self) -> bool:
        """Whether anything is left to evaluate: a crossing, a scan start or a scan not begun
        on a ray with none confirmed."""
        scan_due = self.best is None and self.grid is None
        return bool(self.candidates() or self.scan_left() or scan_due)

    def start_scan(self, s_max: float) -> None:
        """Where every crossing seen failed its pair and none confirmed: the scan's grid from
        half the nearest failing start up to ``s_end`` (:func:`scan_grid`)."""
        if self.best is None and self.grid is None and not self.candidates():
            f = min((e[0] for e in self.hist if not e[1]), default=s_max)
            self.grid = scan_grid(0.5 * f, self.s_end, self.margin)

    def wants(self, limit: int) -> list[tuple]:
        """The next round's items, in order, at most ``limit``: (bracket or None, points); a
        narrow crossing's pair (1 -+ margin) s* with its bracket (lo, hi, s*), a wide one's
        bisection points (:func:`dyadic`), then scan starts."""
        m, items = self.margin, []
        for lo, hi in self.candidates():
            if narrow(lo, hi, m):
                mid = 0.5 * (lo + hi)
                items.append(((lo, hi, mid), [(1.0 - m) * mid, (1.0 + m) * mid]))
            else:
                items += [(None, [x]) for x in dyadic(lo, hi, m, limit)]
            if len(items) >= limit:
                return items[:limit]
        items += [(None, [x]) for x in self.scan_left()[: limit - len(items)]]
        return items

    def record_pair(self, bracket: tuple, inside_ok: bool, outside_ok: bool) -> None:
        """A pair's outcome: its bracket tried; confirmed (nearest so far) or failed."""
        lo, hi, mid = bracket
        rec = (lo, hi, mid, inside_ok, outside_ok)
        self.tried.append((lo, hi))
        if not inside_ok or outside_ok:
            self.failed.append(rec)
        elif self.best is None or lo < self.best[0]:
            self.best = rec
