"""Actuators: per-axis force/torque limits, thruster allocation and first-order thruster lag.

The controller commands a generalised force ``tau_cmd`` (6,) in the body frame. An
:class:`Actuator` turns it into the force that really acts on the vehicle:

1. per-axis saturation ``|tau_i| <= tau_max_i``: a hard clip, or the smooth ``tau_max tanh(tau /
   tau_max)`` (differentiable everywhere with a non-zero slope, for gradient tuning);
2. optionally a thruster set: the allocation matrix ``B`` (6, n) maps thrusts ``f`` (n,) to
   ``tau = B f`` (Fossen (2021) Sec. 11.2); ``f`` is found by the redistributed pseudo-inverse
   (Durham's "redistributed pseudoinverse", see Bodson (2002), "Evaluation of optimization methods
   for control allocation", J. Guid. Control Dyn. 25(4)): ``f = B^+ tau``; thrusters that exceed
   their limits are fixed at the limit and the remainder of ``tau`` is shared among the others;
   a final clip guarantees every limit holds exactly;
3. optionally first-order thruster lag ``f' = (f_cmd - f) / t_lag`` (a continuous state of the
   closed loop, integrated with the rest).

``None`` for an actuator means "ideal": ``tau = tau_cmd`` (the paper's assumption).
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any, Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

Saturation = Literal["none", "clip", "tanh"]
SATURATIONS = get_args(Saturation)

THRUSTER_DIR = Path(__file__).parent / "presets" / "thrusters"

#: Damping of the least-squares re-solve among the unsaturated thrusters, relative to the size of
#: B B^T, as a power of the float spacing (sqrt(eps): 3e-4 in float32, 1.5e-8 in float64): keeps
#: the solve regular when the free thrusters no longer span all six axes.
REDISTRIBUTE_DAMPING_POWER = 0.5


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Thrusters:
    """A thruster set.

    b: (6, n) allocation matrix, column i = [d_i; r_i x d_i] (N per N of thrust).
    b_pinv: (n, 6) Moore-Penrose pseudo-inverse of ``b``.
    f_min, f_max: (n,) thrust limits, N (f_min < 0 < f_max for reversible thrusters).
    t_lag: (n,) first-order time constants, s (used only when the actuator has ``lag=True``).
    n_iter: static number of redistribution passes (at most n useful).
    """

    b: jax.Array
    b_pinv: jax.Array
    f_min: jax.Array
    f_max: jax.Array
    t_lag: jax.Array
    n_iter: int = dataclasses.field(default=8, metadata=dict(static=True))

    @property
    def n(self) -> int:
        """Number of thrusters (columns of the allocation matrix)."""
        return self.b.shape[-1]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Actuator:
    """Static actuator description (see module docstring).

    saturation: static "none" | "clip" | "tanh".  tau_max: (6,) per-axis limits, N and N m.
    thrusters: :class:`Thrusters` or None.  lag: static, first-order thruster lag on/off.
    """

    tau_max: jax.Array
    thrusters: Thrusters | None = None
    saturation: str = dataclasses.field(default="none", metadata=dict(static=True))
    lag: bool = dataclasses.field(default=False, metadata=dict(static=True))


def allocation_matrix(positions: Any, directions: Any) -> np.ndarray:
    """B (6, n) from thruster positions r_i (n, 3), m, and directions d_i (n, 3), body frame.

    Column i is [d_i; r_i x d_i] with d_i normalised (Fossen (2021) eq. 11.23).
    """
    r = np.asarray(positions, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    if r.ndim != 2 or r.shape[1] != 3:
        raise ValueError(f"thrusters.positions: expected (n, 3) values, got shape {r.shape}")
    if d.shape != r.shape:
        raise ValueError(
            f"thrusters.directions: expected shape {r.shape} like positions, got {d.shape}"
        )
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(d))):
        raise ValueError("thrusters: positions and directions must be finite")
    norm = np.linalg.norm(d, axis=1)
    if np.any(norm < 1e-12):
        raise ValueError(f"thrusters.directions: direction {int(np.argmin(norm))} is zero")
    d = d / norm[:, None]
    return np.concatenate([d.T, np.cross(r, d).T], axis=0)


def make_thrusters(
    positions: Any,
    directions: Any,
    f_max: Any,
    f_min: Any = None,
    t_lag: Any = 0.1,
    dtype: Any = None,
) -> Thrusters:
    """Validated :class:`Thrusters`; ``f_min`` defaults to ``-f_max`` (reversible thrusters).

    The geometry must span all six axes (rank-6 B), else ValueError.
    """
    b = allocation_matrix(positions, directions)
    n = b.shape[1]

    def vec(name, v):
        a = np.asarray(v, dtype=np.float64)
        a = np.full(n, float(a)) if a.ndim == 0 else a
        if a.shape != (n,) or not np.all(np.isfinite(a)):
            raise ValueError(f"thrusters.{name}: expected a scalar or {n} finite values")
        return a

    hi = vec("f_max", f_max)
    lo = -hi if f_min is None else vec("f_min", f_min)
    if np.any(hi <= 0) or np.any(lo >= 0):
        raise ValueError("thrusters.f_max/f_min: need f_min < 0 < f_max for every thruster")
    lag = vec("t_lag", t_lag)
    if np.any(lag <= 0):
        raise ValueError("thrusters.t_lag: time constants must be positive")
    if np.linalg.matrix_rank(b) < 6:
        raise ValueError(
            f"thrusters: the geometry spans only {np.linalg.matrix_rank(b)} of 6 axes "
            "(the allocation matrix must have rank 6)"
        )
    dt = jnp.result_type(float) if dtype is None else dtype
    arr = lambda x: jnp.asarray(x, dt)  # noqa: E731
    return Thrusters(arr(b), arr(np.linalg.pinv(b)), arr(lo), arr(hi), arr(lag), n_iter=n)


def load_thrusters(
    name_or_path: str | Path, dtype: Any = None, f_max: Any = None, t_lag: Any = None
) -> Thrusters:
    """A thruster layout from a TOML file with a ``[thrusters]`` table (positions, directions,
    f_max, optional f_min, t_lag), or a shipped layout by name (e.g. ``"odin"``).

    ``f_max`` / ``t_lag`` override the file's values (then ``f_min = -f_max``)."""
    path = Path(name_or_path)
    if not path.suffix:
        path = THRUSTER_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        known = ", ".join(thruster_layouts())
        raise ValueError(f"actuators.thrusters: no layout {name_or_path!r} (shipped: {known})")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"actuators.thrusters: invalid TOML in {path} ({e})") from None
    table = data.get("thrusters")
    if not isinstance(table, dict):
        raise ValueError(f"actuators.thrusters: {path} has no [thrusters] table")
    known_keys = {"positions", "directions", "f_max", "f_min", "t_lag", "description"}
    unknown = sorted(set(table) - known_keys)
    if unknown:
        raise ValueError(f"thrusters.{unknown[0]}: unknown key in {path}")
    for key in ("positions", "directions", "f_max"):
        if key not in table:
            raise ValueError(f"thrusters.{key}: missing key in {path}")
    return make_thrusters(
        table["positions"],
        table["directions"],
        table["f_max"] if f_max is None else f_max,
        table.get("f_min") if f_max is None else None,
        table.get("t_lag", 0.1) if t_lag is None else t_lag,
        dtype,
    )


