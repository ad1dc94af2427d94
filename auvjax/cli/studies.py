"""``auvjax sensing`` and ``auvjax mismatch``: the studies of realistic conditions."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from auvjax import config
from auvjax.cli.common import add_common_arguments
from auvjax.experiments import studies


def _config(args) -> tuple[dict, Any]:
    cfg = config.config_from_args(args)
    if args.t_final is not None:
        cfg = config.merge(cfg, {"sim": {"t_final": args.t_final}}, "--t-final")
    if getattr(args, "no_verify", False):
        cfg = config.merge(cfg, {"montecarlo": {"verify": {"enabled": False}}}, "--no-verify")
    return cfg, config.dtype_of(cfg, args.x64)


def _check_n(n: int) -> int:
    if n < 1:
        raise ValueError(f"--n: must be >= 1, got {n}")
    return n


def run_sensing(args: argparse.Namespace) -> int:
    """``auvjax sensing``."""
    cfg, dtype = _config(args)
    n = _check_n(args.n)
    res = studies.sensing_study(cfg, dtype, n)
    summary = studies.write_sensing(res, cfg, dtype, n, args.out, figures=not args.no_figures)
    print(summary["table_markdown"])
    print(f"wrote {Path(args.out)}")
    return 0


def run_mismatch(args: argparse.Namespace) -> int:
    """``auvjax mismatch``."""
    cfg, dtype = _config(args)
    n = _check_n(args.n)
    try:
        levels = tuple(float(x) for x in args.levels.split(","))
    except ValueError:
        raise ValueError(
            f"--levels: expected comma-separated numbers, got {args.levels!r}"
        ) from None
    if any(not math.isfinite(x) or x < 0 for x in levels):
        raise ValueError(f"--levels: spreads must be finite and >= 0, got {args.levels!r}")
    res = studies.mismatch_study(cfg, dtype, n, levels)
    summary = studies.write_mismatch(res, cfg, dtype, n, args.out, figures=not args.no_figures)
    print(summary["table_markdown"])
    print(f"wrote {Path(args.out)}")
    return 0


def register(subparsers) -> None:
    """Add ``auvjax sensing`` and ``auvjax mismatch``."""
    p = subparsers.add_parser(
        "sensing",
        help="compare the velocity-free law with measured-velocity laws under noisy sensing",
        # the module doc's paragraphs on the sensing study (between the title line and the
        # mismatch study's)
        description=studies.__doc__.split("\n\n``auvjax mismatch``")[0].split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--n", type=int, default=16, help="number of initial poses (16)")
    p.add_argument("--t-final", type=float, default=None, help="horizon, s (sim.t_final)")
    p.add_argument("--no-figures", action="store_true", help="skip the figure")
    p.add_argument(
        "--no-verify",
        action="store_true",
        help="do not re-run suspect members of each variant with the adaptive integrator "
        "(montecarlo.verify)",
    )
    add_common_arguments(p)
    p.set_defaults(func=run_sensing)

    q = subparsers.add_parser(
        "mismatch",
        help="Monte Carlo over perturbed plant parameters (controller keeps the nominal model)",
        description="Success rate and final error versus the spread of the plant's parameters. "
        "With --set controller.compensation=integral or adaptive every compensation mode (none, "
        "integral, adaptive) runs on the same plants and poses, and the figure overlays them.",
    )
    q.add_argument("--out", required=True, help="output folder")
    q.add_argument("--n", type=int, default=32, help="plants (and poses) per level (32)")
    q.add_argument(
        "--levels",
        default=",".join(str(x) for x in studies.MISMATCH_LEVELS),
        help="comma-separated spread levels (log-normal std), e.g. 0,0.05,0.1",
    )
    q.add_argument("--t-final", type=float, default=None, help="horizon, s (sim.t_final)")
    q.add_argument("--no-figures", action="store_true", help="skip the figure")
    q.add_argument(
        "--no-verify",
        action="store_true",
        help="do not re-run suspect members of each spread level and compensation mode with "
        "the adaptive integrator (montecarlo.verify)",
    )
    add_common_arguments(q)
    q.set_defaults(func=run_mismatch)
