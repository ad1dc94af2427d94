"""Quaternion attitude: its kinematics against the Euler-angle forms, the paper scenario in both
attitudes, the violent starts the Euler singularity cannot follow, the norm kept at one, and the
config's refusal of bad attitude and tolerance values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference

import auvjax as A
from auvjax import closed_loop, kinematics
from auvjax.cli import main
from auvjax.experiments import montecarlo

#: |quaternion run - Euler run| over the paper scenario, every pose component (both follow the
#: same solution; they differ by RK4's truncation of two different state spaces)
#: Each is within RK4's global error at dt = 0.01 of the solution, the SOLVE_IVP_TOL 2e-5 of
#: test_closed_loop (seen 4.5e-7 apart, each 5.6e-6 from DOP853: docs/attitude.md).
PAPER_ATTITUDE_TOL = 2e-5
#: |quaternion RK4 at dt = 0.01 - at dt = 1e-4| of the final position from the violent starts, m
#: RK4's global error at dt = 0.01 (that of 1e-4 is 1e8 smaller), large here: the violent
#: starts spin at several rad/s through cos(theta) ~ 0.01 (seen 2.5e-6: docs/attitude.md).
VIOLENT_DT_TOL = 1e-3
#: How far from one |q| may drift (float64, renormalised after every step)
#: (renormalised: a few ulp of 1, 1e-12)
UNIT_TOL = 1e-12
#: float64 kinematics: a few operations on unit-sized quantities, a few eps (2.2e-16): 1e-12
KIN_TOL = 1e-12
#: The two starts of the paper's pose ball (seed 3 of 4000) that pitch within 0.013 and
#: 0.006 rad of vertical within the first 0.2 s.
VIOLENT = [357, 1534]


def violent_starts() -> np.ndarray:
    eta_d = np.asarray(A.controller.PAPER_TARGET)
    return montecarlo.draw_poses(4000, 3, eta_d, (0.0, 10.0), 0.5)[VIOLENT]


@pytest.mark.parametrize("seed", range(4))
def test_quaternion_kinematics_match_euler_forms(seed):
    rng = np.random.default_rng(seed)
    angles = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
    omega = rng.normal(size=3)
    eta = np.concatenate([np.zeros(3), angles])
    q = kinematics.quat_from_euler(jnp.asarray(angles))
    np.testing.assert_allclose(jnp.linalg.norm(q), 1.0, atol=KIN_TOL)
    rot = kinematics.quat_rotation(q)
    np.testing.assert_allclose(rot, reference.rotation(eta), atol=KIN_TOL)
    # asin/atan2 of entries within KIN_TOL-sized round-off, amplified by 1 / cos(theta) (up to
    # ~14 at |theta| <= 1.5): 1e-10
    np.testing.assert_allclose(kinematics.euler_from_rotation(rot), angles, atol=1e-10)
    # d/dt of the Euler angles of q(t) equals T(eta) omega (paper eq. (2))
    q_dot = kinematics.quat_rate(q, jnp.asarray(omega))
    h = 1e-6

    def angles_at(s):
        return kinematics.euler_from_rotation(kinematics.quat_rotation(q + s * q_dot))

    rate = (angles_at(h) - angles_at(-h)) / (2 * h)
    # central differences, h = 1e-6 in float64: truncation h^2 ~ 1e-12 plus round-off eps/h
    # ~ 2e-10, both times 1 / cos(theta)^2 (~2e2 at |theta| <= 1.5)
    np.testing.assert_allclose(rate, reference.transfer(eta) @ omega, rtol=1e-6, atol=1e-7)


def test_euler_extraction_is_exact_at_vertical_pitch():
    # at theta = pi/2 only phi - psi is defined; R rebuilt from the extracted angles is R itself
    angles = jnp.asarray([0.3, np.pi / 2, -0.4])
    rot = kinematics.quat_rotation(kinematics.quat_from_euler(angles))
    back = kinematics.euler_from_rotation(rot)
    # at the gimbal lock asin's slope is infinite: an eps-sized entry error moves theta by
    # sqrt(2 eps) ~ 2e-8: 1e-7
    np.testing.assert_allclose(back[1], np.pi / 2, atol=1e-7)
    eta = np.concatenate([np.zeros(3), np.asarray(back)])
    np.testing.assert_allclose(reference.rotation(eta), rot, atol=1e-7)


@pytest.mark.slow
def test_paper_scenario_in_both_attitudes_agrees(tmp_path):
    runs = {}
    for attitude in ("euler", "quaternion"):
        out = tmp_path / attitude
        argv = ["paper", "--x64", "--no-figures", "--out", str(out)]
        assert main([*argv, "--set", f'sim.attitude="{attitude}"']) == 0
        runs[attitude] = dict(np.load(out / "trajectory.npz"))
    euler, quat = runs["euler"], runs["quaternion"]
    assert "quat" not in euler
    assert quat["quat"].shape == (6001, 4)
    assert quat["eta"].shape == euler["eta"].shape == (6001, 6)
    np.testing.assert_allclose(quat["eta"], euler["eta"], rtol=0, atol=PAPER_ATTITUDE_TOL)
    # the stored angles are those of the stored quaternion (the same float64 conversion,
    # recomputed: a few eps, as KIN_TOL)
    rot = kinematics.quat_rotation(jnp.asarray(quat["quat"].T))
    np.testing.assert_allclose(
        kinematics.euler_from_rotation(rot).T, quat["eta"][:, 3:], atol=1e-12
    )


def _rollout_final(system, eta0, dt, n_steps, save_every):
    x0 = A.batch.initial_states(system, eta0)
    fn = jax.jit(
        jax.vmap(
            lambda x: A.rollout(system, x, dt, n_steps, sim=A.Sim(save_every=save_every)),
        )
    )
    return fn(x0)


def test_violent_starts_are_followed_in_quaternion_attitude_only():
    """Euler RK4 at dt = 0.01 freezes member 357 as diverged at the pitch limit; in quaternion
    attitude the state stays finite and unit-norm, and the vehicle reaches the target."""
    eta0 = violent_starts()
    ctrl = A.paper_controller()
    euler = A.make_system(A.odin(), ctrl)
    quat = A.make_system(A.odin(), ctrl, attitude="quaternion")
    _, s_euler = _rollout_final(euler, eta0, 0.01, 1000, 100)
    traj, s_quat = _rollout_final(quat, eta0, 0.01, 1000, 100)
    assert bool(s_euler.diverged[0])
    assert not np.any(s_quat.diverged)
    assert np.all(np.isfinite(traj.quat))
    np.testing.assert_allclose(np.linalg.norm(traj.quat, axis=-1), 1.0, atol=UNIT_TOL)


@pytest.mark.slow
def test_quaternion_rk4_converges_in_dt_from_violent_starts():
    eta0 = violent_starts()
    system = A.make_system(A.odin(), A.paper_controller(), attitude="quaternion")
    eta_d = np.asarray(A.controller.PAPER_TARGET)
    finals = {}
    for dt, save_every in ((0.01, 6000), (1e-4, 600_000)):
        _, summ = _rollout_final(system, eta0, dt, round(60.0 / dt), save_every)
        assert not np.any(summ.diverged)
        finals[dt] = np.asarray(summ.final.eta)
    gap = np.linalg.norm(finals[0.01][:, :3] - finals[1e-4][:, :3], axis=1)
    assert np.all(gap < VIOLENT_DT_TOL), gap
    assert np.all(np.linalg.norm(finals[1e-4][:, :3] - eta_d[:3], axis=1) < 1e-3)


def test_initial_quaternion_and_projection():
    system = A.make_system(A.odin(), A.paper_controller(), attitude="quaternion")
    x0 = A.initial_state(system, [1.0, 2.0, 3.0, 0.1, -0.2, 0.3])
    np.testing.assert_allclose(
        kinematics.quat_rotation(x0.quat), reference.rotation(np.asarray(x0.eta)), atol=KIN_TOL
    )
    scaled = x0._replace(quat=2.0 * x0.quat, eta=x0.eta.at[3:].set(0.0))
    back = closed_loop.project(system, scaled)
    np.testing.assert_allclose(back.quat, x0.quat, atol=KIN_TOL)
    np.testing.assert_allclose(back.eta, x0.eta, atol=KIN_TOL)
    with pytest.raises(ValueError, match="attitude"):
        A.make_system(A.odin(), A.paper_controller(), attitude="rpy")


@pytest.mark.parametrize(
    "override, key",
    [
        ('sim.attitude="rpy"', "sim.attitude"),
        ("sim.rtol=0", "sim.rtol"),
        ("sim.atol=-1", "sim.atol"),
        ('sim.method="rk45"', "sim.method"),
        ("montecarlo.verify.levels=1", "montecarlo.verify.levels"),
    ],
)
@pytest.mark.parametrize("command", ["paper", "montecarlo"])
def test_bad_values_get_one_line_naming_the_key(tmp_path, capsys, command, override, key):
    status = main([command, "--out", str(tmp_path / "out"), "--set", override])
    err = capsys.readouterr().err
    assert status == 2
    assert len(err.strip().splitlines()) == 1
    assert key in err
    assert not (tmp_path / "out").exists()
