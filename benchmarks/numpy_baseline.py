"""The plain-NumPy baseline of the bench: the tests' independent NumPy reference
(``tests/reference.py``, float64, vectorised over the batch) on the bench's model and starts,
N = 1024, 100 steps (its cost per step is constant), as vehicle-steps per second, the median of
a few runs; beside it, in the same process, the JAX forward rollout of ``auvjax bench`` at
N = 1024 in float32, and their ratio.

    python benchmarks/numpy_baseline.py   # writes results/numpy_baseline/<date>-<machine>-1dev.json
"""

from __future__ import annotations

import json
import re
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the reference is the tests' oracle

import reference  # noqa: E402

from auvjax.experiments import bench  # noqa: E402
from auvjax.io.results import run_metadata  # noqa: E402

N, STEPS, REPEATS = 1024, 100, 3
OUT = ROOT / "benchmarks" / "results" / "numpy_baseline"


def numpy_vsps(n: int = N, n_steps: int = STEPS, repeats: int = REPEATS) -> float:
    """Vehicle-steps per second of the NumPy reference from the bench's starts."""
    p, c = reference.odin_params(), reference.paper_controller()
    eta0 = bench.start_poses(n)
    zf0 = -np.asarray(c["k_filt"]) * (eta0 - np.asarray(c["eta_d"]))
    x0 = np.concatenate([eta0, np.zeros_like(eta0), zf0], axis=1)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        reference.simulate_batch(p, c, x0, bench.DT, n_steps, store=False)
        runs.append(time.perf_counter() - t0)
    return n * n_steps / statistics.median(runs)


def machine(meta: dict) -> str:
    """The machine word of a result file's name (benchmarks/README.md): the processor's family
    or the accelerator's kind, lowercase ("epyc", "xeon", "h100")."""
    text = meta.get("device_kind") or meta.get("cpu") or "host"
    skip = {"intel", "r", "tm", "amd", "nvidia", "processor", "cpu"}
    return next((w for w in re.findall(r"[a-z0-9]+", text.lower()) if w not in skip), "host")


def main() -> None:
    jax_res = bench.run_bench(True, sizes=(N,), dtypes=("float32",))
    rec = {
        "numpy_baseline_vsps": numpy_vsps(),
        "forward_vsps_f32_n1024": jax_res["forward_vsps_f32_n1024"],
        "metadata": run_metadata(None, None, "float32"),
    }
    rec["ratio"] = rec["forward_vsps_f32_n1024"] / rec["numpy_baseline_vsps"]
    print(
        f"NumPy reference (float64): {rec['numpy_baseline_vsps'] / 1e6:.3f} M vehicle-steps/s; "
        f"JAX float32 N = {N}: {rec['forward_vsps_f32_n1024'] / 1e6:.3f} M/s, {rec['ratio']:.1f}x"
    )
    OUT.mkdir(parents=True, exist_ok=True)
    day = rec["metadata"]["created_utc"][:10]
    path = OUT / f"{day}-{machine(rec['metadata'])}-1dev.json"
    path.write_text(json.dumps(rec, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
