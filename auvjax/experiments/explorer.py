"""The live gain explorer behind ``notebooks/05_gain_explorer.ipynb``: one call re-simulates the
scenario at the controls' settings and returns its figures and numbers.

:func:`explore` rolls out the vehicle from the chosen start and from a small fixed batch of
random starts (the ``[poses]`` distribution), all as one batch in one jitted call. The gains
(K_d, K_v, alpha, Lambda, Delta, k1, k2), the start pose and the current's velocity are traced
arguments, so a slider that moves one of them reuses the compiled program. A toggle changes the
program's structure (thrusters, sensing and a current add state and stages to the closed loop),
so each combination of toggles compiles once, the first time it is used; after that every
combination's program is reused too. The widgets of the notebook only turn their values into a
:class:`Settings` and show what :func:`explore` returns.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import batch, config, sensing
from auvjax.analysis import intervals
from auvjax.config import monitor_spec
from auvjax.experiments import montecarlo, paper, studies
from auvjax.io import plots
from auvjax.kinematics import check_pose

#: Members of the batch of random starts whose success rate and settling percentiles are shown.
N_BATCH = 16
#: Seed of the batch's pose draw (fixed: the batch is the same set of starts at every setting).
BATCH_SEED = 0
#: Stored grid of the rollouts, in integration steps.
SAVE_EVERY = 10
#: Horizon of the explorer's rollouts, s (the paper's scenario settles in about a third of it).
T_FINAL = 30.0
#: Rate of the pose fix when sensing is switched on, Hz; its noise is the sensing study's.
SENSING_RATE_HZ = 50.0
#: Velocity of the current when it is switched on, NED m/s.
CURRENT_VELOCITY = (0.3, 0.1, 0.0)
#: The sliders' ranges (lo, hi) in the units of ``[controller]`` and ``[regions]``: the gains'
#: are the ``[tuning]`` bounds (so the tuning button can start from any slider position).
SLIDER_RANGES = {
    "k_d": (10.0, 3000.0),
    "k_v": (10.0, 3000.0),
    "alpha": (0.02, 5.0),
    "lam": (0.05, 5.0),
    "delta": (0.05, 5.0),
    "k1": (0.0, 100.0),
    "k2": (0.0, 100.0),
}
#: The sliders on a log scale (the others are linear).
LOG_SLIDERS = ("k_d", "k_v", "alpha", "lam", "delta")
#: The start pose's sliders: (lo, hi) of x, y, z (m, NED) and of each Euler angle (rad).
START_RANGES = {
    "x": (-5.0, 20.0),
    "y": (-10.0, 10.0),
    "z": (-5.0, 15.0),
    "phi": (-0.8, 0.8),
    "theta": (-0.8, 0.8),
    "psi": (-0.8, 0.8),
}
#: The ``[actuators]`` section when thrusters are switched on: the ODIN layout (its thrust limits
#: and its first-order lag).
THRUSTERS = {"thrusters": "odin", "lag": True}


@dataclasses.dataclass(frozen=True)
class Settings:
    """What the explorer's controls set.

    k_d, k_v, alpha, lam, delta: the controller gains of ``[controller]`` (one value for all
    six axes). k1, k2: the region gains of ``[regions]``. eta0: start pose [x, y, z, phi, theta,
    psi] (m, rad), at rest; with ``random_start`` the start is instead member ``start_seed`` of
    the ``[poses]`` distribution. thrusters, sensing, current: the toggles (the ODIN thruster
    layout with its limits and lag; a noisy pose fix at :data:`SENSING_RATE_HZ`; a constant
    current of :data:`CURRENT_VELOCITY`).
    """

    k_d: float = 300.0
    k_v: float = 400.0
    alpha: float = 0.5
    lam: float = 1.0
    delta: float = 1.0
    k1: float = 18.0
    k2: float = 9.4
    eta0: tuple[float, ...] = tuple(config.PAPER_ETA0)
    random_start: bool = False
    start_seed: int = 0
    thrusters: bool = False
    sensing: bool = False
    current: bool = False

    def structure(self) -> tuple[bool, bool, bool]:
        """The toggles: the part of the settings that selects a compiled program."""
        return (self.thrusters, self.sensing, self.current)


class Exploration(NamedTuple):
    """What one :func:`explore` call returns.

    figures: name -> Figure (see :data:`auvjax.io.plots.EXPLORER_FIGURES`); empty when
    ``figures=False``. numbers: the single rollout's summary (``paper.summarize``) under
    ``"rollout"``, the batch's statistics (``montecarlo.batch_statistics``) under ``"batch"``.
    trajectory: the single rollout's arrays (``paper.trajectory_arrays``). batch: the batch's
    arrays (``montecarlo.result_arrays``). eta0, eta0_batch: the starts (6,) and (N, 6).
    cfg: the config the settings describe.
    """

    figures: dict[str, Any]
    numbers: dict[str, Any]
    trajectory: dict[str, np.ndarray]
    batch: dict[str, np.ndarray]
    eta0: np.ndarray
    eta0_batch: np.ndarray
    cfg: config.Config


def base_config(t_final: float = T_FINAL) -> config.Config:
    """The explorer's starting config: the paper's scenario over ``t_final`` seconds."""
    return config.load_config({"sim": {"t_final": float(t_final)}})


def config_of(settings: Settings, base: Mapping[str, Any] | None = None) -> config.Config:
    """The validated config that ``settings`` describe over ``base`` (default
    :func:`base_config`); a bad value raises a ValueError naming ``section.key``."""
    base = base_config() if base is None else base
    over: dict[str, dict[str, Any]] = {
        "controller": {
            k: float(getattr(settings, k)) for k in ("k_d", "k_v", "alpha", "lam", "delta")
        },
        "regions": {"k1": float(settings.k1), "k2": float(settings.k2)},
        "initial": {"eta0": [float(v) for v in settings.eta0]},
    }
    if settings.thrusters:
        over["actuators"] = dict(THRUSTERS)
    if settings.sensing:
        over["sensing"] = {
            "position_std": studies.STUDY_SENSING["position_std"],
            "attitude_std": studies.STUDY_SENSING["attitude_std"],
            "period": sensing.period_steps(SENSING_RATE_HZ, base.sim.dt),
        }
    if settings.current:
        over["current"] = {"velocity": [float(v) for v in CURRENT_VELOCITY]}
    return config.merge(base, over, "explorer")


def start_pose(settings: Settings, cfg: Mapping[str, Any]) -> np.ndarray:
    """The start (6,) float64: ``settings.eta0``, or with ``random_start`` member
    ``start_seed`` of the ``[poses]`` distribution about the target."""
    if not settings.random_start:
        return check_pose(settings.eta0, field="eta0")
    return montecarlo.poses_of(cfg, 1, int(settings.start_seed))[0]


@functools.lru_cache(maxsize=8)
def batch_starts(n: int, seed: int, eta_d: tuple, poses) -> np.ndarray:
    """The batch's starts (n, 6): :func:`auvjax.experiments.montecarlo.draw_poses` of the
    ``[poses]`` table ``poses`` (cached)."""
    out = montecarlo.draw_poses(n, seed, eta_d, poses.distance, poses.angle, poses.kind)
    out.setflags(write=False)
    return out


def compiled_programs() -> int:
    """How many rollout programs (``auvjax.batch.rollout_batch``) this process has compiled: the
    explorer's alone, one per combination of toggles, dtype and sizes."""
    return batch.rollout_batch._cache_size()


