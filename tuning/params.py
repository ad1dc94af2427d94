"""Parametrisation of the tuned gains: unconstrained ``theta`` -> gains inside ``[lo, hi]``.

Each tuned parameter ``v`` is written as a log-scaled sigmoid of an unconstrained ``theta``::

    v = lo * (hi / lo) ** sigmoid(theta)            lo < v < hi, for every real theta

so positivity and the config's bounds hold by construction (never by clipping), the
optimiser works on a log scale (gains that span orders of magnitude move by ratios, and one Adam
step changes ``K_d = 300`` and ``lambda = 1`` by similar factors), and the map is smooth with a
smooth inverse inside the box. ``theta`` is a dict ``{name: () or (6,) array}``: a scalar entry is
shared by all six axes, a (6,) entry is one value per axis ``[x, y, z, phi, theta, psi]``, a
(6, K) entry a gain schedule (``auvjax.schedules``: one value per axis and knot, each inside the
gain's bounds; docs/schedules.md).
``alpha``, ``k1`` and ``k2`` are scalars by definition (docs/model.md). ``gamma``, the adaptation
gains Gamma of adaptive compensation (docs/compensation.md), has four entries, one per restoring
parameter; per axis it is a (4,) entry, else one value shared by the four.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import schedules
from auvjax.closed_loop import System
from auvjax.compensation import N_THETA
from auvjax.config.sections import Schedule as ScheduleTable
from tuning.config import PER_AXIS_OK, SCHEDULABLE, TUNABLE

#: Gains that live in :class:`auvjax.controller.Gains` (the rest are region gains).
GAIN_FIELDS = ("k_d", "k_v", "lam", "delta", "k_filt", "alpha")
#: Region gains: index of the region in ``Controller.regions`` whose ``k`` they set
#: (``paper_regions`` returns (outer, inner)).
REGION_INDEX = {"k1": 0, "k2": 1}


@dataclasses.dataclass(frozen=True)
class Space:
    """Which parameters are tuned, their shapes and bounds (static, hashable).

    names: tuned parameter names (subset of TUNABLE, in that order).  per_axis: names tuned per
    axis.  bounds: ((lo, hi), ...) aligned with ``names``.  scheduled: names tuned as gain
    schedules at ``knots`` ((6, K) nested tuples, ``schedules.knot_table``).
    """

    names: tuple[str, ...]
    per_axis: tuple[str, ...]
    bounds: tuple[tuple[float, float], ...]
    scheduled: tuple[str, ...] = ()
    knots: tuple = ()

    def bound(self, name: str) -> tuple[float, float]:
        """(lo, hi) bounds of parameter ``name`` in its own units."""
        return self.bounds[self.names.index(name)]

    def shape(self, name: str) -> tuple[int, ...]:
        """(6,) for a per-axis parameter ((4,) for ``gamma``), (6, K) for a scheduled one, () for
        a scalar shared by all axes."""
        if name in self.scheduled:
            return (6, len(self.knots[0]))
        if name not in self.per_axis:
            return ()
        return (N_THETA,) if name == "gamma" else (6,)

    @property
    def size(self) -> int:
        """Number of scalar unknowns."""
        return sum(int(np.prod(self.shape(n))) for n in self.names)


def make_space(
    names: Sequence[str],
    per_axis: Sequence[str] = (),
    bounds: Mapping[str, Sequence[float]] | None = None,
    scheduled: Sequence[str] = (),
    knots=None,
) -> Space:
    """Validated :class:`Space`; ``bounds`` maps a name to ``(lo, hi)`` with 0 < lo < hi;
    ``scheduled`` names (of ``names``) are tuned as schedules at ``knots`` (6, K)."""
    names = tuple(names)
    for n in scheduled:
        if n not in SCHEDULABLE or n not in names or n in per_axis:
            raise ValueError(
                f"tuning.schedule: {n!r} cannot be scheduled (allowed: {SCHEDULABLE}, tuned, "
                "not per_axis)"
            )
    if scheduled:
        kn = np.asarray(knots, np.float64)
        if kn.ndim != 2 or kn.shape[0] != 6 or kn.shape[1] < 2:
            raise ValueError(f"tuning.schedule: knots (6, K >= 2) needed, got {knots!r}")
        knots = tuple(tuple(float(v) for v in row) for row in kn)
    else:
        knots = ()
    bounds = dict(bounds or {})
    if not names:
        raise ValueError("tuning.params: nothing to tune (empty list)")
    for n in names:
        if n not in TUNABLE:
            raise ValueError(
                f"tuning.params: unknown parameter name {n!r} (known: {', '.join(TUNABLE)})"
            )
    for n in per_axis:
        if n not in PER_AXIS_OK:
            raise ValueError(
                f"tuning.per_axis: {n!r} cannot be tuned per axis (allowed: {PER_AXIS_OK})"
            )
    b = []
    for n in names:
        if n not in bounds:
            raise ValueError(f"tuning.bounds.{n}: missing bounds")
        lo, hi = (float(v) for v in bounds[n])
        if not (lo > 0 and hi > lo and math.isfinite(hi)):
            raise ValueError(f"tuning.bounds.{n}: need 0 < lo < hi, got [{lo}, {hi}]")
        b.append((lo, hi))
    order = [n for n in TUNABLE if n in names]
    b = [b[names.index(n)] for n in order]
    return Space(
        tuple(order),
        tuple(n for n in order if n in per_axis),
        tuple(b),
        tuple(n for n in order if n in scheduled),
        knots,
    )


def space_of(settings, schedule=None) -> Space:
    """The :class:`Space` of a ``[tuning]`` table (:class:`tuning.config.Tuning`); ``schedule``:
    the scenario's ``[schedule]`` table, whose knots a ``tuning.schedule`` uses (its defaults
    when None)."""
    schedule = ScheduleTable() if schedule is None else schedule
    return make_space(
        settings.params,
        [n for n in settings.per_axis if n in settings.params],
        {n: getattr(settings.bounds, n) for n in settings.params},
        settings.schedule,
        schedules.knot_table(schedule.distance, schedule.attitude),
    )


#: A starting value within this fraction of its log-range outside a bound counts as on the
#: bound (float32 rounding of a tuned gain that ended there); one on a bound starts EDGE inside.
EDGE_SLACK = 1e-5
EDGE = 1e-6


def to_value(theta: jax.Array, lo: float, hi: float) -> jax.Array:
    """v = lo (hi/lo)^sigmoid(theta): positive and inside (lo, hi) for every theta."""
    return lo * jnp.exp(math.log(hi / lo) * jax.nn.sigmoid(theta))


def from_value(v, lo: float, hi: float) -> np.ndarray:
    """Inverse of :func:`to_value` for lo < v < hi (checked by :func:`encode`)."""
    v = np.asarray(v, np.float64)
    s = np.log(v / lo) / math.log(hi / lo)
    return np.log(s) - np.log1p(-s)


def current_values(space: Space, system: System) -> dict[str, np.ndarray]:
    """The system's present values of the tuned parameters, shaped as ``space`` says."""
    g = system.ctrl.gains
    out = {}
    for n in space.names:
        if n in REGION_INDEX:
            i = REGION_INDEX[n]
            if len(system.ctrl.regions) <= i:
                raise ValueError(f"tuning.params: {n} needs region {i} but the controller has none")
            v = np.asarray(system.ctrl.regions[i].k, np.float64)
        elif n == "gamma":
            v = np.asarray(_adaptive(system).gamma, np.float64)
        elif n in space.scheduled:
            v = _scheduled_values(space, system, n)
        else:
            v = np.asarray(getattr(g, n), np.float64)
        if space.shape(n) == () and v.ndim == 1:
            if not np.allclose(v, v[0], rtol=1e-12, atol=0):
                raise ValueError(
                    f"tuning.per_axis: {n} differs between axes ({v.tolist()}); "
                    "tune it per axis (add it to tuning.per_axis)"
                )
            v = v[0]
        out[n] = np.broadcast_to(v, space.shape(n)).astype(np.float64)
    return out


