"""Do the default tuning's gains hold up on a vehicle? ``auvjax tune`` at its defaults and with
``--preset nominal`` (the nominal plant alone), each a cold process, for a few seeds: the held-out
success (settled in the ``[settle]`` tolerance and not diverged) of the paper's and the tuned
gains on the nominal and on the perturbed held-out plants, the gains on a bound, the wall time.
Also ``--preset smoke``, the docs' first try.

    python benchmarks/tuning_defaults.py [--seeds 0 1 2]

writes ``benchmarks/results/tuning_defaults/tuning-defaults.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "tuning_defaults" / "tuning-defaults.json"
RUNS = {"default": [], "nominal": ["--preset", "nominal"], "smoke": ["--preset", "smoke"]}


def one(name: str, seed: int) -> dict:
    """One cold ``auvjax tune`` of the run ``name`` and ``seed``: its tables' success rates."""
    with tempfile.TemporaryDirectory() as d:
        argv = [sys.executable, "-m", "auvjax.cli", "tune", *RUNS[name], "--no-progress"]
        argv += ["--set", f"tuning.seed={seed}", "--out", d]
        t0 = time.perf_counter()
        # cold: no persistent compilation cache (the command keeps one by default)
        env = {**os.environ, "MPLBACKEND": "Agg", "AUVJAX_CACHE_DIR": "off"}
        subprocess.run(argv, check=True, capture_output=True, env=env)
        wall = time.perf_counter() - t0
        res = json.loads((Path(d) / "tune.json").read_text())
    success = {
        table: {row: round(v["success_rate"], 4) for row, v in rows.items()}
        for table, rows in res["tables"].items()
    }
    return dict(
        run=name,
        seed=seed,
        wall_s=wall,
        success=success,
        at_bound=res["at_bound"],
        gains=res["gains"],
        iterations=res["iterations"],
        metadata=res["metadata"] | {"config": None},
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    a = p.parse_args(argv)
    records = []
    for seed in a.seeds:
        for name in RUNS:
            if name == "smoke" and seed != a.seeds[0]:
                continue
            rec = one(name, seed)
            records.append(rec)
            print(json.dumps({k: rec[k] for k in ("run", "seed", "wall_s", "success")}), flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(records, indent=1) + "\n")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
