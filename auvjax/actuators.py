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

Forces and thrusts have the component axis first and any batch axes after it (``tau`` (6,) or
(6, N), ``f`` (n,) or (n, N); see ``layout``): a batch-last rollout evaluates the actuator
elementwise over its members.

Gradients. The allocation is piecewise linear in ``tau``: within a piece (a fixed set of
saturated thrusters) its derivative is exact, ``P_F`` for the free thrusters and zero for the
fixed ones; at a thruster exactly on a limit it is one-sided. Limits are flat, never NaN: a
thruster at its limit (in the allocation, or a lag state clipped to it) passes no derivative,
and where every thruster is at a limit the applied force does not respond to the command at
all (a finite, zero gradient: there is nothing left to tune there). The hard per-axis clip is
flat beyond ``tau_max`` in the same way; the smooth ``tanh`` saturation keeps a positive slope
on every axis, however deep in saturation, which is what gradient tuning needs when the
thrusters themselves stay within their limits.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any, Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

from auvjax.dynamics import matvec
from auvjax.layout import columns, per_member, rows

Saturation = Literal["none", "clip", "tanh"]
SATURATIONS = get_args(Saturation)

THRUSTER_DIR = Path(__file__).parent / "presets" / "thrusters"

#: Damping of the least-squares re-solve among the unsaturated thrusters, relative to the size of
#: B B^T, as a power of the float spacing (sqrt(eps): 3e-4 in float32, 1.5e-8 in float64): keeps
#: the solve regular when the free thrusters no longer span all six axes.
REDISTRIBUTE_DAMPING_POWER = 0.5

#: Largest layout whose allocation reads the least-squares shares from a table of every subset
#: of fixed thrusters (2^n matrices of n x 6 entries); larger layouts solve per member.
MAX_TABLE_THRUSTERS = 12


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Thrusters:
    """A thruster set.

    b: (6, n) allocation matrix, column i = [d_i; r_i x d_i] (N per N of thrust).
    b_pinv: (n, 6) Moore-Penrose pseudo-inverse of ``b``.
    f_min, f_max: (n,) thrust limits, N (f_min < 0 < f_max for reversible thrusters).
    t_lag: (n,) first-order time constants, s (used only when the actuator has ``lag=True``).
    subset_proj: (n, 6, 2^n) damped least-squares share of a residual among the free thrusters,
    one (n, 6) matrix per set of fixed thrusters (bit k of the last index set: thruster k fixed;
    see :func:`subset_projections`), or None for layouts of more than
    :data:`MAX_TABLE_THRUSTERS` thrusters.
    n_iter: static number of redistribution passes (at most n useful).
    """

    b: jax.Array
    b_pinv: jax.Array
    f_min: jax.Array
    f_max: jax.Array
    t_lag: jax.Array
    subset_proj: jax.Array | None = None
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
    proj = arr(subset_projections(b, dt)) if n <= MAX_TABLE_THRUSTERS else None
    return Thrusters(arr(b), arr(np.linalg.pinv(b)), arr(lo), arr(hi), arr(lag), proj, n_iter=n)


def subset_projections(b: Any, dtype: Any) -> np.ndarray:
    """The table of :attr:`Thrusters.subset_proj` for the allocation matrix b (6, n), float64.

    Entry [:, :, s] is ``P_F = diag(free) B_F^T (B_F B_F^T + d I)^-1`` for the free set F of
    subset index s (bit k set: thruster k fixed, its column of B_F zero), with the damping
    ``d = eps^REDISTRIBUTE_DAMPING_POWER trace(B B^T) / 6`` of ``dtype``'s float spacing eps: the
    damping keeps the system regular when the free thrusters no longer span all six axes.
    Computed in float64 once per layout, so the step holds no solve and no float32 rounding of
    one.
    """
    b = np.asarray(b, dtype=np.float64)
    n = b.shape[1]
    rel = float(jnp.finfo(dtype).eps) ** REDISTRIBUTE_DAMPING_POWER
    damping = rel * np.trace(b @ b.T) / 6.0
    fixed = ((np.arange(2**n)[:, None] >> np.arange(n)) & 1).astype(bool)
    b_free = b[None] * (~fixed)[:, None, :]
    gram = b_free @ b_free.transpose(0, 2, 1) + damping * np.eye(6)
    proj = b_free.transpose(0, 2, 1) @ np.linalg.inv(gram)
    return np.moveaxis(proj, 0, -1)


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
    """Per-axis limits on tau (6, *batch): hard clip or smooth tanh saturation (identity for
    "none")."""
    tau_max = columns(act.tau_max, tau)
    if act.saturation == "clip":
        return jnp.clip(tau, -tau_max, tau_max)
    if act.saturation == "tanh":
        return tau_max * jnp.tanh(tau / tau_max)
    return tau


def _any_rows(x) -> jax.Array:
    """Per member: any of the rows of a component-first bool array (explicit ors)."""
    r = rows(x)
    out = r[0]
    for a in r[1:]:
        out = out | a
    return out


def _all_rows(x) -> jax.Array:
    """Per member: all of the rows of a component-first bool array (explicit ands)."""
    r = rows(x)
    out = r[0]
    for a in r[1:]:
        out = out & a
    return out


