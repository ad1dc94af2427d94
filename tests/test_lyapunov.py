"""Theorem 1, numerically: along passive-law trajectories V never increases (float64).

Bound: a step may raise V by at most V_INCREASE_RTOL * V(0). The exact V' is <= 0, so any increase
is integration error. RK4's local error at dt = 0.01 is of order dt^5 times the state's fifth
derivative (about 1e-10 relative here) and float64 rounding of V is about 1e-16 V; 1e-9 V(0) sits
above both while being ten orders below the increases of a law that breaks the theorem (the
"printed" law raises V by order 1 J, checked below so the bound is known to bite).
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import auvjax as A
from auvjax import lyapunov

N_POSES = 256
V_INCREASE_RTOL = 1e-9
DT = 0.01


#: Gains that are not 1 and differ per axis (alpha: one scalar), for the rate check: at its
#: states (below) |Lambda eb| and |Delta eps| are mostly 0.3-2 on every axis, so that V' from the
#: closed loop and from the formula only agree if the law uses every gain as V does.
PER_AXIS_GAINS = dict(
    k_d=[250.0, 320.0, 180.0, 60.0, 45.0, 75.0],
    k_v=[380.0, 290.0, 440.0, 35.0, 55.0, 40.0],
    lam=[0.22, 0.3, 0.27, 3.1, 2.4, 3.6],
    delta=[0.4, 0.3, 0.5, 0.9, 1.2, 0.7],
    k_filt=[0.35, 0.5, 0.25, 1.6, 0.8, 1.3],
    alpha=0.83,
)
GAIN_SETS = {"paper": None, "per_axis": PER_AXIS_GAINS}


def random_poses(target, n, seed):
    """Positions uniform in a 10 m ball about the target, angles uniform in +-0.5 rad."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d *= 10.0 * rng.uniform(size=(n, 1)) ** (1 / 3) / np.linalg.norm(d, axis=1, keepdims=True)
    return np.concatenate([np.asarray(target[:3]) + d, rng.uniform(-0.5, 0.5, (n, 3))], axis=1)


def _batch(law, inner, t_final, n=N_POSES):
    system = A.make_system(A.odin(), A.paper_controller(law, inner))
    x0 = A.initial_states(system, random_poses(system.ctrl.eta_d, n, seed=7))
    n_steps = round(t_final / DT)
    traj, summary = A.rollout_batch(system, x0, DT, n_steps, sim=A.Sim(save_every=n_steps // 10))
    return traj, summary


@pytest.mark.slow
@pytest.mark.parametrize("inner", ["printed", "repulsive"])
def test_v_never_increases_under_passive_law(inner):
    traj, summary = _batch("passive", inner, 60.0)
    v0 = np.asarray(traj.v[:, 0])
    assert not bool(summary.diverged.any())
    assert np.all(np.asarray(summary.v_max_increase) <= V_INCREASE_RTOL * v0)
    assert np.all(np.diff(np.asarray(traj.v), axis=1) <= V_INCREASE_RTOL * v0[:, None])


@pytest.mark.slow
def test_printed_law_breaks_the_bound():
    traj, summary = _batch("printed", "printed", 10.0, n=32)
    v0 = np.asarray(traj.v[:, 0])
    assert np.any(np.asarray(summary.v_max_increase) > 1e3 * V_INCREASE_RTOL * v0)


@pytest.mark.parametrize("gains", GAIN_SETS.values(), ids=GAIN_SETS.keys())
def test_rate_formula_matches_time_derivative(gains):
    """V' along the passive closed loop equals -nu^T D nu - alpha sum kv eps tanh(delta eps), at
    the paper's gains and at gains that differ per axis."""
    import jax

    def ctrl(law):
        c = A.paper_controller(law, "repulsive")
        return c if gains is None else dataclasses.replace(c, gains=A.make_gains(**gains))

    system = A.make_system(A.odin(), ctrl("passive"))
    # the same V along the printed law's closed loop: its rate has no sign (negative control:
    # the equality above is a property of the passive law, not of V alone)
    printed = A.make_system(A.odin(), ctrl("printed"))
    v = lambda s: lyapunov.lyapunov(system.plant, system.ctrl, s.eta, s.nu, s.zf)  # noqa: E731
    rng = np.random.default_rng(11)
    printed_rates = []
    for _ in range(20):
        x = A.State(
            jnp.asarray(random_poses(system.ctrl.eta_d, 1, rng.integers(1e9))[0]),
            jnp.asarray(rng.uniform(-1, 1, 6)),
            jnp.asarray(rng.uniform(-2, 2, 6)),
        )
        xdot, _ = A.closed_loop.rhs(system, x)
        _, vdot = jax.jvp(v, (x,), (xdot,))
        expected = lyapunov.lyapunov_rate(system.plant, system.ctrl, x.eta, x.nu, x.zf)
        # two float64 forms of V' (jvp, closed form): eps times the cancelling terms (gains
        # ~1e2 to 1e3 times O(1) errors, ~1e-13 of |V'|): rtol 1e-10, atol 1e-9 at V' ~ 0
        np.testing.assert_allclose(float(vdot), float(expected), rtol=1e-10, atol=1e-9)
        xdot_p, _ = A.closed_loop.rhs(printed, x)
        printed_rates.append(float(jax.jvp(v, (x,), (xdot_p,))[1]) - float(expected))
    # under the printed law V' differs from the passive formula, and V rises at some states
    assert max(abs(r) for r in printed_rates) > 1.0
