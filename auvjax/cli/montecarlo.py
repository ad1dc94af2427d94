"""``auvjax montecarlo``: a batch from random initial poses, with Ctrl-C and ``--resume``."""

from __future__ import annotations

import argparse
import contextlib
import math
import shlex
import signal
import sys
import textwrap
import threading
import time

from auvjax import config, processes
from auvjax.analysis import intervals
from auvjax.cli.common import add_common_arguments
from auvjax.experiments import montecarlo

HELP = """\
Monte Carlo over initial poses. Default pose distribution: positions uniform in the ball of radius
10 m about the target position, each Euler angle uniform in [-0.5, 0.5] rad, at rest, eps(0) = 0
(config section [poses]); the rest is the paper scenario (passive law, printed inner region, paper
gains, dt 0.01 s, 60 s). Writes montecarlo.npz (t, eta0, eta/nu/tau/eps/V on a stored grid every
montecarlo.save_every steps including the final time, diverged, settling times, ...),
summary.json (success rate, settling-time / final-error / peak-torque percentiles, each with its
exact 95 % confidence interval, V checks, diverged members) and figures."""


def resume_command(args: argparse.Namespace) -> str:
    """The command line that resumes an interrupted ``auvjax montecarlo`` run."""
    argv = list(getattr(args, "argv", None) or ["montecarlo", "--out", str(args.out)])
    if "--resume" not in argv:
        argv.append("--resume")
    return "auvjax " + shlex.join(argv)


@contextlib.contextmanager
def _remember_sigint(flag: list):
    """Within the block, Ctrl-C (SIGINT) raises KeyboardInterrupt as usual and also appends to
    ``flag``. Python drops an exception raised while it runs a garbage-collection callback
    (JAX registers one), so a Ctrl-C landing there was lost and the run went on to the end;
    the flag lets the chunk loop raise it again once the chunk in hand is saved. Only in the
    main thread (elsewhere signal handlers cannot be set): a no-op there."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        flag.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def config_of_args(args: argparse.Namespace) -> dict:
    """The config of ``auvjax montecarlo``: defaults, --config, --set, then the explicit flags."""
    cfg = config.config_from_args(args)
    for key, val in (("n", args.n), ("seed", args.seed), ("chunk", args.chunk)):
        if val is not None:
            cfg = config.merge(cfg, {"montecarlo": {key: val}}, f"--{key}")
    if args.save_every is not None:
        cfg = config.merge(cfg, {"montecarlo": {"save_every": args.save_every}}, "--save-every")
    if getattr(args, "no_verify", False):
        cfg = config.merge(cfg, {"montecarlo": {"verify": {"enabled": False}}}, "--no-verify")
    return cfg


def run(args: argparse.Namespace) -> int:
    """``auvjax montecarlo``."""
    cfg = config_of_args(args)
    dtype = config.dtype_of(cfg, args.x64)
    group = processes.start(
        getattr(args, "coordinator", None),
        getattr(args, "num_processes", None),
        getattr(args, "process_id", None),
    )
    study = montecarlo.prepare(cfg, dtype, args.out, bool(getattr(args, "resume", False)), group)
    done = [study.resumed]
    own = [i for i in range(study.n_chunks) if group.owns(i)]
    todo = [i for i in own if not montecarlo.chunk_path(study.partial, i).exists()]
    t0 = time.perf_counter()
    interrupted: list = []

    def on_chunk(i, k):
        done[0] = i + 1
        if interrupted:  # a Ctrl-C whose KeyboardInterrupt Python swallowed (see below)
            raise KeyboardInterrupt

    try:
        with _remember_sigint(interrupted):
            res = montecarlo.run_chunks(study, progress=not args.quiet, on_chunk=on_chunk)
    except KeyboardInterrupt:
        print(
            f"auvjax montecarlo: interrupted; {done[0]} of {study.n_chunks} chunks are done and "
            f"kept in {study.partial}; resume with: {resume_command(args)}",
            file=sys.stderr,
        )
        return 130
    wall = time.perf_counter() - t0
    if res is None:  # another process of the group writes the results
        print(
            f"auvjax montecarlo: process {group.index} of {group.count} ran {len(todo)} of its "
            f"{len(own)} chunks (of {study.n_chunks}) in {wall:.1f} s; process 0 writes the "
            f"results in {study.out}"
        )
        processes.barrier(group, "montecarlo-finished")
        return 0
    summary = montecarlo.finish(study, res, wall, figures=not args.no_figures)
    processes.barrier(group, "montecarlo-finished")
    s = summary["statistics"]
    qs = [f"p{q}" for q in montecarlo.PERCENTILES]
    print(
        f"{s['n']} rollouts in {wall:.1f} s: success "
        f"{intervals.format_rate(s['success_rate'], s['success_rate' + intervals.CI])}"
        + intervals.format_failure(s)
        + f"; settling time {'/'.join(qs)} = "
        + "/".join(_fmt(s["settling_time_s"][q]) for q in qs)
        + f" s ({100 * intervals.LEVEL:g} % intervals "
        + " ".join(intervals.format_interval(s["settling_time_s" + intervals.CI][q]) for q in qs)
        + f" s), diverged {s['diverged']['count']}, V increases beyond tolerance "
        f"{s['v_check']['members_with_increase_beyond_tolerance']}"
        + _verification_text(s.get("verification"))
        + f"; wrote {study.out}"
    )
    return 0


def _verification_text(v: dict | None) -> str:
    if v is None:
        return " (not verified)"
    return (
        f"; verified {v['flagged']} flagged members: {v['resolved']} confirmed, "
        f"{v['unresolved']} unresolved"
    )


def _fmt(x: float) -> str:
    if math.isnan(x):
        return "n/a"  # no member left to take a percentile over
    return "inf" if math.isinf(x) else f"{x:.2f}"


def register(subparsers) -> None:
    """Add ``auvjax montecarlo``."""
    p = subparsers.add_parser(
        "montecarlo",
        help="batch of rollouts from random initial poses: statistics and figures",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--n", type=int, default=None, help="number of poses (montecarlo.n, 1000)")
    p.add_argument("--seed", type=int, default=None, help="pose-draw seed (montecarlo.seed, 0)")
    p.add_argument(
        "--chunk", type=int, default=None, help="poses per jitted call (montecarlo.chunk, 2000)"
    )
    p.add_argument(
        "--save-every",
        type=int,
        default=None,
        help="store every n-th step (montecarlo.save_every, 25)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run in --out (same settings): finished chunks are kept in "
        "DIR/partial and skipped",
    )
    p.add_argument(
        "--no-verify",
        action="store_true",
        help="do not re-run suspect members with the adaptive integrator (montecarlo.verify)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group(
        "several processes",
        textwrap.fill(  # the parser keeps its descriptions' line breaks: break this one here
            "One run across processes or hosts under jax.distributed, all writing their chunks "
            "into the same --out (a shared folder); process 0 writes the merged results. "
            "Without these flags, a cluster's environment (SLURM, Open MPI) that names several "
            "tasks starts the group the same way. A process that dies ends the others; run "
            "every one again with --resume (docs/scaling.md#several-processes).",
            width=78,
            break_on_hyphens=False,
        ),
    )
    g.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    g.add_argument("--num-processes", type=int, metavar="N", help="processes in the run")
    g.add_argument("--process-id", type=int, metavar="I", help="this process, 0 to N-1")
    add_common_arguments(p)
    p.set_defaults(func=run)
