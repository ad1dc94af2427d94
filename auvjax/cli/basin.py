"""``auvjax basin``: from which starts the closed loop settles (docs/basin.md)."""

from __future__ import annotations

import argparse

from auvjax import config
from auvjax.analysis import intervals
from auvjax.cli.common import add_common_arguments
from auvjax.experiments import basin

HELP = """\
The basin of the closed loop with the scenario's actuators, sensing and current (e.g. --set
actuators.thrusters=odin): the starts from which it settles (in the [settle] tolerance ball over
the last basin.hold seconds of sim.t_final, not diverged, |pitch| < pi/2 at the start). Along
basin.directions seeded directions of the scaled start space (position offset, attitude offset
at basin.angle_per_m rad per m, with basin.velocity the initial body velocity at
basin.speed_per_m and basin.rate_per_m per m), the critical distance in [0, basin.distance_max]
by basin.bisection bisection rounds and basin.newton Newton rounds on a smooth margin (its
derivative by jax.jvp), one batch rollout of every direction per round; a direction settling at
the range's end is reported as settling throughout. Each finite critical distance s* is
re-simulated in float64 at (1 - basin.confirm_margin) s* (must settle) and (1 +
basin.confirm_margin) s* (must not); where that fails (settling is not monotone along the ray),
up to basin.confirm_rounds more batch rollouts (the usual width, several starts per open
direction) bisect and confirm the other crossings the simulated starts bracket, nearest first,
and where all fail scan the ray (a geometric grid finer than the margin, up to (1 + 2
basin.confirm_margin) s_max), until the nearest crossing that confirms is found. Then
basin.samples uniform samples of the search ball (settled fraction with its exact 95 %
interval); the Lyapunov estimate: the largest level of V(0)
on which every simulated start (the search's, basin.lyapunov_rounds rounds at s_max / 2^k, the
samples, the section) settles with V not rising, and its volume against the sampled basin's;
and the x-z section. Computed in float64. Writes basin.json, basin.npz and figures to --out. All
keys: auvjax config show."""


def config_of_args(args: argparse.Namespace):
    """The config of ``auvjax basin``: defaults, --config, --set, then the explicit flags."""
    cfg = config.config_from_args(args)
    for key in ("directions", "seed"):
        val = getattr(args, key)
        if val is not None:
            cfg = config.merge(cfg, {"basin": {key: val}}, f"--{key}")
    return cfg


def run(args: argparse.Namespace) -> int:
    """``auvjax basin``."""
    cfg = config_of_args(args)
    # float64 throughout: the confirmation re-simulates in float64, and one program serves both
    dtype = config.dtype_of(cfg, True)
    s = basin.run(cfg, dtype, args.out, progress=not args.no_progress, figures=not args.no_figures)
    d, v, ly = s["directions"], s["volume"], s["lyapunov"]
    bmax = cfg.basin.distance_max
    ratio = ly["ratio_to_basin"]
    print(
        f"{d['n']} directions in {s['wall_time_s']:.1f} s: {d['finite']} finite "
        f"({d['confirmed_finite']} confirmed, {d['unconfirmed_finite']} unconfirmed, "
        f"{d['non_monotone']} non-monotone; {d['research_rounds_used']} re-search rounds), "
        f"{d['settles_throughout']} settle throughout [0, {bmax:g}]; bounded by "
        + ", ".join(f"{k} {n}" for k, n in d["bounded_by"].items())
        + f"; sampled basin {intervals.format_rate(v['fraction'], v['fraction_ci95'])} of the "
        f"search ball ({v['settled']} of {v['samples']}); Lyapunov level "
        + ("none" if ly["level"] is None else f"{ly['level']:.4g} J")
        + f" holds {intervals.format_rate(ly['fraction'], ly['fraction_ci95'])}"
        + ("" if ratio is None else f" ({ratio:.3g} of the sampled basin)")
        + f"; wrote {args.out}"
    )
    return 0


def register(subparsers) -> None:
    """Add ``auvjax basin``."""
    p = subparsers.add_parser(
        "basin",
        help="the starts from which the closed loop settles: critical distances, volume, "
        "Lyapunov estimate",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--directions", type=int, default=None, help="number of directions (basin.directions, 64)"
    )
    p.add_argument("--seed", type=int, default=None, help="direction/sample seed (basin.seed, 0)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_common_arguments(p, x64=False)
    p.set_defaults(func=run)
