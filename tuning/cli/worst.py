"""``auvjax worst``: search the worst case of the config's gains (``tuning.worst``,
``tuning.methods.worst``).

Registered through the entry-point group ``auvjax.commands`` (``worst =
"tuning.cli.worst:register"``), as ``auvjax tune`` is. The set, horizon, step and cost scales
are the ``[tuning]`` section's (``[tuning.poses]``, ``[tuning.cost]``; the plant spreads
``[tuning.perturb]``); the gains are the config's (``--config DIR/gains.toml`` of a tuning run,
or ``--set controller.k_d=...``). Each method's search keeps its checkpoint in ``DIR/<method>/``
and ``--resume`` continues them. Writes into ``--out DIR``:

* ``worst.json``: run metadata; the objective, budget and set; per method
  ``methods.<name>.worst_cost``, ``.eta0`` (and ``.current``, ``.plant``, ``.disturbance``
  when searched),
  ``.rollouts``, ``.wall_s``, every objective at the case (``.values``), the re-simulated
  objective (``.resimulated``, ``.rel_diff``) and the worst-found-vs-budget ``.curve``;
* ``worst_curve.png``: those curves.

With ``--campaign N`` (objective ``robustness``) it runs a falsification campaign instead: each
method's search once per seed ``--seed .. --seed + N - 1``, each seed stopped after the call that
found a counterexample (unless ``--full-budget``), and writes ``campaign.json``: per method the
``runs`` (per seed ``falsified``, ``to_first``: the rollouts up to the end of the call that found
the first counterexample, ``robustness`` and its re-simulation, ``curve``), the falsification
``rate`` with its exact 95 % ``interval`` and ``median_to_first``.

With ``--rare N`` (objective ``robustness``) it estimates the probability that a case drawn
uniformly from the set falsifies the requirement, by subset simulation of N rollouts per level
(``tuning.run.failure_probability``), optionally beside plain Monte Carlo (``--brute M``), and
writes ``rare.json`` (``tuning.report.rare_entry``) and ``rare.png``.

Measured comparisons of the methods: docs/worst-case.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tqdm.auto import tqdm

from auvjax import config as scenario
from auvjax.cli import add_common_arguments
from auvjax.io.results import run_metadata, save_figure, write_json
from tuning import config as tconfig, cost, figures, report, run as runs, worst
from tuning.cli import load_config
from tuning.methods import worst as worst_methods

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
        help=f"what is searched for: {' | '.join(worst.OBJECTIVES)} (default cost); every "
        "objective is maximised but robustness (of 'within tuning.worst.t_reach enter the "
        "[settle] ball and stay', m), which is minimised: below zero is a counterexample",
    )
    _add_falsification_arguments(p)
    p.add_argument("--budget", type=int, default=256, help="rollouts per method (default 256)")
    opts = worst_methods.DEFAULT_OPTIONS
    p.add_argument("--seed", type=int, default=opts.seed, help="seed of the starts and draws")
    p.add_argument(
        "--methods",
        default="gradient",
        help=f"comma-separated, of {', '.join(worst_methods.METHODS)} (default gradient: at "
        "equal wall time it found the worst starts on 5 of 6 seeds, docs/worst-case.md#methods; "
        "gradient,random,cmaes compares them at equal rollouts)",
    )
    p.add_argument(
        "--batch", type=int, default=opts.batch, help="cases per call of random search and CMA-ES"
    )
    p.add_argument(
        "--starts", type=int, default=opts.starts, help="cases the gradient ascent moves together"
    )
    p.add_argument(
        "--learning-rate", type=float, default=opts.learning_rate, help="Adam's step, unit coords"
    )
    p.add_argument(
        "--sigma", type=float, default=opts.sigma, help="CMA-ES initial step, unit coords"
    )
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
        help="search the plant too: mass, added mass, damping and volume within [tuning.perturb]",
    )
    p.add_argument(
        "--disturbance",
        action="store_true",
        help="search a disturbance over time too: an NED current and a body force and moment, "
        "piecewise linear between knots, each knot in the box of [tuning.worst.disturbance]",
    )
    p.add_argument(
        "--resume", action="store_true", help="continue each method's search from DIR/<method>/"
    )
    p.add_argument("--noise-seed", type=int, default=0, help="seed of the one noise draw")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def _add_falsification_arguments(p) -> None:
    """The options of a falsification campaign and of a failure probability."""
    p.add_argument(
        "--campaign",
        type=int,
        default=None,
        metavar="N",
        help="falsification campaign (--objective robustness): each method's search for seeds "
        "--seed .. --seed+N-1, the falsification rate and its exact 95%% interval into "
        "DIR/campaign.json",
    )
    p.add_argument(
        "--full-budget",
        action="store_true",
        help="campaign: spend each seed's whole budget (default: stop a seed after the call "
        "that found a counterexample)",
    )
    p.add_argument(
        "--rare",
        type=int,
        default=None,
        metavar="N",
        help="failure probability (--objective robustness) of a case drawn uniformly from the "
        "set, by subset simulation of N rollouts per level, with its 95%% interval, into "
        "DIR/rare.json (replaces the searches); near 1e-5 use 8000 or more: fewer chains "
        "estimate low (docs/worst-case.md#rare-failures)",
    )
    p.add_argument(
        "--p0", type=float, default=0.1, help="--rare: each level's conditional probability"
    )
    p.add_argument(
        "--brute",
        type=int,
        default=0,
        metavar="M",
        help="--rare: plain Monte Carlo of M rollouts beside it, with its exact interval",
    )


def problem_from_args(args: argparse.Namespace):
    """(scenario config, dtype, :class:`tuning.worst.Problem`) of the command's arguments;
    ValueError naming the option or key that is wrong."""
    cfg = load_config(args)
    dtype = scenario.dtype_of(cfg, bool(getattr(args, "x64", False)))
    system = scenario.build_system(cfg, dtype)
    settings = cfg.tuning
    cs = cost.settings_of(settings.cost, cfg.settle, cfg.sim)
    dist = None
    if getattr(args, "disturbance", False):
        dist = worst.disturbance_set(settings.worst.disturbance, cs.n_steps * cs.dt, cs.dt)
    space = worst.make_space(
        cfg.target.eta_d,
        settings.poses.distance,
        settings.poses.angle,
        args.current_lo,
        args.current_hi,
        settings.perturb if args.search_plant else None,
        dist,
    )
    problem = worst.make_problem(
        system, cs, args.objective, space, args.noise_seed, settings.worst.t_reach
    )
    return cfg, dtype, problem


def _methods(text: str) -> list[str]:
    names = [m for m in text.replace(",", " ").split() if m]
    if not names:
        raise ValueError("--methods: no method given")
    known = worst_methods.METHODS
    for m in names:
        if m not in known:
            raise ValueError(f"--methods: unknown method {m!r} (known: {', '.join(known)})")
    return names


def _check_rare(args: argparse.Namespace) -> None:
    """ValueError naming the option of a failure-probability run that cannot run."""
    if args.rare is None:
        if args.brute:
            raise ValueError("--brute: only with --rare")
        return
    if args.rare < 2:
        raise ValueError(f"--rare: must be >= 2 rollouts per level, got {args.rare}")
    if args.objective != "robustness":
        raise ValueError(f"--rare: needs --objective robustness, got --objective {args.objective}")
    if args.campaign is not None or args.resume:
        raise ValueError("--rare: not with --campaign or --resume")
    if args.brute < 0:
        raise ValueError(f"--brute: must be >= 0 rollouts, got {args.brute}")
    k = args.rare * args.p0
    if not (0 < args.p0 < 1) or abs(k - round(k)) > 1e-9 or round(k) < 1:
        raise ValueError(
            f"--p0: must be in (0, 1) with --rare * --p0 a whole number >= 1, got --p0 "
            f"{args.p0} and --rare {args.rare}"
        )
    if abs(1 / args.p0 - round(1 / args.p0)) > 1e-9:
        raise ValueError(f"--p0: 1 / p0 must be a whole number, got {args.p0}")


def _check_campaign(args: argparse.Namespace) -> None:
    """ValueError naming the option of a campaign that cannot run."""
    if args.campaign is None:
        if args.full_budget:
            raise ValueError("--full-budget: only with --campaign")
        return
    if args.campaign < 1:
        raise ValueError(f"--campaign: must be >= 1 seed, got {args.campaign}")
    if args.objective != "robustness":
        raise ValueError(
            f"--campaign: needs --objective robustness, got --objective {args.objective}"
        )
    if args.resume:
        raise ValueError("--campaign: cannot --resume (each seed's search runs to its end)")


def _summary(cfg, dtype, args, problem, entries: dict) -> dict:
    sp = problem.space
    pick = min if problem.objective in worst.MINIMISED else max
    return dict(
        metadata=run_metadata(cfg, args.seed, dtype),
        objective=args.objective,
        t_reach=problem.t_reach,
        budget=args.budget,
        batch=min(args.batch, args.budget),
        starts=min(args.starts, args.budget),
        noise_seed=args.noise_seed,
        space=dict(
            eta_d=sp.eta_d,
            distance=sp.distance,
            angle=sp.angle,
            current_lo=sp.current_lo,
            current_hi=sp.current_hi,
            plant=None if sp.plant is None else sp.plant,
            disturbance=None if sp.disturbance is None else sp.disturbance,
        ),
        methods=entries,
        worst_method=pick(entries, key=lambda m: entries[m]["worst_cost"]) if entries else None,
    )


def run(args: argparse.Namespace) -> int:
    """Run the search described by ``args``; returns the exit status."""
    worst.check_budget(args.budget, args.batch)
    worst.check_budget(args.budget, args.starts, "--starts")
    _check_campaign(args)
    _check_rare(args)
    methods = _methods(args.methods)
    cfg, dtype, problem = problem_from_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.rare is not None:
        return _rare(cfg, dtype, args, problem, out)
    if args.campaign is not None:
        return _campaign(cfg, dtype, args, problem, methods, out)
    entries = {}
    for m in methods:
        (out / m).mkdir(exist_ok=True)
        res = runs.search_worst(
            problem,
            m,
            args.budget,
            batch=args.batch,
            seed=args.seed,
            learning_rate=args.learning_rate,
            sigma=args.sigma,
            starts=args.starts,
            progress=not args.no_progress,
            out=out / m,
            resume=args.resume,
        )
        entries[m] = report.worst_entry(problem, res)
    summary = _summary(cfg, dtype, args, problem, entries)
    write_json(out / "worst.json", summary)
    curves = {m: e["curve"] for m, e in entries.items()}
    save_figure(figures.worst_figure(curves, args.objective), out / "worst_curve.png")
    print(f"{'method':<10} {'worst ' + args.objective:>16} {'re-simulated':>14} {'rel diff':>9}")
    for m, e in entries.items():
        print(
            f"{m:<10} {e['worst_cost']:>16.6g} {e['resimulated']:>14.6g} {e['rel_diff']:>9.1e}"
            f"  eta0={[round(v, 3) for v in e['eta0']]}"
        )
    print(f"worst found by {summary['worst_method']}; wrote {out}/worst.json")
    return 0


def _campaign(cfg, dtype, args, problem, methods: list, out: Path) -> int:
    seeds = list(range(args.seed, args.seed + args.campaign))
    entries = {}
    for m in methods:
        camp = runs.campaign(
            problem,
            m,
            args.budget,
            seeds,
            progress=not args.no_progress,
            stop_early=not args.full_budget,
            batch=args.batch,
            learning_rate=args.learning_rate,
            sigma=args.sigma,
            starts=args.starts,
        )
        entries[m] = report.campaign_entry(problem, camp)
    summary = _summary(cfg, dtype, args, problem, {})
    del summary["methods"], summary["worst_method"]
    summary.update(seeds=seeds, stop_early=not args.full_budget, methods=entries)
    write_json(out / "campaign.json", summary)
    print(
        f"{'method':<9} {'seed':>4} {'falsified':>9} {'to first':>8} {'robustness':>11} "
        f"{'re-simulated':>12} {'wall [s]':>8}"
    )
    for m, e in entries.items():
        for r in e["runs"]:
            first = "-" if r["to_first"] is None else str(r["to_first"])
            print(
                f"{m:<9} {r['seed']:>4} {'yes' if r['falsified'] else 'no':>9} {first:>8} "
                f"{r['robustness']:>11.4g} {r['resimulated']:>12.4g} {r['wall_s']:>8.2f}"
            )
    for m, e in entries.items():
        lo, hi = e["interval"]
        med = "-" if e["median_to_first"] is None else f"{e['median_to_first']:g}"
        print(
            f"{m}: falsified {e['falsified']}/{e['seeds']} = {e['rate']:.2f}, exact "
            f"{e['level']:.0%} interval [{lo:.3f}, {hi:.3f}]; median rollouts to the first "
            f"counterexample {med}"
        )
    print(f"wrote {out}/campaign.json")
    return 0


def _rare(cfg, dtype, args, problem, out: Path) -> int:
    bars = {"level": tqdm(desc="subset simulation", unit="level", disable=args.no_progress)}

    def progress(kind, row):
        if kind == "level":
            bars["level"].set_postfix_str(f"b={row['threshold']:.3g} p={row['p']:.3g}")
            bars["level"].update(1)
            return
        if "brute" not in bars:
            bars["level"].close()
            bars["brute"] = tqdm(
                desc="plain Monte Carlo", total=args.brute, unit="rollout", disable=args.no_progress
            )
        bars["brute"].n = row["rollouts"]
        bars["brute"].refresh()

    try:
        res = runs.failure_probability(
            problem, args.rare, p0=args.p0, seed=args.seed, brute=args.brute, progress=progress
        )
    finally:
        for bar in bars.values():
            bar.close()
    entry = report.rare_entry(problem, res)
    summary = _summary(cfg, dtype, args, problem, {})
    for key in ("methods", "worst_method", "budget", "batch", "starts"):
        del summary[key]
    summary.update(n=args.rare, p0=args.p0, seed=args.seed, **entry)
    write_json(out / "rare.json", summary)
    brute = None if res.brute is None else res.brute["values"]
    title = f"robustness of 'within {problem.t_reach:g} s enter and stay'"
    save_figure(figures.rare_figure(res.estimate, brute, title), out / "rare.png")
    sub = entry["subset"]
    lo, hi = sub["interval"]
    flag = "" if sub["converged"] else "  (NOT converged: the level limit was reached)"
    print(
        f"subset simulation: P(fail) = {sub['probability']:.3g}, c.o.v. {sub['cov']:.2f}, 95% "
        f"interval [{lo:.3g}, {hi:.3g}], {len(sub['levels'])} levels, {sub['evaluations']} "
        f"rollouts, {sub['wall_s']:.1f} s{flag}"
    )
    ok = sum(c["confirmed"] for c in sub["resimulated"])
    print(f"  least robust failures re-simulated: {ok} of {len(sub['resimulated'])} below zero")
    if "brute" in entry:
        b, ratio = entry["brute"], entry["ratio_to_brute"]
        blo, bhi = b["interval"]
        ratio = "-" if ratio is None else f"{ratio:.3f}"
        print(
            f"plain Monte Carlo: {b['failures']} of {b['n']} = {b['fraction']:.3g}, exact 95% "
            f"interval [{blo:.3g}, {bhi:.3g}], {b['wall_s']:.1f} s; ratio "
            f"{ratio}, {entry['rollouts_ratio']:.1f} times the rollouts"
        )
    print(f"wrote {out}/rare.json")
    return 0
