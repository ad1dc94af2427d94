"""``auvjax tune``: tune the controller's gains on the scenario config.

Registered through the entry-point group ``auvjax.commands`` (``tune =
"tuning.cli.tune:register"``), so ``auvjax`` never imports ``tuning``. Writes into ``--out DIR``:

* ``gains.json`` / ``gains.toml``: the tuned values under the config's own keys
  (``[controller] k_d, k_v, lam, delta, alpha, k_filt``; ``[regions] k1, k2``); pass the TOML back
  with ``--config DIR/gains.toml`` or the values with ``--set controller.k_d=...``;
* ``history.json`` (run metadata and one entry per iteration),
  ``checkpoint.npz`` / ``checkpoint.json``;
* ``tune.json``: run metadata, wall times, the before/after tables, the gains that ended on a
  bound of their box, the baseline's curve;
* ``tuning_curve.png`` and ``before_after.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

from auvjax import config as scenario
from auvjax.cli import add_common_arguments
from auvjax.io.results import run_metadata, save_figure, write_json
from tuning import config as tconfig, figures, params, report, run as runs
from tuning.cli import load_config
from tuning.problem import from_config, heldout_draw, initial_theta, make_problem

tconfig.register()


def register(subparsers) -> None:
    """Add ``auvjax tune``."""
    p = subparsers.add_parser(
        "tune",
        help="tune the controller gains over a batch of initial poses",
        description="Gain tuning (docs/tuning.md). The [tuning] config section sets the method, "
        "the cost, the tuned parameters and their bounds, the baseline and robust tuning; see "
        "'auvjax config show'.",
    )
    add_common_arguments(p)
    p.add_argument(
        "--preset",
        choices=tuple(tconfig.PRESETS),
        default=None,
        help="named [tuning] settings (smoke: a short run of the default problem for a first "
        "try; compare: with the CMA-ES baseline; nominal: on the nominal plant alone (the "
        "default tunes over perturbed plants, as robust does); minmax: against an adversarial "
        "pool of starts; vehicle: thrusters, noisy 50 Hz sensing and perturbed vehicles, from "
        "per-axis starting gains that a --config file's gains replace; docs/worst-case.md; "
        "schedule: K_d, K_v, lambda, delta as gain schedules by reverse-mode Adam, "
        "docs/schedules.md); --set still wins",
    )
    p.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.npz")
    p.add_argument(
        "--compare",
        metavar="GAINS_JSON",
        action="append",
        default=[],
        help="also evaluate these gains (a gains.json of another run) in the tables",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def _compared(problem, path: str) -> dict:
    """theta of the gains of another run's ``gains.json`` (the untuned ones from the config)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--compare {path}: cannot read gains ({e})") from None
    vals = dict(params.current_values(problem.space, problem.system))
    for name in problem.space.names:
        table = data.get("regions" if name in params.REGION_INDEX else "controller", {})
        if name in table:
            vals[name] = table[name]
    return params.encode(problem.space, vals, problem.dtype)


def _rows(problem, args, cfg, tuned: dict, baselines) -> dict:
    """The gain sets of the tables: the start ("paper" when the config leaves the paper's gains
    as they are), the tuned gains, each ``--compare`` file's, each baseline's."""
    paper = scenario.load_config()
    is_paper = all(cfg[s] == paper[s] for s in ("controller", "regions", "target", "vehicle"))
    rows = {"paper" if is_paper else "start": initial_theta(problem), "tuned": tuned}
    for path in args.compare:
        rows[Path(path).parent.name or Path(path).stem] = _compared(problem, path)
    rows.update({b.method: b.best_theta for b in baselines})
    return rows


def _baselines(problem, settings, res, progress: bool) -> list:
    """The gradient-free baseline's run (none when ``[tuning.baseline] method = "none"``), from
    a cold start: its programs compile afresh, as in a process of its own, so that the wall
    times compare (docs/tuning-race.md)."""
    if settings.baseline.method == "none":
        return []
    jax.clear_caches()
    cold = make_problem(problem.system, problem.space, problem.cs)
    budget = settings.baseline.rollouts or res.rollouts
    return [runs.baseline(cold, settings, budget, progress=progress)]


