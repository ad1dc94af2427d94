"""Held-out figures of merit, the before/after table, the wall-time table of a race, and the
entries of ``worst.json``."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from auvjax.analysis import intervals, statistics
from tuning import params, worst
from tuning.problem import Problem

#: Columns of the before/after table: (key, header, format).
COLUMNS = (
    ("cost", "cost", "{:.4f}"),
    ("error_term", "error", "{:.4f}"),
    ("torque_term", "torque", "{:.4f}"),
    ("settle_p50_s", "settle p50 [s]", "{:.2f}"),
    ("settle_p90_s", "settle p90 [s]", "{:.2f}"),
    ("peak_force_N", "peak force [N]", "{:.0f}"),
    ("peak_moment_Nm", "peak moment [N m]", "{:.1f}"),
    ("success_rate", "success", "{:.3f}"),
    ("diverged", "diverged", "{:d}"),
)


def evaluate(problem: Problem, theta, eta0, plants=None) -> dict:
    """Figures of merit of ``theta`` over the poses ``eta0`` (N, 6) (and plants, if given).

    The settling time and the percentiles are those of the Monte Carlo
    (:mod:`auvjax.analysis.statistics`, the one home of the definitions), over the tuning's
    horizon and step, with the scenario's ``[settle]`` tolerances: a test holds both reports to
    the same numbers on the same members.

    cost, error_term, torque_term: means over members. settle_p50_s / settle_p90_s: percentiles of
    the settling time over the members that did not diverge (one outside the tolerance at the
    horizon counts as never settled: ``inf``, reported as None). peak_force_N / peak_moment_Nm:
    the largest |tau| component over members (translational / rotational axes). success_rate:
    the fraction settled in the tolerance ball and not diverged, which is the Monte Carlo's
    ``settled_rate`` (its ``success_rate`` also counts members inside the paper's target set).
    ``at_bound``: the tuned parameters that ended on a bound of their box (:func:`at_bound`) is
    the caller's to add. Beside ``success_rate``, ``settle_p50_s`` and ``settle_p90_s`` their
    exact 95 % intervals ``<key>_ci95`` ([lo, hi]; a percentile's ends may be ``inf`` or ``-inf``,
    ``null`` in the JSON) and ``failure_upper95``, the one-sided bound of the probability of not
    settling (:mod:`auvjax.analysis.statistics`).
    """
    r = problem.programs.evaluate(theta, eta0, plants)
    r = {k: np.asarray(v) for k, v in r._asdict().items()}
    settle = np.where(r["settled"], r["settle_time"], np.inf)[~r["diverged"].astype(bool)]

    def pct(q):
        v = statistics.percentile(settle, q)
        return v if math.isfinite(v) else None

    ci = intervals.CI
    n = int(r["cost"].shape[0])
    return dict(
        n=n,
        cost=float(np.mean(r["cost"])),
        error_term=float(np.mean(r["error"])),
        torque_term=float(np.mean(r["torque"])),
        settle_p50_s=pct(50),
        **{"settle_p50_s" + ci: list(intervals.percentile_interval(settle, 50))},
        settle_p90_s=pct(90),
        **{"settle_p90_s" + ci: list(intervals.percentile_interval(settle, 90))},
        peak_force_N=float(np.max(r["peak_tau"][:, :3])),
        peak_moment_Nm=float(np.max(r["peak_tau"][:, 3:])),
        **statistics.success_entries(int(np.sum(r["settled"])), n),
        diverged=int(np.sum(r["diverged"])),
    )


def _cell(m: Mapping, key: str, fmt: str) -> str:
    """A table cell: the value (``n/a``: None), then its 95 % interval where the row has one
    (a rate's rounded outwards), and for the success rate the failure bound where none failed."""
    v = m.get(key)
    text = "n/a" if v is None else fmt.format(v)
    ci = m.get(key + intervals.CI)
    if ci is None:
        return text
    if key == "success_rate":  # three decimals, as the column's
        lo, hi = math.floor(ci[0] * 1000) / 1000, math.ceil(ci[1] * 1000) / 1000
        return f"{text} [{lo:.3f}, {hi:.3f}]" + intervals.format_failure(m, short=True)
    return f"{text} {intervals.format_interval(ci, fmt)}"


def format_table(rows: Mapping[str, Mapping]) -> str:
    """Plain-text table: one line per row name (e.g. "paper", "tuned"); rates and percentiles
    with their exact 95 % intervals in brackets."""
    head = ["gains"] + [h for _, h, _ in COLUMNS]
    lines = []
    for name, m in rows.items():
        lines.append([name] + [_cell(m, key, fmt) for key, _, fmt in COLUMNS])
    widths = [max(len(head[i]), *(len(c[i]) for c in lines)) for i in range(len(head))]
    fmt_line = lambda cs: "  ".join(c.rjust(w) for c, w in zip(cs, widths, strict=True))  # noqa: E731
    return "\n".join(
        [fmt_line(head), fmt_line(["-" * w for w in widths])] + [fmt_line(c) for c in lines]
    )


def format_markdown(rows: Mapping[str, Mapping]) -> str:
    """The same table in Markdown (for the docs)."""
    head = "| gains | " + " | ".join(h for _, h, _ in COLUMNS) + " |"
    sep = "|---" * (len(COLUMNS) + 1) + "|"
    body = []
    for name, m in rows.items():
        vals = [_cell(m, key, fmt) for key, _, fmt in COLUMNS]
        body.append(f"| {name} | " + " | ".join(vals) + " |")
    return "\n".join([head, sep, *body])


def _reached(points, target):
    """Wall time of the first (wall_s, cost) point at or below target (None: never)."""
    return next((t for t, c in points if c <= target), None)


def race_rows(optimizer: str, res, baselines: Sequence = ()) -> list[dict]:
    """The wall-time table of a run with baselines: one row per method (the gradient run
    first) with its steps, rollouts, compile and wall seconds, final held-out cost, and the
    wall time at which it first reached each baseline's final held-out cost."""
    grad = [
        (h["wall_s"], h["heldout_cost"]) for h in res.history if h.get("heldout_cost") is not None
    ]
    rows = [
        dict(
            method=f"gradient ({optimizer})",
            steps=res.iterations,
            rollouts=res.rollouts,
            compile_s=sum(res.compile_s.values()),
            wall_s=res.wall_s,
            heldout=res.best_heldout,
            points=grad,
        )
    ]
    for b in baselines:
        pts = [
            (h["wall_s"], h["heldout_cost"]) for h in b.history if h.get("heldout_cost") is not None
        ]
        rows.append(
            dict(
                method=b.method,
                steps=len(b.history) - 1,
                rollouts=b.rollouts,
                compile_s=sum(b.compile_s.values()),
                wall_s=b.wall_s,
                heldout=pts[-1][1],
                points=pts,
            )
        )
    for b, ref in zip(baselines, rows[1:], strict=True):
        for row in rows:
            row[f"reached_{b.method}_s"] = _reached(row["points"], ref["heldout"])
    for row in rows:
        row.pop("points")
    return rows


def format_race(rows: Sequence[Mapping]) -> str:
    """Plain-text wall-time table of :func:`race_rows`."""
    refs = [k for k in rows[0] if k.startswith("reached_")]
    head = ["method", "steps", "rollouts", "compile s", "wall s", "held-out"]
    head += [f"to {k[len('reached_') : -2]} final, s" for k in refs]
    lines = []
    for r in rows:
        cells = [
            r["method"],
            str(r["steps"]),
            str(r["rollouts"]),
            f"{r['compile_s']:.1f}",
            f"{r['wall_s']:.1f}",
            f"{r['heldout']:.4f}",
        ]
        cells += ["not reached" if r[k] is None else f"{r[k]:.1f}" for k in refs]
        lines.append(cells)
    widths = [max(len(head[i]), *(len(c[i]) for c in lines)) for i in range(len(head))]
    fmt_line = lambda cs: "  ".join(c.rjust(w) for c, w in zip(cs, widths, strict=True))  # noqa: E731
    return "\n".join(
        [fmt_line(head), fmt_line(["-" * w for w in widths])] + [fmt_line(c) for c in lines]
    )


def bound_hits(space, theta, rel: float = 1e-3) -> list[str]:
    """The tuned parameters (``name`` or ``name[i]`` per axis) whose value lies within ``rel`` of
    its log-range of a bound of its box: a gain the bounds stopped, which the report names."""
    hits = []
    for name, v in params.decode(space, theta).items():
        lo, hi = space.bound(name)
        s = np.log(np.asarray(v, np.float64) / lo) / math.log(hi / lo)
        for i, si in np.ndenumerate(np.atleast_1d(s)):
            if si < rel or si > 1.0 - rel:
                side = "lower" if si < rel else "upper"
                hits.append((f"{name}[{i[0]}]" if np.ndim(s) else name) + f" ({side})")
    return hits


def worst_entry(problem: worst.Problem, res) -> dict:
    """The ``methods.<name>`` entry of ``worst.json`` of a search's result
    (``tuning.run.Found``): the worst case, the values at it, the re-simulated objective and
    its relative (and absolute) difference, the budget spent and the curve. The objective and
    the curve are the objective's own values (``tuning.worst.reported``: the robustness, which
    the search minimised, not its negation)."""
    re = worst.resimulate(problem, res.z)
    again = re[problem.objective]
    found = worst.reported(problem.objective, res.worst)
    rel = abs(again - found) / max(abs(found), np.finfo(np.float64).tiny)
    curve = [[n, None if w is None else worst.reported(problem.objective, w)] for n, w in res.curve]
    return dict(
        worst_cost=found,
        **worst.case_dict(problem, res.z),
        rollouts=res.rollouts,
        wall_s=res.wall_s,
        values=res.values,
        resimulated=again,
        resimulated_values=re,
        rel_diff=rel,
        abs_diff=abs(again - found),
        curve=curve,
    )


def campaign_entry(problem: worst.Problem, camp, level: float = intervals.LEVEL) -> dict:
    """The ``methods.<name>`` entry of ``campaign.json`` of a ``tuning.run.Campaign``: per seed
    (``runs``) whether it falsified, the rollouts to the first counterexample, the least
    robustness found and its re-simulation (``worst_entry``'s); the falsification ``rate`` over
    the seeds with its exact ``interval`` at ``level``
    (``auvjax.analysis.intervals.binomial_interval``), and the median rollouts to the first
    counterexample over the seeds that found one (None where none did)."""
    runs = []
    for seed, res, hit, n_first in zip(
        camp.seeds, camp.found, camp.falsified, camp.to_first, strict=True
    ):
        e = worst_entry(problem, res)
        runs.append(
            dict(
                seed=seed,
                falsified=hit,
                to_first=n_first,
                robustness=e["worst_cost"],
                resimulated=e["resimulated"],
                abs_diff=e["abs_diff"],
                resimulated_falsified=bool(e["resimulated"] < 0),
                **worst.case_dict(problem, res.z),
                rollouts=res.rollouts,
                wall_s=res.wall_s,
                curve=e["curve"],
            )
        )
    k, n = sum(camp.falsified), len(camp.seeds)
    hits = [r["to_first"] for r in runs if r["falsified"]]
    return dict(
        runs=runs,
        falsified=k,
        seeds=n,
        rate=k / n,
        interval=list(intervals.binomial_interval(k, n, level)),
        level=level,
        median_to_first=float(np.median(hits)) if hits else None,
    )


#: Failures of a subset simulation re-simulated by the plain rollout (the least robust first).
RARE_RESIMULATED = 5


def rare_entry(problem: worst.Problem, res, level: float = intervals.LEVEL) -> dict:
    """``rare.json``'s figures of a ``tuning.run.Rare``: the subset simulation's estimate, c.o.v.,
    95 % interval, levels and rollouts; its least robust failures (at most
    :data:`RARE_RESIMULATED`) re-simulated by the plain rollout (``tuning.worst.resimulate``:
    float64 NumPy from the stored trajectory), each ``confirmed`` where that robustness is below
    zero too; and plain Monte Carlo's failures, fraction and exact ``interval`` at ``level``
    beside it, with the ratio of the two estimates."""
    est = dict(res.estimate)
    cases, vals = est.pop("cases"), est.pop("failure_values")
    order = np.argsort(vals, kind="stable")[:RARE_RESIMULATED]
    checked = []
    for i in order:
        again = worst.resimulate(problem, cases[i])["robustness"]
        checked.append(
            dict(
                robustness=float(vals[i]),
                resimulated=again,
                confirmed=bool(again < 0),
                **worst.case_dict(problem, cases[i]),
            )
        )
    out = dict(
        subset=dict(
            est,
            failures_found=int(len(vals)),
            resimulated=checked,
            wall_s=res.wall_s,
        )
    )
    if res.brute is not None:
        k, n = res.brute["failures"], res.brute["n"]
        frac = k / n
        out["brute"] = dict(
            n=n,
            failures=k,
            fraction=frac,
            interval=list(intervals.binomial_interval(k, n, level)),
            level=level,
            wall_s=res.brute_wall_s,
        )
        out["ratio_to_brute"] = est["probability"] / frac if frac > 0 else None
        out["rollouts_ratio"] = n / est["evaluations"]
    return out
