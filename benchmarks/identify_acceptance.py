"""Does identification recover a vehicle it does not know? The acceptance runs of
docs/identify.md, on a truth vehicle: the BlueROV2 Heavy preset with every fitted parameter
moved by a seeded random factor in [0.6, 1.6] (the restoring moments that are 0 stay 0).

Stages (``--stages``, default all):

* ``design``: ``auvjax identify --design`` on the preset (what the user knows), 6 runs of 60 s,
  a cold process; the plans are played on the truth (RK4, 8 steps per 50 Hz sample, float64),
  the poses logged at 50 Hz with 2 cm and 0.005 rad of Gaussian noise;
* ``fit``: ``auvjax identify`` on runs 1-5 with run 6 held out, a cold process timed from its
  start; every determined parameter against the truth; the held-out run simulated open-loop
  (20 s), its RMS error against the noise-free truth and against the log; the same for the
  equation-error baseline;
* ``closed``: 5 runs of 60 s of the truth under the region controller (a digital controller at
  50 Hz, gains scaled to the vehicle, from seeded starts), logged as above, then fitted;
* ``cmaes``: CMA-ES (pycma) on the same output-error cost (the segments' states fitted for
  each candidate) for the fit's wall time, against the fit's cost at the same wall time;
* ``tuning``: ``auvjax tune`` (nominal plant) on the identified and on the true vehicle; both
  gain sets' held-out cost on the true vehicle.

    python benchmarks/identify_acceptance.py [--seed 0] [--stages design fit closed cmaes tuning]

writes ``benchmarks/results/identify_acceptance/identify-acceptance.json`` (each stage's
record, with its metadata) and the logs under ``--work`` (default a temporary folder).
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

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from auvjax import actuators, config as scenario, controller, open_loop, vehicle as vmod  # noqa: E402
from auvjax.config.build import build_controller  # noqa: E402
from auvjax.io import logs as logio  # noqa: E402
from auvjax.io.presets import vehicle_toml  # noqa: E402
from auvjax.io.results import run_metadata, write_json, write_text  # noqa: E402
from tuning.identify import (  # noqa: E402  # noqa: E402
    config as iconfig,
    design,
    equation_error,
    model as mdl,
    problem as prob,
    run as runs,
)
from tuning.methods import identify as imethod  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "identify_acceptance" / "identify-acceptance.json"
PRESET = "bluerov2_heavy"
NOISE = (0.02, 0.005)  # m, rad
RATE_HZ = 50.0
HOLDOUT_S = 20.0
#: The closed loop's gains, scaled from the paper's ODIN gains by the mass ratio (13.5 / 125)
#: and, on the angles, to the vehicle's restoring couple.
CLOSED_GAINS = dict(
    k_d=[30.0, 30.0, 30.0, 3.0, 3.0, 3.0], k_v=[40.0, 40.0, 40.0, 4.0, 4.0, 4.0], k1=1.8, k2=0.94
)
STAGES = ("design", "fit", "window", "closed", "cmaes", "tuning")
#: Smoothing windows of the equation-error baseline's sweep, s.
WINDOWS = (0.4, 0.8, 1.2, 1.6, 2.0)


def _env():
    # cold processes: no persistent compilation cache (the command keeps one by default)
    return {**os.environ, "MPLBACKEND": "Agg", "AUVJAX_CACHE_DIR": "off"}


def truth_vehicle(seed: int):
    """(truth Vehicle, the model over the preset, the true values (P,))."""
    base = vmod.preset(PRESET, jnp.float64)
    st = iconfig.Identify()
    model = mdl.make_model(base, st.fit, st.range, st.span)
    rng = np.random.default_rng(seed)
    values = mdl.start(model) * rng.uniform(0.6, 1.6, model.size)
    return mdl.apply(model, jnp.asarray(values)), model, values


def _cold(argv: list[str]) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(argv, capture_output=True, text=True, env=_env())
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed:\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0


def _log(path: Path, truth, t, tau, seed: int) -> np.ndarray:
    eta, _ = design.play(truth, t, tau, substeps=8)
    noisy = design.noisy(eta, *NOISE, seed)
    logio.write_log(path, t, noisy, tau=tau)
    return eta


def stage_design(work: Path, truth, seed: int) -> dict:
    argv = [sys.executable, "-m", "auvjax.cli", "identify", "--design", "--out", str(work)]
    argv += ["--set", f'vehicle.preset="{PRESET}"', "--set", "identify.design.logs=6"]
    argv += ["--set", f"identify.design.seed={seed}"]
    wall = _cold(argv)
    plan = json.loads((work / "plan.json").read_text())
    truths = []
    for k, path in enumerate(plan["plans"]):
        cols = np.genfromtxt(path, delimiter=",", names=True)
        t = cols["t"]
        tau = np.stack([cols[n] for n in logio.TAU], axis=1)
        truths.append(_log(work / f"run_{k + 1}.csv", truth, t, tau, 1000 + k))
    np.save(work / "truth_eta.npy", np.stack(truths))
    return dict(design_wall_s=wall, criterion=[plan["criterion"][0], plan["criterion"][-1]])


def _fit(work: Path, names: list[str], holdout: list[str], out: Path) -> tuple[dict, float]:
    argv = [sys.executable, "-m", "auvjax.cli", "identify", "--no-progress", "--out", str(out)]
    argv += ["--logs", *[str(work / n) for n in names]]
    if holdout:
        argv += ["--holdout", *[str(work / n) for n in holdout]]
    argv += ["--set", f'vehicle.preset="{PRESET}"']
    wall = _cold(argv)
    return json.loads((out / "identify.json").read_text()), wall


def _errors(model, values, summary) -> list[dict]:
    scale = mdl.scales(model, values)
    out = []
    for k, e in enumerate(summary["parameters"]):
        err = (e["value"] - values[k]) / scale[k]
        limit = 0.01 if e["name"] == "restoring.w_minus_b" else 0.05
        out.append(
            dict(
                name=e["name"],
                truth=float(values[k]),
                fit=e["value"],
                relative_error=float(err),
                relative_se=e["relative_se"],
                determined=e["determined"],
                within=bool(abs(err) <= limit),
                equation_error=e.get("equation_error"),
            )
        )
    return out


def _holdout_vs_truth(model, fitted_values, work: Path, k: int, truth_eta) -> dict:
    """The held-out run simulated open-loop with ``fitted_values``: RMS over its first 20 s
    against the noise-free truth."""
    log = logio.read_log(work / f"run_{k}.csv")
    n = int(HOLDOUT_S * RATE_HZ) + 1
    short = log._replace(t=log.t[:n], eta=log.eta[:n], tau=log.tau[:n])
    st = iconfig.Identify()
    problem = runs.make_problem(model.base, [short], st, None, jnp.float64)
    h = runs.holdout_errors(problem, [fitted_values], [short])[0][0]
    e = h["eta"] - truth_eta[:n]
    return dict(
        position_rms_truth=float(np.sqrt(np.mean(e[:, :3] ** 2))),
        attitude_rms_truth=float(np.sqrt(np.mean(e[:, 3:] ** 2))),
        position_rms_log=h["position_rms"],
        attitude_rms_log=h["attitude_rms"],
    )


def stage_fit(work: Path, model, values) -> dict:
    names = [f"run_{k}.csv" for k in range(1, 6)]
    summary, wall = _fit(work, names, ["run_6.csv"], work / "fit")
    truth_eta = np.load(work / "truth_eta.npy")[5]
    fit_values = np.array([e["value"] for e in summary["parameters"]])
    base_values = np.array([e["equation_error"] for e in summary["parameters"]])
    return dict(
        wall_s=wall,
        fit_wall_s=summary["wall_s"],
        iterations=summary["iterations"],
        sigma=summary["sigma"],
        excess=summary["excess"],
        converged=summary["converged"],
        parameters=_errors(model, values, summary),
        undetermined=summary["undetermined"],
        holdout_fit=_holdout_vs_truth(model, fit_values, work, 6, truth_eta),
        holdout_equation_error=_holdout_vs_truth(model, base_values, work, 6, truth_eta),
        metadata=summary["metadata"] | {"config": None},
    )


def stage_window(work: Path, model) -> dict:
    """The equation-error baseline at each smoothing window of :data:`WINDOWS`: its held-out
    error (20 s, against the noise-free truth) on the designed logs."""
    jax.config.update("jax_enable_x64", False)
    logs = logio.read_logs([work / f"run_{k}.csv" for k in range(1, 6)])
    base = vmod.preset(PRESET, jnp.float32)
    problem = runs.make_problem(base, logs, iconfig.Identify(), None, jnp.float32)
    forces = [runs.force_of(log, None) for log in logs]
    truth_eta = np.load(work / "truth_eta.npy")[5]
    out = []
    for w in WINDOWS:
        b = equation_error.fit(problem.model, logs, forces, None, w)
        out.append(
            dict(window_s=w, outside_box=b["outside"])
            | _holdout_vs_truth(model, b["values"], work, 6, truth_eta)
        )
    return dict(windows=out, metadata=run_metadata(None, None, jnp.float32))


def closed_loop_logs(work: Path, truth, seed: int, n_runs: int = 5, duration_s: float = 60.0):
    """Logs of the truth under the region controller at 50 Hz (the controller believes the
    preset): the digital filter by Euler; the commanded force allocated to the eight T200
    thrusters within their limits (``auvjax.actuators.allocate``), the applied ``B f`` held
    over each sample and logged. Without the limits the commanded force reaches 2 kN on a
    13.5 kg vehicle, which no user's log shows."""
    over = {"vehicle": {"preset": PRESET}, "controller": {}, "regions": {}}
    over["controller"].update({k: CLOSED_GAINS[k] for k in ("k_d", "k_v")})
    over["regions"].update({k: CLOSED_GAINS[k] for k in ("k1", "k2")})
    cfg = scenario.merge(scenario.defaults(), over)
    ctrl = build_controller(cfg, jnp.float64)
    believed = vmod.preset(PRESET, jnp.float64)
    dt = 1.0 / RATE_HZ
    n = int(duration_s * RATE_HZ)
    rng = np.random.default_rng(seed)
    sim = jax.jit(
        lambda x, tau: open_loop.simulate(truth, x[0], x[1], tau[None], jnp.full(1, dt), 8)
    )
    thr = actuators.load_thrusters(PRESET, jnp.float64)

    def applied(eta, zf):
        tau_cmd, zf_dot = controller.update(ctrl, believed, eta, zf)
        return thr.b @ actuators.allocate(thr, tau_cmd), zf_dot

    upd = jax.jit(applied)
    for k in range(n_runs):
        eta_d = np.asarray(cfg.target.eta_d)
        eta = eta_d + np.concatenate([rng.uniform(-6, 6, 3), rng.uniform(-0.4, 0.4, 3)])
        nu = np.zeros(6)
        zf = np.asarray(controller.init(ctrl, jnp.asarray(eta)))
        etas, taus = [eta], []
        for _ in range(n):
            tau, zf_dot = upd(jnp.asarray(eta), jnp.asarray(zf))
            e, v = sim((jnp.asarray(eta), jnp.asarray(nu)), tau)
            eta, nu, zf = np.asarray(e[-1]), np.asarray(v[-1]), zf + dt * np.asarray(zf_dot)
            etas.append(eta)
            taus.append(np.asarray(tau))
        taus.append(taus[-1])
        t = np.arange(n + 1) * dt
        noisy = design.noisy(np.stack(etas), *NOISE, 2000 + k)
        logio.write_log(work / f"closed_{k + 1}.csv", t, noisy, tau=np.stack(taus))


