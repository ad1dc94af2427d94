"""``auvjax vehicles``: the vehicle presets; ``auvjax vehicles show NAME`` prints one as TOML."""

from __future__ import annotations

import argparse
import sys

from auvjax import vehicle
from auvjax.io.presets import describe, preset_toml


def run(args: argparse.Namespace) -> int:
    """``auvjax vehicles [list | show NAME]``; returns the exit status."""
    if args.action is None or args.action == "list":
        if args.name is not None:
            raise ValueError("vehicles: 'list' takes no name (use 'auvjax vehicles show NAME')")
        for name in vehicle.preset_names():
            print(describe(name))
        return 0
    if args.name is None:
        raise ValueError("vehicles show: give a preset name, e.g. 'auvjax vehicles show remus100'")
    sys.stdout.write(preset_toml(args.name))
    return 0


def register(subparsers) -> None:
    """Add ``auvjax vehicles [list | show NAME]``."""
    p = subparsers.add_parser(
        "vehicles",
        help="list the vehicle presets, or print one as TOML",
        description="List the built-in vehicle presets (default), or print one as TOML with "
        "'show NAME' (save it, edit it and use it with --set vehicle.file=PATH).",
    )
    p.add_argument("action", nargs="?", choices=("list", "show"), default=None)
    p.add_argument("name", nargs="?", default=None, help="preset name (for 'show')")
    p.set_defaults(func=run)
