"""The tuning race: held-out cost against wall time, every run a cold start in a process of its
own (compilation included), for each gradient method against CMA-ES and random search, on the
paper's five scalar gains and on 25 per-axis unknowns, nominal and robust, over seeds; and gain
schedules (121 unknowns, docs/schedules.md) against the per-axis gains and CMA-ES given five times
the gradient's time.

One command runs everything and writes the page::

    python benchmarks/tuning_race.py                      # run, benchmark, write the page
    python benchmarks/tuning_race.py run --seeds 0 1 2    # the races only (JSON under results/)
    python benchmarks/tuning_race.py iteration            # one iteration against one gradient
    python benchmarks/tuning_race.py compile              # what a cold run compiles, per method
    python benchmarks/tuning_race.py page                 # docs/tuning-race.md from stored JSON
    python benchmarks/tuning_race.py run --problems per_axis-nominal schedule-nominal \
        --methods lm --long schedule-nominal --out benchmarks/results/tuning_race/schedule.json

Results are stored as JSON in ``benchmarks/results/tuning_race/`` (``tuning-race.json``, one record
per run, each with the run's metadata: date, commit, JAX version, CPU, device count, load; apart
from the bench records that docs/performance.md is made from) and the page
``docs/tuning-race.md`` with its figures under ``docs/figures/`` is generated from them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
RACE_JSON = RESULTS / "tuning_race" / "tuning-race.json"
ITER_JSON = RESULTS / "tuning_race" / "tuning-iteration.json"
COMPILE_JSON = RESULTS / "tuning_race" / "tuning-compile.json"
SCHEDULE_JSON = RESULTS / "tuning_race" / "schedule.json"
PAGE = ROOT / "docs" / "tuning-race.md"
FIGURES = ROOT / "docs" / "figures"

#: The problems: tuned parameters and whether the plants are perturbed.
#: Per-axis tuning (25 unknowns) trains on 32 poses, the default 16 on 5 unknowns
#: (docs/tuning.md#why-the-defaults).
#: The per-axis problems: their longer runs take XLA's full optimisation (docs/tuning.md).
AXES = "k_d k_v lam delta"
PROBLEMS = {
    "scalar-nominal": dict(per_axis="", robust=False),
    "scalar-robust": dict(per_axis="", robust=True),
    "per_axis-nominal": dict(per_axis=AXES, robust=False, batch=32, compile_effort="full"),
    "per_axis-robust": dict(per_axis=AXES, robust=True, batch=32, compile_effort="full"),
    # the same gains as schedules over [schedule]'s default knots (4 x 6 x 7 + alpha = 169)
    "schedule-nominal": dict(schedule=AXES, robust=False, batch=32, compile_effort="full"),
}
#: The problems of the main race (the schedules have their own file and command, above).
MAIN_PROBLEMS = tuple(p for p in PROBLEMS if p != "schedule-nominal")
#: Gradient methods: ``[tuning]`` overrides (the default optimizer first).
GRADIENT = {
    "lm": dict(optimizer="lm"),
    "lbfgs": dict(optimizer="lbfgs"),
    "adam": dict(optimizer="adam", refresh_every=1, iterations=100),
    "lm-mf": {"optimizer": "lm", "coarse.iterations": 15, "coarse.dt": 0.1, "coarse.t_final": 25.0},
    # reverse mode: one gradient costs a few rollouts whatever the number of unknowns (LM's
    # linearisation carries one tangent per unknown), the method for the schedules' 121
    # (a cosine decay of the step to 1/20: at a constant 0.2 one seed's run blew up after its
    # best point and never came back)
    "adam-rev": {
        "optimizer": "adam",
        "grad_mode": "reverse",
        "refresh_every": 1,
        "iterations": 300,
        "adam.decay_to": 0.05,
    },
}
#: Gradient-free baselines (``tuning.baseline``), at the budget below.
BASELINES = ("cmaes", "pycma", "random")
BUDGET = 3200
#: Iterations of the gradient runs (Adam's are set above).
ITERATIONS = {"scalar": 40, "per_axis": 60, "schedule": 30}
#: The race's held-out cadence: every iteration and every generation, so that curves are fine.
RACE_SETTINGS = {"eval_every": 1, "baseline.eval_every": 1, "patience": 10_000}
#: The CMA-ES runs that get a multiple of a gradient run's wall time to its best held-out cost:
#: three times LM's on 25 unknowns, five times reverse-mode Adam's on the schedules.
LONG_FACTORS = {"per_axis-nominal": 3.0, "schedule-nominal": 5.0}
LONG_REF = {"per_axis-nominal": "lm", "schedule-nominal": "adam-rev"}


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (``uptime``), or None where not known."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def one(method: str, problem: str, seed: int, time_limit: float | None) -> dict:
    """One cold run in this process; returns its record (curve, compile times, metadata)."""
    from auvjax.sharding import configure_host_devices

    configure_host_devices()
    import jax.numpy as jnp

    import tuning
    from auvjax import config as scenario
    from auvjax.io.results import run_metadata

    kind = problem.split("-")[0]
    keys = {**PROBLEMS[problem], **RACE_SETTINGS, "seed": seed, "iterations": ITERATIONS[kind]}
    keys.update(GRADIENT.get(method, {}))
    cfg = scenario.load_config({"tuning": keys})
    pr, settings = tuning.from_config(cfg, jnp.float32)
    load_before = load_average()
    t0 = time.perf_counter()
    if method in GRADIENT:
        res = tuning.tune(pr, settings, progress=False)
    else:
        budget = BUDGET if time_limit is None else 10**9
        res = tuning.baseline(pr, settings, budget, method, progress=False, time_limit_s=time_limit)
    wall = time.perf_counter() - t0
    heldout_s, curve = 0.0, []
    for h in res.history:
        heldout_s += h.get("split", {}).get("heldout_s", 0.0)
        if h.get("heldout_cost") is not None:
            curve.append(
                dict(
                    wall_s=h["wall_s"],
                    heldout_cost=h["heldout_cost"],
                    rollouts=h["rollouts"],
                    step=h["iteration"],
                    heldout_s=heldout_s,
                )
            )
    compile_s, ran = res.compile_s, res.method
    meta = run_metadata(None, seed, jnp.float32)
    meta.pop("config", None)
    extra = {}
    if kind == "schedule" and method in GRADIENT:
        # the tuned schedule's config keys: docs/schedules.md runs them through Monte Carlo
        extra["gains"] = tuning.gains(pr, res.best_theta)
    return dict(
        **extra,
        method=method,
        ran=ran,
        problem=problem,
        seed=seed,
        unknowns=pr.space.size,
        time_limit_s=time_limit,
        wall_s=wall,
        compile_s=compile_s,
        curve=curve,
        load_before=load_before,
        load_after=load_average(),
        metadata=meta,
    )


def _subprocess(args: list[str], sub: str = "one") -> dict:
    out = subprocess.run(
        [sys.executable, __file__, sub, *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    if out.returncode != 0:
        raise RuntimeError(f"{args}: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def reach_time(curve: list[dict], target: float, net: bool = False) -> float | None:
    """Wall time at which the curve first reaches ``target`` (None: never); ``net``: less the
    time spent on held-out evaluations until then."""
    for p in curve:
        if p["heldout_cost"] <= target:
            return p["wall_s"] - (p["heldout_s"] if net else 0.0)
    return None


def run_races(seeds, problems, methods, out: Path, tqdm, long=tuple(LONG_FACTORS)) -> list[dict]:
    """Every (problem, seed, method) as a cold subprocess, methods alternating within a seed;
    then, for the problems of ``long`` among them, CMA-ES given ``LONG_FACTORS`` times LM's time
    to its best; records appended to ``out`` as they finish (a rerun skips those already
    stored)."""
    records = json.loads(out.read_text()) if out.is_file() else []
    done = {(r["problem"], r["seed"], r["method"]) for r in records}
    jobs = [(p, s, m) for p in problems for s in seeds for m in methods]
    jobs += [(p, s, "cmaes-long") for p in problems if p in long for s in seeds]
    bar = tqdm(total=len(jobs), desc="tuning race", unit="run")
    for problem, seed, method in jobs:
        bar.update(1)
        if (problem, seed, method) in done:
            continue
        args = ["--problem", problem, "--seed", str(seed), "--method", method]
        if method == "cmaes-long":
            ref = LONG_REF[problem]
            lm = next(
                (
                    r
                    for r in records
                    if (r["problem"], r["seed"], r["method"]) == (problem, seed, ref)
                ),
                None,
            )
            if lm is None:
                continue
            best = min(p["heldout_cost"] for p in lm["curve"])
            limit = LONG_FACTORS[problem] * reach_time(lm["curve"], best)
            args = ["--problem", problem, "--seed", str(seed), "--method", "cmaes"]
            args += ["--time-limit", f"{limit:.3f}"]
        bar.set_postfix_str(f"{problem} seed {seed} {method}")
        rec = _subprocess(args)
        rec["method"] = method
        records.append(rec)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(records, indent=1) + "\n")
    bar.close()
    return records


def iteration_benchmark(out: Path, repeats: int = 20) -> dict:
    """One training iteration of the default method against the batch gradient alone, in one
    process after compilation: the linearisation program timed alone (median of ``repeats``
    calls), then a default run whose per-iteration wall time (median over its sync intervals
    after the first, which holds the small programs' compiles) includes the held-out
    evaluation at the default cadence, the solver's update and the host's work."""
    from auvjax.sharding import configure_host_devices

    configure_host_devices()
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.flatten_util import ravel_pytree

    import tuning
    from auvjax import config as scenario
    from auvjax.io.results import run_metadata
    from tuning.methods import gradient
    from tuning.problem import place

    cfg = scenario.load_config({"tuning": {"iterations": 60, "patience": 10_000}})
    pr, rs = tuning.from_config(cfg, jnp.float32)
    space = pr.space
    load_before = load_average()
    res = tuning.tune(pr, rs, progress=False)
    # the run's linearisation program, built again as the run builds it and compiled by its
    # first call, then timed alone on a training batch
    x, unravel = ravel_pytree(tuning.initial_theta(pr))
    layout = gradient.layout_of(rs, space.size)
    full = gradient.stages(pr, rs, unravel, layout)[-1]
    stack = full.draws(0)
    idx = place(np.int32(full.n_front), layout.where)
    x = place(x, layout.where)
    jax.block_until_ready(full.lin_all(x, stack, idx))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(full.lin_all(x, stack, idx))
        times.append(time.perf_counter() - t)
    grad_s = float(np.median(times))
    hist = res.history[1:]
    syncs = [h for h in hist if h.get("heldout_cost") is not None]
    per_it = []
    for a, b in zip(syncs, syncs[1:], strict=False):
        per_it.append((b["wall_s"] - a["wall_s"]) / (b["iteration"] - a["iteration"]))
    iteration_s = float(np.median(per_it[1:]))
    split = {
        k: float(np.median([h["split"][k] for h in hist[rs.eval_every :]]))
        for k in hist[0]["split"]
    }
    meta = run_metadata(None, rs.seed, jnp.float32)
    meta.pop("config", None)
    rec = dict(
        optimizer=rs.optimizer,
        robust=rs.robust,
        eval_every=rs.eval_every,
        batch=rs.batch,
        unknowns=space.size,
        gradient_s=grad_s,
        iteration_s=iteration_s,
        ratio=iteration_s / grad_s,
        split_median_s=split,
        compile_s=res.compile_s,
        load_before=load_before,
        load_after=load_average(),
        metadata=meta,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rec, indent=1) + "\n")
    return rec


def compile_profile(method: str, problem: str = "scalar-nominal", seed: int = 0) -> dict:
    """Every program one cold run of ``method`` compiles, in this process: name, tracing and
    lowering seconds, backend compile seconds (``jax.log_compiles``), and the wall time from
    the run's start to its first held-out point and to its first step."""
    import logging
    import re

    import jax

    compiled, traced = [], []
    pat_c = re.compile(r"Finished XLA compilation of (.+?) in ([0-9.eE+-]+) sec")
    pat_t = re.compile(
        r"Finished tracing \+? ?(?:transforming )?(.+?) for \w+ in ([0-9.eE+-]+) sec"
    )

    class Catch(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            if m := pat_c.search(msg):
                compiled.append((m.group(1), float(m.group(2))))
            elif m := pat_t.search(msg):
                traced.append((m.group(1), float(m.group(2))))

    handler = Catch(level=logging.DEBUG)
    logging.getLogger("jax").addHandler(handler)
    jax.config.update("jax_log_compiles", True)
    rec = one(method, problem, seed, None)
    jax.config.update("jax_log_compiles", False)
    logging.getLogger("jax").removeHandler(handler)
    big = sorted(compiled, key=lambda c: -c[1])
    return dict(
        method=method,
        problem=problem,
        seed=seed,
        programs=len(compiled),
        compile_total_s=sum(c[1] for c in compiled),
        trace_total_s=sum(t[1] for t in traced),
        largest=[dict(name=n, compile_s=c) for n, c in big[:6]],
        first_point_s=rec["curve"][0]["wall_s"],
        first_step_s=rec["curve"][1]["wall_s"] if len(rec["curve"]) > 1 else None,
        compile_s=rec["compile_s"],
        load_before=rec["load_before"],
        load_after=rec["load_after"],
        metadata=rec["metadata"],
    )


def compile_profiles(methods, out: Path, repeats: int) -> list[dict]:
    """:func:`compile_profile` of each method, each a cold process, methods alternating."""
    recs = []
    for _ in range(repeats):
        for m in methods:
            recs.append(_subprocess(["--method", m], sub="compile-one"))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(recs, indent=1) + "\n")
    return recs


# ---- the page ------------------------------------------------------------------------------


def _median(vals):
    vals = sorted(v if v is not None else math.inf for v in vals)
    if not vals:
        return None
    m = (
        vals[len(vals) // 2]
        if len(vals) % 2
        else 0.5 * (vals[len(vals) // 2 - 1] + vals[len(vals) // 2])
    )
    return None if math.isinf(m) else m


def _fmt(v, f="{:.1f}"):
    return "not reached" if v is None else f.format(v)


def _meta_line(recs) -> str:
    m = recs[0]["metadata"]
    dates = sorted({r["metadata"]["created_utc"][:10] for r in recs})
    commits = sorted({(r["metadata"]["git_commit"] or "?")[:12] for r in recs})
    loads = [r["load_before"][0] for r in recs if r.get("load_before")]
    load = f"load average {min(loads):.1f}-{max(loads):.1f} at the runs' starts" if loads else ""
    return (
        f"{', '.join(dates)}; commit {', '.join(commits)}; JAX {m['jax_version']}; "
        f"CPU {m['cpu']}; {m['device_count']} {m['device']} devices; {load}"
    )


def race_table(recs, problem) -> tuple[list[str], dict]:
    """Markdown rows of one problem and the per-method medians."""
    seeds = sorted({r["seed"] for r in recs if r["problem"] == problem})
    by = {(r["method"], r["seed"]): r for r in recs if r["problem"] == problem}
    methods = [m for m in [*GRADIENT, *BASELINES, "cmaes-long"] if any((m, s) in by for s in seeds)]
    targets = {}
    for ref in ("cmaes", "pycma"):
        for s in seeds:
            if (ref, s) in by:
                targets[(ref, s)] = by[(ref, s)]["curve"][-1]["heldout_cost"]
    rows, med = [], {}
    head = (
        "| method | runs | compile s | wall s | best held-out | to CMA-ES (evosax) final, s "
        "| to pycma final, s | rollouts |"
    )
    rows += [head, "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for m in methods:
        rs = [by[(m, s)] for s in seeds if (m, s) in by]
        comp = _median([sum(r["compile_s"].values()) for r in rs])
        wall = _median([r["wall_s"] for r in rs])
        final = _median([min(p["heldout_cost"] for p in r["curve"]) for r in rs])

        def to(ref, net=False, rs=rs):
            return _median(
                [
                    reach_time(r["curve"], targets[(ref, r["seed"])], net)
                    for r in rs
                    if (ref, r["seed"]) in targets
                ]
            )

        t_c, t_p = to("cmaes"), to("pycma")
        n_c, n_p = to("cmaes", True), to("pycma", True)
        roll = _median([r["curve"][-1]["rollouts"] for r in rs])
        med[m] = dict(compile=comp, wall=wall, final=final, to_cmaes=t_c, to_pycma=t_p)
        factor = LONG_FACTORS.get(problem, 0.0)
        name = {"cmaes-long": f"cmaes, {factor:g}x the LM run's time"}.get(m, m)
        both = lambda a, b: _fmt(a) if a is None else f"{_fmt(a)} ({_fmt(b)})"  # noqa: E731
        rows.append(
            f"| {name} | {len(rs)} | {_fmt(comp)} | {_fmt(wall)} | {_fmt(final, '{:.4f}')} | "
            f"{both(t_c, n_c)} | {both(t_p, n_p)} | {_fmt(roll, '{:.0f}')} |"
        )
    return rows, med


def long_table(recs, problem, ref: str = "lm") -> list[str]:
    """Markdown rows, per seed, of ``ref``'s best held-out cost and the time it took against
    the best that the CMA-ES run given ``LONG_FACTORS[problem]`` times that time reached."""
    by = {(r["method"], r["seed"]): r for r in recs if r["problem"] == problem}
    rows = [
        f"| seed | {ref} best held-out | {ref} time to it, s | CMA-ES time limit, s "
        "| CMA-ES best within it | CMA-ES rollouts |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for s in sorted({k[1] for k in by}):
        if (ref, s) not in by or ("cmaes-long", s) not in by:
            continue
        g, c = by[(ref, s)], by[("cmaes-long", s)]
        best = min(p["heldout_cost"] for p in g["curve"])
        rows.append(
            f"| {s} | {best:.4f} | {reach_time(g['curve'], best):.1f} | {c['time_limit_s']:.1f} "
            f"| {min(p['heldout_cost'] for p in c['curve']):.4f} | {c['curve'][-1]['rollouts']} |"
        )
    return rows


def schedule_table(recs) -> list[str]:
    """Markdown rows, per seed, of the schedules against the per-axis gains (the same seed's
    held-out set): LM's best per-axis cost, reverse-mode Adam's best on the schedules with the
    time it took to it, and the CMA-ES run on the schedules given ``LONG_FACTORS`` times that
    time (``LONG_REF``)."""
    by = {(r["problem"], r["method"], r["seed"]): r for r in recs}
    ref = LONG_REF["schedule-nominal"]
    rows = [
        f"| seed | per-axis LM best | schedules, {ref} best (s to it) | below per-axis "
        "| CMA-ES time limit, s | CMA-ES best within it | CMA-ES rollouts |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def best(key):
        r = by.get(key)
        if r is None:
            return None, "n/a"
        b = min(p["heldout_cost"] for p in r["curve"])
        return b, f"{b:.4f} ({reach_time(r['curve'], b):.1f})"

    for s in sorted({k[2] for k in by}):
        axis, _ = best(("per_axis-nominal", "lm", s))
        if axis is None:
            continue
        g, grad = best(("schedule-nominal", ref, s))
        below = "n/a" if g is None else f"{100 * (1 - g / axis):.1f} %"
        c = by.get(("schedule-nominal", "cmaes-long", s))
        cm = (
            "n/a | n/a | n/a"
            if c is None
            else f"{c['time_limit_s']:.1f} | {min(p['heldout_cost'] for p in c['curve']):.4f} "
            f"| {c['curve'][-1]['rollouts']}"
        )
        rows.append(f"| {s} | {axis:.4f} | {grad} | {below} | {cm} |")
    return rows


def race_figure(recs, path: Path) -> None:
    from matplotlib.figure import Figure

    from auvjax.io.results import save_figure

    problems = [p for p in PROBLEMS if any(r["problem"] == p for r in recs)]
    fig = Figure(figsize=(6 * len(problems), 4.5))
    axes = fig.subplots(1, len(problems), squeeze=False)[0]
    colours = {m: f"C{i}" for i, m in enumerate([*GRADIENT, *BASELINES, "cmaes-long"])}
    for ax, problem in zip(axes, problems, strict=True):
        for r in sorted((r for r in recs if r["problem"] == problem), key=lambda r: r["seed"]):
            xs = [p["wall_s"] for p in r["curve"]]
            ys = [p["heldout_cost"] for p in r["curve"]]
            first = r["seed"] == min(q["seed"] for q in recs if q["problem"] == problem)
            ax.plot(
                xs,
                ys,
                "-",
                lw=1.2,
                color=colours[r["method"]],
                alpha=0.8,
                label=r["method"] if first else None,
            )
        ax.set_xlabel("wall time from a cold start, s (compilation included)")
        ax.set_ylabel("held-out cost")
        ax.set_yscale("log")
        ax.set_title(
            f"{problem} ({next(r['unknowns'] for r in recs if r['problem'] == problem)} unknowns)"
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def compile_table(recs: list[dict]) -> list[str]:
    """Markdown rows of the compile profiles: medians over the cold runs of each method."""
    rows = [
        "| method | runs | programs compiled | compile s, all | largest program, s "
        "| first held-out point, s | first step, s | load average |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for m in dict.fromkeys(r["method"] for r in recs):
        rs = [r for r in recs if r["method"] == m]
        big = {}
        for r in rs:
            big.setdefault(r["largest"][0]["name"], []).append(r["largest"][0]["compile_s"])
        name, vals = max(big.items(), key=lambda kv: len(kv[1]))
        loads = [r["load_before"][0] for r in rs if r.get("load_before")]
        rows.append(
            f"| {m} | {len(rs)} | {_fmt(_median([r['programs'] for r in rs]), '{:.0f}')} | "
            f"{_fmt(_median([r['compile_total_s'] for r in rs]))} | "
            f"{_fmt(_median(vals))} (`{name}`) | "
            f"{_fmt(_median([r['first_point_s'] for r in rs]))} | "
            f"{_fmt(_median([r['first_step_s'] for r in rs]))} | "
            f"{min(loads):.1f}-{max(loads):.1f} |"
        )
    return rows


def write_page(
    race: list[dict],
    it: dict | None,
    comp: list[dict] | None = None,
    sched: list[dict] | None = None,
) -> None:
    FIGURES.mkdir(parents=True, exist_ok=True)
    fig_path = FIGURES / "tuning_race.png"
    race_figure(race, fig_path)
    lines = [
        "# The tuning race: gradient against sampling",
        "",
        "Held-out cost against wall time from a cold start (each run a fresh process, "
        "compilation included), for each gradient method of `auvjax tune` against CMA-ES and "
        "random search at the same held-out cadence (every iteration, every generation). "
        "Generated by `python benchmarks/tuning_race.py` from the stored JSON in "
        "`benchmarks/results/tuning_race/`; no number on this page is typed in.",
        "",
        f"![held-out cost against wall time](figures/{fig_path.name})",
        "",
        f"Runs: {_meta_line(race)}.",
        "",
    ]
    for problem in PROBLEMS:
        if not any(r["problem"] == problem for r in race):
            continue
        rows, _ = race_table(race, problem)
        n = next(r["unknowns"] for r in race if r["problem"] == problem)
        lines += [
            f"## {problem} ({n} unknowns)",
            "",
            "Medians over the seeds. *Compile s*: the programs each run compiles ahead of time "
            "(the gradient's linearisation, Adam's update (LM's is NumPy on the host) and, "
            "where it has one, its held-out program, summed, though the update is traced and "
            "compiled while the linearisation compiles; a baseline's member "
            "evaluation; evosax's ask and tell compile at their first call, see "
            "[Compile time](#compile-time)). *Best held-out*: the lowest held-out cost of "
            "the run. "
            "*To ... final*: the wall time at which a method first reached that baseline's final "
            "held-out cost (its recommendation's after its last generation, 3200 rollouts) on the "
            "same seed (in brackets: less the time it spent evaluating its held-out set until "
            "then).",
            "",
            *rows,
            "",
        ]
        if any(r["problem"] == problem and r["method"] == "cmaes-long" for r in race):
            lines += [
                f"CMA-ES given {LONG_FACTORS[problem]:g} times the time LM took to its best "
                "held-out cost "
                "(a cold run like every other, stopped after the generation that passes the "
                "limit):",
                "",
                *long_table(race, problem),
                "",
            ]
    if sched:
        sched_fig = FIGURES / "tuning_race_schedule.png"
        race_figure(sched, sched_fig)
        n = next(r["unknowns"] for r in sched if r["problem"] == "schedule-nominal")
        lines += [
            f"## Gain schedules ({n} unknowns)",
            "",
            f"Runs: {_meta_line(sched)}.",
            "",
            "`K_d`, `K_v`, `lambda` and `delta` as schedules over the default knots of "
            "[`[schedule]`](schedules.md) (7 per axis), `alpha` shared, against the same gains "
            "per axis (25 unknowns, LM, "
            f"{ITERATIONS['per_axis']} iterations), from the paper's gains on the nominal "
            "problem (batch 32), each seed's own held-out set. On the schedules Adam in reverse "
            f"mode (`{LONG_REF['schedule-nominal']}`: "
            f"{GRADIENT[LONG_REF['schedule-nominal']]['iterations']} iterations, a fresh batch "
            "each, the step size falling by a cosine from 0.2 to 0.01); CMA-ES on the schedules "
            "given "
            f"{LONG_FACTORS['schedule-nominal']:g} times the time "
            f"`{LONG_REF['schedule-nominal']}` took to its best held-out cost (a cold run, "
            "stopped after the generation that passes the limit). Every run a cold process, "
            "all on one day.",
            "",
            *schedule_table(sched),
            "",
            f"![schedules against per-axis gains and CMA-ES](figures/{sched_fig.name})",
            "",
        ]
    if it is not None:
        im = it["metadata"]
        lines += [
            "## One iteration against one gradient",
            "",
            f"{im['created_utc'][:10]}; commit {(im['git_commit'] or '?')[:12]}; "
            f"JAX {im['jax_version']}; CPU {im['cpu']}; "
            f"{im['device_count']} {im['device']} devices; load average "
            f"{it['load_before'][0] if it['load_before'] else '?'} at the start.",
            "",
            f"Default method ({it['optimizer']}, {it['unknowns']} unknowns, batch {it['batch']}"
            + (", each pose with a perturbed plant" if it.get("robust") else "")
            + ", "
            f"held-out every {it['eval_every']} iterations): the batch gradient alone (the "
            f"linearisation program) takes {it['gradient_s']:.3f} s; one training iteration of "
            f"the loop after compilation {it['iteration_s']:.3f} s, {it['ratio']:.2f}x the "
            "gradient. Median split of an iteration (from `history.json`): "
            + ", ".join(f"{k} {v:.3f} s" for k, v in it["split_median_s"].items())
            + ".",
            "",
        ]
    if comp:
        lines += [
            "## Compile time",
            "",
            f"{_meta_line(comp)}.",
            "",
            "What a cold run compiles before it can take its first step, from "
            "`python benchmarks/tuning_race.py compile` (each run a fresh process; "
            "`jax.log_compiles` counts every program, the small ones an eager operation compiles "
            "included). The "
            "gradient's one large program is the linearisation (a `jax.jvp` with the tangents in "
            "the member axis, which also evaluates the held-out set), compiled in a second "
            "thread. LM's update is NumPy on the host and compiles nothing: XLA compiles the "
            "linearisation on more than one core, so a second program compiling beside it (as "
            "Adam's update does, traced while the linearisation compiles; XLA releases the "
            "interpreter lock) delays it. CMA-ES compiles its member "
            "evaluation and evosax's ask and tell. On a CPU host with several devices both the "
            "linearisation and the member evaluation are single-device programs, each call run "
            "once per device on its share of the members, side by side from threads "
            "(`optimize.host_parts`: XLA:CPU runs concurrent calls of one executable in "
            "parallel, and the program compiles sooner than its `shard_map` form), compiled at "
            "`tuning.compile_effort` (default `fast`: XLA's backend optimisation level 1). "
            "Training and held-out poses are drawn with NumPy on the host, so no run compiles a "
            "draw. Medians over the runs.",
            "",
            *compile_table(comp),
            "",
        ]
    PAGE.parent.mkdir(parents=True, exist_ok=True)
    PAGE.write_text("\n".join(lines).rstrip() + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd")
    r = sub.add_parser("run", help="run the races (cold subprocesses), store JSON")
    r.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    r.add_argument("--problems", nargs="+", default=list(MAIN_PROBLEMS), choices=list(PROBLEMS))
    r.add_argument("--methods", nargs="+", default=[*GRADIENT, *BASELINES])
    r.add_argument("--out", type=Path, default=RACE_JSON)
    r.add_argument(
        "--long",
        nargs="*",
        default=["per_axis-nominal"],
        choices=list(LONG_FACTORS),
        help="the problems whose CMA-ES gets a multiple of LM's time (LONG_FACTORS)",
    )
    o = sub.add_parser("one", help="one cold run in this process (prints its JSON record)")
    o.add_argument("--method", required=True)
    o.add_argument("--problem", required=True, choices=list(PROBLEMS))
    o.add_argument("--seed", type=int, default=0)
    o.add_argument("--time-limit", type=float, default=None)
    i = sub.add_parser("iteration", help="one iteration against one batch gradient")
    i.add_argument("--out", type=Path, default=ITER_JSON)
    c = sub.add_parser("compile", help="the programs a cold run compiles, per method")
    c.add_argument("--methods", nargs="+", default=["lm", "cmaes"])
    c.add_argument("--repeats", type=int, default=3)
    c.add_argument("--out", type=Path, default=COMPILE_JSON)
    co = sub.add_parser("compile-one", help="one compile profile in this process (prints JSON)")
    co.add_argument("--method", required=True)
    pg = sub.add_parser("page", help="write docs/tuning-race.md from the stored JSON")
    pg.add_argument("--race", type=Path, default=RACE_JSON)
    pg.add_argument("--iteration", type=Path, default=ITER_JSON)
    args = p.parse_args(argv)
    from tqdm.auto import tqdm

    if args.cmd == "compile-one":
        print(json.dumps(compile_profile(args.method)))
        return 0
    if args.cmd == "compile":
        for r in compile_profiles(args.methods, args.out, args.repeats):
            print(r["method"], r["programs"], f"{r['compile_total_s']:.1f}", r["load_before"])
        return 0
    if args.cmd == "one":
        print(json.dumps(one(args.method, args.problem, args.seed, args.time_limit)))
        return 0
    if args.cmd in (None, "run"):
        seeds = getattr(args, "seeds", [0, 1, 2])
        problems = getattr(args, "problems", list(MAIN_PROBLEMS))
        methods = getattr(args, "methods", [*GRADIENT, *BASELINES])
        long = getattr(args, "long", ["per_axis-nominal"])
        run_races(seeds, problems, methods, getattr(args, "out", RACE_JSON), tqdm, long)
    if args.cmd in (None, "iteration"):
        print(json.dumps(_subprocess_iteration(getattr(args, "out", ITER_JSON))))
    if args.cmd in (None, "page"):
        race = json.loads(Path(getattr(args, "race", RACE_JSON)).read_text())
        it_path = Path(getattr(args, "iteration", ITER_JSON))
        it = json.loads(it_path.read_text()) if it_path.is_file() else None
        comp = json.loads(COMPILE_JSON.read_text()) if COMPILE_JSON.is_file() else None
        sched = json.loads(SCHEDULE_JSON.read_text()) if SCHEDULE_JSON.is_file() else None
        write_page(race, it, comp, sched)
        print(f"wrote {PAGE.relative_to(ROOT)}")
    return 0


def _subprocess_iteration(out: Path) -> dict:
    if os.environ.get("TUNING_RACE_INPROCESS"):
        return iteration_benchmark(out)
    res = subprocess.run(
        [sys.executable, __file__, "iteration", "--out", str(out)],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT), "TUNING_RACE_INPROCESS": "1"},
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        raise RuntimeError(res.stderr[-2000:])
    return json.loads(out.read_text())


if __name__ == "__main__":
    sys.exit(main())
