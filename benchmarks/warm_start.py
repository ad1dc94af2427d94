"""How soon a fresh ``auvjax tune`` takes its first step: with an empty cache, with XLA's compiled
programs cached but no traced ones, and with both (what a second run of the same command finds).

    python benchmarks/warm_start.py                  # 7 rounds of the three, --preset compare
    python benchmarks/warm_start.py --rounds 3 --args tune --preset smoke

Each run is a fresh ``auvjax`` process (the console script of this environment) with
``AUVJAX_CACHE_DIR`` set to a folder of this script's; its clock runs from the process's start
until ``history.json`` holds iteration 1 (polled every 10 ms), and the process is then killed.
The three cases run in turn in each round: *empty* (the folder removed first), *xla* (the
folder filled by the round's empty run, its ``traced/`` subfolder removed) and *warm* (the
folder as the empty run left it, traced programs included). Writes
``benchmarks/results/warm_start/warm-start.json``: the metadata, every run's seconds, and the
medians and their ratios. Measured results: docs/configuration.md#the-compilation-cache.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "warm_start"
CASES = ("empty", "xla", "warm")
#: The longest a run may take to its first step, s.
LIMIT_S = 600.0


def first_step(argv: list[str], cache: Path) -> float:
    """Seconds from starting ``auvjax argv --out DIR`` until its history holds iteration 1."""
    out = Path(tempfile.mkdtemp(prefix="warm-start-"))
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env.update(MPLBACKEND="Agg", AUVJAX_CACHE_DIR=str(cache))
    exe = Path(sys.executable).with_name("auvjax")
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [str(exe), *argv, "--no-progress", "--out", str(out)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        while time.perf_counter() - t0 < LIMIT_S:
            try:
                steps = json.loads((out / "history.json").read_text())["iterations"]
            except (OSError, ValueError, KeyError):
                steps = []
            if len(steps) >= 2:
                return time.perf_counter() - t0
            if proc.poll() is not None:
                raise RuntimeError(f"auvjax {' '.join(argv)} ended before its first step")
            time.sleep(0.01)
        raise RuntimeError(f"no first step in {LIMIT_S} s")
    finally:
        proc.kill()
        proc.wait()
        shutil.rmtree(out, ignore_errors=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--args", nargs=argparse.REMAINDER, default=["tune", "--preset", "compare"])
    a = p.parse_args(argv)
    cache = Path(tempfile.mkdtemp(prefix="warm-start-cache-"))
    runs = {c: [] for c in CASES}
    try:
        for r in range(a.rounds):
            for case in CASES:
                if case == "empty":
                    shutil.rmtree(cache, ignore_errors=True)
                if case == "xla":
                    shutil.rmtree(cache / "traced", ignore_errors=True)
                s = first_step(a.args, cache)
                runs[case].append(round(s, 3))
                print(f"round {r}: {case:5s} {s:6.2f} s", flush=True)
            if r == 0 and not (cache / "traced").is_dir():
                raise RuntimeError("the warm run kept no traced program")
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    med = {c: statistics.median(v) for c, v in runs.items()}
    record = dict(
        command=["auvjax", *a.args],
        date=time.strftime("%Y-%m-%d %H:%M"),
        commit=subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip(),
        machine=platform.processor() or platform.machine(),
        cpus=os.cpu_count(),
        load_average=os.getloadavg(),
        runs=runs,
        median_s=med,
        ratio_empty_over_warm=round(med["empty"] / med["warm"], 2),
        ratio_empty_over_xla=round(med["empty"] / med["xla"], 2),
    )
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "warm-start.json").write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps({k: record[k] for k in ("median_s", "ratio_empty_over_warm")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
