"""Wall time of `auvjax montecarlo --n 1024` with the realistic layers, against the ideal loop.

Each case is the same command with a few ``--set`` overrides (thrusters with a hard clip, with
lag, 50 Hz noisy sensing, a Gauss-Markov current, all of them together), run as a process of
its own (cold start: compilation included), the cases interleaved within each repeat so that a
change of the machine's load hits them alike. The ratio of each case to the ideal run of the same
repeat is what the page reports, as the median over repeats::

    python benchmarks/realistic_timing.py --repeats 3      # writes the JSON below

Results: ``benchmarks/results/realistic_timing/realistic-timing.json`` (one record per run, with
the load average before it and the run's metadata); the page ``docs/realistic-performance.md``
quotes them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "realistic_timing" / "realistic-timing.json"

THRUSTERS = ['actuators.thrusters="odin"', 'actuators.saturation="clip"']
SENSING = ["sensing.position_std=0.02", "sensing.attitude_std=0.005", "sensing.period=2"]
CURRENT = ["current.velocity=[0.2,-0.1,0.0]", "current.sigma=[0.05,0.05,0.01]"]
#: Case name -> the --set overrides on top of the default (paper) scenario.
CASES = {
    "ideal": [],
    "thrusters, clip": THRUSTERS,
    "thrusters, clip, lag": [*THRUSTERS, "actuators.lag=true"],
    "sensing 50 Hz": SENSING,
    "current, Gauss-Markov": CURRENT,
    "all of them": [*THRUSTERS, "actuators.lag=true", *SENSING, *CURRENT],
}


def run_case(sets: list[str], n: int, out: Path) -> tuple[float, dict]:
    """Wall seconds of one cold `auvjax montecarlo` process, and its summary statistics."""
    cmd = [sys.executable, "-m", "auvjax.cli", "montecarlo", "--n", str(n), "--quiet"]
    cmd += ["--out", str(out)]
    for s in sets:
        cmd += ["--set", s]
    # cold: no persistent compilation cache (the command keeps one by default)
    env = {**os.environ, "MPLBACKEND": "Agg", "AUVJAX_CACHE_DIR": "off"}
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    wall = time.perf_counter() - t0
    summary = json.loads((out / "summary.json").read_text())
    return wall, summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--n", type=int, default=1024)
    args = ap.parse_args(argv)
    records = []
    tmp = Path(tempfile.mkdtemp(prefix="realistic-timing-"))
    try:
        for r in range(args.repeats):
            for name, sets in CASES.items():
                load = os.getloadavg()[0]
                out = tmp / f"{r}-{len(records)}"
                wall, summary = run_case(sets, args.n, out)
                st = summary["statistics"]
                records.append(
                    dict(
                        repeat=r,
                        case=name,
                        sets=sets,
                        n=args.n,
                        wall_s=wall,
                        load_before=load,
                        success_rate=st["success_rate"],
                        settling_p50_s=st["settling_time_s"]["p50"],
                        metadata=summary.get("metadata"),
                    )
                )
                print(f"{r} {name:24s} {wall:7.1f} s  load {load:.2f}", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    OUT.write_text(json.dumps(records, indent=1) + "\n")
    for name in CASES:
        ratios = [
            rec["wall_s"] / ideal["wall_s"]
            for rec in records
            if rec["case"] == name
            for ideal in records
            if ideal["case"] == "ideal" and ideal["repeat"] == rec["repeat"]
        ]
        print(f"{name:24s} median ratio to ideal {statistics.median(ratios):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
