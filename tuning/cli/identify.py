"""``auvjax identify``: fit the scenario vehicle's hydrodynamics to logged runs
(``tuning.identify``, docs/identify.md), or write an excitation plan (``--design``).

Registered through the entry-point group ``auvjax.commands`` (``identify =
"tuning.cli.identify:register"``). The scenario's vehicle (``[vehicle]`` preset or file) gives
what is known and the starting values of what is fitted (``[identify] fit``); logs of thruster
forces need ``[actuators] thrusters``. Writes into ``--out DIR``:

* ``vehicle.toml``: the identified vehicle (``--set vehicle.file='"DIR/vehicle.toml"'``);
* ``identify.json``: run metadata, every parameter (start, value, standard error, determined),
  the strongest correlations, residual RMS per log, held-out errors of the fit and of the
  equation-error baseline, wall times;
* ``fit/``: the fit's history and checkpoint; figures ``pose_<log>.png`` (logged against
  simulated), ``residuals.png``, ``parameters.png``.

With ``--design``: ``plan_<k>.csv`` (one run each, the log format's force columns, to play on the
vehicle), ``plan.json`` and ``plan.png``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from auvjax import __version__, actuators, config as scenario
from auvjax.cli import add_common_arguments
from auvjax.config.build import build_vehicle
from auvjax.io import logs as logio
from auvjax.io.results import run_metadata, save_figure, write_json, write_text
from tuning.identify import (
    config as iconfig,
    design,
    equation_error,
    figures,
    model as mdl,
    report,
    run as runs,
)

iconfig.register()


def register(subparsers) -> None:
    """Add ``auvjax identify``."""
    p = subparsers.add_parser(
        "identify",
        help="fit the vehicle's hydrodynamics to logged runs (poses and forces, no velocities)",
        description="Identify the scenario vehicle's added mass, drag and restoring terms "
        "([identify] fit) from logged runs by output error over multiple shooting segments "
        "(Levenberg-Marquardt), with standard errors; or, with --design, write an excitation "
        "plan to log (docs/identify.md; the log format: docs/log-format.md).",
    )
    add_common_arguments(p)
    p.add_argument("--logs", nargs="+", metavar="FILE", help="logged runs (CSV or NPZ)")
    p.add_argument(
        "--holdout",
        nargs="+",
        default=[],
        metavar="FILE",
        help="logs simulated open-loop with the fitted model, their pose errors reported",
    )
    p.add_argument(
        "--design", action="store_true", help="write an excitation plan instead of fitting"
    )
    p.add_argument("--no-baseline", action="store_true", help="skip the equation-error baseline")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def _setup(args):
    cfg = scenario.config_from_args(args)
    dtype = scenario.dtype_of(cfg, bool(args.x64))
    vehicle = build_vehicle(cfg, dtype)
    layout = None
    if cfg.actuators.thrusters:
        layout = actuators.load_thrusters(cfg.actuators.thrusters, dtype)
    return cfg, dtype, vehicle, layout


def run(args: argparse.Namespace) -> int:
    """Fit, or write a plan; returns the exit status."""
    out = Path(args.out)
    if args.design:
        return _design(args, out)
    if not args.logs:
        raise ValueError("--logs: give the logged runs to fit (or --design for a plan)")
    t_start = time.perf_counter()
    cfg, dtype, vehicle, layout = _setup(args)
    logs, held = logio.read_logs(args.logs), logio.read_logs(args.holdout) if args.holdout else []
    alloc = None if layout is None else np.asarray(layout.b, np.float64)
    settings = cfg.identify
    problem = runs.make_problem(vehicle, logs, settings, alloc, dtype)
    out.mkdir(parents=True, exist_ok=True)
    baseline, baseline_s = None, 0.0
    if not args.no_baseline:
        forces = [runs.force_of(log, problem.allocation) for log in logs]
        baseline, baseline_s = runs.timed(
            equation_error.fit,
            problem.model,
            logs,
            forces,
            problem.allocation,
            settings.smooth_s,
        )
    fitted, fit_s = runs.timed(runs.fit, problem, out / "fit", not args.no_progress)
    warnings = [runs.convergence_warning(problem, fitted)]
    warnings.append(runs.undetermined_warning(problem.model, fitted))
    sets = [fitted.values] + ([baseline["values"]] if baseline else [])
    held_fit, *rest = runs.holdout_errors(problem, sets, held, fitted.programs)
    held_base = rest[0] if rest else []
    summary = dict(
        metadata=run_metadata(cfg, None, dtype),
        logs=[str(p) for p in args.logs],
        holdout=[str(p) for p in args.holdout],
        parameters=report.parameters(problem.model, fitted, baseline),
        undetermined=[
            p.name for p, ok in zip(problem.model.params, fitted.determined, strict=True) if not ok
        ],
        strongest_correlations=report.strongest_correlations(problem.model, fitted.corr),
        sigma=fitted.sigma,
        converged=runs.converged(problem, fitted),
        excess=fitted.excess,
        fit_cost=fitted.cost,
        iterations=fitted.result.iterations,
        residual_rms=runs.residual_rms(problem, fitted),
        holdout_errors=[{k: v for k, v in h.items() if k != "eta"} for h in held_fit],
        equation_error=None
        if baseline is None
        else dict(
            outside_box=baseline["outside"],
            holdout_errors=[{k: v for k, v in h.items() if k != "eta"} for h in held_base],
            wall_s=baseline_s,
        ),
        wall_s=dict(fit=fit_s, compile=fitted.compile_s, total=time.perf_counter() - t_start),
    )
    when = summary["metadata"].get("time_utc", "")
    write_text(
        out / "vehicle.toml",
        report.vehicle_file(problem.model, fitted, summary["logs"], when, __version__),
    )
    write_json(out / "identify.json", summary)
    _figures(problem, fitted, logs, held, held_fit, summary, out)
    print(report.table(problem.model, fitted, baseline))
    for h in held_fit:
        print(
            f"held out {h['log']}: position RMS {h['position_rms']:.4f} m, "
            f"attitude RMS {h['attitude_rms']:.4f} rad"
        )
    for h in held_base:
        print(
            f"  equation error: position RMS {h['position_rms']:.4f} m, "
            f"attitude RMS {h['attitude_rms']:.4f} rad"
        )
    for w in warnings:
        if w:
            print(w)
    print(f"wrote {out}/vehicle.toml and {out}/identify.json ({fit_s:.1f} s fit)")
    return 0


def _figures(problem, fitted, logs, held, held_fit, summary, out: Path) -> None:
    eta = runs.simulated_poses(problem, fitted)
    segs = problem.segs
    t_list, res_list = [], []
    for j, log in enumerate(logs):
        sim = np.full_like(log.eta, np.nan)
        for i in np.flatnonzero(segs.log == j):
            m = int(np.sum(segs.w[i]))
            a = int(segs.first[i])
            sim[a : a + m] = eta[i, :m]
        name = Path(log.path).stem
        save_figure(
            figures.pose_figure(log.t, log.eta, sim, f"{log.path}: fit"), out / f"pose_{name}.png"
        )
        t_list.append(log.t)
        res_list.append(log.eta - sim)
    for log, h in zip(held, held_fit, strict=True):
        name = Path(log.path).stem
        save_figure(
            figures.pose_figure(log.t, log.eta, h["eta"], f"{log.path}: held out, open loop"),
            out / f"pose_holdout_{name}.png",
        )
    st = problem.settings
    std = np.array([st.position_std] * 3 + [st.attitude_std] * 3)
    names = [Path(log.path).stem for log in logs]
    save_figure(figures.residual_figure(t_list, res_list, names, std), out / "residuals.png")
    save_figure(figures.parameter_figure(summary["parameters"]), out / "parameters.png")


def _design(args, out: Path) -> int:
    cfg, dtype, vehicle, layout = _setup(args)
    settings = cfg.identify
    n_thr = 0 if layout is None else layout.n
    groups = tuple(g for g in settings.fit if g != "thrust_gain" or n_thr)
    model = mdl.make_model(vehicle, groups, settings.range, settings.span, n_thr)
    alloc = None if layout is None else np.asarray(layout.b, np.float64)
    f_max = (
        None if layout is None else np.minimum(np.asarray(layout.f_max), -np.asarray(layout.f_min))
    )
    u_max = design.limits(settings.design, vehicle, alloc, f_max, cfg.actuators.tau_max)
    t, inputs, history = design.optimise(model, settings, u_max, alloc, dtype=dtype)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for r in range(inputs.shape[0]):
        path = out / f"plan_{r + 1}.csv"
        _write_plan(path, t, inputs[r], layout is not None)
        paths.append(str(path))
    write_json(
        out / "plan.json",
        dict(
            metadata=run_metadata(cfg, settings.design.seed, dtype),
            plans=paths,
            limits=u_max.tolist(),
            criterion=history,
            fitted=list(model.names),
        ),
    )
    save_figure(figures.plan_figure(t, inputs), out / "plan.png")
    print(
        f"design criterion {history[0]:.4g} -> {history[-1]:.4g}; wrote {len(paths)} plans to {out}"
    )
    return 0


def _write_plan(path: Path, t, u, thrust: bool) -> None:
    names = [f"f_{k + 1}" for k in range(u.shape[1])] if thrust else list(logio.TAU)
    lines = [",".join(["t", *names])]
    lines += [",".join(repr(float(x)) for x in (tk, *uk)) for tk, uk in zip(t, u, strict=True)]
    write_text(path, "\n".join(lines) + "\n")
