"""Rare failures of the falsification scenario: subset simulation against plain Monte Carlo.

The scenario of docs/worst-case.md#falsification: the paper's gains, the ODIN-like thrusters, a
constant current of 0.3 m/s north and 0.1 m/s east, the default pose set, horizon 25 s at
dt 0.05 s, float32; the requirement "within T_reach, enter the [settle] ball and stay". Its
failure probability falls steeply with T_reach (about 2e-2 at 20 s). For each T_reach given:

- subset simulation (``tuning.run.failure_probability``, ``--n`` rollouts per level, p0 0.1)
  for each seed of ``--seeds``, with its c.o.v., interval, rollouts and wall time;
- plain Monte Carlo of ``--brute`` rollouts through the same program (its own stream), with its
  exact interval: the reference the estimates are compared with (their ratio), where it sees
  failures at all.

    python benchmarks/rare_event.py   # writes results/rare_event/rare-event.json

Each run's programs are compiled before the timed part (one warm-up estimate), so the wall times
are of the estimates alone.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from auvjax.sharding import configure_host_devices

configure_host_devices()

from auvjax import config as scenario  # noqa: E402
from auvjax.analysis import intervals  # noqa: E402
from auvjax.io.results import run_metadata  # noqa: E402
from tuning import cost, report, run as runs, worst  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "rare_event" / "rare-event.json"
OVERRIDES = ["actuators.thrusters=odin", "current.velocity=[0.3,0.1,0.0]"]


def problem_at(t_reach: float):
    cfg = scenario.load_config(None, OVERRIDES + [f"tuning.worst.t_reach={t_reach}"])
    dtype = scenario.dtype_of(cfg, False)
    system = scenario.build_system(cfg, dtype)
    space = worst.make_space(cfg.target.eta_d, cfg.tuning.poses.distance, cfg.tuning.poses.angle)
    cs = cost.settings_of(cfg.tuning.cost, cfg.settle, cfg.sim)
    return cfg, dtype, worst.make_problem(system, cs, "robustness", space, 0, t_reach)


def one_case(t_reach: float, n: int, seeds, brute: int) -> dict:
    cfg, dtype, problem = problem_at(t_reach)
    runs.failure_probability(problem, n, seed=10_000)  # compile both batch sizes
    rows = []
    for s in seeds:
        res = runs.failure_probability(problem, n, seed=s)
        e = report.rare_entry(problem, res)["subset"]
        rows.append(
            {k: e[k] for k in ("seed", "probability", "cov", "interval", "evaluations", "wall_s")}
            | dict(
                levels=len(e["levels"]),
                converged=e["converged"],
                resimulated_confirmed=sum(c["confirmed"] for c in e["resimulated"]),
                resimulated=len(e["resimulated"]),
            )
        )
        print(f"T_reach {t_reach}: seed {s}: {rows[-1]}", flush=True)
    out = dict(t_reach=t_reach, n=n, p0=0.1, subset=rows)
    if brute:
        t0 = time.perf_counter()
        res = runs.failure_probability(problem, n, seed=seeds[0], brute=brute)
        k = res.brute["failures"]
        frac = k / brute
        out["brute"] = dict(
            n=brute,
            failures=k,
            fraction=frac,
            interval=list(intervals.binomial_interval(k, brute)),
            wall_s=res.brute_wall_s,
            wall_with_estimate_s=time.perf_counter() - t0,
        )
        for r in rows:
            r["ratio_to_brute"] = r["probability"] / frac if frac > 0 else None
            r["rollouts_ratio"] = brute / r["evaluations"]
        print(f"T_reach {t_reach}: plain Monte Carlo {out['brute']}", flush=True)
    out["median_probability"] = statistics.median(r["probability"] for r in rows)
    return out, cfg, dtype


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-reach", type=float, nargs="+", default=[20.85, 21.35])
    ap.add_argument("--n", type=int, default=2000, help="rollouts per level")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--brute", type=int, default=200_000, help="plain Monte Carlo rollouts")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    cases, cfg, dtype = [], None, None
    for t in args.t_reach:
        case, cfg, dtype = one_case(t, args.n, list(range(args.seeds)), args.brute)
        cases.append(case)
    doc = dict(metadata=run_metadata(cfg, 0, dtype), overrides=OVERRIDES, cases=cases)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
