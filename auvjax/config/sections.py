"""The built-in config sections, in the order ``config show`` writes them, and their checks.

Core sections first (``[vehicle]`` ... ``[settle]``: the paper's scenario, docs/paper.md), then the
realistic conditions (``[actuators]``, ``[current]``, ``[sensing]``, ``[mismatch]``, all off by
default). :func:`validate` checks values beyond their types (choices, lengths, signs,
finiteness); :func:`load_config` is the usual entry point.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from auvjax import compensation, controller, integrators, kinematics, regions, vehicle
from auvjax._toml import read_toml
from auvjax.config import realism
from auvjax.config.schema import (
    PITCH_LIMIT,
    _check_choice,
    _check_finite,
    _check_len,
    _check_pose,
    _check_positive,
    _is_number,
    defaults,
    merge,
    parse_override,
    register_section,
)

PAPER_ETA_D = [8.0, 0.0, 5.0, 0.2, 0.15, 0.2]
PAPER_ETA0 = [1.5, 0.0, 1.0, 0.0, 0.0, 0.0]
#: Gain keys of ``[controller]`` that take a number or 6 values (``alpha`` is a scalar).
GAIN_NAMES = ("k_d", "k_v", "lam", "delta", "k_filt", "k_nu")
#: The mode names, defined once where each mode is implemented.
LAW_NAMES = controller.LAWS
COMPENSATION_NAMES = compensation.MODES
LEAKAGE_NAMES = compensation.LEAKAGES
INNER_NAMES = regions.INNER_FORMS
METHOD_NAMES = integrators.METHODS
ATTITUDE_NAMES = kinematics.ATTITUDES
DTYPE_NAMES = ("float32", "float64")

register_section(
    "vehicle",
    {"preset": "odin", "file": ""},
    "Vehicle: a built-in preset (odin, remus100, ...) or a vehicle TOML file (file wins if set).",
    key_docs={
        "preset": "built-in vehicle name",
        "file": "path of a vehicle TOML file with a [vehicle] table; empty: use the preset",
    },
)
register_section(
    "controller",
    {
        "law": "passive",
        "k_d": 300.0,
        "k_v": 400.0,
        "lam": 1.0,
        "delta": 1.0,
        "k_filt": 1.0,
        "alpha": 0.5,
        "k_nu": 100.0,
        "compensation": "none",
        "gamma": [2000.0, 200.0, 200.0, 200.0],
        "beta": 0.025,
        "theta_bound": [800.0, 50.0, 50.0, 50.0],
        "sigma": 0.0,
        "leakage": "unexcited",
        "k_i": 20.0,
        "iota_max": [800.0, 800.0, 800.0, 50.0, 50.0, 50.0],
    },
    "Velocity-free region-reaching controller (paper eqs. (13)-(14)); gains are a number or 6 "
    "values [x, y, z, phi, theta, psi].",
    kinds={**{k: "gain" for k in GAIN_NAMES}, "k_i": "gain", "iota_max": "gain"},
    key_docs={
        "law": "passive (tau = g - J^T u, Theorem 1's law) | printed (eq. (13) as printed) | "
        "measured (eq. (12) with measured velocity)",
        "k_d": "K_d, position feedback gain",
        "k_v": "K_v, filtered-error feedback gain",
        "lam": "Lambda, slope of tanh(Lambda eb), 1/m and 1/rad",
        "delta": "Delta, slope of tanh(Delta eps)",
        "k_filt": "K, the filter gain (the seed does not give it: 1)",
        "alpha": "filter pole factor alpha (eps' = -alpha K eps + K eb')",
        "k_nu": "velocity gain of the 'measured' law only",
        "compensation": "none (the nominal g(eta)) | integral (bounded integral of the "
        "position-error feedback) | adaptive (velocity-free estimate of theta = [W - B, "
        "r_G W - r_B B]; docs/compensation.md)",
        "gamma": "adaptive: adaptation gains Gamma, 4 values [N/m, N m, N m, N m]",
        "beta": "adaptive: weight of the pose-error term of the update, 1/s (>= 0)",
        "theta_bound": "adaptive: half-widths of the projection box about the nominal theta, "
        "4 values [N, N m, N m, N m]",
        "sigma": "adaptive: leakage rate of the estimate towards the nominal theta, 1/s (>= 0; "
        "0: no leakage, the law without it bit for bit; docs/compensation.md recommends a value)",
        "leakage": "adaptive, sigma > 0: unexcited (leak only the combination of theta the "
        "target pose does not excite; no bias at the target) | full (every direction: "
        "sigma-modification, biased)",
        "k_i": "integral: gain K_i of iota' = K_i tanh(Lambda eb), N/s and N m/s",
        "iota_max": "integral: anti-windup bound of |iota| per axis, N and N m",
    },
)
register_section(
    "regions",
    {"inner": "printed", "k1": 18.0, "k2": 9.4, "r1": 1.0, "r2": 1.0, "extra": []},
    "Regions about the target position (paper eqs. (6)-(11)) plus extra regions.",
    kinds={"extra": "tables"},
    key_docs={
        "inner": "inner sphere: printed (eq. (9) as printed: attractive) | repulsive (as the "
        "text describes it)",
        "k1": "gain of the outer sphere",
        "k2": "gain of the inner sphere",
        "r1": "radius of the outer sphere, m",
        "r2": "radius of the inner sphere, m",
        "extra": 'more regions, e.g. [{type = "sphere", center = [5, 0, 3], radius = 1.0, '
        'k = 5.0, mode = "repel"}, {type = "band", lo = 2.0, hi = 6.0, k = 5.0, axis = 2}, '
        '{type = "box", lo = [0, -5, 0], hi = [10, 5, 8], k = 5.0}]',
    },
)
register_section(
    "target",
    {"eta_d": list(PAPER_ETA_D)},
    "Target pose (at rest).",
    key_docs={"eta_d": "[x, y, z, phi, theta, psi], m and rad, NED"},
)
register_section(
    "initial",
    {"eta0": list(PAPER_ETA0), "nu0": [0.0] * 6},
    "Initial state of single runs (filter state chosen so that eps(0) = 0).",
    key_docs={
        "eta0": "initial pose [x, y, z, phi, theta, psi], m and rad",
        "nu0": "initial body velocity [u, v, w, p, q, r], m/s and rad/s",
    },
)
register_section(
    "sim",
    {
        "dt": 0.01,
        "t_final": 60.0,
        "method": "rk4",
        "dtype": "float32",
        "save_every": 1,
        "attitude": "euler",
        "rtol": integrators.DEFAULT_RTOL,
        "atol": integrators.DEFAULT_ATOL,
    },
    "Time integration.",
    key_docs={
        "dt": "fixed step, s (adaptive methods: the output step, integrated in substeps)",
        "t_final": "horizon, s (a multiple of dt)",
        "method": "rk4 | euler (fixed step) | tsit5 | dopri5 (adaptive, diffrax)",
        "dtype": "float32 | float64 (--x64 forces float64)",
        "save_every": "store every n-th step of single runs (1: every step)",
        "attitude": "euler (the plant integrates ZYX Euler angles, the seed's model; singular "
        "at pitch +-pi/2) | quaternion (the plant integrates a unit quaternion, renormalised "
        "after every step; the controller reads the Euler angles derived from it)",
        "rtol": "relative tolerance of the adaptive methods",
        "atol": "absolute tolerance of the adaptive methods",
    },
)
register_section(
    "poses",
    {"radius": 10.0, "angle": 0.5},
    "Monte-Carlo initial poses: positions uniform in the ball of `radius` about the target "
    "position, each Euler angle uniform in [-angle, angle]; at rest, eps(0) = 0.",
    key_docs={"radius": "ball radius, m", "angle": "half-width of each Euler angle, rad"},
)
register_section(
    "montecarlo",
    {
        "n": 1000,
        "seed": 0,
        "chunk": 2000,
        "save_every": 25,
        "verify": True,
        "verify_pitch_margin": 0.05,
        "verify_max_rotation": 0.25,
        "verify_rtol": 1e-4,
        "verify_levels": 3,
        "verify_agree": 1e-3,
    },
    "Monte-Carlo batch. Verification re-runs the members a fixed step cannot vouch for (V rose "
    "beyond tolerance, diverged, came near the Euler singularity, or turned too fast for the "
    "step) with the adaptive tsit5 at tightening tolerances, in quaternion attitude when the "
    "singularity is a cause, until two tolerances agree.",
    key_docs={
        "n": "number of initial poses",
        "seed": "random seed of the pose draw",
        "chunk": "poses per jitted vmapped call (memory vs speed)",
        "save_every": "stored grid: every n-th step (the final time is always stored)",
        "verify": "verify suspect members and replace their results, here and in the sensing and "
        "mismatch studies (false: off, for timing)",
        "verify_pitch_margin": "flag a member whose |pitch| comes within this of pi/2, rad",
        "verify_max_rotation": "flag a member whose largest angular speed times dt exceeds this, "
        "rad",
        "verify_rtol": "relative tolerance of the first re-run (each further one: a tenth; "
        "atol = rtol / 100)",
        "verify_levels": "most re-runs per member (at least 2: confirmation takes two that agree)",
        "verify_agree": "two re-runs agree when their final positions are within this, m (and "
        "their settling times within 1.5 dt)",
    },
)
register_section(
    "settle",
    {"pos_tol": 0.1, "ang_tol": 0.05, "v_rtol32": 1e-6, "v_rtol64": 1e-9, "v_ulps": 4.0},
    "Tolerances: settled = |position error| <= pos_tol and every |angle error| <= ang_tol from "
    "some time until the end. V check: an increase of V between steps counts when it exceeds "
    "v_rtol * max(V(0), 1) + v_ulps * eps * S, where eps is the float spacing at 1 of the dtype "
    "and S = sum(k_d / lam + k_v / (k_filt delta)) the scale of V's log-cosh terms (their "
    "rounding near the target).",
    key_docs={
        "pos_tol": "radius of the position tolerance ball, m",
        "ang_tol": "tolerance of each Euler-angle error, rad",
        "v_rtol32": "relative V-increase tolerance in float32",
        "v_rtol64": "relative V-increase tolerance in float64",
        "v_ulps": "rounding allowance of the log-cosh terms, in units of eps * S",
    },
)


register_section(
    "actuators",
    {
        "saturation": "none",
        "tau_max": math.inf,
        "thrusters": "",
        "thrust_max": 0.0,
        "lag": False,
        "t_lag": 0.0,
    },
    "Actuators (off by default: the ideal force of the paper): per-axis saturation of tau, "
    "a thruster layout with pseudo-inverse allocation and limits, optional first-order lag.",
    realism.apply_actuators,
    kinds={"tau_max": "gain"},
    key_docs={
        "saturation": "none | clip (hard limit) | tanh (smooth, tau_max tanh(tau / tau_max))",
        "tau_max": "per-axis limit(s) of |tau|, N and N m (a number or 6 values)",
        "thrusters": 'thruster layout: "" (none), a shipped name (odin) or a TOML file path',
        "thrust_max": "per-thruster limit |f| <= thrust_max, N (0: the layout's value)",
        "lag": "first-order thruster lag on/off (needs thrusters)",
        "t_lag": "thruster time constant, s (0: the layout's value)",
    },
)

register_section(
    "current",
    {"velocity": [0.0, 0.0, 0.0], "sigma": [0.0, 0.0, 0.0], "time_constant": 60.0},
    "Ocean current in NED, irrotational (off by default: still water): constant mean plus an "
    "optional first-order Gauss-Markov drift.",
    realism.apply_current,
    key_docs={
        "velocity": "mean current [north, east, down], m/s",
        "sigma": "stationary std of the Gauss-Markov drift per axis, m/s (0: constant current)",
        "time_constant": "Gauss-Markov time constant, s",
    },
)

register_section(
    "sensing",
    {
        "position_std": 0.0,
        "attitude_std": 0.0,
        "velocity_std": 0.0,
        "angular_rate_std": 0.0,
        "period": 1,
        "velocity": "sensor",
        "seed": 0,
    },
    "Pose sensing (off by default: exact pose every step): Gaussian noise, a sample every "
    "`period` steps with zero-order hold; the measured-velocity law's velocity from a noisy "
    "sensor or from finite differences of the noisy pose.",
    realism.apply_sensing,
    key_docs={
        "position_std": "std of the position noise, m (each NED axis)",
        "attitude_std": "std of the Euler-angle noise, rad",
        "velocity_std": "std of the linear-velocity sensor noise, m/s ('measured' law)",
        "angular_rate_std": "std of the angular-rate sensor noise, rad/s ('measured' law)",
        "period": "integration steps between samples (sensor rate = 1 / (period * sim.dt))",
        "velocity": "sensor (noisy velocity sensor) | difference (finite differences of the "
        "noisy pose)",
        "seed": "seed of the per-member noise keys",
    },
)

register_section(
    "mismatch",
    {
        "mass_scale": 1.0,
        "volume_scale": 1.0,
        "added_mass_scale": 1.0,
        "damping_scale": 1.0,
        "r_g_offset": [0.0, 0.0, 0.0],
        "mass_std": 0.0,
        "volume_std": 0.0,
        "r_g_std": 0.0,
        "added_mass_std": 0.0,
        "damping_std": 0.0,
        "seed": 0,
    },
    "Model mismatch (off by default): the plant's parameters differ from the nominal vehicle "
    "whose g(eta) the controller compensates. Fixed factors apply to every run; the log-normal "
    "spreads (*_std) are sampled by 'auvjax mismatch'.",
    realism.apply_mismatch,
    key_docs={
        "mass_scale": "plant mass (and weight W) factor",
        "volume_scale": "plant displaced volume (and buoyancy B) factor",
        "added_mass_scale": "plant added-mass factor",
        "damping_scale": "plant damping factor (linear and quadratic)",
        "r_g_offset": "plant CG offset [x, y, z], m",
        "mass_std": "log-normal spread of the mass factor",
        "volume_std": "log-normal spread of the volume factor",
        "r_g_std": "std of the CG offset per axis, m",
        "added_mass_std": "log-normal spread of the added-mass factor",
        "damping_std": "log-normal spread of the damping factor",
        "seed": "seed of the parameter draw",
    },
)


def validate(cfg: Mapping[str, Mapping[str, Any]]) -> None:
    """Value checks of the core sections beyond types (choices, lengths, signs, finiteness)."""
    v = cfg["vehicle"]
    if not v["file"]:
        _check_choice("vehicle.preset", v["preset"], tuple(vehicle.preset_names()))
    c = cfg["controller"]
    _check_choice("controller.law", c["law"], LAW_NAMES)
    for k in (*GAIN_NAMES, "alpha", "k_i", "iota_max"):
        _check_positive(f"controller.{k}", c[k])
    _check_choice("controller.compensation", c["compensation"], COMPENSATION_NAMES)
    for k in ("gamma", "theta_bound"):
        _check_len(f"controller.{k}", c[k], compensation.N_THETA)
        _check_positive(f"controller.{k}", c[k])
    _check_positive("controller.beta", c["beta"], strict=False)
    _check_positive("controller.sigma", c["sigma"], strict=False)
    _check_choice("controller.leakage", c["leakage"], LEAKAGE_NAMES)
    r = cfg["regions"]
    _check_choice("regions.inner", r["inner"], INNER_NAMES)
    for k in ("r1", "r2"):
        _check_positive(f"regions.{k}", r[k])
    for k in ("k1", "k2"):
        _check_positive(f"regions.{k}", r[k], strict=False)
    for i, table in enumerate(r["extra"]):
        _extra_region_args(f"regions.extra[{i}]", table)
    _check_pose("target.eta_d", cfg["target"]["eta_d"])
    _check_pose("initial.eta0", cfg["initial"]["eta0"])
    _check_len("initial.nu0", cfg["initial"]["nu0"], 6)
    _check_finite("initial.nu0", cfg["initial"]["nu0"])
    s = cfg["sim"]
    _check_positive("sim.dt", s["dt"])
    _check_positive("sim.t_final", s["t_final"])
    _check_choice("sim.method", s["method"], METHOD_NAMES)
    _check_choice("sim.dtype", s["dtype"], DTYPE_NAMES)
    _check_choice("sim.attitude", s["attitude"], ATTITUDE_NAMES)
    _check_positive("sim.rtol", s["rtol"])
    _check_positive("sim.atol", s["atol"])
    if s["save_every"] < 1:
        raise ValueError(f"sim.save_every: must be >= 1, got {s['save_every']}")
    n_steps(cfg)
    p = cfg["poses"]
    _check_positive("poses.radius", p["radius"], strict=False)
    _check_positive("poses.angle", p["angle"], strict=False)
    if p["angle"] >= PITCH_LIMIT:
        raise ValueError(f"poses.angle: must be below {PITCH_LIMIT:.4f} rad, got {p['angle']!r}")
    m = cfg["montecarlo"]
    for k in ("n", "chunk", "save_every"):
        if m[k] < 1:
            raise ValueError(f"montecarlo.{k}: must be >= 1, got {m[k]}")
    if m["seed"] < 0:
        raise ValueError(f"montecarlo.seed: must be >= 0, got {m['seed']}")
    for k in ("verify_pitch_margin", "verify_max_rotation", "verify_rtol", "verify_agree"):
        _check_positive(f"montecarlo.{k}", m[k])
    if m["verify_levels"] < 2:
        raise ValueError(f"montecarlo.verify_levels: must be >= 2, got {m['verify_levels']}")
    for k in ("pos_tol", "ang_tol", "v_rtol32", "v_rtol64", "v_ulps"):
        _check_positive(f"settle.{k}", cfg["settle"][k])


#: Most integration steps of one run.
MAX_STEPS = 2**31 - 1


def n_steps(cfg: Mapping[str, Any]) -> int:
    """Number of integration steps, t_final / dt, which must be a whole number."""
    dt, t_final = cfg["sim"]["dt"], cfg["sim"]["t_final"]
    if not t_final / dt <= MAX_STEPS:  # also inf: the scan's step count must fit an int32
        raise ValueError(f"sim.dt: {dt} gives more than {MAX_STEPS} steps up to sim.t_final")
    n = round(t_final / dt)
    if n < 1 or abs(n * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ValueError(
            f"sim.t_final: must be a whole number of steps sim.dt ({dt}), got {t_final}"
        )
    return n


_EXTRA_KEYS = {
    "sphere": ({"center", "radius", "k"}, {"mode"}),
    "band": ({"lo", "hi", "k"}, {"axis"}),
    "box": ({"lo", "hi", "k"}, set()),
}


def _extra_region_args(where: str, table: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
    kind = table.get("type")
    if kind not in _EXTRA_KEYS:
        raise ValueError(f"{where}.type: expected one of {', '.join(_EXTRA_KEYS)}, got {kind!r}")
    required, optional = _EXTRA_KEYS[kind]
    keys = set(table) - {"type"}
    unknown = sorted(keys - required - optional)
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown key for a {kind} region")
    missing = sorted(required - keys)
    if missing:
        raise ValueError(f"{where}.{missing[0]}: missing key for a {kind} region")
    args = {k: table[k] for k in keys}
    for k, val in args.items():
        if k == "mode":
            _check_choice(f"{where}.mode", val, ("attract", "repel"))
        elif k == "axis":
            if isinstance(val, bool) or val not in (0, 1, 2):
                raise ValueError(f"{where}.axis: expected 0, 1 or 2, got {val!r}")
        elif k in ("center",) or (kind == "box" and k in ("lo", "hi")):
            if not isinstance(val, list) or not all(_is_number(x) for x in val):
                raise ValueError(f"{where}.{k}: expected a list of 3 numbers, got {val!r}")
            _check_len(f"{where}.{k}", val, 3)
            _check_finite(f"{where}.{k}", val)
        else:
            if not _is_number(val):
                raise ValueError(f"{where}.{k}: expected a number, got {val!r}")
            _check_finite(f"{where}.{k}", val)
    _check_positive(f"{where}.k", args["k"], strict=False)
    if kind == "sphere":
        _check_positive(f"{where}.radius", args["radius"])
    lo, hi = args.get("lo"), args.get("hi")
    if lo is not None and not all(
        b > a
        for a, b in zip(lo if kind == "box" else [lo], hi if kind == "box" else [hi], strict=True)
    ):
        raise ValueError(f"{where}.hi: must exceed lo, got lo={lo!r}, hi={hi!r}")
    return kind, args


#: Built-in scenarios: name -> (description, overrides of the defaults).
BUILTIN: dict[str, tuple[str, dict[str, dict[str, Any]]]] = {
    "paper": ("the paper's scenario (docs/paper.md), the default", {}),
    "paper-repulsive": (
        "the paper's scenario with the inner region repulsive, as the seed's text describes it",
        {"regions": {"inner": "repulsive"}},
    ),
    "paper-printed-law": (
        "the paper's scenario under control law eq. (13) exactly as printed",
        {"controller": {"law": "printed"}},
    ),
}


def builtin(name: str) -> dict[str, dict[str, Any]]:
    """A built-in config by name (see :data:`BUILTIN`)."""
    if name not in BUILTIN:
        raise ValueError(f"config: unknown built-in config {name!r} (known: {', '.join(BUILTIN)})")
    return load_config(BUILTIN[name][1])


def load_config(
    path: str | Path | Mapping[str, Any] | None = None, overrides: Iterable[str] = ()
) -> dict[str, dict[str, Any]]:
    """The built-in defaults, then the file at ``path`` (or a mapping), then ``overrides``
    (strings ``section.key=value``), merged and validated. Returns a new nested dict."""
    cfg = defaults()
    if path is not None:
        if isinstance(path, Mapping):
            cfg = merge(cfg, path, "config")
        else:
            cfg = merge(cfg, read_toml(path), str(path))
    for text in overrides:
        section, key, value = parse_override(text)
        cfg = merge(cfg, {section: {key: value}}, "--set")
    validate(cfg)
    return cfg


def config_from_args(args: Any, base: Mapping[str, Any] | None = None) -> dict:
    """The config of a command: ``base`` (or the defaults), ``--config FILE``, then ``--set``.

    args: the command's parsed arguments (``args.config``, a path or None; ``args.overrides``,
    the ``--set`` strings)."""
    cfg = load_config(base) if base is not None else load_config()
    if getattr(args, "config", None):
        cfg = merge(cfg, read_toml(args.config), args.config)
    for text in getattr(args, "overrides", ()) or ():
        section, key, value = parse_override(text)
        cfg = merge(cfg, {section: {key: value}}, "--set")
    validate(cfg)
    return cfg
