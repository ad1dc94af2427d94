"""Two checks of adaptive compensation (docs/compensation.md) that no command prints as such.

``beta``: the largest step change of the adaptive loop's function W along 256 random poses
(nominal plant, float64, RK4, dt 0.01 s, 60 s) for several ``controller.beta``, with the number of
steps beyond the V check's tolerance::

    python benchmarks/compensation_checks.py beta 0.02 0.025 0.03 0.04 0.05 0.07

``noise``: 16 plants at a 10 % spread from 16 random poses under 50 Hz pose sensing with 2 cm /
0.005 rad noise over 300 s; whether the applied estimate stayed inside its box, and how the
estimate at the target pose moved over the second half against the same run without noise::

    python benchmarks/compensation_checks.py noise [--set controller.gamma=[2000,50,50,50]]

Both print Markdown tables (the pages quote them) after the date and the load average.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import batch, closed_loop, compensation, config, mismatch, sensing
from auvjax.experiments.montecarlo import draw_poses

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
        eta_d = np.asarray(cfg["target"]["eta_d"])
        eta0 = draw_poses(n, 0, eta_d, cfg["poses"]["radius"], cfg["poses"]["angle"])
        x0 = batch.initial_states(system, jnp.asarray(eta0))
        mons = config.settling_monitors(cfg, dtype)
        _, summ = batch.rollout_batch(
            system, x0, cfg["sim"]["dt"], config.n_steps(cfg), store=False, monitors=mons
        )
        count = np.asarray(summ.monitors[1].count)
        inc = float(np.max(np.asarray(summ.v_max_increase)))
        print(f"| {beta} | {inc:+.2g} | {int(count.sum())} | {int(np.sum(count > 0))} |")


def noise_run(sets, n=16):
    base = [
        "controller.compensation=adaptive",
        "sim.t_final=300",
        "sensing.position_std=0.02",
        "sensing.attitude_std=0.005",
        "sensing.period=2",
    ]
    cfg = config.load_config(None, base + sets)
    dtype = config.dtype_of(cfg)
    system = config.build_system(cfg, dtype)
    eta_d = np.asarray(cfg["target"]["eta_d"])
    eta0 = jnp.asarray(draw_poses(n, 0, eta_d, 10.0, 0.5), dtype)
    nominal = system.model
    mm = mismatch.Mismatch(
        mass_std=0.1, volume_std=0.1, r_g_std=0.005, added_mass_std=0.1, damping_std=0.1
    )
    plants = mismatch.sample_plants(nominal, mm, jax.random.PRNGKey(0), n)
    comp = system.ctrl.comp
    _, lo, hi = compensation.box(comp, nominal)
    phi_d = np.asarray(compensation.potential_basis(jnp.asarray(eta_d, dtype)))

    def run(sys):
        x0 = batch.initial_states(sys, eta0)
        if sys.sensor is not None:
            x0 = closed_loop.with_keys(x0, sensing.member_keys(0, n))
        traj, summ = batch.rollout_batch(
            mismatch.batched_systems(sys, plants),
            x0,
            cfg["sim"]["dt"],
            config.n_steps(cfg),
            save_every=100,
            batched_system=True,
        )
        eta = jnp.moveaxis(traj.eta, -1, 0)
        chi = jnp.moveaxis(traj.comp, -1, 0)
        th = np.asarray(compensation.applied(comp, nominal, compensation.estimate(comp, eta, chi)))
        target = chi - jnp.asarray(np.asarray(comp.gamma) * phi_d)[:, None, None]
        at_target = np.asarray(compensation.applied(comp, nominal, target))
        return traj, summ, th, at_target

    traj, summ, th, noisy = run(system)
    _, _, _, clean = run(dataclasses.replace(system, sensor=None))
    t = np.asarray(traj.t[0])
    i150 = int(np.searchsorted(t, 150.0))
    inside = bool(
        np.all((th >= np.asarray(lo)[:, None, None]) & (th <= np.asarray(hi)[:, None, None]))
    )
    pos = np.linalg.norm(np.asarray(summ.final.eta)[:, :3] - eta_d[:3], axis=1)
    print(
        f"applied estimate inside [lo, hi] at every stored sample: {inside}; diverged "
        f"{int(np.asarray(summ.diverged).sum())}; final position error p50 {np.median(pos):.4f} m,"
        f" max {pos.max():.4f} m"
    )
    true = np.asarray(jax.vmap(compensation.theta_of)(plants)).T
    print(
        "| parameter | change 150 -> 300 s, max | trend 150..300 s, max per 100 s | noisy - "
        "noise-free at 300 s, max | noise-free change 150 -> 300 s, max | abs error at 150 s / "
        "300 s, median (noise-free) |"
    )
    print("|---|---|---|---|---|---|")
    for k, name in enumerate(NAMES):
        late = noisy[k, :, i150:]
        slope = np.polyfit(t[i150:], late.T, 1)[0] * 100.0
        e = np.abs(noisy[k] - true[k][:, None])
        c = np.abs(clean[k] - true[k][:, None])
        print(
            f"| {name} | {np.abs(noisy[k, :, -1] - noisy[k, :, i150]).max():.2f} | "
            f"{np.abs(slope).max():.2f} | {np.abs(noisy[k, :, -1] - clean[k, :, -1]).max():.2f} | "
            f"{np.abs(clean[k, :, -1] - clean[k, :, i150]).max():.2f} | "
            f"{np.median(e[:, i150]):.2f} / {np.median(e[:, -1]):.2f} "
            f"({np.median(c[:, i150]):.2f} / {np.median(c[:, -1]):.2f}) |"
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("check", choices=("beta", "noise"))
    p.add_argument("betas", nargs="*", type=float, help="beta values of the sweep")
    p.add_argument("--set", dest="sets", action="append", default=[], help="config overrides")
    args = p.parse_args()
    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    print(f"{now}, load average {os.getloadavg()}")
    if args.check == "beta":
        beta_sweep(args.betas or (0.02, 0.025, 0.03, 0.04, 0.05, 0.07), args.sets)
    else:
        noise_run(args.sets)


if __name__ == "__main__":
    main()
