"""The worst disturbance over time at equal wall time: gradient ascent, CMA-ES and random search,
each in a cold process, the worst found against the seconds since the process started.

    python benchmarks/disturbance_worst.py                      # seeds 0 1 2, the defaults below
    python benchmarks/disturbance_worst.py --seeds 0 --wall cmaes=20 gradient=10 random=20
    python benchmarks/disturbance_worst.py --warm --methods cmaes gradient   # a filled cache

The searched set is ``auvjax worst --disturbance``'s at the defaults: the tuning's pose set and
the knots of ``[tuning.worst.disturbance]`` over ``[tuning.cost]``'s horizon, the paper's gains,
the tuning cost, float32. Each run is a fresh ``python`` process with the persistent compilation
cache off (``AUVJAX_CACHE_DIR=off``), so its clock includes the interpreter's start, the imports
and every compilation; it stops after the call that passes its wall budget, then re-simulates
its worst case by the plain rollout (not timed). ``--warm``: every run reads its programs from a
persistent compilation cache that one untimed run per method filled first (what a second
``auvjax worst`` finds). Writes
``benchmarks/results/disturbance_worst/disturbance-worst.json`` (``--warm``:
``disturbance-worst-warm.json``): the run metadata, per run the
curve (seconds, worst so far, rollouts; :func:`thin`'s points of it), the final worst and its
re-simulation,
and per seed the time the gradient needed to reach CMA-ES's final worst. Measured results:
docs/worst-case.md#disturbances-over-time.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results" / "disturbance_worst"
#: Wall budget of each method's run, s: CMA-ES's 60 s is the reference; the gradient is asked to
#: match it in a fifth of that, so half of it shows whether and when it does.
WALL = {"cmaes": 60.0, "gradient": 30.0, "random": 60.0}
#: Cases per call: CMA-ES's population, random search's batch, the gradient's starts (16 starts
#: ended below CMA-ES's 60-s worst on one seed of three, 64 above it on all three:
#: docs/worst-case.md#disturbances-over-time; ``--starts``).
BATCH = {"cmaes": 16, "random": 64}
STARTS = 64
#: The gradient's calls (its cosine schedule's length); the others run until their budget ends.
GRADIENT_CALLS = 64
OPEN_ENDED_CALLS = 100_000


def _problem():
    from tuning.cli import worst as worst_cli

    args = argparse.Namespace(
        config=None,
        overrides=[],
        x64=False,
        preset=None,
        objective="cost",
        current_lo=None,
        current_hi=None,
        search_plant=False,
        disturbance=True,
        noise_seed=0,
    )
    return worst_cli.problem_from_args(args)


def one(method: str, seed: int, wall: float, spawned: float, out: Path, starts: int) -> None:
    """One method's run in this (cold) process; ``spawned``: the parent's clock at its start."""
    from auvjax.sharding import configure_host_devices

    configure_host_devices()  # as the command does: one host device per core
    from tuning import loop, report, run
    from tuning.methods import worst as worst_methods

    cfg, dtype, problem = _problem()
    batch = BATCH.get(method, starts)
    calls = GRADIENT_CALLS if method == "gradient" else OPEN_ENDED_CALLS
    opts = worst_methods.Options(batch=batch, seed=seed, starts=starts)
    plan, n_calls = worst_methods.build(problem, method, calls * batch, opts)
    t_loop = time.time() - spawned
    res = loop.run(
        plan.method,
        plan.evaluator,
        loop.Settings(n_calls, 1, time_limit_s=max(wall - t_loop, 0.0)),
        progress=False,
        fingerprint=plan.fingerprint,
    )
    curve, best = [], -float("inf")
    for h in res.history[1:]:
        if h["worst"] > best or h is res.history[-1]:
            best = max(best, h["worst"])
            curve.append([round(t_loop + h["wall_s"], 3), h["worst"], h["rollouts"]])
    case = res.best
    found = run.Found(method, float(case.value), case.z, {}, res.rollouts, res.wall_s, [], [])
    entry = report.worst_entry(problem, found)
    record = dict(
        method=method,
        seed=seed,
        wall_budget_s=wall,
        batch=batch,
        calls=len(res.history) - 1,
        rollouts=res.rollouts,
        start_s=round(t_loop, 3),
        end_s=round(t_loop + res.wall_s, 3),
        worst=entry["worst_cost"],
        resimulated=entry["resimulated"],
        rel_diff=entry["rel_diff"],
        curve=curve,
        unknowns=problem.space.dim,
        case={k: entry[k] for k in ("eta0", "disturbance")},
    )
    out.write_text(json.dumps(record))


def _fresh(
    method: str, seed: int, wall: float, cache: str | None = None, starts: int = STARTS
) -> dict:
    """One run in a fresh process: cold (``cache`` None) or reading the cache folder ``cache``."""
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "run.json"
        # cold: no persistent compilation cache (the command keeps one by default)
        env = {**os.environ, "MPLBACKEND": "Agg", "AUVJAX_CACHE_DIR": "off"}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        if cache is not None:
            env.update(
                JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0"
            )
        spawned = repr(time.time())
        argv = [sys.executable, __file__, "one", method, str(seed), str(wall), spawned, str(path)]
        argv.append(str(starts))
        subprocess.run(argv, check=True, env=env)
        return json.loads(path.read_text())


def thin(curve: list, rise: float = 1e-3, every_s: float = 2.0) -> list:
    """The curve's points where the worst rose by ``rise`` (relative) or ``every_s`` passed since
    the last one kept, and its last point: what the stored file keeps (the summary is computed
    from the whole curve)."""
    kept = curve[:1]
    for point in curve[1:-1]:
        s, w, _ = point
        if w > kept[-1][1] * (1 + rise) or s >= kept[-1][0] + every_s:
            kept.append(point)
    kept = kept + curve[-1:] if len(curve) > 1 else kept
    return [[s, round(w, 5), n] for s, w, n in kept]


def worst_at(run: dict, t: float) -> float | None:
    """The worst found by ``t`` s after the process started (None: nothing yet)."""
    seen = [w for s, w, _ in run["curve"] if s <= t]
    return max(seen) if seen else None


def reached_at(run: dict, value: float) -> float | None:
    """The first time the run's worst reached ``value`` (None: never within its budget)."""
    return next((s for s, w, _ in run["curve"] if w >= value), None)