def _scheduled_values(space: Space, system: System, n: str) -> np.ndarray:
    """(6, K) values of the scheduled gain ``n``: the system's schedule's, or its constant gain
    at every knot (a tuning of a schedule starts from the constant gains)."""
    sched = system.ctrl.schedule
    if sched is None or getattr(sched, n) is None:
        return np.broadcast_to(
            np.asarray(getattr(system.ctrl.gains, n), np.float64)[:, None], space.shape(n)
        ).copy()
    if not np.allclose(np.asarray(sched.knots, np.float64), space.knots, rtol=1e-12, atol=0):
        raise ValueError("tuning.schedule: the system's schedule has other knots than [schedule]'s")
    return np.asarray(getattr(sched, n), np.float64)


def _with_schedule(space: Space, vals: Mapping[str, jax.Array], ctrl, members: int | None):
    """``ctrl`` with the scheduled values of ``vals`` in its schedule ((6, K) each, or (M, 6, K)
    for ``members`` = M, moved to (6, K, M)); its other scheduled gains kept."""
    if not space.scheduled:
        return ctrl
    old = ctrl.schedule
    dt = ctrl.eta_d.dtype
    given = {}
    for n in space.scheduled:
        v = vals[n].astype(dt)
        given[n] = v if members is None else jnp.moveaxis(v, 0, -1)
    kept = {} if old is None else {n: getattr(old, n) for n in old.names if n not in given}
    sched = schedules.Schedule(jnp.asarray(space.knots, dt), **kept, **given)
    return dataclasses.replace(ctrl, schedule=sched)


