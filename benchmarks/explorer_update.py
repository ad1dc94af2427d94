"""How long one slider move of the gain explorer takes once its program is compiled.

Runs ``auvjax.experiments.explorer.explore`` at its notebook defaults (float32, the paper's
scenario over ``explorer.T_FINAL`` seconds, the start plus ``explorer.N_BATCH`` random starts),
compiles it once, then times a sequence of slider moves (each gain of the controls in turn moved
within its slider's range, log-uniformly on a log slider, and a fresh random start every fifth
move) three ways:

- ``update``: ``explore(..., reuse=figures)``, what the widget runs on a move: the new rollouts,
  the numbers, the figures' data updated in place;
- ``simulate``: ``explore(..., figures=False)``, the rollouts and the numbers alone;
- ``draw``: rendering both figures to PNG at their resolution, what showing them adds;

and ``update`` again with a batch of :data:`BIG_BATCH` starts.

Writes the medians and spreads with the run's metadata (date, commit, JAX version, CPU, device
count) and the load average of the machine as JSON::

    python benchmarks/explorer_update.py \
        --out benchmarks/results/explorer_update/DATE-MACHINE-NDEV.json
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from auvjax.experiments import explorer
from auvjax.io import results

#: The larger live batch also timed (the notebook's comment on ``N_BATCH``).
BIG_BATCH = 64


def moves(n: int, seed: int = 0) -> list[explorer.Settings]:
    """``n`` slider positions: one gain moved at a time, a new random start every fifth move."""
    rng = np.random.default_rng(seed)
    out, s = [], explorer.Settings()
    names = list(explorer.SLIDER_RANGES)
    for i in range(n):
        name = names[i % len(names)]
        lo, hi = explorer.SLIDER_RANGES[name]
        if name in explorer.LOG_SLIDERS:
            value = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        else:
            value = float(rng.uniform(lo, hi))
        s = dataclasses.replace(s, **{name: value})
        if i % 5 == 4:
            s = dataclasses.replace(s, random_start=True, start_seed=i)
        out.append(s)
    return out


def _stats(ts: list[float]) -> dict[str, float]:
    a = np.asarray(ts)
    return {
        "median_s": float(np.median(a)),
        "p10_s": float(np.percentile(a, 10)),
        "p90_s": float(np.percentile(a, 90)),
        "min_s": float(a.min()),
        "max_s": float(a.max()),
        "n": int(a.size),
    }


def run(n_moves: int = 30) -> dict:
    """The benchmark's numbers (see the module docstring)."""
    dtype = jnp.float32
    # what was measured: the checkout as the run starts
    metadata = results.run_metadata(explorer.base_config(), None, dtype)
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    first = explorer.explore(dtype=dtype)
    first_call_s = time.perf_counter() - t0
    figs = first.figures
    update, simulate, draw = [], [], []
    for s in moves(n_moves):
        t0 = time.perf_counter()
        out = explorer.explore(s, dtype=dtype, reuse=figs)
        update.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        explorer.explore(s, dtype=dtype, figures=False)
        simulate.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for fig in out.figures.values():
            fig.savefig(io.BytesIO(), format="png")
        draw.append(time.perf_counter() - t0)
    # the same moves with the larger batch the notebook's comment offers
    big = explorer.explore(dtype=dtype, n_batch=BIG_BATCH)
    update_big = []
    for s in moves(n_moves):
        t0 = time.perf_counter()
        explorer.explore(s, dtype=dtype, n_batch=BIG_BATCH, reuse=big.figures)
        update_big.append(time.perf_counter() - t0)
    cfg = first.cfg
    return {
        "what": "gain explorer: one slider move once compiled",
        "t_final_s": cfg.sim.t_final,
        "dt_s": cfg.sim.dt,
        "n_steps": int(round(cfg.sim.t_final / cfg.sim.dt)),
        "n_batch": explorer.N_BATCH,
        "rollouts_per_move": explorer.N_BATCH + 1,
        "first_call_s": first_call_s,
        "compiled_programs": explorer.compiled_programs(),
        "update": _stats(update),
        "simulate": _stats(simulate),
        "draw": _stats(draw),
        "big_batch": BIG_BATCH,
        "update_big_batch": _stats(update_big),
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
        "cores": len(os.sched_getaffinity(0)),
        "devices": [str(d) for d in jax.devices()],
        "metadata": metadata,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--moves", type=int, default=30, help="slider moves to time")
    parser.add_argument("--out", type=Path, default=None, help="JSON file to write")
    args = parser.parse_args(argv)
    res = run(args.moves)
    u, s, d = res["update"], res["simulate"], res["draw"]
    print(
        f"first call {res['first_call_s']:.1f} s; per move: update median {u['median_s']:.3f} s "
        f"(p90 {u['p90_s']:.3f}), simulate {s['median_s']:.3f} s, draw {d['median_s']:.3f} s; "
        f"load {res['load_average_before'][0]:.2f} -> {res['load_average_after'][0]:.2f}"
    )
    if args.out is not None:
        results.write_json(args.out, res)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
