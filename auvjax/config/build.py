"""From a validated config to the objects it describes: the closed loop, its dtype, the initial
pose, and the monitors and tolerances of its ``[settle]`` section.

:func:`build_system` is the one place where a config becomes a
:class:`~auvjax.closed_loop.System`: the core sections build the plant and the controller, then
every registered section's ``apply`` hook runs in registration order.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import compensation, controller, integrators, regions, schedules, vehicle
from auvjax.analysis import monitors
from auvjax.closed_loop import make_system
from auvjax.config.schema import Config, sections, to_table
from auvjax.config.sections import GAIN_NAMES, extra_region_args
from auvjax.rollouts import Monitor, Sim


def dtype_of(cfg: Config, x64: bool = False):
    """The float dtype of a run: float64 if ``x64`` or ``sim.dtype = "float64"`` (which then
    switches JAX to 64-bit), else float32."""
    if x64 or cfg.sim.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
        return jnp.float64
    return jnp.float32


def _prefixed(where: str, fn: Callable[[], Any], sep: str = ": ") -> Any:
    """Run ``fn``; a ValueError gets ``where`` in front, so the message names the config key."""
    try:
        return fn()
    except ValueError as e:
        msg = str(e)
        raise ValueError(msg if msg.startswith(where) else f"{where}{sep}{msg}") from None


def build_vehicle(cfg: Config, dtype=None):
    """The plant of ``cfg.vehicle``."""
    v = cfg.vehicle
    if v.file:
        return _prefixed(
            f"vehicle.file ({v.file})", lambda: vehicle.load_vehicle_toml(v.file, dtype)
        )
    return _prefixed("vehicle.preset", lambda: vehicle.preset(v.preset, dtype))


def build_regions(cfg: Config, dtype=None) -> tuple:
    """The paper's two spheres about the target plus ``regions.extra``."""
    r = cfg.regions
    out = list(
        regions.paper_regions(
            cfg.target.eta_d, k1=r.k1, k2=r.k2, r1=r.r1, r2=r.r2, inner=r.inner, dtype=dtype
        )
    )
    for i, table in enumerate(r.extra):
        where = f"regions.extra[{i}]"
        kind, args = extra_region_args(where, table)
        make = {"sphere": regions.sphere, "band": regions.band, "box": regions.box}[kind]
        made = _prefixed(where, lambda make=make, args=args: make(**args, dtype=dtype), sep=".")
        out.extend(made if isinstance(made, tuple) else (made,))
    return tuple(out)


def build_controller(cfg: Config, dtype=None):
    """The controller of ``cfg.controller`` with the regions and the target."""
    c = cfg.controller
    gains = _prefixed(
        "controller",
        lambda: controller.make_gains(
            **{k: getattr(c, k) for k in (*GAIN_NAMES, "alpha")}, dtype=dtype
        ),
        sep=".",
    )
    region_set = build_regions(cfg, dtype)
    comp = _prefixed(
        "controller",
        lambda: compensation.make_compensation(
            c.compensation,
            **{k: getattr(c, k) for k in ("gamma", "beta", "theta_bound", "k_i", "iota_max")},
            sigma=c.leak_rate,
            leakage=c.leakage,
            dtype=dtype,
        ),
        sep=".",
    )
    sched = schedule_of(cfg["schedule"], dtype)
    return _prefixed(
        "controller",
        lambda: controller.make_controller(
            gains, region_set, cfg.target.eta_d, c.law, dtype, comp, sched
        ),
    )


def schedule_of(section, dtype=None):
    """The :class:`auvjax.schedules.Schedule` of a ``[schedule]`` table, None if it schedules no
    gain."""
    given = {n: getattr(section, n) for n in schedules.SCHEDULED if getattr(section, n)}
    if not given:
        return None
    kn = schedules.knot_table(section.distance, section.attitude)
    vals = {n: np.reshape(v, kn.shape) for n, v in given.items()}
    return _prefixed("schedule", lambda: schedules.make_schedule(kn, dtype, **vals), sep=".")


def build_system(cfg: Config, dtype=None):
    """The closed loop the config describes, then every registered section's ``apply`` hook."""
    plant = build_vehicle(cfg, dtype)
    system = make_system(plant, build_controller(cfg, dtype), attitude=cfg.sim.attitude)
    for name, sec in sections().items():
        if sec.apply is not None:
            system = _prefixed(
                name, lambda sec=sec, name=name, system=system: sec.apply(cfg[name], system)
            )
    return system