def _adaptive(system: System):
    comp = system.ctrl.comp
    if comp is None or comp.mode != "adaptive":
        raise ValueError(
            'tuning.params: gamma is tuned only with controller.compensation = "adaptive"'
        )
    return comp


def encode(space: Space, values: Mapping[str, np.ndarray], dtype=None) -> dict[str, jax.Array]:
    """theta for the given values; ValueError naming ``tuning.bounds.<name>`` if outside."""
    dt = jnp.result_type(float) if dtype is None else dtype
    theta = {}
    for n in space.names:
        lo, hi = space.bound(n)
        v = np.broadcast_to(np.asarray(values[n], np.float64), space.shape(n))
        s = np.log(v / lo) / math.log(hi / lo)
        if not np.all(np.isfinite(s)) or np.any(s < -EDGE_SLACK) or np.any(s > 1 + EDGE_SLACK):
            raise ValueError(
                f"tuning.bounds.{n}: the starting value {v.tolist()} is outside [{lo}, {hi}]"
            )
        # a value on a bound (a tuned gain that ended there, rounded to float32) starts just
        # inside it, where theta is finite
        s = np.clip(s, EDGE, 1.0 - EDGE)
        theta[n] = jnp.asarray(np.log(s) - np.log1p(-s), dt)
    return theta


