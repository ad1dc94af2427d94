"""The paper's scenario (docs/paper.md): one rollout, its trajectory, summary and figures.

``auvjax paper`` runs the scenario of the built-in config (ODIN preset, paper gains, target
[8, 0, 5, 0.2, 0.15, 0.2], start [1.5, 0, 1, 0, 0, 0] at rest, 60 s at dt = 0.01 s, float32) and
writes ``trajectory.npz`` (docs/paper.md, every integration step unless ``--decimate``),
``summary.json`` and the paper's Figs. 5-13 plus V(t) as PNGs. ``--compare`` overlays the
passive and printed laws.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from auvjax import batch, config, integrators
from auvjax.analysis.monitors import v_tolerance
from auvjax.closed_loop import initial_state
from auvjax.config import monitor_spec, v_rule, v_tolerances_of
from auvjax.io import plots, results
from auvjax.vehicle import AXES, FORCE_AXES

#: The laws ``--compare`` overlays: the paper's two (the measured-velocity law needs a velocity).
COMPARE_LAWS = ("passive", "printed")


def simulate(cfg: config.Config, dtype, save_every: int | None = None) -> dict[str, Any]:
    """One rollout of the config's scenario.

    Returns a dict with ``trajectory`` (NumPy arrays t (T,), eta, nu, tau, eps (T, 6), V (T,),
    and in quaternion attitude quat (T, 4)),
    ``summary`` (final errors, settling times, peak torques, V checks; JSON-ready) and the
    ``system``. ``save_every`` (default ``sim.save_every``) decimates the stored trajectory; the
    statistics always see every step.
    """
    system = config.build_system(cfg, dtype)
    eta0, nu0 = config.initial_pose(cfg)
    x0 = initial_state(system, eta0, nu0)
    steps = config.n_steps(cfg)
    save_every = int(save_every or cfg.sim.save_every)
    if save_every < 1 or steps % save_every:
        raise ValueError(
            f"decimate: {save_every} must be a positive divisor of the number of steps {steps}"
        )
    sim = config.sim_of(cfg, save_every=save_every)
    traj, summ = batch.rollout_jit(
        system, x0, cfg.sim.dt, steps, sim=sim, monitors=monitor_spec(cfg, dtype)
    )
    traj = trajectory_arrays(traj)
    return {"trajectory": traj, "summary": summarize(traj, summ, cfg, dtype), "system": system}


def trajectory_arrays(traj) -> dict[str, np.ndarray]:
    """A rollout's :class:`~auvjax.rollouts.Sample` trajectory as the NumPy arrays every result
    uses: t (T,), eta, nu, tau, eps (T, 6), V (T,); in quaternion attitude also quat (T, 4),
    the unit quaternion [w, x, y, z] (``eta`` then holds the Euler angles derived from it)."""
    out = {
        "t": np.asarray(traj.t),
        "eta": np.asarray(traj.eta),
        "nu": np.asarray(traj.nu),
        "tau": np.asarray(traj.tau),
        "eps": np.asarray(traj.eps),
        "V": np.asarray(traj.v),
    }
    if traj.quat is not None:
        out["quat"] = np.asarray(traj.quat)
    return out


def summarize(traj: dict[str, np.ndarray], summ, cfg: config.Config, dtype) -> dict[str, Any]:
    """The JSON-ready summary of one rollout: final errors, settling times, peak forces and the V
    check. traj: :func:`trajectory_arrays` of the rollout; summ: its
    :class:`~auvjax.rollouts.Summary` with the monitors of :func:`settling_monitors_of`."""
    settle, vcheck = summ.monitors
    eta_d = np.asarray(cfg.target.eta_d, float)
    eb = np.asarray(summ.final.eta, float) - eta_d
    v0 = float(traj["V"][0])
    tol = float(v_tolerance(v0, *v_tolerances_of(cfg, dtype)))
    v_inc = float(summ.v_max_increase)
    diverged = bool(summ.diverged)
    summary = {
        "diverged": diverged,
        "diverged_step": int(summ.diverged_step),
        "final_time_s": float(summ.final.t),
        "final_error": {
            **{a: float(eb[i]) for i, a in enumerate(AXES)},
            "position_norm_m": float(np.linalg.norm(eb[:3])),
            "angle_max_abs_rad": float(np.max(np.abs(eb[3:]))),
        },
        "settling_time_s": {
            "pose": _time(settle.ball),
            "target_set": _time(settle.region),
            **{a: _time(settle.axes[i]) for i, a in enumerate(AXES)},
        },
        "peak_abs_tau": {a: float(summ.peak_tau[i]) for i, a in enumerate(FORCE_AXES)},
        "v_check": {
            "v0": v0,
            "v_final": float(summ.final.v),
            "largest_increase": v_inc,
            "tolerance": tol,
            "tolerance_rule": v_rule(cfg, dtype),
            "steps_beyond_tolerance": int(vcheck.count),
            "non_increasing": bool(int(vcheck.count) == 0),
        },
    }
    if diverged:
        summary["warning"] = (
            "the rollout diverged (non-finite state, or in Euler attitude |theta| near pi/2) at "
            "step "
            f"{int(summ.diverged_step)}; the state is frozen from there"
        )
    return summary


def _time(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def settings_of(cfg: config.Config, dtype) -> dict[str, Any]:
    """The settings recorded in ``summary.json``."""
    tables = {name: config.to_table(cfg[name]) for name in ("vehicle", "controller", "regions")}
    return {
        **tables,
        "target": config.to_table(cfg.target),
        "initial": config.to_table(cfg.initial),
        "dt": cfg.sim.dt,
        "t_final": cfg.sim.t_final,
        "method": cfg.sim.method,
        "dtype": str(np.dtype(dtype)),
        "attitude": cfg.sim.attitude,
        **(
            {"rtol": cfg.sim.rtol, "atol": cfg.sim.atol}
            if integrators.is_adaptive(cfg.sim.method)
            else {}
        ),
        "settle": config.to_table(cfg.settle),
    }


def run(
    cfg: config.Config, dtype, out: str | Path, compare: bool = False, figures: bool = True
) -> dict:
    """The paper scenario of ``cfg`` (``compare``: and the other law of :data:`COMPARE_LAWS`);
    writes ``trajectory.npz`` (the other law's as ``trajectory_<law>.npz``), ``summary.json`` and
    (``figures``) the figures into ``out``. Returns ``law -> summary`` of each run, in order."""
    out = Path(out)
    law = cfg.controller.law
    laws = [law] + [other for other in COMPARE_LAWS if other != law] if compare else [law]
    runs, cfgs = {}, {}
    for name in laws:
        cfgs[name] = config.merge(cfg, {"controller": {"law": name}}, "--compare")
        runs[name] = simulate(cfgs[name], dtype)
    out.mkdir(parents=True, exist_ok=True)
    meta = results.run_metadata(cfg, None, dtype)
    for i, (name, r) in enumerate(runs.items()):
        fname = "trajectory.npz" if i == 0 else f"trajectory_{name}.npz"
        # each trajectory records the config it was made with (the law differs under --compare)
        run_meta = meta if i == 0 else results.run_metadata(cfgs[name], None, dtype)
        results.write_npz(out / fname, metadata=run_meta, **r["trajectory"])
    first = runs[law]
    summary = {
        "settings": settings_of(cfg, dtype),
        **first["summary"],
        "stored_every_steps": cfg.sim.save_every,
    }
    if compare:
        summary["compare"] = {name: r["summary"] for name, r in runs.items()}
    summary["metadata"] = meta
    results.write_json(out / "summary.json", summary)
    if figures:
        figs = plots.paper_figures({n: r["trajectory"] for n, r in runs.items()}, cfg)
        for name, fig in figs.items():
            results.save_figure(fig, out / f"{name}.png")
        plots.close(figs)
    return {name: r["summary"] for name, r in runs.items()}
