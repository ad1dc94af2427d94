"""``auvjax tune``: tune the controller's gains by gradient on the scenario config.

Registered through the entry-point group ``auvjax.commands`` (``tune = "tuning.cli:register"``),
so ``auvjax`` never imports ``tuning``. Writes into ``--out DIR``:

* ``gains.json`` / ``gains.toml``: the tuned values under the config's own keys
  (``[controller] k_d, k_v, lam, delta, alpha, k_filt``; ``[regions] k1, k2``); pass the TOML back
  with ``--config DIR/gains.toml`` or the values with ``--set controller.k_d=...``;
* ``history.json`` (run metadata and one entry per iteration),
  ``checkpoint.npz`` / ``checkpoint.json``;
* ``tune.json``: run metadata, wall times, the before/after tables, the baseline's curve;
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
from tuning import baseline, config as tconfig, optimize, params, report, run as run_mod

tconfig.register()


def register(subparsers) -> None:
    """Add ``auvjax tune``."""
    p = subparsers.add_parser(
        "tune",
        help="tune the controller gains by gradient over a batch of initial poses",
        description="Gradient-based gain tuning (docs/tuning.md). The [tuning] config section sets "
        "the cost, the tuned parameters and their bounds, the optimiser, the baseline and robust "
        "tuning; see 'auvjax config show'.",
    )
    add_common_arguments(p)
    p.add_argument(
        "--preset",
        choices=tuple(tconfig.PRESETS),
        default=None,
        help="named [tuning] settings (smoke: a tiny run for a first try; compare: with the "
        "CMA-ES baseline; robust: over perturbed vehicles; minmax: against an adversarial "
        "pool of starts; vehicle: thrusters, noisy 50 Hz sensing and perturbed vehicles, from "
        "per-axis starting gains that a --config file's gains replace; docs/worst-case.md); "
        "--set still wins",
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


def load_settings(args: argparse.Namespace) -> tuple[dict, dict]:
    """(scenario config, validated [tuning] section) from --config, --preset and --set.

    Order: defaults, the preset's starting gains (``tuning.config.START_PRESETS``), the config
    file, the preset, then every --set (a --set always wins; a config file's gains win over the
    preset's starting gains).
    """
    cfg = scenario.config_from_args(args, base=tconfig.START_PRESETS.get(args.preset or "default"))
    extra = tconfig.SCENARIO_PRESETS.get(args.preset or "default")
    if extra:
        cfg = scenario.merge(cfg, extra, "--preset")
        for text in getattr(args, "overrides", ()) or ():
            sec, key, value = scenario.parse_override(text)
            if sec != "tuning":
                cfg = scenario.merge(cfg, {sec: {key: value}}, "--set")
    section = dict(cfg["tuning"])
    section.update(tconfig.PRESETS.get(args.preset or "default", {}))
    for text in getattr(args, "overrides", ()) or ():
        sec, key, value = scenario.parse_override(text)
        if sec == "tuning":
            section[key] = value
    cfg["tuning"] = scenario.merge(cfg, {"tuning": section}, "--preset")["tuning"]
    return cfg, tconfig.validate(cfg["tuning"])


def _gain_rows(problem, args, tuned_theta, extra_rows, start_name):
    rows = {start_name: optimize.initial_theta(problem), "tuned": tuned_theta}
    for path in args.compare:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"--compare {path}: cannot read gains ({e})") from None
        vals = dict(params.current_values(problem.space, problem.system))
        for name in problem.space.names:
            table = data.get("regions" if name in params.REGION_INDEX else "controller", {})
            if name in table:
                vals[name] = table[name]
        rows[Path(path).parent.name or Path(path).stem] = params.encode(
            problem.space, vals, problem.dtype
        )
    rows.update(extra_rows)
    return rows


def run(args: argparse.Namespace) -> int:
    """Run the tuning described by ``args``; returns the exit status."""
    t0 = time.perf_counter()
    cfg, tsec = load_settings(args)
    dtype = scenario.dtype_of(cfg, bool(getattr(args, "x64", False)))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    setup, res = run_mod.tune_config(
        cfg,
        tsec,
        dtype,
        out,
        resume=args.resume,
        progress=progress,
        metadata=run_metadata(cfg, tsec["seed"], dtype),
    )
    system, space, problem, rs = setup
    gains = params.as_config(space, res.best_theta, system)
    write_json(out / "gains.json", gains)
    (out / "gains.toml").write_text(scenario.config_to_toml(gains, comments=False))

    baselines = []
    if tsec["baseline"] != "none":
        # a cold start for the baseline too: its programs compile afresh, as in a process of
        # its own, so that the wall times compare (docs/tuning-race.md)
        jax.clear_caches()
        cold = optimize.make_problem(system, space, problem.cs)
        baselines.append(
            baseline.run(
                cold,
                rs,
                tsec["baseline_rollouts"] or res.rollouts,
                tsec["baseline"],
                tsec["baseline_batch"],
                tsec["baseline_sigma"],
                progress,
                eval_every=tsec["baseline_eval_every"],
            )
        )
    # the starting gains are "paper" when the config leaves the paper's gains as they are
    paper = scenario.load_config()
    is_paper = all(cfg[s] == paper[s] for s in ("controller", "regions", "target", "vehicle"))
    rows_theta = _gain_rows(
        problem,
        args,
        res.best_theta,
        {b.method: b.best_theta for b in baselines},
        "paper" if is_paper else "start",
    )
    tables = {}
    for label, perturbed in (("heldout_nominal", False), ("heldout_perturbed", True)):
        eta0, plants = optimize.heldout_draw(problem, rs, perturbed=perturbed)
        tables[label] = {
            name: report.evaluate(problem, th, eta0, plants) for name, th in rows_theta.items()
        }
    main_table = "heldout_perturbed" if rs.robust else "heldout_nominal"
    fig = report.curve_figure(res.history, baselines)
    save_figure(fig, out / "tuning_curve.png")
    fig2 = report.before_after_figure(
        tables[main_table], f"{main_table.replace('_', ' ')} ({rs.heldout} poses)"
    )
    save_figure(fig2, out / "before_after.png")
    wall = time.perf_counter() - t0
    race = report.race_rows(rs.optimizer, res, baselines)
    summary = dict(
        metadata=run_metadata(cfg, rs.seed, dtype),
        gains=gains,
        iterations=res.iterations,
        stopped_early=res.stopped_early,
        best_heldout=res.best_heldout,
        rollouts=res.rollouts,
        tune_wall_s=res.wall_s,
        total_wall_s=wall,
        tables=tables,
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
        race=race,
    )
    write_json(out / "tune.json", summary)
    for label, rows in tables.items():
        print(f"{label.replace('_', ' ')} ({rs.heldout} poses):")
        print(report.format_table(rows))
    print(f"gains: {json.dumps(gains)}")
    if baselines:
        print("wall time from a cold start (compilation included):")
        print(report.format_race(race))
    print(
        f"tuning: {res.iterations} iterations, {res.rollouts} rollouts, {res.wall_s:.1f} s; "
        f"total {wall:.1f} s"
        + "".join(f"; {b.method}: {b.rollouts} rollouts, {b.wall_s:.1f} s" for b in baselines)
    )
    print(f"wrote {out}/gains.json (use --config {out}/gains.toml)")
    return 0
