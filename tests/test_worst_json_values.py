"""``worst.json`` (``auvjax worst``) against re-simulation: every value it reports at each
method's case (the objective and every other one, the settling time, the divergence flag, the
re-simulated values and their relative difference) equals a plain rollout of that case with the
trajectory stored, evaluated in float64 NumPy by the definitions.

The search: float32 (the command's default), a 2 s horizon, a searched current and plant, two
methods of four rollouts each (every method's entry is written by the same report).
"""

import argparse
import json
import tomllib
from importlib import metadata
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import cli, rollouts
from auvjax.closed_loop import initial_state
from auvjax.dynamics import restoring
from tuning import sampling, worst
from tuning.cli import worst as worst_cli

ROOT = Path(__file__).resolve().parents[1]
#: The reported values (float32 rollouts by the search's program form) against a float32 plain
#: rollout summed in float64: float32 round-off (6e-8) of the 40 steps' states and sums.
RESIM_RTOL = 1e-4
#: A short horizon keeps each compile and rollout to seconds.
SHORT = {"cost.t_final": 2.0, "cost.dt": 0.05, "cost.segment": 10}
CURRENT_LO, CURRENT_HI = [-0.2, -0.2, 0.0], [0.2, 0.2, 0.0]


@pytest.fixture
def entry_points(monkeypatch):
    """``auvjax`` commands from the entry points this tree's pyproject.toml declares (the
    installed metadata may predate them)."""
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]
    eps = declared[cli.ENTRY_POINT_GROUP]

    def entry_points(group):
        return metadata.EntryPoints(metadata.EntryPoint(n, v, group) for n, v in eps.items())

    monkeypatch.setattr(cli.metadata, "entry_points", entry_points)


@pytest.mark.slow
def test_every_value_in_worst_json_equals_a_plain_resimulation(tmp_path, entry_points):
    out = tmp_path / "w"
    argv = ["worst", "--budget", "4", "--batch", "2", "--no-progress", "--out", str(out)]
    argv += ["--methods", "random,cmaes", "--current-lo", *map(str, CURRENT_LO)]
    argv += ["--current-hi", *map(str, CURRENT_HI), "--search-plant"]
    for k, v in SHORT.items():
        argv += ["--set", f"tuning.{k}={v}"]
    assert cli.main(argv) == 0
    d = json.loads((out / "worst.json").read_text())
    assert set(d["methods"]) == {"random", "cmaes"}
    pr = _json_problem()
    for name, e in d["methods"].items():
        again = _plain_values(pr, e)
        assert e["values"]["diverged"] is again["diverged"] is e["resimulated_values"]["diverged"]
        assert e["values"]["settle_time"] == again["settle_time"], name
        assert e["values"]["peak_thrust"] is None and e["resimulated_values"]["peak_thrust"] is None
        for k in ("cost", "settle", "peak_tau", "final_error"):
            for got in (e["values"][k], e["resimulated_values"][k]):
                assert got == pytest.approx(again[k], rel=RESIM_RTOL), (name, k)
        assert e["worst_cost"] == e["values"]["cost"] and e["resimulated"] == pytest.approx(
            again["cost"], rel=RESIM_RTOL
        )
        rel = abs(e["resimulated"] - e["worst_cost"]) / abs(e["worst_cost"])
        assert e["rel_diff"] == pytest.approx(rel, rel=1e-12, abs=1e-15)
    # the worst method is the one of the largest worst case
    assert d["worst_method"] == max(d["methods"], key=lambda m: d["methods"][m]["worst_cost"])


def _json_problem():
    """The worst-case problem that the command searched (float32, as the command
    runs without --x64): the same config, set, horizon and cost."""
    over = [f"tuning.{k}={v}" for k, v in SHORT.items()]
    args = argparse.Namespace(
        config=None,
        overrides=over,
        preset=None,
        x64=False,
        current_lo=CURRENT_LO,
        current_hi=CURRENT_HI,
        search_plant=True,
        objective="cost",
        noise_seed=0,
    )
    _, dtype, pr = worst_cli.problem_from_args(args)
    assert dtype == jnp.float32
    return pr


def _plain_values(pr, e) -> dict:
    """Each objective and figure of worst.json's entry ``e`` (its eta0, current and plant
    factors) from a plain rollout with the trajectory stored, in float64 NumPy by the
    definitions of ``tuning.worst``'s docstring and ``auvjax.analysis.statistics`` (the
    settling time: the first sample from which the pose stays inside the tolerance ball)."""
    cs = pr.cs
    z = np.concatenate([e["eta0"], e["current"], [e["plant"][f] for f in sampling.FACTORS]])
    zz = jnp.asarray(z, pr.dtype)
    sys = worst.system_of(pr, zz)
    x0 = initial_state(sys, zz[:6], key=jax.random.PRNGKey(0))
    traj, summ = jax.jit(rollouts.rollout, static_argnames=("n_steps", "sim"))(
        sys, x0, cs.dt, n_steps=cs.n_steps, sim=cs.sim(for_gradient=False)
    )
    diverged = bool(summ.diverged)
    n, t_final = cs.n_steps, cs.n_steps * cs.dt
    w = np.full(n + 1, cs.dt)
    w[0] = w[-1] = 0.5 * cs.dt
    t = np.asarray(traj.t, np.float64)
    eb = np.asarray(traj.eta, np.float64) - np.asarray(sys.ctrl.eta_d, np.float64)
    tau = np.asarray(traj.tau, np.float64)
    g = np.asarray(restoring(sys.model, traj.eta.T), np.float64).T
    e_s = eb / np.asarray(cs.error_scale)
    u_s = (tau - g) / np.asarray(cs.torque_scale)
    cost_ = cs.w_error * 2.0 / t_final**2 * np.sum(w * t * np.sum(e_s**2, axis=1))
    cost_ += cs.w_torque / t_final * np.sum(w * np.sum(u_s**2, axis=1))
    dist = np.sqrt(np.sum((eb[:, :3] / cs.pos_tol) ** 2 + (eb[:, 3:] / cs.ang_tol) ** 2, axis=1))
    hinge = np.logaddexp(0.0, worst.SETTLE_SHARPNESS * (dist - 1.0)) / worst.SETTLE_SHARPNESS
    inside = (np.linalg.norm(eb[:, :3], axis=1) <= cs.pos_tol) & np.all(
        np.abs(eb[:, 3:]) <= cs.ang_tol, axis=1
    )
    outside = np.flatnonzero(~inside)
    if not inside[-1]:
        settle_time = None  # never settled: inf, which worst.json writes as null
    else:
        settle_time = float(t[outside[-1] + 1] if outside.size else t[0])
    out = dict(
        cost=cost_,
        settle=2.0 / t_final**2 * np.sum(w * t * hinge),
        peak_tau=np.max(np.abs(tau) / np.asarray(cs.torque_scale)),
        final_error=np.sqrt(np.sum(e_s[-1] ** 2)),
    )
    if diverged:
        out = {k: cs.divergence_cost for k in out}
    return {k: float(v) for k, v in out.items()} | dict(diverged=diverged, settle_time=settle_time)
    # the same float64 rollout in another program form: eps per step, times the steps and
    # the gains: 1e-10
    # central differences at FD_STEP, as GRAD_RTOL, with the penalty's curvature: 1e-5
    # float32 weights: a few eps32 (1.2e-7) of 1
    # float32: the weighted sum against the program's mean, eps32 (1.2e-7) times the
    # members' cancellation in the gradient: 1e-4; the cost (no cancellation): 1e-5
