"""Worst-case search and tuning against it: the measurements of docs/worst-case.md.

    python benchmarks/worst_case.py acceptance   # 3 seeds x 3 methods at 256 rollouts
    python benchmarks/worst_case.py minmax       # nominal, robust and min-max gains
    python benchmarks/worst_case.py minmax --tuning-seed 1   # the same at another seed
    python benchmarks/worst_case.py vehicle      # the vehicle preset: paper, start, tuned
    python benchmarks/worst_case.py page         # the page's tables and figures from the JSON

Each measurement writes one JSON file under ``benchmarks/results/worst_case/``
(``worst-case*.json``, with the run metadata: date, commit, JAX version, CPU, device count, load
averages); ``page`` fills the generated blocks of ``docs/worst-case.md`` and draws
``docs/figures/worst-case-*.png`` from those files alone.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results" / "worst_case"
ACCEPT_JSON = RESULTS / "worst-case.json"
MINMAX_JSON = RESULTS / "worst-case-minmax.json"
#: The same comparison at other tuning seeds (``minmax --tuning-seed N``), one file each.
MINMAX_SEED_JSON = "worst-case-minmax-seed-{}.json"
VEHICLE_JSON = RESULTS / "worst-case-vehicle.json"
PAGE = ROOT / "docs" / "worst-case.md"
FIGURES = ROOT / "docs" / "figures"
METHODS = ("gradient", "random", "cmaes")


def _setup():
    os.environ.setdefault("MPLBACKEND", "Agg")
    from auvjax.sharding import configure_host_devices

    configure_host_devices()


def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def _problem(objective="cost", overrides=(), preset=None, x64=False):
    from tuning.cli import worst as worst_cli

    args = argparse.Namespace(
        config=None,
        overrides=list(overrides),
        x64=x64,
        preset=preset,
        objective=objective,
        current_lo=None,
        current_hi=None,
        search_plant=False,
        noise_seed=0,
    )
    return worst_cli.problem_from_args(args)


def acceptance(seeds=(0, 1, 2), budget=256, batch=8, starts=16, objective="cost") -> None:
    """Every method at the same budget on the paper's gains and pose set, per seed."""
    from auvjax.io.results import run_metadata, write_json
    from tuning import report, run

    cfg, dtype, problem = _problem(objective)
    runs = []
    load0 = _load()
    for seed in seeds:
        for m in METHODS:
            res = run.search_worst(
                problem, m, budget, batch=batch, seed=seed, progress=False, starts=starts
            )
            entry = report.worst_entry(problem, res)
            entry.update(seed=seed, method=m, load=_load())
            runs.append(entry)
            print(
                f"seed {seed} {m:<9} worst {entry['worst_cost']:.6g} "
                f"re-simulated {entry['resimulated']:.6g} rel {entry['rel_diff']:.1e} "
                f"{entry['wall_s']:.1f} s",
                flush=True,
            )
    write_json(
        ACCEPT_JSON,
        dict(
            metadata=run_metadata(cfg, None, dtype),
            objective=objective,
            budget=budget,
            batch=batch,
            starts=starts,
            seeds=list(seeds),
            load_start=load0,
            load_end=_load(),
            runs=runs,
        ),
    )


def _meta_line(meta: dict, load=None) -> str:
    commit = (meta.get("git_commit") or "unknown")[:7]
    text = (
        f"{meta['created_utc'][:10]}, commit `{commit}`, JAX {meta['jax_version']}, "
        f"{meta.get('cpu') or 'unknown CPU'}, {meta['device_count']} {meta['device']} device(s), "
        f"{meta['dtype']}"
    )
    if load:
        text += f", load average {load[0]} at the start and {load[1]} at the end (2 cores shared)"
    return text