def _tables(problem, settings, rows: dict) -> dict:
    tables = {}
    for label, perturbed in (("heldout_nominal", False), ("heldout_perturbed", True)):
        eta0, plants = heldout_draw(problem, settings, perturbed=perturbed)
        tables[label] = {
            name: report.evaluate(problem, th, eta0, plants) for name, th in rows.items()
        }
    return tables


def _summary(cfg, settings, dtype, res, gains, tables, baselines, at_bound, wall) -> dict:
    return dict(
        metadata=run_metadata(cfg, settings.seed, dtype),
        gains=gains,
        method=res.method,
        iterations=res.iterations,
        stopped_early=res.stopped_early,
        best_heldout=res.best_heldout,
        rollouts=res.rollouts,
        tune_wall_s=res.wall_s,
        total_wall_s=wall,
        tables=tables,
        at_bound=at_bound,
        compile_s=res.compile_s,
        baselines=[
            dict(
                method=b.method,
                rollouts=b.rollouts,
                wall_s=b.wall_s,
                compile_s=b.compile_s,
                history=b.history,
            )
            for b in baselines
        ],
        race=report.race_rows(res.method, res, baselines),
    )


def _print(out: Path, settings, summary: dict, baselines) -> None:
    for label, rows in summary["tables"].items():
        print(f"{label.replace('_', ' ')} ({settings.heldout} poses):")
        print(report.format_table(rows))
    gains = dict(summary["gains"])
    if "schedule" in gains:  # 6 K values a gain: its range here, the values in gains.toml
        sched = gains.pop("schedule")
        gains["schedule"] = {
            n: f"{min(v):.4g}..{max(v):.4g}"
            for n, v in sched.items()
            if n not in ("distance", "attitude")
        }
    print(f"gains: {json.dumps(gains)}")
    if summary["at_bound"]:
        print(
            "on a bound of its box (widen it under [tuning.bounds] to let it move): "
            + ", ".join(summary["at_bound"])
        )
    if baselines:
        print("wall time from a cold start (compilation included):")
        print(report.format_race(summary["race"]))
    print(
        f"tuning: {summary['iterations']} iterations, {summary['rollouts']} rollouts, "
        f"{summary['tune_wall_s']:.1f} s; total {summary['total_wall_s']:.1f} s"
        + "".join(f"; {b.method}: {b.rollouts} rollouts, {b.wall_s:.1f} s" for b in baselines)
    )
    print(f"wrote {out}/gains.json (use --config {out}/gains.toml)")


def run(args: argparse.Namespace) -> int:
    """Run the tuning described by ``args``; returns the exit status."""
    t0 = time.perf_counter()
    cfg = load_config(args)
    dtype = scenario.dtype_of(cfg, bool(getattr(args, "x64", False)))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    problem, settings = from_config(cfg, dtype)
    progress = not args.no_progress
    meta = run_metadata(cfg, settings.seed, dtype)
    res = runs.tune(problem, settings, out, resume=args.resume, progress=progress, metadata=meta)
    gains = params.as_config(problem.space, res.best_theta, problem.system)
    write_json(out / "gains.json", gains)
    (out / "gains.toml").write_text(scenario.config_to_toml(gains, comments=False))
    baselines = _baselines(problem, settings, res, progress)
    tables = _tables(problem, settings, _rows(problem, args, cfg, res.best_theta, baselines))
    at_bound = report.bound_hits(problem.space, res.best_theta)
    save_figure(figures.curve_figure(res.history, baselines), out / "tuning_curve.png")
    main = "heldout_perturbed" if settings.robust else "heldout_nominal"
    title = f"{main.replace('_', ' ')} ({settings.heldout} poses)"
    save_figure(figures.before_after_figure(tables[main], title), out / "before_after.png")
    wall = time.perf_counter() - t0
    summary = _summary(cfg, settings, dtype, res, gains, tables, baselines, at_bound, wall)
    write_json(out / "tune.json", summary)
    _print(out, settings, summary, baselines)
    return 0
