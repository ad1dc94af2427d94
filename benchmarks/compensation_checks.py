"""Two checks of adaptive compensation (docs/compensation.md) that no command prints as such.

``beta``: the largest step change of the adaptive loop's function W along 256 random poses
(nominal plant, float64, RK4, dt 0.01 s, 60 s) for several ``controller.beta``, with the number of
steps beyond the V check's tolerance::

    python benchmarks/compensation_checks.py beta 0.02 0.025 0.03 0.04 0.05 0.07

``noise``: 16 plants at a 10 % spread from 16 random poses under 50 Hz pose sensing with 2 cm /
0.005 rad noise over 300 s; whether the applied estimate stayed inside its box, and how the
estimate at the target pose moved over the second half against the same run without noise::

    python benchmarks/compensation_checks.py noise [--sigma 0 0.02] [--leakage full] \
        [--json benchmarks/results/compensation_checks/compensation-noise.json] \
        [--set controller.gamma=[2000,50,50,50]]

``--sigma`` runs the check at each leakage rate (``controller.leak_rate``, 1/s) with
``controller.leakage`` from ``--leakage``; besides the four parameters it reports the estimate at
the target along the unexcited direction n (``compensation.unexcited_direction``), success and the
final position error of the noisy and the noise-free run (the latter is the price of leakage).

Both print Markdown tables (the pages quote them) after the date and the load average; ``noise``
also writes them with the run's metadata to ``--json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import batch, closed_loop, compensation, config, mismatch, sensing
from auvjax.experiments.montecarlo import draw_poses
from auvjax.rollouts import Sim

NAMES = ("W - B, N", "x_G W - x_B B, N m", "y_G W - y_B B, N m", "z_G W - z_B B, N m")


def beta_sweep(betas, sets, n=256):
    print("| beta | largest step change of W | steps beyond tolerance | members with one |")
    print("|---|---|---|---|")
    for beta in betas:
        cfg = config.load_config(
            None,
            ["sim.dtype=float64", "controller.compensation=adaptive", f"controller.beta={beta}"]
            + sets,
        )
        dtype = config.dtype_of(cfg)
        system = config.build_system(cfg, dtype)
        eta_d = np.asarray(cfg.target.eta_d)
        eta0 = draw_poses(n, 0, eta_d, cfg.poses.distance, cfg.poses.angle, cfg.poses.kind)
        x0 = batch.initial_states(system, jnp.asarray(eta0))
        mons = config.settling_monitors(cfg, dtype)
        _, summ = batch.rollout_batch(
            system, x0, cfg.sim.dt, config.n_steps(cfg), store=False, monitors=mons
        )
        count = np.asarray(summ.monitors[1].count)
        inc = float(np.max(np.asarray(summ.v_max_increase)))
        print(f"| {beta} | {inc:+.2g} | {int(count.sum())} | {int(np.sum(count > 0))} |")


def _noise_stats(cfg, sets, n):
    """One configuration of the noise check: the noisy and the noise-free run, summarised."""
    dtype = config.dtype_of(cfg)
    system = config.build_system(cfg, dtype)
    eta_d = np.asarray(cfg.target.eta_d)
    eta0 = jnp.asarray(draw_poses(n, 0, eta_d, (0.0, 10.0), 0.5), dtype)
    nominal = system.model
    mm = mismatch.Mismatch(
        mass_std=0.1, volume_std=0.1, r_g_std=0.005, added_mass_std=0.1, damping_std=0.1
    )
    plants = mismatch.sample_plants(nominal, mm, jax.random.PRNGKey(0), n)
    comp = system.ctrl.comp
    _, lo, hi = compensation.box(comp, nominal)
    phi_d = np.asarray(compensation.potential_basis(jnp.asarray(eta_d, dtype)))
    n_dir = np.asarray(compensation.unexcited_direction(jnp.asarray(eta_d, dtype)), np.float64)
    mons = config.settling_monitors(cfg, dtype)

    def run(sys):
        x0 = batch.initial_states(sys, eta0)
        if sys.sensor is not None:
            x0 = closed_loop.with_keys(x0, sensing.member_keys(0, n))
        traj, summ = batch.rollout_batch(
            mismatch.batched_systems(sys, plants),
            x0,
            cfg.sim.dt,
            config.n_steps(cfg),
            batched_system=True,
            monitors=mons,
            sim=Sim(save_every=100),
        )
        eta = jnp.moveaxis(traj.eta, -1, 0)
        chi = jnp.moveaxis(traj.comp, -1, 0)
        th = np.asarray(compensation.applied(comp, nominal, compensation.estimate(comp, eta, chi)))
        target = chi - jnp.asarray(np.asarray(comp.gamma) * phi_d)[:, None, None]
        at_target = np.asarray(compensation.applied(comp, nominal, target), np.float64)
        pos = np.linalg.norm(np.asarray(summ.final.eta, np.float64)[:, :3] - eta_d[:3], axis=1)
        settle = summ.monitors[0]
        ok = ~np.asarray(summ.diverged)
        success = np.isfinite(np.asarray(settle.ball)) | np.isfinite(np.asarray(settle.region))
        return dict(
            t=np.asarray(traj.t[0]),
            th=th,
            at_target=at_target,
            pos=pos,
            diverged=int((~ok).sum()),
            success=float((success & ok).mean()),
        )

    noisy = run(system)
    clean = run(dataclasses.replace(system, sensor=None))
    t = noisy["t"]
    i150 = int(np.searchsorted(t, 150.0))
    inside = bool(
        np.all(
            (noisy["th"] >= np.asarray(lo)[:, None, None])
            & (noisy["th"] <= np.asarray(hi)[:, None, None])
        )
    )
    true = np.asarray(jax.vmap(compensation.theta_of)(plants), np.float64).T
    nz, cl = noisy["at_target"], clean["at_target"]
    # the estimate at the target along the unexcited direction n, and the rest (excited part)
    rows_ = [*zip(NAMES, nz, cl, true, strict=True)]
    proj = lambda a: np.einsum("i,i...->...", n_dir, a)  # noqa: E731
    rows_.append(("along n (unexcited), N m", proj(nz), proj(cl), proj(true)))
    params = []
    for name, a, c, tr in rows_:
        slope = np.polyfit(t[i150:], a[:, i150:].T, 1)[0] * 100.0
        e = np.abs(a - tr[:, None])
        ec = np.abs(c - tr[:, None])
        params.append(
            dict(
                parameter=name,
                change_150_300_max=float(np.abs(a[:, -1] - a[:, i150]).max()),
                trend_per_100s_max=float(np.abs(slope).max()),
                noisy_minus_clean_300_max=float(np.abs(a[:, -1] - c[:, -1]).max()),
                clean_change_150_300_max=float(np.abs(c[:, -1] - c[:, i150]).max()),
                noise_trend_per_100s_max=float(
                    np.abs(np.polyfit(t[i150:], (a - c)[:, i150:].T, 1)[0] * 100.0).max()
                ),
                clean_trend_per_100s_max=float(
                    np.abs(np.polyfit(t[i150:], c[:, i150:].T, 1)[0] * 100.0).max()
                ),
                error_150_300_median=[float(np.median(e[:, i150])), float(np.median(e[:, -1]))],
                clean_error_150_300_median=[
                    float(np.median(ec[:, i150])),
                    float(np.median(ec[:, -1])),
                ],
            )
        )
    c = cfg.controller
    return dict(
        sets=sets,
        sigma=float(c.leak_rate),
        leakage=c.leakage,
        gamma=list(c.gamma),
        inside_box=inside,
        diverged=noisy["diverged"],
        success=noisy["success"],
        final_position_error_m=dict(
            p50=float(np.median(noisy["pos"])), max=float(noisy["pos"].max())
        ),
        clean_diverged=clean["diverged"],
        clean_success=clean["success"],
        clean_final_position_error_m=dict(
            p50=float(np.median(clean["pos"])), max=float(clean["pos"].max())
        ),
        params=params,
    )


def _print_noise(r):
    fp, cp = r["final_position_error_m"], r["clean_final_position_error_m"]
    print(
        f"\nsigma = {r['sigma']:g} ({r['leakage']}), {' '.join(r['sets'])}: applied estimate "
        f"inside [lo, hi] at every stored sample: {r['inside_box']}; diverged {r['diverged']}; "
        f"success {100 * r['success']:.0f} %; final position error p50 {fp['p50']:.4f} m, max "
        f"{fp['max']:.4f} m; noise-free: success {100 * r['clean_success']:.0f} %, final position"
        f" error p50 {cp['p50']:.4f} m, max {cp['max']:.4f} m"
    )
    print(
        "| parameter | change 150 -> 300 s, max | trend 150..300 s, max per 100 s | noisy - "
        "noise-free at 300 s, max | trend of noisy - noise-free, max per 100 s | noise-free "
        "change 150 -> 300 s, max | abs error at 150 s / 300 s, median (noise-free) |"
    )
    print("|---|---|---|---|---|---|---|")
    for p in r["params"]:
        e, ec = p["error_150_300_median"], p["clean_error_150_300_median"]
        print(
            f"| {p['parameter']} | {p['change_150_300_max']:.2f} | {p['trend_per_100s_max']:.2f} "
            f"| {p['noisy_minus_clean_300_max']:.2f} | {p['noise_trend_per_100s_max']:.2f} | "
            f"{p['clean_change_150_300_max']:.2f} | "
            f"{e[0]:.2f} / {e[1]:.2f} ({ec[0]:.2f} / {ec[1]:.2f}) |"
        )


def noise_run(sets, sigmas=(0.0,), leakage="unexcited", out=None, n=16):
    """The noise check at each leakage rate in ``sigmas``; prints the tables and writes them
    with the run's metadata to ``out`` (JSON) when given."""
    from auvjax.io.results import run_metadata, write_json

    base = [
        "controller.compensation=adaptive",
        "sim.t_final=300",
        "sensing.position_std=0.02",
        "sensing.attitude_std=0.005",
        "sensing.period=2",
        f"controller.leakage={leakage}",
    ]
    runs = []
    cfg = None
    for sigma in sigmas:
        extra = [f"controller.leak_rate={sigma}", *sets]
        cfg = config.load_config(None, base + extra)
        runs.append(_noise_stats(cfg, extra, n))
        _print_noise(runs[-1])
    if out is not None:
        meta = run_metadata(cfg, 0, config.dtype_of(cfg))
        meta["load_average"] = list(os.getloadavg())
        write_json(out, dict(metadata=meta, check="noise", n=n, runs=runs))
        print(f"\nwrote {out}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("check", choices=("beta", "noise"))
    p.add_argument("betas", nargs="*", type=float, help="beta values of the sweep")
    p.add_argument("--set", dest="sets", action="append", default=[], help="config overrides")
    p.add_argument(
        "--sigma", type=float, nargs="+", default=[0.0], help="noise: leakage rates, 1/s"
    )
    p.add_argument("--leakage", default="unexcited", help="noise: controller.leakage")
    p.add_argument("--json", type=Path, default=None, help="noise: the JSON file to write")
    args = p.parse_args()
    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    print(f"{now}, load average {os.getloadavg()}")
    if args.check == "beta":
        beta_sweep(args.betas or (0.02, 0.025, 0.03, 0.04, 0.05, 0.07), args.sets)
    else:
        noise_run(args.sets, args.sigma, args.leakage, args.json)


if __name__ == "__main__":
    main()