def _acceptance_block(data: dict) -> str:
    from auvjax.io.results import save_figure
    from tuning import figures

    runs = data["runs"]
    seeds = data["seeds"]
    rows = [
        "| method | " + " | ".join(f"seed {s}" for s in seeds) + " | max re-simulation rel. diff "
        "| median wall [s] |",
        "|---|" + "---|" * (len(seeds) + 2),
    ]
    for m in METHODS:
        rs = {r["seed"]: r for r in runs if r["method"] == m}
        walls = sorted(r["wall_s"] for r in rs.values())
        rows.append(
            f"| {m} | "
            + " | ".join(f"{rs[s]['worst_cost']:.4f}" for s in seeds)
            + f" | {max(r['rel_diff'] for r in rs.values()):.1e} | {walls[len(walls) // 2]:.1f} |"
        )
    wins = all(
        next(r for r in runs if r["seed"] == s and r["method"] == "gradient")["worst_cost"]
        >= max(r["worst_cost"] for r in runs if r["seed"] == s)
        for s in seeds
    )
    curves = {m: [r["curve"] for r in runs if r["method"] == m] for m in METHODS}
    FIGURES.mkdir(parents=True, exist_ok=True)
    save_figure(
        figures.worst_figure(curves, data["objective"], "worst tuning cost found, 3 seeds"),
        FIGURES / "worst-case-curves.png",
    )
    best = max(runs, key=lambda r: r["worst_cost"])
    eta0 = ", ".join(f"{v:.3f}" for v in best["eta0"])
    return "\n".join(
        [
            f"Worst {data['objective']} found with {data['budget']} rollouts per method "
            f"(random search and CMA-ES {data['batch']} cases per call, the gradient "
            f"{data['starts']} starts), paper gains, the default pose set; "
            f"{_meta_line(data['metadata'], [data['load_start'][0], data['load_end'][0]])}:",
            "",
            *rows,
            "",
            f"The gradient search finds the highest worst case on "
            f"{'every' if wins else 'not every'} seed. The worst start of all runs "
            f"({best['method']}, seed {best['seed']}): eta0 = [{eta0}], cost "
            f"{best['worst_cost']:.4f}, re-simulated by the plain rollout to "
            f"{best['resimulated']:.4f} (relative difference {best['rel_diff']:.1e}). The wall "
            "times include compilation (each run compiles its own programs) and come from a "
            "shared machine.",
            "",
            "![worst found against rollouts](figures/worst-case-curves.png)",
        ]
    )


def _fill(text: str, name: str, block: str) -> str:
    pat = re.compile(rf"(<!-- generated: {name} -->\n).*?(<!-- end: {name} -->)", re.S)
    if not pat.search(text):
        raise SystemExit(f"{PAGE}: no generated block {name!r}")
    return pat.sub(lambda m: m.group(1) + block + "\n" + m.group(2), text)


def page() -> None:
    """Fill the page's generated blocks from the stored JSON."""
    text = PAGE.read_text()
    if ACCEPT_JSON.is_file():
        text = _fill(text, "acceptance", _acceptance_block(json.loads(ACCEPT_JSON.read_text())))
    if MINMAX_JSON.is_file():
        others = [
            json.loads(p.read_text()) for p in sorted(RESULTS.glob(MINMAX_SEED_JSON.format("*")))
        ]
        text = _fill(text, "minmax", _minmax_block(json.loads(MINMAX_JSON.read_text()), others))
    if VEHICLE_JSON.is_file():
        text = _fill(text, "vehicle", _vehicle_block(json.loads(VEHICLE_JSON.read_text())))
    PAGE.write_text(text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("acceptance", "vehicle", "minmax", "page"))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--budget", type=int, default=256)
    p.add_argument("--set", dest="overrides", action="append", default=[], help="vehicle: --set")
    p.add_argument("--json", type=Path, default=None, help="vehicle: the JSON file to write")
    p.add_argument(
        "--tuning-seed", type=int, default=0, help="minmax: the tunings' seed (0: the page's)"
    )
    a = p.parse_args(argv)
    _setup()
    t = time.perf_counter()
    if a.what == "acceptance":
        acceptance(tuple(a.seeds), a.budget)
    elif a.what == "vehicle":
        vehicle(overrides=a.overrides, out=a.json or VEHICLE_JSON)
    elif a.what == "minmax":
        minmax(tuning_seed=a.tuning_seed)
    else:
        page()
    print(f"{a.what}: {time.perf_counter() - t:.0f} s")
    return 0