def stage_closed(work: Path, truth, model, values, seed: int) -> dict:
    closed_loop_logs(work, truth, seed)
    names = [f"closed_{k}.csv" for k in range(1, 6)]
    summary, wall = _fit(work, names, [], work / "fit_closed")
    return dict(
        wall_s=wall,
        sigma=summary["sigma"],
        excess=summary["excess"],
        converged=summary["converged"],
        iterations=summary["iterations"],
        parameters=_errors(model, values, summary),
        undetermined=summary["undetermined"],
        metadata=summary["metadata"] | {"config": None},
    )


def stage_cmaes(work: Path, budget_s: float | None, seed: int) -> dict:
    """pycma on the fit's output-error cost for the fit's wall time (float32, as the command)."""
    import cma

    jax.config.update("jax_enable_x64", False)
    logs = logio.read_logs([work / f"run_{k}.csv" for k in range(1, 6)])
    base = vmod.preset(PRESET, jnp.float32)
    problem = runs.make_problem(base, logs, iconfig.Identify(), None, jnp.float32)
    fit_hist = json.loads((work / "fit" / "fit" / "history.json").read_text())["iterations"]
    summary = json.loads((work / "fit" / "identify.json").read_text())
    # the fit's curve from the start of its compilation (its programs compile at once)
    compile_s = max(summary["wall_s"]["compile"].values())
    budget = budget_s or (fit_hist[-1]["wall_s"] + compile_s)
    segs = prob.device_segments(problem.segs, jnp.float32)
    step = imethod.programs(problem).state_step
    costs = jax.jit(lambda v, s: prob.segment_costs(problem, v, s, segs))
    guess = jnp.asarray(problem.s0)

    def cost(x):
        v = mdl.values(problem.model, jnp.asarray(x, jnp.float32))
        s = guess
        for _ in range(2):
            s = step(v, s, segs, guess)
        c = float(jnp.sum(costs(v, s))) / problem.n_res
        return c if np.isfinite(c) else 1e30

    x0 = mdl.unconstrained(problem.model, mdl.start(problem.model))
    es = cma.CMAEvolutionStrategy(x0, 0.5, {"seed": seed + 1, "verbose": -9})
    t0, curve, evals = time.perf_counter(), [], 0  # from before the first compile
    best = cost(x0)
    curve.append((time.perf_counter() - t0, evals, best))
    while time.perf_counter() - t0 < budget:
        xs = es.ask()
        fs = [cost(x) for x in xs]
        es.tell(xs, fs)
        evals += len(xs)
        best = min(best, min(fs))
        curve.append((time.perf_counter() - t0, evals, best))
    lm = [
        (h["wall_s"] + compile_s, h.get("fit_cost"))
        for h in fit_hist
        if h.get("fit_cost") is not None
    ]
    return dict(
        budget_s=budget,
        cmaes_curve=curve,
        cmaes_best=best,
        cmaes_evaluations=evals,
        lm_curve=lm,
        lm_best=min(c for _, c in lm),
        metadata=run_metadata(None, seed, jnp.float32),
    )