def thruster_layouts() -> list[str]:
    """Names of the shipped thruster layouts."""
    return sorted(p.stem for p in THRUSTER_DIR.glob("*.toml"))


def make_actuator(
    saturation: Saturation = "none",
    tau_max: Any = np.inf,
    thrusters: Thrusters | None = None,
    lag: bool = False,
    dtype: Any = None,
) -> Actuator:
    """Validated :class:`Actuator`. ``tau_max``: scalar or (6,) positive limits (inf = none)."""
    if saturation not in SATURATIONS:
        raise ValueError(
            f"actuators.saturation: unknown {saturation!r} (expected one of {SATURATIONS})"
        )
    t = np.asarray(tau_max, dtype=np.float64)
    t = np.full(6, float(t)) if t.ndim == 0 else t
    if t.shape != (6,) or np.any(np.isnan(t)) or np.any(t <= 0):
        raise ValueError(f"actuators.tau_max: expected a positive scalar or 6 values, got {t}")
    if saturation == "tanh" and not np.all(np.isfinite(t)):
        raise ValueError("actuators.tau_max: the tanh saturation needs finite limits on all axes")
    if lag and thrusters is None:
        raise ValueError(
            "actuators.lag: thruster lag needs a thruster layout (actuators.thrusters)"
        )
    dt = jnp.result_type(float) if dtype is None else dtype
    return Actuator(jnp.asarray(t, dt), thrusters, saturation, bool(lag))