def _rows_of(wp, z, systems: dict) -> dict:
    """Success, settling and peak thrust of each closed loop over the cases z (the table).

    As the tuning report defines them (``tuning.report.evaluate``): success is settled in the
    ``[settle]`` tolerance ball from some sample to the end of the horizon and not diverged; the
    settling percentiles are ``auvjax.analysis.statistics.percentile`` over the members that
    did not diverge, a member not settled counting as never (``inf``, reported as None)."""
    import math

    import jax
    import numpy as np

    from auvjax.analysis import statistics
    from tuning import worst

    ev = jax.jit(lambda zz, s: worst.values(wp, zz, system=s))
    f_lim = float(np.max(np.abs(np.asarray(wp.system.actuator.thrusters.f_max))))
    out = {}
    for name, closed in systems.items():
        v = jax.device_get(ev(z, closed))
        settled = (~v.diverged) & np.isfinite(v.settle_time)
        settle = np.where(settled, v.settle_time, np.inf)[~np.asarray(v.diverged, bool)]

        def pct(q, settle=settle):
            s = statistics.percentile(settle, q)
            return s if math.isfinite(s) else None

        out[name] = dict(
            n=int(z.shape[0]),
            cost=float(np.mean(v.cost)),
            success_rate=float(np.mean(settled)),
            settle_p50_s=pct(50),
            settle_p90_s=pct(90),
            peak_thrust_N=float(np.max(v.peak_thrust)) * f_lim,
            diverged=int(np.sum(v.diverged)),
        )
    return out


def vehicle(heldout=32, budget=48, starts=8, seed=0, overrides=(), out=VEHICLE_JSON) -> None:
    """``tune --preset vehicle``, then the paper's, the starting and the tuned gains on a
    held-out set of poses and perturbed plants under the same conditions, and at the worst case
    a gradient search finds against each."""
    import dataclasses

    import jax
    import numpy as np

    import tuning
    from auvjax import config as scenario
    from auvjax.io.results import run_metadata, write_json
    from tuning import params, report, run as run_mod, worst
    from tuning.cli import load_config

    args = argparse.Namespace(config=None, overrides=list(overrides), x64=False, preset="vehicle")
    cfg = load_config(args)
    dtype = scenario.dtype_of(cfg)
    problem, settings = tuning.from_config(cfg, dtype)
    system, space, cs = problem.system, problem.space, problem.cs
    load0 = _load()
    # taken before the run: the commit that ran, whatever the tree holds when it ends
    meta = run_metadata(cfg, settings.seed, dtype)
    res = run_mod.tune(problem, settings, progress=False)
    print(f"tuned: {res.iterations} iterations, {res.wall_s:.0f} s", flush=True)
    print(params.as_config(space, res.best_theta, system), flush=True)
    # the paper's gains under the same conditions, the preset's starting gains, the tuned ones
    paper = scenario.load_config()
    paper_vals = {
        n: getattr(paper["regions" if n in params.REGION_INDEX else "controller"], n)
        for n in space.names
    }
    thetas = {
        "paper": params.encode(space, paper_vals, dtype),
        "start": tuning.initial_theta(problem),
        "tuned": res.best_theta,
    }
    systems = {k: params.apply(space, th, system) for k, th in thetas.items()}
    wsp = worst.make_space(
        cfg.target.eta_d, settings.poses.distance, settings.poses.angle, plant=settings.perturb
    )
    wp = worst.make_problem(system, cs, "cost", wsp, noise_seed=1000 + seed)
    # held out: a draw of its own (another seed than the tuning's streams)
    z = worst.draw(wsp, jax.random.PRNGKey(1000 + seed), heldout, dtype)
    table = _rows_of(wp, z, systems)
    print(json.dumps(table, indent=1), flush=True)
    adversarial = {}
    for name, closed in systems.items():
        wpg = dataclasses.replace(wp, system=closed)
        r = run_mod.search_worst(wpg, "gradient", budget, seed=seed, progress=False, starts=starts)
        e = report.worst_entry(wpg, r)
        row = _rows_of(wpg, jax.numpy.asarray(r.z)[None], {name: closed})[name]
        adversarial[name] = dict(
            worst_cost=e["worst_cost"],
            resimulated=e["resimulated"],
            rel_diff=e["rel_diff"],
            eta0=e["eta0"],
            plant=e["plant"],
            rollouts=e["rollouts"],
            **{k: row[k] for k in ("success_rate", "settle_p50_s", "peak_thrust_N")},
        )
        print(name, json.dumps(adversarial[name]), flush=True)
    write_json(
        out,
        dict(
            metadata=meta,
            gains={k: params.as_config(space, th, system) for k, th in thetas.items()},
            iterations=res.iterations,
            rollouts=res.rollouts,
            tune_wall_s=res.wall_s,
            history=[
                {k: h.get(k) for k in ("iteration", "train_cost", "heldout_cost", "rollouts")}
                for h in res.history
            ],
            heldout=table,
            heldout_n=heldout,
            adversarial=adversarial,
            adversarial_budget=budget,
            load_start=load0,
            load_end=_load(),
            overrides=list(overrides),
            peak_thrust_limit_N=float(np.max(np.asarray(system.actuator.thrusters.f_max))),
        ),
    )


