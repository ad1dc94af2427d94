"""Studies of realistic conditions: ``auvjax sensing`` and ``auvjax mismatch``.

``auvjax sensing`` compares, on the same initial poses and the same pose-noise draws (one PRNG key
per member, shared by the three runs):

  (a) ``filter``: the velocity-free filter law (``passive``), reading only the noisy held pose;
  (b) ``velocity-sensor``: the measured-velocity law with a noisy velocity sensor;
  (c) ``finite-difference``: the measured-velocity law with the velocity from finite differences
      of the noisy held pose.

It reports the settling time, the final position error and the torque chatter, the RMS of the
force's rate of change ``sqrt(1/T integral |d tau/dt|^2 dt)`` over the second half of the horizon
(after the approach; forces and moments separately, finite differences at the step dt), and
writes ``sensing.json``, ``sensing.npz`` and ``sensing.png``.

``auvjax mismatch`` draws perturbed plants (``auvjax.mismatch``) at several spread levels while the
controller keeps the nominal model, runs them with ``vmap`` over parameters
(``rollout_batch(..., batched_system=True)``) and reports how the success rate and final error
degrade; writes ``mismatch.json`` and ``mismatch.png``. With ``controller.compensation`` set to
``integral`` or ``adaptive`` it runs every compensation mode (none, integral, adaptive) on the
same plants and poses, reports each, and the figure overlays them.

Both studies verify their members as ``auvjax montecarlo`` does (``[montecarlo.verify]``,
``--no-verify``; :mod:`auvjax.analysis.verification`): in each sensing variant, and in each spread
level of each compensation mode, the flagged members are re-run by the adaptive integrator, each
with its own PRNG key and its own plant, and their confirmed results replace the fixed step's.
The sensing study's chatter of a replaced member is recomputed in the re-run. An unresolved member
is not a success; each variant's or level's stats hold ``verification`` (flagged, resolved,
unresolved, unresolved_indices). A rise of V flags a member only where Theorem 1 applies: the
sensing study's exact-pose reference (noise and a mismatched plant make V rise in the exact
solution too).

Definitions of settling and success are those of :mod:`auvjax.analysis.statistics` ([settle]
tolerances).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import batch, closed_loop, compensation, config, mismatch, sensing
from auvjax.analysis import verification
from auvjax.analysis.intervals import CI, format_failure, format_interval, format_rate
from auvjax.analysis.monitors import attitude_monitor, chatter_monitor
from auvjax.analysis.statistics import outcomes, rate_entries, success_entries, with_intervals
from auvjax.experiments import montecarlo
from auvjax.io import plots, results

#: Sensor of the sensing study for the [sensing] keys the config leaves at their defaults:
#: a 50 Hz pose fix (every 2 steps of dt = 0.01 s) with 2 cm / 0.3 deg noise, and a velocity
#: sensor (DVL/gyro-like) with 2 cm/s / 0.3 deg/s noise at the same rate. (At 10 Hz the paper's
#: gains lose attitude stability under the sample-and-hold; see the realistic-conditions page of
#: the docs.)
STUDY_SENSING = {
    "position_std": 0.02,
    "attitude_std": 0.005,
    "velocity_std": 0.02,
    "angular_rate_std": 0.005,
    "period": 2,
}
METHODS = ("exact", "filter", "velocity-sensor", "finite-difference")
METHOD_TEXT = {
    "exact": "reference: velocity-free filter law, exact pose every step",
    "filter": "(a) velocity-free filter law",
    "velocity-sensor": "(b) measured-velocity law, noisy velocity sensor",
    "finite-difference": "(c) measured-velocity law, finite differences of the noisy pose",
}
#: Default spread levels of the mismatch study (log-normal std of mass, volume, added mass and
#: damping; the CG offset std is the level times |r_G| of the nominal vehicle).
MISMATCH_LEVELS = (0.0, 0.02, 0.05, 0.1, 0.2)


def _study_sensing(cfg: config.Config):
    """The study's ``[sensing]``: each key the config leaves at its default takes the value of
    :data:`STUDY_SENSING` (so ``--set sensing.period=10`` changes the rate and keeps the noise)."""
    default = type(cfg.sensing)()
    changed = {
        k: v for k, v in STUDY_SENSING.items() if getattr(cfg.sensing, k) == getattr(default, k)
    }
    return dataclasses.replace(cfg.sensing, **changed)


def _batch(system, eta0, keys, cfg, dtype, monitors, save_every):
    x0 = batch.initial_states(system, jnp.asarray(eta0, dtype))
    if keys is not None:
        x0 = closed_loop.with_keys(x0, keys)
    steps = config.n_steps(cfg)
    sim = config.sim_of(cfg, save_every=save_every)
    return batch.rollout_batch(system, x0, cfg.sim.dt, steps, sim=sim, monitors=monitors)


def _monitors(cfg: config.Config, dtype, chatter: float | None = None) -> tuple:
    """The studies' monitors: settling and V check (``[settle]``), the attitude monitor that
    verification reads, and with ``chatter`` (the window start, s) the chatter monitor; in the
    order :func:`~auvjax.experiments.montecarlo.result_arrays` reads them."""
    out = (*config.settling_monitors(cfg, dtype), attitude_monitor())
    if chatter is not None:
        out = (*out, chatter_monitor(cfg.sim.dt, chatter))
    return out


def _verified(system, eta0, res, cfg, dtype, **kw) -> dict[str, np.ndarray]:
    """``res`` after :func:`~auvjax.experiments.montecarlo.verify_members` (keywords: its
    own), or ``res`` itself when ``montecarlo.verify.enabled`` is off."""
    if not cfg.montecarlo.verify.enabled:
        return res
    return montecarlo.verify_members(system, eta0, res, cfg, dtype, **kw)


def _stats(res: dict[str, np.ndarray], eta_d) -> dict[str, Any]:
    """A variant's or level's statistics from its per-member arrays (those of
    :func:`~auvjax.experiments.montecarlo.result_arrays`, after verification when on): an
    unresolved member is not a success, and ``verification`` counts the flagged ones."""
    diverged = np.asarray(res["diverged"])
    eb = np.asarray(res["eta_final"], float) - np.asarray(eta_d, float)
    pos = np.linalg.norm(eb[:, :3], axis=1)
    ball = np.asarray(res["settle_time"], float)
    status = res.get("verification")
    unresolved = None if status is None else status == verification.UNRESOLVED
    ok, settled, _, success = outcomes(diverged, ball, res["target_set_time"], unresolved)
    n = int(diverged.size)
    samples = {
        "settling_time_s": ball[ok],
        "final_position_error_m": pos[ok],
        "final_angle_error_max_rad": np.max(np.abs(eb[ok, 3:]), axis=1),
    }
    if "chatter_sq" in res:
        rms = np.sqrt(
            np.asarray(res["chatter_sq"], float) / np.asarray(res["chatter_t"], float)[:, None]
        )
        samples["chatter_force_rms_N_per_s"] = np.linalg.norm(rms[ok, :3], axis=1)
        samples["chatter_moment_rms_Nm_per_s"] = np.linalg.norm(rms[ok, 3:], axis=1)
    out = {
        "n": n,
        "diverged": int(diverged.sum()),
        **success_entries(int(success.sum()), n),
        **rate_entries("settled_rate", int(settled.sum()), n),
        **with_intervals(samples),
    }
    if status is not None:
        out["verification"] = verification.summary(status)
    return out


def sensing_study(
    cfg: config.Config, dtype, n: int, save_every: int = 10, methods=METHODS
) -> dict[str, Any]:
    """Run the three sensing variants and the exact-pose reference (``methods``: a subset of
    :data:`METHODS`; the table and the files need all four) on ``n`` poses; returns a dict of
    results (NumPy), per method its ``stats``, the stored grid ``t``, the position errors, member
    0's force and ``members`` (the per-member arrays of ``result_arrays``).

    With ``montecarlo.verify.enabled`` each variant's members are verified
    (:func:`~auvjax.experiments.montecarlo.verify_members`, each re-run with its own noise key;
    the V-rise criterion only for the exact-pose reference, the paper's loop) and the chatter of
    a replaced member is recomputed in its re-run."""
    sec = _study_sensing(cfg)
    config.build_system(cfg, dtype)  # validates every section, [sensing] included
    base = config.build_system(cfg.replace(sensing=type(cfg.sensing)()), dtype)
    eta_d = np.asarray(cfg.target.eta_d, float)
    eta0 = montecarlo.poses_of(cfg, n, cfg.montecarlo.seed)
    keys = sensing.member_keys(sec.seed, n)
    window = 0.5 * cfg.sim.t_final
    monitors = _monitors(cfg, dtype, window)
    steps = config.n_steps(cfg)
    save_every = math.gcd(save_every, steps)
    out: dict[str, Any] = {"eta0": eta0, "sensing": sec, "methods": {}, "method_text": METHOD_TEXT}
    for method in methods:
        law = "passive" if method in ("exact", "filter") else "measured"
        source = "difference" if method == "finite-difference" else "sensor"
        sensor = None
        if method != "exact":
            sensor = config.sensor_of(dataclasses.replace(sec, velocity=source), dtype)
        ctrl = dataclasses.replace(base.ctrl, law=law)
        system = dataclasses.replace(base, ctrl=ctrl, sensor=sensor)
        t0 = time.perf_counter()
        member_keys = None if system.sensor is None and system.current is None else keys
        traj, summ = _batch(system, eta0, member_keys, cfg, dtype, monitors, save_every)
        res = montecarlo.result_arrays(traj, summ)
        res = _verified(
            system, eta0, res, cfg, dtype, keys=member_keys, save_every=save_every, chatter=window
        )
        wall = time.perf_counter() - t0
        err = np.linalg.norm(res["eta"][..., :3] - eta_d[:3], axis=-1)
        out["methods"][method] = {
            "stats": _stats(res, eta_d),
            "t": res["t"],
            "pos_error": err,
            "tau": res["tau"][0],
            "wall_s": wall,
            "members": res,
        }
    return out


def _success_cell(s: dict[str, Any]) -> str:
    """``"100 % [79.4, 100] %, failure <= 1.8e-1"``: the success rate, its 95 % interval and,
    where no member failed, the failure probability's one-sided bound."""
    return format_rate(s["success_rate"], s["success_rate" + CI], 0, 1) + format_failure(s, True)


def _rate_cell(s: dict[str, Any], key: str) -> str:
    return format_rate(s[key], s[key + CI], 0, 1)


def _pct_cell(s: dict[str, Any], key: str, qs=("p50", "p90"), fmt: str = "{:.2f}") -> str:
    """``"p50 [lo, hi] / p90 [lo, hi]"`` of a percentile entry and its 95 % intervals."""
    d, ci = s[key], s[key + CI]
    f = lambda x: "inf" if math.isinf(x) else fmt.format(x)  # noqa: E731
    return " / ".join(f"{f(d[q])} {format_interval(ci[q], fmt)}" for q in qs)


def sensing_table(res: dict[str, Any]) -> str:
    """Markdown table of the sensing study: success with its exact 95 % interval (and the
    failure bound where none failed), p50 / p90 of the rest, each with its 95 % interval in
    brackets (:mod:`auvjax.analysis.statistics`)."""
    lines = [
        "| method | success | settling time p50 / p90, s | "
        "final position error p50 / p90, m | final max angle error p50 / p90, rad | "
        "force chatter p50 / p90, N/s | moment chatter p50 / p90, N m/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for method in METHODS:
        s = res["methods"][method]["stats"]
        lines.append(
            f"| {METHOD_TEXT[method]} | {_success_cell(s)} | "
            f"{_pct_cell(s, 'settling_time_s')} | "
            f"{_pct_cell(s, 'final_position_error_m', fmt='{:.3f}')} | "
            f"{_pct_cell(s, 'final_angle_error_max_rad', fmt='{:.3f}')} | "
            f"{_pct_cell(s, 'chatter_force_rms_N_per_s', fmt='{:.0f}')} | "
            f"{_pct_cell(s, 'chatter_moment_rms_Nm_per_s', fmt='{:.0f}')} |"
        )
    return "\n".join(lines)


def mismatch_modes(cfg: config.Config) -> tuple[str, ...]:
    """The compensation modes the mismatch study runs: the config's alone when it is "none",
    else every mode (``compensation.MODES``), so that they share plants and poses."""
    mode = cfg.controller.compensation
    return (mode,) if mode == "none" else tuple(compensation.MODES)


def mismatch_study(
    cfg: config.Config, dtype, n: int, levels=MISMATCH_LEVELS, save_every: int | None = None
) -> dict[str, Any]:
    """Success rate and final error of ``n`` perturbed plants per spread level (same poses, same
    plants for every compensation mode of :func:`mismatch_modes`). ``results`` holds the config's
    own mode, ``modes`` every mode run (mode -> list of per-level stats), ``members`` the
    per-member arrays (mode -> list per level, those of ``result_arrays`` without a trajectory).
    With adaptive compensation each level's stats also give ``w_max_increase``, the largest step
    increase of the adaptive loop's function W (``lyapunov.lyapunov_adaptive``), over the members
    whose true parameters lie inside the projection box.

    With ``montecarlo.verify.enabled`` each (mode, level)'s members are verified
    (:func:`~auvjax.experiments.montecarlo.verify_members`), each re-run with its own plant (and
    noise key); a rise of V flags nothing here (Theorem 1 is for the model that is the plant)."""
    eta0 = montecarlo.poses_of(cfg, n, cfg.montecarlo.seed)
    save_every = save_every or config.n_steps(cfg)
    own = cfg.controller.compensation
    out: dict[str, Any] = {"levels": list(levels), "modes": {}, "compensation": own}
    out["members"] = {}
    for mode in mismatch_modes(cfg):
        mode_cfg = config.merge(cfg, {"controller": {"compensation": mode}}, "mismatch study")
        runs = [_mismatch_level(mode_cfg, dtype, eta0, level, save_every) for level in levels]
        out["modes"][mode] = [stats for stats, _ in runs]
        out["members"][mode] = [res for _, res in runs]
    out["results"] = out["modes"][own]
    return out


def _mismatch_level(mode_cfg: config.Config, dtype, eta0, level: float, save_every: int):
    """(stats, member arrays) of one compensation mode at one spread ``level``: the plants of
    ``[mismatch]``'s fixed part times log-normal spreads of std ``level`` (the CG offset's
    ``level`` times |r_G|), from the same key at every level and mode."""
    n = eta0.shape[0]
    nominal = config.build_system(mode_cfg, dtype)
    keys = None
    if nominal.sensor is not None or nominal.current is not None:
        keys = sensing.member_keys(mode_cfg.sensing.seed, n)
    r_g = float(np.linalg.norm(np.asarray(nominal.model.r_g)))
    mm = dataclasses.replace(
        config.mismatch_of(mode_cfg.mismatch),
        mass_std=level,
        volume_std=level,
        added_mass_std=level,
        damping_std=level,
        r_g_std=level * r_g,
    )
    plants = mismatch.sample_plants(
        nominal.model, mm, jax.random.PRNGKey(mode_cfg.mismatch.seed), n
    )
    systems = mismatch.batched_systems(nominal, plants)
    x0 = batch.initial_states(nominal, jnp.asarray(eta0, dtype))
    if keys is not None:
        x0 = closed_loop.with_keys(x0, keys)
    traj, summ = batch.rollout_batch(
        systems,
        x0,
        mode_cfg.sim.dt,
        config.n_steps(mode_cfg),
        sim=config.sim_of(mode_cfg, save_every=save_every),
        store=False,
        monitors=_monitors(mode_cfg, dtype),
        batched_system=True,
    )
    res = montecarlo.result_arrays(traj, summ)
    res = _verified(
        systems, eta0, res, mode_cfg, dtype, keys=keys, batched_system=True, save_every=save_every
    )
    stats = _stats(res, np.asarray(mode_cfg.target.eta_d, float))
    stats["level"] = level
    stats.update(
        with_intervals(
            {"net_buoyancy_N": np.abs(np.asarray(plants.buoyancy - plants.weight, float))}
        )
    )
    if nominal.ctrl.comp is not None and nominal.ctrl.comp.mode == "adaptive":
        _, lo, hi = compensation.box(nominal.ctrl.comp, nominal.model)
        theta = np.asarray(jax.vmap(compensation.theta_of)(plants))
        inside = np.all((theta > np.asarray(lo)) & (theta < np.asarray(hi)), axis=1)
        inc = np.asarray(res["v_max_increase"], float)[inside]
        stats["inside_box"] = int(inside.sum())
        stats["w_max_increase"] = float(inc.max()) if inc.size else None
    return stats, res


def mismatch_table(res: dict[str, Any]) -> str:
    """Markdown table of the mismatch study: success, settled, final error per spread level,
    one block of columns per compensation mode run; rates and percentiles with their exact
    95 % intervals in brackets (the failure bound where no member failed)."""
    modes = list(res.get("modes", {"none": res["results"]}))
    err = "final position error p50 / p90, m"
    if len(modes) == 1:
        lines = [
            f"| spread | success | settled | {err} | diverged |",
            "|---|---|---|---|---|",
        ]
        for s in res["results"]:
            lines.append(
                f"| {100 * s['level']:.0f} % | {_success_cell(s)} | "
                f"{_rate_cell(s, 'settled_rate')} | "
                f"{_pct_cell(s, 'final_position_error_m', fmt='{:.3f}')} | {s['diverged']} |"
            )
        return "\n".join(lines)
    head = "| spread | " + " | ".join(
        f"{m}: success | {m}: settled | {m}: {err.replace('position ', '')}" for m in modes
    )
    lines = [head + " |", "|---" * (1 + 3 * len(modes)) + "|"]
    for i, level in enumerate(res["levels"]):
        cells = [f"{100 * level:.0f} %"]
        for m in modes:
            s = res["modes"][m][i]
            cells += [
                _success_cell(s),
                _rate_cell(s, "settled_rate"),
                _pct_cell(s, "final_position_error_m", fmt="{:.3f}"),
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_sensing(
    res: dict[str, Any], cfg: config.Config, dtype, n: int, out: str | Path, figures: bool = True
) -> dict[str, Any]:
    """Write ``sensing.json``, ``sensing.npz`` and (``figures``) ``sensing.png`` of a
    :func:`sensing_study` result into ``out``; returns the summary (``table_markdown`` included)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = sensing_table(res)
    summary = {
        "settings": config.summary_settings(cfg, dtype, n=n, verify=cfg.montecarlo.verify.enabled),
        "sensing": res["sensing"],
        "methods": {m: res["methods"][m]["stats"] for m in METHODS},
        "wall_time_s": {m: res["methods"][m]["wall_s"] for m in METHODS},
        "table_markdown": table,
        "metadata": results.run_metadata(cfg, cfg.montecarlo.seed, dtype),
    }
    results.write_json(out / "sensing.json", summary)
    arrays = {"t": res["methods"]["filter"]["t"], "eta0": res["eta0"]}
    for m in METHODS:
        key = m.replace("-", "_")
        arrays[f"{key}_pos_error"] = res["methods"][m]["pos_error"]
        arrays[f"{key}_tau_member0"] = res["methods"][m]["tau"]
    results.write_npz(out / "sensing.npz", metadata=summary["metadata"], **arrays)
    if figures:
        results.save_figure(plots.sensing_figure(res), out / "sensing.png")
    return summary


def write_mismatch(
    res: dict[str, Any], cfg: config.Config, dtype, n: int, out: str | Path, figures: bool = True
) -> dict[str, Any]:
    """Write ``mismatch.json`` and (``figures``) ``mismatch.png`` of a :func:`mismatch_study`
    result into ``out``; returns the summary (``table_markdown`` included)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = mismatch_table(res)
    summary = {
        "settings": config.summary_settings(cfg, dtype, n=n, verify=cfg.montecarlo.verify.enabled),
        "spread_definition": "log-normal std = level for mass, volume, added mass and damping; "
        "CG offset std = level * |r_G| per axis; the controller keeps the nominal model",
        "compensation": res.get("compensation", "none"),
        "results": res["results"],
        "modes": res.get("modes", {}),
        "table_markdown": table,
        "metadata": results.run_metadata(cfg, cfg.mismatch.seed, dtype),
    }
    results.write_json(out / "mismatch.json", summary)
    if figures:
        results.save_figure(plots.mismatch_figure(res), out / "mismatch.png")
    return summary