def saturate(act: Actuator, tau: jax.Array) -> jax.Array:
    """Per-axis limits on tau (6,): hard clip or smooth tanh saturation (identity for "none")."""
    if act.saturation == "clip":
        return jnp.clip(tau, -act.tau_max, act.tau_max)
    if act.saturation == "tanh":
        return act.tau_max * jnp.tanh(tau / act.tau_max)
    return tau


def allocate(thr: Thrusters, tau: jax.Array) -> jax.Array:
    """Thrusts f (n,) with f_min <= f <= f_max and B f = tau whenever that is reachable by the
    redistributed pseudo-inverse; exactly ``B^+ tau`` when no thruster saturates."""
    f0 = thr.b_pinv @ tau
    rel = float(jnp.finfo(tau.dtype).eps) ** REDISTRIBUTE_DAMPING_POWER
    damping = rel * jnp.trace(thr.b @ thr.b.T) / 6.0
    eye = jnp.eye(6, dtype=tau.dtype)

    def body(carry, _):
        f, fixed = carry
        over = (f > thr.f_max) | (f < thr.f_min)
        fixed_new = fixed | over
        f_fixed = jnp.where(fixed_new, jnp.clip(f, thr.f_min, thr.f_max), 0.0)
        free = (~fixed_new).astype(tau.dtype)
        b_free = thr.b * free
        residual = tau - thr.b @ f_fixed
        # minimum-norm share of the residual among the free thrusters (damped least squares)
        y = jnp.linalg.solve(b_free @ b_free.T + damping * eye, residual)
        f_new = f_fixed + free * (b_free.T @ y)
        # no new saturation: keep f (so the unsaturated answer stays exactly B^+ tau)
        use = jnp.any(over) & jnp.all(jnp.isfinite(f_new))
        return (jnp.where(use, f_new, f), fixed_new), None

    (f, _), _ = jax.lax.scan(body, (f0, jnp.zeros(thr.n, bool)), length=thr.n_iter)
    return jnp.clip(f, thr.f_min, thr.f_max)


def initial_thrust(act: Actuator | None, dtype: Any) -> jax.Array | None:
    """Initial lag state: thrusters at rest (zeros (n,)), or None without lag."""
    if act is None or not act.lag:
        return None
    return jnp.zeros(act.thrusters.n, dtype)


def apply(
    act: Actuator | None, tau_cmd: jax.Array, thrust: jax.Array | None = None
) -> tuple[jax.Array, jax.Array | None]:
    """The force that acts (6,) and the lag state's derivative (n,) or None.

    tau_cmd: (6,) commanded body force.  thrust: (n,) current thrusts (lag state) or None.
    """
    if act is None:
        return tau_cmd, None
    tau = saturate(act, tau_cmd)
    if act.thrusters is None:
        return tau, None
    f_cmd = allocate(act.thrusters, tau)
    if not act.lag:
        return act.thrusters.b @ f_cmd, None
    # the clip keeps the limits exact even where a Runge-Kutta combination of stages overshoots
    applied = jnp.clip(thrust, act.thrusters.f_min, act.thrusters.f_max)
    return act.thrusters.b @ applied, (f_cmd - thrust) / act.thrusters.t_lag


def commanded_thrust(act: Actuator, tau_cmd: jax.Array) -> jax.Array:
    """Thrust command (n,) for a commanded force (saturation, then allocation)."""
    return allocate(act.thrusters, saturate(act, tau_cmd))