def decode(space: Space, theta: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    """Values of the tuned parameters (traceable)."""
    return {n: to_value(theta[n], *space.bound(n)) for n in space.names}


def apply(space: Space, theta: Mapping[str, jax.Array], system: System) -> System:
    """``system`` with the tuned parameters set from ``theta`` (traceable, differentiable)."""
    vals = decode(space, theta)
    ctrl = system.ctrl
    g = ctrl.gains
    new_gains = {}
    for n in GAIN_FIELDS:
        if n in vals and n not in space.scheduled:
            ref = getattr(g, n)
            new_gains[n] = jnp.broadcast_to(vals[n], ref.shape).astype(ref.dtype)
    regions = list(ctrl.regions)
    for n, i in REGION_INDEX.items():
        if n in vals:
            regions[i] = dataclasses.replace(regions[i], k=vals[n].astype(regions[i].k.dtype))
    ctrl = dataclasses.replace(
        ctrl, gains=dataclasses.replace(g, **new_gains), regions=tuple(regions)
    )
    ctrl = _with_schedule(space, vals, ctrl, None)
    if "gamma" in vals:
        comp = _adaptive(system)
        gamma = jnp.broadcast_to(vals["gamma"], comp.gamma.shape).astype(comp.gamma.dtype)
        ctrl = dataclasses.replace(ctrl, comp=dataclasses.replace(comp, gamma=gamma))
    return dataclasses.replace(system, ctrl=ctrl)


def apply_members(space: Space, theta_m: Mapping[str, jax.Array], system: System) -> System:
    """``system`` with one gain set per member, in the batch-last layout (traceable).

    theta_m: theta with a leading member axis M on every leaf ((M,) for a scalar parameter,
    (M, 6) for a per-axis one). Returns a system whose gains all have a trailing member axis:
    each (6,) gain becomes (6, M), ``alpha`` and the region gains ``k`` become (M,), so that a
    batch-last rollout (eta (6, M), ``auvjax.layout``) runs every member under its own gains
    in one elementwise program. Gains that are not tuned are broadcast.
    """
    vals = decode(space, theta_m)
    n = jax.tree.leaves(theta_m)[0].shape[0]
    ctrl = system.ctrl
    g = ctrl.gains
    new_gains = {}
    for f in dataclasses.fields(g):
        ref = getattr(g, f.name)
        v = None if f.name in space.scheduled else vals.get(f.name)
        if f.name == "alpha":
            v = ref if v is None else v
            new_gains[f.name] = jnp.broadcast_to(v.astype(ref.dtype), (n,))
        elif v is None:
            new_gains[f.name] = jnp.broadcast_to(ref[:, None], (6, n))
        else:
            v = v.astype(ref.dtype)
            new_gains[f.name] = v.T if v.ndim == 2 else jnp.broadcast_to(v, (6, n))
    regions = []
    for i, r in enumerate(ctrl.regions):
        name = next((k for k, j in REGION_INDEX.items() if j == i and k in vals), None)
        k = r.k if name is None else vals[name].astype(r.k.dtype)
        regions.append(dataclasses.replace(r, k=jnp.broadcast_to(k, (n,))))
    ctrl = dataclasses.replace(
        ctrl, gains=dataclasses.replace(g, **new_gains), regions=tuple(regions)
    )
    ctrl = _with_schedule(space, vals, ctrl, n)
    if "gamma" in vals:
        # (M,) or (M, 4) -> (4, M): one Gamma per member, batch last
        comp = _adaptive(system)
        v = vals["gamma"].astype(comp.gamma.dtype)
        gamma = v.T if v.ndim == 2 else jnp.broadcast_to(v, (N_THETA, n))
        ctrl = dataclasses.replace(ctrl, comp=dataclasses.replace(comp, gamma=gamma))
    return dataclasses.replace(system, ctrl=ctrl)


def as_config(space: Space, theta: Mapping[str, jax.Array], system: System) -> dict[str, dict]:
    """Tuned values in the scenario config's keys: ``{"controller": {k_d, k_v, lam, delta,
    alpha, k_filt, gamma}, "regions": {k1, k2}, "schedule": {distance, attitude, and the
    scheduled gains' 6 K values}}`` (only the tuned ones). Scalars stay scalars, except
    ``gamma``, which the config holds as 4 values."""
    vals = {n: np.asarray(v, np.float64) for n, v in decode(space, theta).items()}
    ctrl, reg, sched = {}, {}, {}
    for n, v in vals.items():
        if n in space.scheduled:
            sched[n] = [float(e) for e in v.ravel()]  # axis by axis, as [schedule] holds them
            continue
        if n == "gamma":
            v = np.broadcast_to(v, (N_THETA,))
        x = float(v) if v.ndim == 0 else [float(e) for e in v]
        (reg if n in REGION_INDEX else ctrl)[n] = x
    out = {"controller": ctrl}
    if reg:
        out["regions"] = reg
    if sched:
        kn = np.asarray(space.knots)
        out["schedule"] = {"distance": kn[0].tolist(), "attitude": kn[3].tolist(), **sched}
    return out


def values_of_flat(space: Space, theta_like: Mapping, x) -> dict[str, list | float]:
    """Values (plain floats and lists, for a history) of the flat unknowns ``x`` (P,), a NumPy
    array in ``jax.flatten_util.ravel_pytree(theta_like)`` order; computed in NumPy, so a
    history written on the host compiles nothing."""
    x = np.asarray(x, np.float64)
    out, i = {}, 0
    for name in sorted(theta_like):
        n = int(np.prod(np.shape(theta_like[name])))
        th = x[i : i + n].reshape(np.shape(theta_like[name]))
        i += n
        lo, hi = space.bound(name)
        out[name] = (lo * np.exp(math.log(hi / lo) / (1.0 + np.exp(-th)))).tolist()
    return {n: out[n] for n in space.names}


def describe(space: Space, theta: Mapping[str, jax.Array]) -> str:
    """Short text of the current values for a progress bar."""
    parts = []
    for n, v in decode(space, theta).items():
        a = np.asarray(v, np.float64)
        if a.ndim == 2:  # a schedule: its range
            parts.append(f"{n}=[{a.min():.3g}..{a.max():.3g}]")
            continue
        parts.append(f"{n}={a:.3g}" if a.ndim == 0 else f"{n}=[{' '.join(f'{e:.3g}' for e in a)}]")
    return " ".join(parts)