def explore(
    settings: Settings = Settings(),
    *,
    base: Mapping[str, Any] | None = None,
    dtype: Any = jnp.float32,
    n_batch: int = N_BATCH,
    batch_seed: int = BATCH_SEED,
    save_every: int = SAVE_EVERY,
    figures: bool = True,
    reuse: Mapping[str, Any] | None = None,
) -> Exploration:
    """Simulate ``settings``: the rollout from the start and ``n_batch`` rollouts from the fixed
    random starts, as one batch (the start is its member 0) in one jitted call; then the numbers
    and (``figures``) the figures.

    base: the config the settings are laid over (default :func:`base_config`: the paper's
    scenario over :data:`T_FINAL` seconds). dtype: float32 (default) or float64. The stored grid
    is every ``save_every`` steps; the statistics see every step. figures: False skips the
    figures (numbers and arrays only). reuse: the figures of an earlier call with the same target
    and batch size, updated in place instead of built again (what a slider move needs).
    """
    cfg = config_of(settings, base)
    steps = config.n_steps(cfg)
    if save_every < 1 or steps % save_every:
        raise ValueError(f"save_every: {save_every} must divide the number of steps {steps}")
    if n_batch < 1:
        raise ValueError(f"n_batch: must be >= 1, got {n_batch}")
    system = config.build_system(cfg, dtype)
    eta0 = start_pose(settings, cfg)
    eta0_batch = batch_starts(int(n_batch), int(batch_seed), cfg.target.eta_d, cfg.poses)
    starts = jnp.asarray(np.concatenate([eta0[None], eta0_batch]), dtype)
    # the monitors are built inside the program from the traced gains, and the starts are
    # traced: a slider move reuses the compiled program
    traj, summ = batch.rollout_batch(
        system,
        batch.initial_states(system, starts),
        cfg.sim.dt,
        steps,
        sim=config.sim_of(cfg, save_every=int(save_every)),
        monitors=monitor_spec(cfg, dtype),
    )
    traj, summ = jax.device_get((traj, summ))
    res = montecarlo.result_arrays(traj, summ)
    one = {"t": res["t"], **{k: res[k][0] for k in ("eta", "nu", "tau", "eps", "V")}}
    res = {k: (v if k == "t" else v[1:]) for k, v in res.items()}
    numbers = {
        "rollout": paper.summarize(one, jax.tree.map(lambda a: a[0], summ), cfg, dtype),
        "batch": montecarlo.batch_statistics(res, cfg, dtype),
    }
    if not figures:
        figs = {}
    elif reuse is not None:
        figs = plots.update_explorer_figures(dict(reuse), one, res, cfg, numbers)
    else:
        figs = plots.explorer_figures(one, res, cfg, numbers)
    return Exploration(figs, numbers, one, res, eta0, eta0_batch, cfg)