def sim_of(cfg: Config, **fields: Any) -> Sim:
    """The rollouts' :class:`~auvjax.rollouts.Sim` of ``cfg.sim`` (integrator, tolerances, save
    interval), ``fields`` replacing any of its fields (a batch's own save interval, say)."""
    s = cfg.sim
    base = dict(method=s.method, rtol=s.rtol, atol=s.atol, save_every=s.save_every)
    return Sim(**{**base, **fields})


def initial_pose(cfg: Config):
    """(eta0, nu0) of single runs as float64 NumPy arrays (validated with the config)."""
    return np.asarray(cfg.initial.eta0, float), np.asarray(cfg.initial.nu0, float)


def summary_settings(cfg: Config, dtype: Any, **extra: Any) -> dict[str, Any]:
    """The settings block of a batch command's ``summary.json``: vehicle, controller (and its
    gain schedule, where it has one), target, pose distribution, time integration, dtype and
    settling tolerances, plus ``extra``."""
    sim = cfg.sim
    settings = {
        "vehicle": to_table(cfg.vehicle),
        "controller": to_table(cfg.controller),
        **(
            {"schedule": to_table(cfg["schedule"])}
            if any(getattr(cfg["schedule"], n) for n in schedules.SCHEDULED)
            else {}
        ),
        "target": to_table(cfg.target),
        "poses": to_table(cfg.poses),
        "dt": sim.dt,
        "t_final": sim.t_final,
        "method": sim.method,
        "dtype": str(np.dtype(dtype)),
        "attitude": sim.attitude,
    }
    if integrators.is_adaptive(sim.method):
        settings.update(rtol=sim.rtol, atol=sim.atol)
    settings.update(extra)
    settings["settle"] = to_table(cfg.settle)
    return settings


def settling_monitors(cfg: Config, dtype) -> tuple[Monitor, Monitor]:
    """(settle monitor, V-check monitor) with the tolerances of ``cfg.settle``."""
    st, rg = cfg.settle, cfg.regions
    rtol, atol = v_tolerances_of(cfg, dtype)
    return (
        monitors.settle_monitor(
            tuple(cfg.target.eta_d), st.pos_tol, st.ang_tol, rg.r1, rg.r2, rg.inner
        ),
        monitors.v_check_monitor(rtol, atol),
    )


def monitor_spec(cfg: Config, dtype, extra: tuple = ()) -> monitors.MonitorSpec:
    """The :class:`~auvjax.analysis.monitors.MonitorSpec` of ``cfg`` for ``dtype`` (``extra``:
    monitors after the settling and V-check ones)."""
    st, rg = cfg.settle, cfg.regions
    is64 = np.dtype(dtype) == np.float64
    return monitors.MonitorSpec(
        settle=(tuple(cfg.target.eta_d), st.pos_tol, st.ang_tol, rg.r1, rg.r2, rg.inner),
        v_rtol=float(st.v_rtol64 if is64 else st.v_rtol32),
        v_atol_per_scale=float(st.v_ulps * np.finfo(np.dtype(dtype)).eps),
        extra=tuple(extra),
    )


def v_tolerances_of(cfg: Config, dtype) -> tuple[float, float]:
    """(v_rtol, v_atol) of the V check for ``dtype`` (see :mod:`auvjax.analysis.statistics`)."""
    st, c, sc = cfg.settle, cfg.controller, cfg["schedule"]
    is64 = np.dtype(dtype) == np.float64
    rtol = st.v_rtol64 if is64 else st.v_rtol32
    # a scheduled gain at its largest (k_d, k_v) or smallest (lam, delta) knot value: a bound on
    # the size of V's log-cosh terms along the run
    pick = {"k_d": np.max, "k_v": np.max, "lam": np.min, "delta": np.min}
    g = {
        k: pick[k](np.reshape(getattr(sc, k), (6, -1)), axis=1)
        if k in pick and getattr(sc, k)
        else np.broadcast_to(np.asarray(getattr(c, k), float), (6,))
        for k in ("k_d", "lam", "k_v", "delta", "k_filt")
    }
    scale = float(np.sum(g["k_d"] / g["lam"]) + np.sum(g["k_v"] / (g["k_filt"] * g["delta"])))
    return rtol, float(st.v_ulps * np.finfo(np.dtype(dtype)).eps * scale)


def v_rule(cfg: Config, dtype) -> str:
    """The V-check rule in words, with the numbers used."""
    rtol, atol = v_tolerances_of(cfg, dtype)
    rule = f"V(k+1) - V(k) <= {rtol:g} * max(V(0), 1) + {atol:.3g} between consecutive steps"
    if any(getattr(cfg["schedule"], n) for n in schedules.SCHEDULED):
        rule += ", less what the scheduled gains' change allows (docs/schedules.md)"
    return rule
