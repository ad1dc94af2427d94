"""``auvjax paper``: the paper's scenario, its trajectory, summary and figures."""

from __future__ import annotations

import argparse
from pathlib import Path

from auvjax import config, regions
from auvjax.cli.common import add_common_arguments
from auvjax.experiments import paper


def config_of_args(args: argparse.Namespace) -> dict:
    """The config of ``auvjax paper``: defaults, --config, --set, then the explicit flags."""
    cfg = config.config_from_args(args)
    flags = {
        ("controller", "law"): args.law,
        ("regions", "inner"): args.inner,
        ("sim", "dt"): args.dt,
        ("sim", "t_final"): args.t_final,
        ("sim", "save_every"): args.decimate,
    }
    for (section, key), val in flags.items():
        if val is not None:
            cfg = config.merge(cfg, {section: {key: val}}, f"--{key.replace('_', '-')}")
    return cfg


def run(args: argparse.Namespace) -> int:
    """``auvjax paper``."""
    cfg = config_of_args(args)
    dtype = config.dtype_of(cfg, args.x64)
    out = Path(args.out)
    summaries = paper.run(cfg, dtype, out, compare=args.compare, figures=not args.no_figures)
    # with adaptive compensation the rollout's function is W of the adaptive loop, not V
    fn = "W" if cfg.controller.compensation == "adaptive" else "V"
    for name, s in summaries.items():
        ts = s["settling_time_s"]["pose"]
        print(
            f"{name} law, {cfg.regions.inner} inner: final position error "
            f"{s['final_error']['position_norm_m']:.3g} m, angle error "
            f"{s['final_error']['angle_max_abs_rad']:.3g} rad, settling time "
            f"{'not settled' if ts is None else f'{ts:.2f} s'}, largest {fn} increase "
            f"{s['v_check']['largest_increase']:.3g} (tolerance {s['v_check']['tolerance']:.3g})"
        )
    print(f"wrote {out}")
    return 0


def register(subparsers) -> None:
    """Add ``auvjax paper``."""
    p = subparsers.add_parser(
        "paper",
        help="the paper's scenario: trajectory, summary and Figs. 5-13",
        description="Run the paper's scenario (docs/paper.md: ODIN preset, paper gains, target "
        "[8, 0, 5, 0.2, 0.15, 0.2], start [1.5, 0, 1, 0, 0, 0] at rest; default passive law, "
        "printed inner region, dt 0.01 s, 60 s, float32) and write trajectory.npz, summary.json "
        "and the paper's figures (PNG).",
    )
    p.add_argument(
        "--law", choices=paper.COMPARE_LAWS, default=None, help="control law (default: passive)"
    )
    p.add_argument(
        "--inner",
        choices=regions.INNER_FORMS,
        default=None,
        help="inner-region form (default: printed)",
    )
    p.add_argument("--dt", type=float, default=None, metavar="S", help="time step (0.01 s)")
    p.add_argument("--t-final", type=float, default=None, metavar="S", help="horizon (60 s)")
    p.add_argument("--compare", action="store_true", help="also run the other law and overlay both")
    p.add_argument(
        "--decimate",
        type=int,
        default=None,
        metavar="N",
        help="store every N-th step (default: every step)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    add_common_arguments(p)
    p.set_defaults(func=run)
