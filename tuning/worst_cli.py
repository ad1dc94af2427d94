"""``auvjax worst``: search the worst case of the config's gains (``tuning.worst``).

Registered through the entry-point group ``auvjax.commands`` (``worst =
"tuning.worst_cli:register"``), as ``auvjax tune`` is. The set, horizon, step and cost scales
are the ``[tuning]`` section's (``pose_distance``, ``pose_angle``, ``horizon``, ``dt``, ...; the
plant spreads ``perturb_*``); the gains are the config's (``--config DIR/gains.toml`` of a tuning
run, or ``--set controller.k_d=...``). Writes into ``--out DIR``:

* ``worst.json``: run metadata; the objective, budget and set; per method
  ``methods.<name>.worst_cost``, ``.eta0`` (and ``.current``, ``.plant`` when searched),
  ``.rollouts``, ``.wall_s``, every objective at the case (``.values``), the re-simulated
  objective (``.resimulated``, ``.rel_diff``) and the worst-found-vs-budget ``.curve``;
* ``worst_curve.png``: those curves.

Measured comparisons of the methods: docs/worst-case.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from auvjax import config as scenario
from auvjax.cli import add_common_arguments
from auvjax.io.results import run_metadata, save_figure, write_json
from tuning import cli as tune_cli, config as tconfig, cost, sampling, worst

tconfig.register()


def register(subparsers) -> None:
    """Add ``auvjax worst``."""
    p = subparsers.add_parser(
        "worst",
        help="search the start (and current, plant) that is worst for the config's gains",
        description="Worst-case search over the tuning's pose set, optionally a current box "
        "and the plant spreads: projected gradient ascent, random search and CMA-ES at the "
        "same rollout budget (docs/worst-case.md).",
    )
    add_common_arguments(p)
    p.add_argument(
        "--preset",
        choices=tuple(tconfig.PRESETS),
        default=None,
        help="named [tuning] settings whose set, horizon and cost are searched (see "
        "'auvjax tune --help')",
    )
    p.add_argument(
        "--objective",
        default="cost",
        help=f"what is maximised: {' | '.join(worst.OBJECTIVES)} (default cost)",
    )
    p.add_argument("--budget", type=int, default=256, help="rollouts per method (default 256)")
    p.add_argument("--seed", type=int, default=0, help="seed of the starts and draws")
    p.add_argument(
        "--methods",
        default="gradient,random,cmaes",
        help=f"comma-separated, of {', '.join(worst.METHODS)} (default gradient,random,cmaes)",
    )
    p.add_argument(
        "--batch", type=int, default=8, help="cases per call of random search and CMA-ES"
    )
    p.add_argument(
        "--starts", type=int, default=16, help="cases the gradient ascent moves together"
    )
    p.add_argument("--learning-rate", type=float, default=0.2, help="Adam's step, unit coordinates")
    p.add_argument("--sigma", type=float, default=0.5, help="CMA-ES initial step, unit coords")
    p.add_argument(
        "--current-lo",
        type=float,
        nargs=3,
        metavar=("N", "E", "D"),
        help="search the current too: lower NED bound, m/s (with --current-hi)",
    )
    p.add_argument("--current-hi", type=float, nargs=3, metavar=("N", "E", "D"))
    p.add_argument(
        "--search-plant",
        action="store_true",
        help="search the plant too: mass, added mass, drag and buoyancy within tuning.perturb_*",
    )
    p.add_argument("--noise-seed", type=int, default=0, help="seed of the one noise draw")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def problem_from_args(args: argparse.Namespace):
    """(scenario config, dtype, :class:`tuning.worst.Problem`) of the command's arguments;
    ValueError naming the option or key that is wrong."""
    cfg, tsec = tune_cli.load_settings(args)
    dtype = scenario.dtype_of(cfg, bool(getattr(args, "x64", False)))
    system = scenario.build_system(cfg, dtype)
    space = worst.make_space(
        cfg["target"]["eta_d"],
        tsec["pose_distance"],
        tsec["pose_angle"],
        args.current_lo,
        args.current_hi,
        sampling.perturbation_from_config(tsec) if args.search_plant else None,
    )
    cs = cost.settings_from_config(tsec, cfg.get("settle"), cfg.get("sim"))
    return cfg, dtype, worst.make_problem(system, cs, args.objective, space, args.noise_seed)


def _methods(text: str) -> list[str]:
    names = [m for m in text.replace(",", " ").split() if m]
    if not names:
        raise ValueError("--methods: no method given")
    for m in names:
        if m not in worst.METHODS:
            raise ValueError(f"--methods: unknown method {m!r} (known: {', '.join(worst.METHODS)})")
    return names


def run(args: argparse.Namespace) -> int:
    """Run the search described by ``args``; returns the exit status."""
    worst.check_budget(args.budget, args.batch)
    worst.check_budget(args.budget, args.starts, "--starts")
    methods = _methods(args.methods)
    cfg, dtype, problem = problem_from_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    entries = {}
    for m in methods:
        res = worst.search(
            problem,
            m,
            args.budget,
            args.batch,
            args.seed,
            args.learning_rate,
            args.sigma,
            progress=not args.no_progress,
            starts=args.starts,
        )
        entries[m] = worst.method_entry(problem, res)
    best = max(entries, key=lambda m: entries[m]["worst_cost"])
    summary = dict(
        metadata=run_metadata(cfg, args.seed, dtype),
        objective=args.objective,
        budget=args.budget,
        batch=min(args.batch, args.budget),
        starts=min(args.starts, args.budget),
        noise_seed=args.noise_seed,
        space=dict(
            eta_d=problem.space.eta_d,
            distance=problem.space.distance,
            angle=problem.space.angle,
            current_lo=problem.space.current_lo,
            current_hi=problem.space.current_hi,
            plant=None if problem.space.plant is None else problem.space.plant.__dict__,
        ),
        methods=entries,
        worst_method=best,
    )
    write_json(out / "worst.json", summary)
    fig = worst.curve_figure({m: e["curve"] for m, e in entries.items()}, args.objective)
    save_figure(fig, out / "worst_curve.png")
    print(f"{'method':<10} {'worst ' + args.objective:>16} {'re-simulated':>14} {'rel diff':>9}")
    for m, e in entries.items():
        print(
            f"{m:<10} {e['worst_cost']:>16.6g} {e['resimulated']:>14.6g} {e['rel_diff']:>9.1e}"
            f"  eta0={[round(v, 3) for v in e['eta0']]}"
        )
    print(f"worst found by {best}; wrote {out}/worst.json")
    return 0