#: The tuning scenario of the BlueROV2: the closed loop's gains as the start, the region gains
#: and the gain bounds scaled to the vehicle (the defaults are the 125 kg ODIN's).
TUNING_SCENARIO = """
[controller]
k_d = 30.0
k_v = 40.0
[regions]
k1 = 1.8
k2 = 0.94
[tuning.bounds]
k_d = [1.0, 300.0]
k_v = [1.0, 300.0]
"""


def _tune(work: Path, name: str, vfile: Path, seed: int, iterations: int, extra=()) -> dict:
    d = work / f"tune_{name}"
    argv = [sys.executable, "-m", "auvjax.cli", "tune", "--preset", "nominal", "--no-progress"]
    argv += ["--config", str(work / "tuning_scenario.toml")]
    argv += ["--set", f'vehicle.file="{vfile}"', "--set", f"tuning.iterations={iterations}"]
    argv += ["--set", f"tuning.seed={seed}", *extra, "--out", str(d)]
    wall = _cold(argv)
    return dict(wall_s=wall, tune=json.loads((d / "tune.json").read_text()))


def stage_tuning(work: Path, truth, seed: int, iterations: int) -> dict:
    """Gains tuned on the identified and on the true vehicle (nominal plant); the identified
    gains evaluated on the true vehicle (a one-step run's starting row, same held-out poses)."""
    write_text(work / "truth.toml", vehicle_toml(truth, "truth vehicle of the acceptance runs"))
    write_text(work / "tuning_scenario.toml", TUNING_SCENARIO)
    ident = _tune(work, "identified", work / "fit" / "vehicle.toml", seed, iterations)
    true = _tune(work, "true", work / "truth.toml", seed, iterations)
    sets = [f"controller.{k}={v}" for k, v in ident["tune"]["gains"]["controller"].items()] + [
        f"regions.{k}={v}" for k, v in ident["tune"]["gains"].get("regions", {}).items()
    ]
    extra = [a for kv in sets for a in ("--set", kv)]
    check = _tune(work, "check", work / "truth.toml", seed, 1, extra)
    on_true = true["tune"]["tables"]["heldout_nominal"]["tuned"]
    identified_on_true = check["tune"]["tables"]["heldout_nominal"]["start"]
    return dict(
        identified_gains=ident["tune"]["gains"],
        true_gains=true["tune"]["gains"],
        true_tuned_on_true=on_true,
        identified_tuned_on_true=identified_on_true,
        relative_cost_difference=identified_on_true["cost"] / on_true["cost"] - 1.0,
        wall_s={"identified": ident["wall_s"], "true": true["wall_s"]},
        scenario=TUNING_SCENARIO,
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stages", nargs="+", default=list(STAGES), choices=STAGES)
    p.add_argument("--work", default=None, help="folder of the logs and runs (kept)")
    p.add_argument("--tune-iterations", type=int, default=30)
    a = p.parse_args(argv)
    work = Path(a.work or tempfile.mkdtemp(prefix="identify-acceptance-"))
    work.mkdir(parents=True, exist_ok=True)
    truth, model, values = truth_vehicle(a.seed)
    records = json.loads(OUT.read_text()) if OUT.is_file() else {}
    key = f"seed{a.seed}"
    rec = records.get(key, {})
    rec["truth"] = {n: float(v) for n, v in zip(model.names, values, strict=True)}
    for stage in a.stages:
        t0 = time.perf_counter()
        if stage == "design":
            rec["design"] = stage_design(work, truth, a.seed)
        elif stage == "fit":
            rec["fit"] = stage_fit(work, model, values)
        elif stage == "window":
            rec["window"] = stage_window(work, model)
        elif stage == "closed":
            rec["closed"] = stage_closed(work, truth, model, values, a.seed)
        elif stage == "cmaes":
            rec["cmaes"] = stage_cmaes(work, None, a.seed)
        elif stage == "tuning":
            rec["tuning"] = stage_tuning(work, truth, a.seed, a.tune_iterations)
        print(f"{stage}: {time.perf_counter() - t0:.1f} s", flush=True)
        records[key] = rec
        write_json(OUT, records)
    print(f"wrote {OUT} (work folder {work})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
