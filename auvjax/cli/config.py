"""``auvjax config show [NAME]`` / ``auvjax config list``: scenario configs as TOML."""

from __future__ import annotations

import argparse
import sys

from auvjax.cli.common import add_common_arguments
from auvjax.config import BUILTIN, builtin, config_from_args, config_to_toml


def run(args: argparse.Namespace) -> int:
    """``auvjax config show [NAME]`` / ``auvjax config list``."""
    if args.action == "list":
        for name, (desc, _) in BUILTIN.items():
            print(f"{name}: {desc}")
        return 0
    if args.name is not None and args.name not in BUILTIN:
        builtin(args.name)
    base = BUILTIN[args.name or "paper"][1]
    cfg = config_from_args(args, base)
    sys.stdout.write(config_to_toml(cfg, comments=not args.no_comments))
    return 0


def register(subparsers) -> None:
    """Add ``auvjax config``."""
    p = subparsers.add_parser(
        "config",
        help="print a scenario config (TOML) that can be saved and passed back with --config",
        description="Print a built-in scenario config as TOML (merged with --config and --set). "
        "Save it, edit it and pass it back to any command with --config FILE.",
    )
    p.add_argument("action", choices=("show", "list"), help="show: print a config; list: names")
    p.add_argument(
        "name", nargs="?", default=None, help=f"built-in config ({', '.join(BUILTIN)}; paper)"
    )
    p.add_argument("--no-comments", action="store_true", help="omit the explanatory comments")
    add_common_arguments(p, x64=False)
    p.set_defaults(func=run)