def png(fig) -> bytes:
    """``fig`` drawn as PNG bytes (cropped to what it shows), the value of an image widget. The
    notebook shows its figures in image widgets, not in an Output widget: a notebook runner
    (nbclient, under the docs' build and Voila) echoes each output of an Output widget back to
    the kernel on the socket it waits on for the cell's reply, and can then miss the reply until
    the cell's timeout (docs/development.md#the-explorers-stall-and-its-cause)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return buf.getvalue()


def _seconds(t: float | None) -> str:
    return "never" if t is None or not math.isfinite(t) else f"{t:.1f} s"


def headline(numbers: Mapping[str, Any]) -> str:
    """One line of the numbers a reader watches while moving a slider (settling times ``never``:
    not settled by the end of the horizon)."""
    r, b = numbers["rollout"], numbers["batch"]
    st = b["settling_time_s"]
    return (
        f"start: settled {_seconds(r['settling_time_s']['pose'])}, final error "
        f"{r['final_error']['position_norm_m']:.3g} m, peak surge force "
        f"{r['peak_abs_tau']['surge']:.3g} N, V non-increasing: {r['v_check']['non_increasing']}"
        f" | batch of {b['n']}: success "
        f"{intervals.format_rate(b['success_rate'], b['success_rate' + intervals.CI], 0, 0)}"
        f", settling p50 "
        f"{_seconds(st['p50'])}, p90 {_seconds(st['p90'])}, diverged {b['diverged']['count']}"
    )
