"""How long each notebook takes top to bottom, at its small default size and at its full size.

Each run is a fresh kernel with an empty XLA compilation cache of its own (what a reader's first
run costs: compiling is most of a small run), one notebook at a time. The small size is the
notebook's parameter cell as stored; the full size replaces the knobs named in :data:`FULL` (the
values the parameter cells' comments give). Writes the seconds per notebook and size with the
run's metadata (date, commit, JAX version, CPU, device count) and the machine's load average as
JSON::

    python benchmarks/notebook_times.py \
        --out benchmarks/results/notebook_times/DATE-MACHINE-NDEV.json

``--only NAME`` and ``--size small|full`` restrict the runs (``--merge`` keeps the other entries
of an existing ``--out`` file).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import nbclient
import nbformat

from auvjax.io import results

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
#: The full size of each notebook: parameter name -> value (as written in the parameter cell).
FULL = {
    "01_paper_reproduction": {"LAWS": '("passive", "printed")', "X64": "True"},
    "02_monte_carlo": {"N": "10_000", "T_FINAL": "60.0"},
    "03_gain_tuning": {
        "ITERATIONS": "100",
        "BATCH": "32",
        "HELDOUT": "64",
        "HORIZON": "25.0",
        "PATHS_T_FINAL": "60.0",
    },
    "04_sensing_and_disturbances": {"N": "1000", "T_FINAL": "60.0"},
    "05_gain_explorer": {
        "T_FINAL": "60.0",
        "N_BATCH": "64",
        "TUNE_ITERATIONS": "100",
        "TUNE_BATCH": "32",
        "TUNE_HELDOUT": "64",
        "TUNE_HORIZON": "25.0",
    },
    "06_identify_your_vehicle": {
        "N_LOGS": "5",
        "DURATION_S": "60.0",
        "DESIGN": "True",
        "PATIENCE": "10",
        "TUNE_ITERATIONS": "20",
        "TUNE_HORIZON": "25.0",
        "MC_N": "1000",
        "MC_T_FINAL": "60.0",
    },
}


def _is_parameter_cell(cell) -> bool:
    lines = cell.source.splitlines()
    return (
        cell.cell_type == "code"
        and bool(cell.source.strip())
        and all(ln[:1].isupper() and "=" in ln and "#" in ln for ln in lines)
    )


def with_parameters(book, values: dict[str, str]):
    """``book`` with the parameter cell's knobs in ``values`` set (KeyError for an unknown one)."""
    cell = next(c for c in book.cells if _is_parameter_cell(c))
    names = {ln.split("=")[0].strip() for ln in cell.source.splitlines()}
    missing = set(values) - names
    if missing:
        raise KeyError(f"no parameter {sorted(missing)} in the parameter cell")
    lines = []
    for ln in cell.source.splitlines():
        name = ln.split("=")[0].strip()
        lines.append(f"{name} = {values[name]}  # full size" if name in values else ln)
    cell.source = "\n".join(lines)
    return book


def run_notebook(name: str, size: str) -> float:
    """Seconds to run notebook ``name`` top to bottom at ``size`` ("small" or "full")."""
    book = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    if size == "full":
        book = with_parameters(book, FULL[name])
    with tempfile.TemporaryDirectory(prefix="auvjax-nb-cache-") as cache:
        path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
        env = {
            **os.environ,
            "PYTHONPATH": path,
            "MPLBACKEND": "Agg",
            "JAX_COMPILATION_CACHE_DIR": cache,
        }
        client = nbclient.NotebookClient(
            book,
            kernel_name="python3",
            timeout=3600,
            resources={"metadata": {"path": str(NOTEBOOKS)}},
        )
        t0 = time.perf_counter()
        client.execute(env=env)
        return time.perf_counter() - t0


def _measured(meta: dict) -> dict:
    """Where and when a run measured an entry: its date, CPU and commit."""
    return {k: meta.get(k) for k in ("created_utc", "cpu", "git_commit")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", action="append", default=None, help="notebook name (stem)")
    parser.add_argument("--size", choices=("small", "full", "both"), default="both")
    parser.add_argument("--out", type=Path, default=None, help="JSON file to write")
    parser.add_argument("--merge", action="store_true", help="keep other entries of --out")
    args = parser.parse_args(argv)
    names = args.only or sorted(FULL)
    sizes = ("small", "full") if args.size == "both" else (args.size,)
    res = {"notebooks": {}}
    if args.merge and args.out is not None and args.out.exists():
        res = json.loads(args.out.read_text())
        # a kept entry says which run measured it (the file's metadata becomes this run's)
        for entry in res["notebooks"].values():
            for r in entry.values():
                r.setdefault("measured", _measured(res.get("metadata", {})))
    # what was measured: the checkout as the runs start
    res["metadata"] = results.run_metadata(None, None, None)
    for name in names:
        for size in sizes:
            load = os.getloadavg()
            took = run_notebook(name, size)
            entry = res["notebooks"].setdefault(name, {})
            entry[size] = {
                "seconds": took,
                "load_average_before": list(load),
                "load_average_after": list(os.getloadavg()),
                "parameters": FULL[name] if size == "full" else "as stored",
                "measured": _measured(res["metadata"]),
            }
            print(f"{name} {size}: {took:.1f} s (load {load[0]:.2f})", flush=True)
    res["cores"] = len(os.sched_getaffinity(0))
    if args.out is not None:
        results.write_json(args.out, res)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
