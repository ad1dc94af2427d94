"""The tuned gain schedule through ``auvjax montecarlo`` on fresh starts, beside the paper's gains
on the same starts (docs/schedules.md#measured).

The schedule is the one reverse-mode Adam tuned on seed 0 of the schedule race
(``benchmarks/results/tuning_race/schedule.json``, docs/tuning-race.md); Monte Carlo draws its own
starts (``--seed``, not the tuning's), over the default pose distribution and horizon (60 s at
dt = 0.01 s, float32, verification on). Per run it stores the command's ``summary.json`` and,
from ``montecarlo.npz``, how many members' plain ``V`` rose beyond the V check's tolerance (what
the schedule's term allows) against how many the V check counts (what it does not)::

    python benchmarks/schedule_montecarlo.py            # both runs, JSON under results/
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from auvjax import config as scenario
from auvjax.analysis import monitors
from auvjax.config.schema import config_to_toml

ROOT = Path(__file__).resolve().parents[1]
RACE = ROOT / "benchmarks" / "results" / "tuning_race" / "schedule.json"
OUT = ROOT / "benchmarks" / "results" / "schedule_montecarlo"


def tuned_schedule(seed: int = 0, method: str = "adam-rev") -> dict:
    """The config keys of the race's tuned schedule (``[controller]``, ``[schedule]``)."""
    recs = json.loads(RACE.read_text())
    rec = next(
        r
        for r in recs
        if (r["problem"], r["method"], r["seed"]) == ("schedule-nominal", method, seed)
    )
    return rec["gains"]


def run(name: str, gains: dict | None, n: int, seed: int, work: Path) -> dict:
    """One ``auvjax montecarlo`` run; its summary plus the V counts."""
    out = work / name
    cmd = [sys.executable, "-m", "auvjax.cli", "montecarlo", "--n", str(n), "--seed", str(seed)]
    cmd += ["--out", str(out), "--quiet", "--no-figures"]
    if gains is not None:
        cfg = work / f"{name}.toml"
        cfg.write_text(config_to_toml(gains, comments=False))
        cmd += ["--config", str(cfg)]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if done.returncode != 0:
        raise RuntimeError(done.stderr[-2000:])
    summary = json.loads((out / "summary.json").read_text())
    res = np.load(out / "montecarlo.npz")
    cfg = scenario.merge(scenario.defaults(), gains or {})
    tol = monitors.v_tolerance(res["V"][:, 0], *scenario.v_tolerances_of(cfg, jnp.float32))
    return dict(
        name=name,
        gains=gains,
        printed=done.stdout.strip().splitlines()[-1],
        summary=summary,
        # plain V (every step, the rollout's running maximum of V(k+1) - V(k)) beyond the
        # V check's tolerance, against the steps the V check (with the schedule's allowance)
        # counts
        members_v_rose=int(np.sum(res["v_max_increase"] > tol)),
        v_max_rise=float(np.max(res["v_max_increase"])),
        members_v_check_counted=int(np.sum(res["v_increase_count"] > 0)),
        # the verification's causes (docs/attitude.md): a step's rotation, the pitch margin
        flagged_fast=int(np.sum(res["rate_max"] * cfg.sim.dt > cfg.montecarlo.verify.max_rotation)),
        flagged_pitch=int(
            np.sum(res["pitch_max"] >= np.pi / 2 - cfg.montecarlo.verify.pitch_margin)
        ),
        v_rule=scenario.v_rule(cfg, jnp.float32),
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--seed", type=int, default=11)
    args = p.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name, gains in (("schedule", tuned_schedule()), ("paper", None)):
            rec = run(name, gains, args.n, args.seed, Path(tmp))
            (OUT / f"{name}.json").write_text(json.dumps(rec, indent=1) + "\n")
            print(name, rec["printed"])
            print(
                f"  members whose V rose beyond the tolerance: {rec['members_v_rose']} (largest "
                f"{rec['v_max_rise']:.3g} J); counted by the V check: "
                f"{rec['members_v_check_counted']}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