def summarise(runs: list[dict], seeds) -> dict:
    """Per seed: CMA-ES's final worst, when the gradient reached it, each method at a fifth of
    CMA-ES's budget and at its end; medians over the seeds."""
    by = {(r["method"], r["seed"]): r for r in runs}
    rows = []
    for s in seeds:
        cma, grad = by[("cmaes", s)], by[("gradient", s)]
        methods = [m for m in WALL if (m, s) in by]
        fifth = cma["wall_budget_s"] / 5
        t_reach = reached_at(grad, cma["worst"])
        rows.append(
            dict(
                seed=s,
                cmaes_final=cma["worst"],
                cmaes_end_s=cma["end_s"],
                gradient_reaches_cmaes_final_s=t_reach,
                ratio_to_cmaes_budget=None if t_reach is None else t_reach / cma["wall_budget_s"],
                at_fifth={m: worst_at(by[(m, s)], fifth) for m in methods},
                final={m: by[(m, s)]["worst"] for m in methods},
                first_point_s={m: by[(m, s)]["curve"][0][0] for m in methods},
            )
        )
    ratios = [r["ratio_to_cmaes_budget"] for r in rows]
    return dict(
        seeds=rows,
        median_ratio=None if None in ratios else statistics.median(ratios),
        gradient_within_a_fifth=sum(r is not None and r <= 0.2 for r in ratios),
    )


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "one":
        _, method, seed, wall, spawned, out, starts = argv
        one(method, int(seed), float(wall), float(spawned), Path(out), int(starts))
        return 0
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--wall", nargs="*", default=[], metavar="METHOD=S", help="budgets, s")
    p.add_argument("--methods", nargs="+", default=list(WALL), choices=list(WALL))
    p.add_argument("--warm", action="store_true", help="programs from a filled cache")
    p.add_argument("--starts", type=int, default=STARTS, help="the gradient's starts")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    out = a.out or RESULTS / ("disturbance-worst-warm.json" if a.warm else "disturbance-worst.json")
    wall = dict(WALL)
    for item in a.wall:
        m, _, v = item.partition("=")
        wall[m] = float(v)
    from auvjax.io.results import run_metadata, write_json

    cache = tempfile.mkdtemp(prefix="disturbance-worst-cache-") if a.warm else None
    for m in a.methods if a.warm else ():
        _fresh(m, a.seeds[0], 0.0, cache, a.starts)  # one call of each program, untimed: fills it
    load0 = [round(v, 2) for v in os.getloadavg()]
    runs = []
    for seed in a.seeds:
        for m in a.methods:
            r = _fresh(m, seed, wall[m], cache, a.starts)
            r["load"] = [round(v, 2) for v in os.getloadavg()]
            runs.append(r)
            print(
                f"seed {seed} {m:<8} worst {r['worst']:.5f} (re-simulated rel. diff "
                f"{r['rel_diff']:.1e}) first point {r['curve'][0][0]:.1f} s, end {r['end_s']:.1f}"
                f" s, {r['rollouts']} rollouts",
                flush=True,
            )
    summary = summarise(runs, a.seeds)
    # the worst case of all runs keeps its knots; the others their values only
    top = max(runs, key=lambda r: r["worst"])
    for r in runs:
        r["curve"] = thin(r["curve"])
        if r is not top:
            del r["case"]
    meta = run_metadata(None, None, "float32") | {"load_start": load0, "warm": a.warm}
    meta["gradient_starts"] = a.starts
    meta["load_end"] = [round(v, 2) for v in os.getloadavg()]
    if cache is not None:
        shutil.rmtree(cache, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, dict(metadata=meta, wall=wall, runs=runs, summary=summary))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
