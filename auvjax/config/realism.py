"""Parsers of the realistic-condition sections: ``[actuators]``, ``[sensing]``, ``[current]``,
``[mismatch]``. Each turns its section into the core object (through the core's validated
constructor) and has an ``apply_*`` hook that ``build_system`` calls; a section left at its
defaults leaves the system ideal, exactly as the paper's closed loop.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from auvjax import actuators, currents, mismatch, sensing
from auvjax.currents import Current
from auvjax.sensing import Sensor


def apply_actuators(section, system):
    """``[actuators]`` hook of :func:`~auvjax.config.build_system`: the system with its actuator."""
    sat, thr_name = section.saturation, section.thrusters
    # Every value is checked, also while the feature it belongs to is off.
    tau_max = np.asarray(section.tau_max, dtype=np.float64)
    if np.any(np.isnan(tau_max)) or np.any(tau_max <= 0):
        raise ValueError(f"actuators.tau_max: limits must be positive (inf: none), got {tau_max}")
    for key in ("thrust_max", "t_lag"):
        value = getattr(section, key)
        if not np.isfinite(value) or value < 0:
            raise ValueError(f"actuators.{key}: must be finite and >= 0, got {value!r}")
    finite = np.isfinite(tau_max)
    if sat == "none" and np.any(finite):
        raise ValueError(
            'actuators.tau_max: per-axis limits need actuators.saturation = "clip" or "tanh"'
        )
    if sat == "none" and not thr_name:
        if section.lag:
            raise ValueError("actuators.lag: thruster lag needs a layout (actuators.thrusters)")
        return system
    dtype = system.ctrl.eta_d.dtype
    thr = None
    if thr_name:
        f_max = section.thrust_max if section.thrust_max > 0 else None
        t_lag = section.t_lag if section.t_lag > 0 else None
        thr = actuators.load_thrusters(thr_name, dtype, f_max, t_lag)
    act = actuators.make_actuator(sat, section.tau_max, thr, section.lag, dtype)
    return dataclasses.replace(system, actuator=act)


def sensor_of(section, dtype: Any = None) -> Sensor | None:
    """The sensor of a ``[sensing]`` section, or None when it describes a perfect sensor
    (no noise, every step, velocity from a sensor)."""
    # Built first so that every key is validated even when the section describes a perfect sensor.
    sensor = sensing.make_sensor(
        section.position_std,
        section.attitude_std,
        section.velocity_std,
        section.angular_rate_std,
        section.period,
        section.velocity,
        dtype,
    )
    on = (
        any(getattr(section, k) > 0 for k in ("position_std", "attitude_std", "velocity_std"))
        or section.angular_rate_std > 0
        or section.period > 1
        or section.velocity != "sensor"
    )
    return sensor if on else None


def apply_sensing(section, system):
    """``[sensing]`` hook of :func:`~auvjax.config.build_system`."""
    sensor = sensor_of(section, system.ctrl.eta_d.dtype)
    return system if sensor is None else dataclasses.replace(system, sensor=sensor)


def current_of(section, dtype: Any = None) -> Current | None:
    """The current of a ``[current]`` section, or None for still water (zero mean, no drift)."""
    for key in ("velocity", "drift_std"):
        if len(getattr(section, key)) != 3:
            raise ValueError(f"current.{key}: expected 3 values [north, east, down], m/s")
    # Built first so that every key is validated even when the section describes still water.
    cur = currents.make_current(section.velocity, section.drift_std, section.time_constant, dtype)
    if not any(section.velocity) and not any(s > 0 for s in section.drift_std):
        return None
    return cur


def apply_current(section, system):
    """``[current]`` hook of :func:`~auvjax.config.build_system`."""
    cur = current_of(section, system.ctrl.eta_d.dtype)
    return system if cur is None else dataclasses.replace(system, current=cur)


def mismatch_of(section) -> mismatch.Mismatch:
    """A :class:`~auvjax.mismatch.Mismatch` from a ``[mismatch]`` section (ValueError names
    the key)."""
    fields = {f.name: getattr(section, f.name) for f in dataclasses.fields(section)}
    fields.pop("seed")
    return mismatch.Mismatch(**fields)


def apply_mismatch(section, system):
    """``[mismatch]`` hook: the plant gets the fixed perturbation, the controller keeps the
    nominal model. The spreads (``*_std``) are for the Monte-Carlo study only."""
    mm = mismatch_of(section)
    fixed = dataclasses.replace(mm, **{k: 0.0 for k in mismatch.STD_KEYS})
    if fixed.is_nominal:
        return system
    return dataclasses.replace(system, plant=mismatch.fixed_plant(system.model, mm))
