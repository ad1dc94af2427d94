"""``auvjax bench``: the fixed performance workload (:mod:`auvjax.experiments.bench`)."""

from __future__ import annotations

import argparse
import sys

from auvjax.experiments import bench

HELP = bench.__doc__.split("\n\n", 1)[1]


def register(subparsers) -> None:
    """Add ``auvjax bench``."""
    p = subparsers.add_parser(
        "bench",
        help="throughput, compile time, gradient cost and memory of a fixed workload",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="N = 1024 only, forward-mode gradient only (a short check; see docs/performance.md)",
    )
    p.add_argument("--json", metavar="FILE", help="write the results as one flat JSON object")
    # compile times are measured: no persistent cache (auvjax.cli.cache)
    p.set_defaults(func=run, compile_cache=False)


def run(args: argparse.Namespace) -> int:
    """``auvjax bench``."""

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    # ``workload``: keyword overrides of :func:`run_bench` (not on the command line; tests)
    res = bench.run_bench(
        quick=bool(args.quick), log=log, **(getattr(args, "workload", None) or {})
    )
    print(bench.format_table(res))
    if args.json:
        bench.save(res, args.json)
    return 0
