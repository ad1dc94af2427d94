"""The built-in config sections, in the order ``config show`` writes them, each one frozen dataclass
(:mod:`~auvjax.config.schema`): its fields carry the default, the doc and the checks.

Core sections first (``[vehicle]`` ... ``[settle]``: the paper's scenario, docs/paper.md), then the
realistic conditions (``[actuators]``, ``[current]``, ``[sensing]``, ``[mismatch]``, all off by
default). :func:`load_config` is the usual entry point.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from auvjax import (
    actuators,
    compensation,
    controller,
    integrators,
    kinematics,
    regions,
    sampling,
    schedules,
    sensing,
    vehicle,
)
from auvjax._toml import read_toml
from auvjax.config import realism, schema
from auvjax.config.schema import (
    PITCH_LIMIT,
    Config,
    Invalid,
    Rename,
    at_least,
    below,
    finite,
    flag,
    gain,
    integer,
    length,
    nonneg,
    number,
    one_of,
    pose,
    positive,
    sub,
    table,
    tables,
    text,
    vector,
)

PAPER_ETA_D = (8.0, 0.0, 5.0, 0.2, 0.15, 0.2)
PAPER_ETA0 = (1.5, 0.0, 1.0, 0.0, 0.0, 0.0)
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
#: Entries of the adaptive compensation's theta (and of its gains Gamma).
N_THETA = compensation.N_THETA
MAX_STEPS = schema.MAX_STEPS


@table(
    "Vehicle: a built-in preset (odin, remus100, ...) or a vehicle TOML file (file wins if set)."
)
class Vehicle:
    preset: str = text("odin", "built-in vehicle name")
    file: str = text(
        "", "path of a vehicle TOML file with a [vehicle] table; empty: use the preset"
    )

    def check(self):
        if not self.file:
            schema.checked("preset", one_of(tuple(vehicle.preset_names())), self.preset)


@table(
    "Velocity-free region-reaching controller (paper eqs. (13)-(14)); gains are a number or 6 "
    "values [x, y, z, phi, theta, psi].",
    renamed=(Rename("sigma", "leak_rate"),),
)
class Controller:
    law: str = text(
        "passive",
        "passive (tau = g - J^T u, Theorem 1's law) | printed (eq. (13) as printed) | "
        "measured (eq. (12) with measured velocity)",
        one_of(LAW_NAMES),
    )
    k_d: float = gain(300.0, "K_d, position feedback gain", positive)
    k_v: float = gain(400.0, "K_v, filtered-error feedback gain", positive)
    lam: float = gain(1.0, "Lambda, slope of tanh(Lambda eb), 1/m and 1/rad", positive)
    delta: float = gain(1.0, "Delta, slope of tanh(Delta eps)", positive)
    k_filt: float = gain(1.0, "K, the filter gain (the seed does not give it: 1)", positive)
    alpha: float = number(0.5, "filter pole factor alpha (eps' = -alpha K eps + K eb')", positive)
    k_nu: float = gain(100.0, "velocity gain of the 'measured' law only", positive)
    compensation: str = text(
        "none",
        "none (the nominal g(eta)) | integral (bounded integral of the position-error feedback) "
        "| adaptive (velocity-free estimate of theta = [W - B, r_G W - r_B B]; "
        "docs/compensation.md)",
        one_of(COMPENSATION_NAMES),
    )
    gamma: tuple = vector(
        (2000.0, 200.0, 200.0, 200.0),
        "adaptive: adaptation gains Gamma, 4 values [N/m, N m, N m, N m]",
        length(N_THETA),
        positive,
    )
    beta: float = number(
        0.025, "adaptive: weight of the pose-error term of the update, 1/s (>= 0)", nonneg
    )
    theta_bound: tuple = vector(
        (800.0, 50.0, 50.0, 50.0),
        "adaptive: half-widths of the projection box about the nominal theta, 4 values "
        "[N, N m, N m, N m]",
        length(N_THETA),
        positive,
    )
    leak_rate: float = number(
        0.0,
        "adaptive: leakage rate of the estimate towards the nominal theta, 1/s (>= 0; 0: no "
        "leakage, the law without it bit for bit; docs/compensation.md recommends a value)",
        nonneg,
    )
    leakage: str = text(
        "unexcited",
        "adaptive, leak_rate > 0: unexcited (leak only the combination of theta the target "
        "pose does not excite; no bias at the target) | full (every direction: "
        "sigma-modification, biased)",
        one_of(LEAKAGE_NAMES),
    )
    k_i: float = gain(
        20.0, "integral: gain K_i of iota' = K_i tanh(Lambda eb), N/s and N m/s", positive
    )
    iota_max: float = gain(
        (800.0, 800.0, 800.0, 50.0, 50.0, 50.0),
        "integral: anti-windup bound of |iota| per axis, N and N m",
        positive,
    )


@table(
    "Gain schedule (off by default; docs/schedules.md): K_d, K_v, lam, delta as piecewise-linear "
    "functions of the distance to the target (the position axes) and of the attitude error "
    "|eb[3:6]| (the attitude axes). A gain given here replaces [controller]'s constant; one left "
    "empty keeps it."
)
class Schedule:
    distance: tuple = vector(
        (0.0, 0.25, 0.75, 1.5, 3.0, 5.0, 8.0),
        "knots of the distance to the target, m, increasing from >= 0",
    )
    attitude: tuple = vector(
        (0.0, 0.025, 0.075, 0.15, 0.3, 0.5, 0.8),
        "knots of the attitude error, rad, increasing from >= 0 (as many as distance)",
    )
    k_d: tuple = vector(
        (),
        "K_d at the knots: 6 x K values axis by axis (x's K knots, then y's, ...); empty: not "
        "scheduled",
        positive,
    )
    k_v: tuple = vector((), "K_v at the knots, as k_d", positive)
    lam: tuple = vector((), "lam at the knots, as k_d", positive)
    delta: tuple = vector((), "delta at the knots, as k_d", positive)

    def check(self):
        kn = schedules.knot_table(self.distance, self.attitude)  # names schedule.<key>
        for name in schedules.SCHEDULED:
            v = getattr(self, name)
            if v and len(v) != kn.size:
                raise Invalid(
                    name,
                    f"expected {kn.size} values (6 axes x {kn.shape[1]} knots), got {len(v)}",
                )


@table("Regions about the target position (paper eqs. (6)-(11)) plus extra regions.")
class Regions:
    inner: str = text(
        "printed",
        "inner sphere: printed (eq. (9) as printed: attractive) | repulsive (as the text "
        "describes it)",
        one_of(INNER_NAMES),
    )
    k1: float = number(18.0, "gain of the outer sphere", nonneg)
    k2: float = number(9.4, "gain of the inner sphere", nonneg)
    r1: float = number(1.0, "radius of the outer sphere, m", positive)
    r2: float = number(1.0, "radius of the inner sphere, m", positive)
    extra: tuple = tables(
        'more regions, e.g. [{type = "sphere", center = [5, 0, 3], radius = 1.0, k = 5.0, '
        'mode = "repel"}, {type = "band", lo = 2.0, hi = 6.0, k = 5.0, axis = 2}, '
        '{type = "box", lo = [0, -5, 0], hi = [10, 5, 8], k = 5.0}]'
    )

    def check(self):
        for i, t in enumerate(self.extra):
            extra_region_args(f"extra[{i}]", t)


@table("Target pose (at rest).")
class Target:
    eta_d: tuple = vector(PAPER_ETA_D, "[x, y, z, phi, theta, psi], m and rad, NED", pose)


@table("Initial state of single runs (filter state chosen so that eps(0) = 0).")
class Initial:
    eta0: tuple = vector(PAPER_ETA0, "initial pose [x, y, z, phi, theta, psi], m and rad", pose)
    nu0: tuple = vector(
        (0.0,) * 6, "initial body velocity [u, v, w, p, q, r], m/s and rad/s", length(6), finite
    )


@table("Time integration.")
class Sim:
    dt: float = number(
        0.01, "fixed step, s (adaptive methods: the output step, integrated in substeps)", positive
    )
    t_final: float = number(60.0, "horizon, s (a multiple of dt)", positive)
    method: str = text(
        "rk4", "rk4 | euler (fixed step) | tsit5 | dopri5 (adaptive, diffrax)", one_of(METHOD_NAMES)
    )
    dtype: str = text("float32", "float32 | float64 (--x64 forces float64)", one_of(DTYPE_NAMES))
    save_every: int = integer(
        1, "store every n-th step of single runs (1: every step)", at_least(1)
    )
    attitude: str = text(
        "euler",
        "euler (the plant integrates ZYX Euler angles, the seed's model; singular at pitch "
        "+-pi/2) | quaternion (the plant integrates a unit quaternion, renormalised after every "
        "step; the controller reads the Euler angles derived from it)",
        one_of(ATTITUDE_NAMES),
    )
    rtol: float = number(
        integrators.DEFAULT_RTOL, "relative tolerance of the adaptive methods", positive
    )
    atol: float = number(
        integrators.DEFAULT_ATOL, "absolute tolerance of the adaptive methods", positive
    )

    @property
    def n_steps(self) -> int:
        """Integration steps, t_final / dt (a whole number, checked)."""
        return schema.whole_steps(self.t_final, self.dt, "t_final", "dt")

    def check(self):
        self.n_steps  # noqa: B018 - checks the step count


def _radius_to_distance(radius: Any) -> list:
    return [0.0, radius]


@table(
    "Monte-Carlo initial poses about the target, at rest with eps(0) = 0 (auvjax.sampling): the "
    "position at a distance in [lo, hi] m along a uniformly random direction, each Euler angle "
    "within angle rad; kind ball: uniform in the volume of that shell (a ball for lo = 0), the "
    "angles absolute; shell: the distance uniform, the angles about the target's.",
    renamed=(Rename("radius", "distance", _radius_to_distance),),
)
class Poses:
    distance: tuple = vector(
        (0.0, 10.0),
        "[lo, hi] distance of the start's position from the target, m",
        schema.interval,
        nonneg,
    )
    angle: float = number(
        0.5, "half-width of each Euler angle, rad", nonneg, below(PITCH_LIMIT, " rad (pi/2)")
    )
    kind: str = text(
        "ball",
        "ball (uniform in the volume, angles in [-angle, angle]) | shell (the distance uniform "
        "in [lo, hi], angles the target's +- angle)",
        one_of(sampling.KINDS),
    )


@table(
    "Verification of a Monte-Carlo batch: the members a fixed step cannot vouch for (V rose "
    "beyond tolerance, diverged, came near the Euler singularity, or turned too fast for the "
    "step) re-run with the adaptive tsit5 at tightening tolerances, in quaternion attitude when "
    "the singularity is a cause, until two tolerances agree."
)
class Verify:
    enabled: bool = flag(
        True,
        "verify suspect members and replace their results, in montecarlo and in the sensing "
        "and mismatch studies (false: off, for timing)",
    )
    pitch_margin: float = number(
        0.05, "flag a member whose |pitch| comes within this of pi/2, rad", positive
    )
    max_rotation: float = number(
        0.25, "flag a member whose largest angular speed times dt exceeds this, rad", positive
    )
    rtol: float = number(
        1e-4,
        "relative tolerance of the first re-run (each further one: a tenth; atol = rtol / 100)",
        positive,
    )
    levels: int = integer(
        3, "most re-runs per member (at least 2: confirmation takes two that agree)", at_least(2)
    )
    agree: float = number(
        1e-3,
        "two re-runs agree when their final positions are within this, m (and their settling "
        "times within 1.5 dt)",
        positive,
    )


@table(
    "Monte-Carlo batch.",
    renamed=(
        Rename("verify", "verify.enabled", when=lambda v: isinstance(v, bool)),
        *(
            Rename(f"verify_{k}", f"verify.{k}")
            for k in ("pitch_margin", "max_rotation", "rtol", "levels", "agree")
        ),
    ),
)
class Montecarlo:
    n: int = integer(1000, "number of initial poses", at_least(1))
    seed: int = integer(0, "random seed of the pose draw", at_least(0))
    chunk: int = integer(2000, "poses per jitted vmapped call (memory vs speed)", at_least(1))
    save_every: int = integer(
        25, "stored grid: every n-th step (the final time is always stored)", at_least(1)
    )
    verify: Verify = sub(Verify)


@table(
    "Basin of attraction (auvjax basin): the starts from which the closed loop settles. A "
    "direction is a unit vector u in the scaled start space [position offset (3), attitude "
    "offset (3), initial body velocity (6, with velocity = true)]; the start at distance s "
    "along it is eta_d + s [u_p, angle_per_m u_a] with nu0 = s [speed_per_m u_v, rate_per_m "
    "u_w]. Settled: not diverged, |pitch| < pi/2 at the start, and in the [settle] tolerance "
    "ball over the last `hold` seconds of sim.t_final."
)
class Basin:
    directions: int = integer(
        64, "number of directions, drawn uniformly on the sphere", at_least(1)
    )
    seed: int = integer(0, "seed of the direction and volume-sample draws", at_least(0))
    distance_max: float = number(
        200.0, "search range s_max: each direction's distance searched in [0, s_max], m", positive
    )
    angle_per_m: float = number(
        0.02, "attitude offset per unit distance, rad per m (0: attitude not searched)", nonneg
    )
    velocity: bool = flag(True, "search the initial velocity too (a 12- instead of 6-D space)")
    speed_per_m: float = number(0.05, "initial linear speed per unit distance, (m/s) per m", nonneg)
    rate_per_m: float = number(
        0.02, "initial angular rate per unit distance, (rad/s) per m", nonneg
    )
    hold: float = number(
        5.0, "settled: in the tolerance ball over the last `hold` s of the horizon", nonneg
    )
    bisection: int = integer(10, "bisection rounds (one batch rollout each)", at_least(1))
    newton: int = integer(
        2,
        "safeguarded Newton rounds on the smooth margin after the bisection (jax.jvp)",
        at_least(0),
    )
    confirm_margin: float = number(
        0.02,
        "confirmation: each finite critical distance s* re-simulated in float64 at (1 - margin) "
        "s* (must settle) and (1 + margin) s* (must not)",
        positive,
        below(1.0),
    )
    confirm_rounds: int = integer(
        12,
        "re-search after a failed confirmation: at most this many batch rollouts of the usual "
        "width (bisection points, confirmation pairs and, where every crossing seen failed, scan "
        "starts up to (1 + 2 confirm_margin) distance_max) looking for the nearest crossing that "
        "confirms; 0: confirm once, no re-search",
        at_least(0),
    )
    lyapunov_rounds: int = integer(
        7,
        "Lyapunov estimate: batch rollouts of the directions at s_max / 2^k, k = 1 .. this, so "
        "that small starts are simulated too",
        at_least(0),
    )
    samples: int = integer(
        256, "uniform samples in the search ball for the volume and the Lyapunov level", at_least(1)
    )
    section_grid: int = integer(
        12, "points per side of the x-z section (at the target attitude, at rest)", at_least(2)
    )
    section_rays: int = integer(
        16, "directions in the x-z section bisected with the others, for its boundary", at_least(0)
    )


@table(
    "Tolerances: settled = |position error| <= pos_tol and every |angle error| <= ang_tol from "
    "some time until the end. V check: an increase of V between steps counts when it exceeds "
    "v_rtol * max(V(0), 1) + v_ulps * eps * S, where eps is the float spacing at 1 of the dtype "
    "and S = sum(k_d / lam + k_v / (k_filt delta)) the scale of V's log-cosh terms (their "
    "rounding near the target)."
)
class Settle:
    pos_tol: float = number(0.1, "radius of the position tolerance ball, m", positive)
    ang_tol: float = number(0.05, "tolerance of each Euler-angle error, rad", positive)
    v_rtol32: float = number(1e-6, "relative V-increase tolerance in float32", positive)
    v_rtol64: float = number(1e-9, "relative V-increase tolerance in float64", positive)
    v_ulps: float = number(
        4.0, "rounding allowance of the log-cosh terms, in units of eps * S", positive
    )


def _limit(value) -> None:
    """Limits of |tau|: positive, inf for none."""
    if not all(v > 0 for v in schema._values(value)):  # also refuses NaN
        raise ValueError(f"limits must be positive (inf: none), got {schema._shown(value)}")


@table(
    "Actuators (off by default: the ideal force of the paper): per-axis saturation of tau, "
    "a thruster layout with pseudo-inverse allocation and limits, optional first-order lag."
)
class Actuators:
    saturation: str = text(
        "none",
        "none | clip (hard limit) | tanh (smooth, tau_max tanh(tau / tau_max))",
        one_of(actuators.SATURATIONS),
    )
    tau_max: float = gain(
        math.inf, "per-axis limit(s) of |tau|, N and N m (a number or 6 values)", _limit
    )
    thrusters: str = text(
        "", 'thruster layout: "" (none), a shipped name (odin) or a TOML file path'
    )
    thrust_max: float = number(
        0.0, "per-thruster limit |f| <= thrust_max, N (0: the layout's value)", nonneg
    )
    lag: bool = flag(False, "first-order thruster lag on/off (needs thrusters)")
    t_lag: float = number(0.0, "thruster time constant, s (0: the layout's value)", nonneg)


@table(
    "Ocean current in NED, irrotational (off by default: still water): constant mean plus an "
    "optional first-order Gauss-Markov drift.",
    renamed=(Rename("sigma", "drift_std"),),
)
class Current:
    velocity: tuple = vector(
        (0.0, 0.0, 0.0), "mean current [north, east, down], m/s", length(3), finite
    )
    drift_std: tuple = vector(
        (0.0, 0.0, 0.0),
        "stationary std of the Gauss-Markov drift per axis, m/s (0: constant current)",
        length(3),
        nonneg,
    )
    time_constant: float = number(60.0, "Gauss-Markov time constant, s", positive)


@table(
    "Pose sensing (off by default: exact pose every step): Gaussian noise, a sample every "
    "`period` steps with zero-order hold; the measured-velocity law's velocity from a noisy "
    "sensor or from finite differences of the noisy pose."
)
class Sensing:
    position_std: float = number(0.0, "std of the position noise, m (each NED axis)", nonneg)
    attitude_std: float = number(0.0, "std of the Euler-angle noise, rad", nonneg)
    velocity_std: float = number(
        0.0, "std of the linear-velocity sensor noise, m/s ('measured' law)", nonneg
    )
    angular_rate_std: float = number(
        0.0, "std of the angular-rate sensor noise, rad/s ('measured' law)", nonneg
    )
    period: int = integer(
        1, "integration steps between samples (sensor rate = 1 / (period * sim.dt))", at_least(1)
    )
    velocity: str = text(
        "sensor",
        "sensor (noisy velocity sensor) | difference (finite differences of the noisy pose)",
        one_of(sensing.VELOCITY_SOURCES),
    )
    seed: int = integer(0, "seed of the per-member noise keys", at_least(0))


@table(
    "Model mismatch (off by default): the plant's parameters differ from the nominal vehicle "
    "whose g(eta) the controller compensates. Fixed factors apply to every run; the log-normal "
    "spreads (*_std) are sampled by 'auvjax mismatch'. The mass factor scales the rigid body's "
    "mass and inertia together (the same shape, another density; auvjax.mismatch.perturb)."
)
class Mismatch:
    mass_scale: float = number(
        1.0, "plant mass and inertia factor (weight W with the mass)", positive
    )
    volume_scale: float = number(1.0, "plant displaced volume (and buoyancy B) factor", positive)
    added_mass_scale: float = number(1.0, "plant added-mass factor", positive)
    damping_scale: float = number(1.0, "plant damping factor (linear and quadratic)", positive)
    r_g_offset: tuple = vector((0.0, 0.0, 0.0), "plant CG offset [x, y, z], m", length(3), finite)
    mass_std: float = number(0.0, "log-normal spread of the mass factor", nonneg)
    volume_std: float = number(0.0, "log-normal spread of the volume factor", nonneg)
    r_g_std: float = number(0.0, "std of the CG offset per axis, m", nonneg)
    added_mass_std: float = number(0.0, "log-normal spread of the added-mass factor", nonneg)
    damping_std: float = number(0.0, "log-normal spread of the damping factor", nonneg)
    seed: int = integer(0, "seed of the parameter draw", at_least(0))


for _name, _cls, _apply in (
    ("vehicle", Vehicle, None),
    ("controller", Controller, None),
    ("schedule", Schedule, None),
    ("regions", Regions, None),
    ("target", Target, None),
    ("initial", Initial, None),
    ("sim", Sim, None),
    ("poses", Poses, None),
    ("montecarlo", Montecarlo, None),
    ("basin", Basin, None),
    ("settle", Settle, None),
    ("actuators", Actuators, realism.apply_actuators),
    ("current", Current, realism.apply_current),
    ("sensing", Sensing, realism.apply_sensing),
    ("mismatch", Mismatch, realism.apply_mismatch),
):
    schema.register(_name, _cls, _apply)


def n_steps(cfg: Mapping[str, Any]) -> int:
    """Number of integration steps of ``[sim]``, t_final / dt (a whole number)."""
    return cfg["sim"].n_steps


_EXTRA_KEYS = {
    "sphere": ({"center", "radius", "k"}, {"mode"}),
    "band": ({"lo", "hi", "k"}, {"axis"}),
    "box": ({"lo", "hi", "k"}, set()),
}


def extra_region_args(where: str, t: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
    """(kind, constructor arguments) of one table of ``regions.extra``; :class:`Invalid` naming
    ``where.key`` for what is wrong."""
    kind = t.get("type")
    if kind not in _EXTRA_KEYS:
        raise Invalid(f"{where}.type", f"expected one of {', '.join(_EXTRA_KEYS)}, got {kind!r}")
    required, optional = _EXTRA_KEYS[kind]
    keys = set(t) - {"type"}
    unknown = sorted(keys - required - optional)
    if unknown:
        raise Invalid(f"{where}.{unknown[0]}", f"unknown key for a {kind} region")
    missing = sorted(required - keys)
    if missing:
        raise Invalid(f"{where}.{missing[0]}", f"missing key for a {kind} region")
    args = {k: t[k] for k in keys}
    for k, val in args.items():
        _check_extra_value(where, kind, k, val)
    if args["k"] < 0:
        raise Invalid(f"{where}.k", f"must be non-negative, got {args['k']!r}")
    if kind == "sphere" and args["radius"] <= 0:
        raise Invalid(f"{where}.radius", f"must be positive, got {args['radius']!r}")
    lo, hi = args.get("lo"), args.get("hi")
    if lo is not None:
        pairs = zip(lo, hi, strict=True) if kind == "box" else [(lo, hi)]
        if not all(b > a for a, b in pairs):
            raise Invalid(f"{where}.hi", f"must exceed lo, got lo={lo!r}, hi={hi!r}")
    return kind, args


def _check_extra_value(where: str, kind: str, k: str, val: Any) -> None:
    if k == "mode":
        if val not in ("attract", "repel"):
            raise Invalid(f"{where}.mode", f"expected attract or repel, got {val!r}")
    elif k == "axis":
        if isinstance(val, bool) or val not in (0, 1, 2):
            raise Invalid(f"{where}.axis", f"expected 0, 1 or 2, got {val!r}")
    elif k == "center" or (kind == "box" and k in ("lo", "hi")):
        if not isinstance(val, list) or not all(schema._is_number(x) for x in val):
            raise Invalid(f"{where}.{k}", f"expected a list of 3 numbers, got {val!r}")
        if len(val) != 3 or not all(math.isfinite(x) for x in val):
            raise Invalid(f"{where}.{k}", f"expected 3 finite values, got {val!r}")
    elif not schema._is_number(val) or not math.isfinite(val):
        raise Invalid(f"{where}.{k}", f"expected a finite number, got {val!r}")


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


def builtin(name: str) -> Config:
    """A built-in config by name (see :data:`BUILTIN`)."""
    if name not in BUILTIN:
        raise ValueError(f"config: unknown built-in config {name!r} (known: {', '.join(BUILTIN)})")
    return load_config(BUILTIN[name][1])


def apply_overrides(cfg: Mapping[str, Any], overrides: Iterable[str]) -> Config:
    """``cfg`` with the ``--set`` strings (``section.key=value``, ``section.table.key=value``)
    merged in, all at once (a later one wins over an earlier one of the same key), so that only
    the config they make together is checked."""
    data: dict[str, Any] = {}
    for text_ in overrides:
        path, value = schema.parse_override(text_)
        data = schema.deep_merge(data, schema.nested(path, value))
    return schema.merge(cfg, data, "--set")


def load_config(
    path: str | Path | Mapping[str, Any] | None = None, overrides: Iterable[str] = ()
) -> Config:
    """The built-in defaults, then the file at ``path`` (or a mapping of tables), then
    ``overrides`` (strings ``section.key=value``), merged and validated."""
    cfg = schema.defaults()
    if path is not None:
        if isinstance(path, Mapping):
            data = path.to_dict() if isinstance(path, Config) else path
            cfg = schema.merge(cfg, data, "config")
        else:
            cfg = schema.merge(cfg, read_toml(path), str(path))
    return apply_overrides(cfg, overrides)


def config_from_args(
    args: Any, base: Mapping[str, Any] | None = None, over: Mapping[str, Any] | None = None
) -> Config:
    """The config of a command: ``base`` (or the defaults), ``--config FILE``, ``over`` (a
    command's own layer over the file, e.g. a preset), then ``--set``.

    args: the command's parsed arguments (``args.config``, a path or None; ``args.overrides``,
    the ``--set`` strings)."""
    cfg = load_config(base)
    if getattr(args, "config", None):
        cfg = schema.merge(cfg, read_toml(args.config), args.config)
    if over:
        cfg = schema.merge(cfg, over, "--preset")
    return apply_overrides(cfg, getattr(args, "overrides", ()) or ())