def _fmt(v, f="{:.2f}"):
    return "n/a" if v is None else f.format(v)


def _vehicle_block(data: dict) -> str:
    g = data["gains"]
    rows = [
        "| gains | cost | success | settle p50 [s] | settle p90 [s] | peak thrust [N] | diverged |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in data["heldout"].items():
        rows.append(
            f"| {name} | {r['cost']:.4f} | {r['success_rate']:.3f} | {_fmt(r['settle_p50_s'])} "
            f"| {_fmt(r['settle_p90_s'])} | {r['peak_thrust_N']:.1f} | {r['diverged']} |"
        )
    adv = [
        "| gains | worst cost found | re-simulated (rel. diff) | settled | settle [s] "
        "| peak thrust [N] |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in data["adversarial"].items():
        adv.append(
            f"| {name} | {r['worst_cost']:.4f} | {r['resimulated']:.4f} ({r['rel_diff']:.1e}) "
            f"| {'yes' if r['success_rate'] == 1.0 else 'no'} | {_fmt(r['settle_p50_s'])} "
            f"| {r['peak_thrust_N']:.1f} |"
        )

    def num(v):
        return "[" + ", ".join(f"{x:.3g}" for x in v) + "]" if isinstance(v, list) else f"{v:.3g}"

    def gains_of(name):
        return ", ".join(f"`{k}` {num(v)}" for k, v in g[name]["controller"].items())

    tuned = gains_of("tuned")
    if "start" in g:
        tuned += f" (from {gains_of('start')})"
    sets = "".join(f" --set {o}" for o in data.get("overrides", []))
    return "\n".join(
        [
            f"`auvjax tune --preset vehicle{sets}`: {data['iterations']} iterations, "
            f"{data['rollouts']} training rollouts, {data['tune_wall_s']:.0f} s of tuning; "
            f"{_meta_line(data['metadata'], [data['load_start'][0], data['load_end'][0]])}. "
            f"Tuned gains: {tuned}.",
            "",
            f"Held-out set under the same conditions ({data['heldout_n']} poses, each with its "
            "own perturbed plant, a draw of its own; success: settled in the `[settle]` "
            "tolerance ball from some sample to the end of the horizon, not diverged; settle "
            "pXX over the members that did not diverge, n/a where a member that never settled "
            "falls in it):",
            "",
            *rows,
            "",
            f"At the worst case a gradient search finds against each ({data['adversarial_budget']} "
            "rollouts, poses and plants):",
            "",
            *adv,
        ]
    )


def minmax(iterations=40, budget=384, starts=24, seeds=(10,), tuning_seed=0) -> None:
    """Nominal, robust and min-max gains (each at most ``iterations`` steps from the paper's
    gains; each run stops early at its patience): the
    worst case a fresh gradient search (other seeds, a larger budget) finds against each, and
    the held-out average cost."""
    import numpy as np

    import tuning
    from auvjax import config as scenario
    from auvjax.io.results import run_metadata, to_jsonable, write_json
    from tuning import params, report, run as run_mod, worst
    from tuning.cli import load_config

    runs = {"nominal": "nominal", "robust": "robust", "minmax": "minmax"}
    load0 = _load()
    meta, out, mm_settings = None, {}, {}
    for name, preset in runs.items():
        sets = [f"tuning.iterations={iterations}", f"tuning.seed={tuning_seed}"]
        if preset == "nominal":  # the tuning without the plant spread (its default has it)
            preset, sets = None, [*sets, "tuning.robust=false"]
        args = argparse.Namespace(config=None, overrides=sets, x64=False, preset=preset)
        cfg = load_config(args)
        dtype = scenario.dtype_of(cfg)
        problem, settings = tuning.from_config(cfg, dtype)
        meta = meta or run_metadata(cfg, settings.seed, dtype)
        if name == "minmax":
            mm_settings = {
                "minmax": to_jsonable(settings.minmax),
                "adam.learning_rate": settings.adam.learning_rate,
                "cost.w_divergence": settings.cost.w_divergence,
                "batch": settings.batch,
            }
        res = run_mod.tune(problem, settings, progress=False)
        out[name] = dict(
            gains=params.as_config(problem.space, res.best_theta, problem.system),
            iterations=res.iterations,
            rollouts=res.rollouts,
            tune_wall_s=res.wall_s,
            theta=res.best_theta,
            cfg_problem=problem,
            rs=settings,
        )
        print(f"{name}: {res.iterations} iterations, {res.wall_s:.0f} s", flush=True)
    rows = {}
    base = out["nominal"]
    problem, rs = base["cfg_problem"], base["rs"]
    out = {"paper": dict(theta=tuning.initial_theta(problem), gains=None), **out}
    eta_ho, _ = tuning.heldout_draw(problem, rs, perturbed=False)
    for name, r in out.items():
        avg = report.evaluate(problem, r["theta"], eta_ho)
        sys_ = params.apply(problem.space, r["theta"], problem.system)
        space = worst.make_space(
            np.asarray(problem.system.ctrl.eta_d), rs.poses.distance, rs.poses.angle
        )
        wp = worst.make_problem(sys_, problem.cs, "cost", space)
        found = []
        for seed in seeds:
            w = run_mod.search_worst(
                wp, "gradient", budget, seed=seed, progress=False, starts=starts
            )
            e = report.worst_entry(wp, w)
            found.append(
                dict(
                    seed=seed,
                    worst_cost=e["worst_cost"],
                    resimulated=e["resimulated"],
                    rel_diff=e["rel_diff"],
                    eta0=e["eta0"],
                )
            )
        rows[name] = dict(
            gains=r["gains"],
            iterations=r.get("iterations"),
            rollouts=r.get("rollouts"),
            tune_wall_s=r.get("tune_wall_s"),
            average_cost=avg["cost"],
            success_rate=avg["success_rate"],
            heldout_worst=max(f["worst_cost"] for f in found),
            searches=found,
        )
        print(name, json.dumps({k: rows[name][k] for k in ("average_cost", "heldout_worst")}))
    out_path = MINMAX_JSON if tuning_seed == 0 else RESULTS / MINMAX_SEED_JSON.format(tuning_seed)
    write_json(
        out_path,
        dict(
            tuning_seed=tuning_seed,
            metadata=meta,
            iterations=iterations,
            budget=budget,
            starts=starts,
            seeds=list(seeds),
            heldout_n=int(eta_ho.shape[0]),
            minmax_settings=mm_settings,
            rows=rows,
            load_start=load0,
            load_end=_load(),
        ),
    )


def _dotted(table: dict, prefix: str = ""):
    """(dotted key, value) of a nested dict, the way --set names them."""
    for k, v in table.items():
        if isinstance(v, dict):
            yield from _dotted(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def _minmax_block(data: dict, others: list[dict] = ()) -> str:
    rows = [
        "| gains | held-out worst cost | average cost | success (average set) | tuning rollouts |",
        "|---|---|---|---|---|",
    ]
    for name, r in data["rows"].items():
        rows.append(
            f"| {name} | {r['heldout_worst']:.4f} | {r['average_cost']:.4f} | "
            f"{r['success_rate']:.3f} | {r['rollouts'] if r['rollouts'] is not None else '-'} |"
        )
    d_worst, d_avg = _minmax_change(data)
    return "\n".join(
        [
            f"Each set of gains tuned for at most {data['iterations']} iterations from the "
            "paper's (each run stops early at its patience); the "
            f"held-out worst case is the highest cost a fresh gradient search finds against "
            f"each (seeds {', '.join(map(str, data['seeds']))}, {data['budget']} rollouts, "
            f"{data['starts']} starts; the tuning used other seeds), the average cost that of "
            f"the {data['heldout_n']} held-out random starts; "
            f"{_meta_line(data['metadata'], [data['load_start'][0], data['load_end'][0]])}:",
            "",
            *rows,
            "",
            f"Min-max against nominal gains: held-out worst case {100 * d_worst:+.1f} %, "
            f"average case {100 * d_avg:+.1f} %."
            + (
                " The min-max run's settings (`tuning.*`, the `minmax` preset): "
                + ", ".join(f"`{k}` {v}" for k, v in _dotted(data["minmax_settings"]))
                + "."
                if data.get("minmax_settings")
                else ""
            ),
            *([""] + [_other_seeds(others)] if others else []),
        ]
    )


def _minmax_change(data: dict) -> tuple[float, float]:
    """Min-max against nominal gains: the relative change of the held-out worst and average."""
    nom, mm = data["rows"]["nominal"], data["rows"]["minmax"]
    d_worst = (mm["heldout_worst"] - nom["heldout_worst"]) / nom["heldout_worst"]
    return d_worst, (mm["average_cost"] - nom["average_cost"]) / nom["average_cost"]


def _other_seeds(others: list[dict]) -> str:
    cells = []
    for o in others:
        nom, mm = o["rows"]["nominal"], o["rows"]["minmax"]
        d_worst, d_avg = _minmax_change(o)
        cells.append(
            f"tuning seed {o['tuning_seed']}: held-out worst {mm['heldout_worst']:.4f} against "
            f"the nominal gains' {nom['heldout_worst']:.4f} ({100 * d_worst:+.1f} %), average "
            f"{mm['average_cost']:.4f} against {nom['average_cost']:.4f} ({100 * d_avg:+.1f} %)"
        )
    meta = others[0]["metadata"]
    return (
        "At other tuning seeds (`python benchmarks/worst_case.py minmax --tuning-seed N`, the "
        "same held-out search, the average set that seed's held-out draw; "
        f"{meta['created_utc'][:10]}, commit "
        f"`{(meta.get('git_commit') or '?')[:7]}`): " + "; ".join(cells) + "."
    )


if __name__ == "__main__":
    sys.exit(main())