def _share_by_table(thr: Thrusters, residual: list, fixed: jax.Array) -> list:
    """Damped least-squares share of the residual among the free thrusters, from the
    precomputed matrix of the free set: ``P_F r`` (n rows of shape batch)."""
    weights = columns(jnp.asarray(2 ** np.arange(thr.n), jnp.int32), fixed)
    index = sum(rows(jnp.where(fixed, weights, 0)))
    p = [rows(row) for row in rows(jnp.take(thr.subset_proj, index, axis=2))]
    return [sum(p[k][i] * residual[i] for i in range(6)) for k in range(thr.n)]


def _share_by_solve(thr: Thrusters, residual: list, fixed: jax.Array) -> list:
    """As :func:`_share_by_table`, solving the damped normal equations of each member (a
    library LU solve per member, for layouts too large for the table)."""
    rel = float(jnp.finfo(residual[0].dtype).eps) ** REDISTRIBUTE_DAMPING_POWER
    damping = rel * jnp.trace(thr.b @ thr.b.T) / 6.0

    def one(r, fix):
        b_free = thr.b * (~fix).astype(r.dtype)
        y = jnp.linalg.solve(b_free @ b_free.T + damping * jnp.eye(6, dtype=r.dtype), r)
        return b_free.T @ y

    return list(rows(per_member(one, jnp.stack(residual), fixed)))


def allocate(thr: Thrusters, tau: jax.Array) -> jax.Array:
    """Thrusts f (n, *batch) with f_min <= f <= f_max and B f = tau whenever that is reachable
    by the redistributed pseudo-inverse; exactly ``B^+ tau`` when no thruster saturates.

    tau: (6, *batch) body force, N and N m (component axis first, see ``layout``).

    Each pass fixes the thrusters that exceed a limit at that limit and shares the remainder
    r of tau among the free ones F by damped least squares, ``P_F r`` with
    ``P_F = B_F^T (B_F B_F^T + d I)^-1`` (see :func:`subset_projections`). ``P_F`` depends on
    the free set only, so it is read from the table of every subset made with the layout: a
    gather and a matrix-vector product, elementwise over the batch, where a library solve of
    the 6x6 system per member, per pass, per Runge-Kutta stage and per step cost more than all
    the rest of the closed loop (docs/realistic-performance.md). A pass that no member needs
    (no new thruster over a limit anywhere in the batch) is skipped by a conditional: it would
    change nothing. Under ``vmap`` of one-vehicle calls the condition is per member and
    becomes a select (same values). Layouts without a table (more than
    :data:`MAX_TABLE_THRUSTERS` thrusters) solve the system per member instead.
    """
    t = rows(tau)
    lo, hi = columns(thr.f_min, tau), columns(thr.f_max, tau)
    f0 = jnp.einsum("ij,j...->i...", thr.b_pinv, tau)
    share = _share_by_solve if thr.subset_proj is None else _share_by_table

    def redistribute(f, over, fixed_new):
        f_fixed = jnp.where(fixed_new, jnp.clip(f, lo, hi), 0.0)
        ff = rows(f_fixed)
        bf = matvec(thr.b, ff)
        residual = [t[i] - bf[i] for i in range(6)]
        # minimum-norm share of the residual among the free thrusters (damped least squares)
        s = share(thr, residual, fixed_new)
        f_new = jnp.stack([ff[k] + s[k] for k in range(thr.n)])
        # no new saturation: keep f (so the unsaturated answer stays exactly B^+ tau)
        use = _any_rows(over) & _all_rows(jnp.isfinite(f_new))
        return jnp.where(use, f_new, f)

    def body(carry, _):
        f, fixed = carry
        over = (f > hi) | (f < lo)
        fixed_new = fixed | over
        f = jax.lax.cond(jnp.any(over), redistribute, lambda f, *_: f, f, over, fixed_new)
        return (f, fixed_new), None

    (f, _), _ = jax.lax.scan(body, (f0, jnp.zeros(f0.shape, bool)), length=thr.n_iter)
    return jnp.clip(f, lo, hi)


def initial_thrust(act: Actuator | None, dtype: Any) -> jax.Array | None:
    """Initial lag state of one vehicle: thrusters at rest (zeros (n,)), or None without lag."""
    if act is None or not act.lag:
        return None
    return jnp.zeros(act.thrusters.n, dtype)


def apply(
    act: Actuator | None, tau_cmd: jax.Array, thrust: jax.Array | None = None
) -> tuple[jax.Array, jax.Array | None]:
    """The force that acts (6, *batch) and the lag state's derivative (n, *batch) or None.

    tau_cmd: (6, *batch) commanded body force.  thrust: (n, *batch) current thrusts (lag
    state) or None. See the module docstring for what its derivatives mean at the limits.
    """
    if act is None:
        return tau_cmd, None
    tau = saturate(act, tau_cmd)
    if act.thrusters is None:
        return tau, None
    f_cmd = allocate(act.thrusters, tau)
    thr = act.thrusters
    if not act.lag:
        return jnp.stack(matvec(thr.b, f_cmd)), None
    # the clip keeps the limits exact even where a Runge-Kutta combination of stages overshoots
    applied = jnp.clip(thrust, columns(thr.f_min, thrust), columns(thr.f_max, thrust))
    return jnp.stack(matvec(thr.b, applied)), (f_cmd - thrust) / columns(thr.t_lag, thrust)


def commanded_thrust(act: Actuator, tau_cmd: jax.Array) -> jax.Array:
    """Thrust command (n, *batch) for a commanded force (6, *batch) (saturation, then
    allocation)."""
    return allocate(act.thrusters, saturate(act, tau_cmd))
