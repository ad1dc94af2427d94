"""Bad input to the Python API raises ValueError naming the offending field."""

import numpy as np
import pytest

import auvjax as A
from auvjax import controller, integrators, regions, vehicle

GOOD = vehicle.odin_spec()


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("mass", -1.0, "mass"),
        ("mass", 0.0, "mass"),
        ("mass", float("nan"), "mass"),
        ("volume", 0.0, "volume"),
        ("inertia", [[5.0, 1.0, 0.0], [0.0, 5.0, 0.0], [0.0, 0.0, 5.0]], "inertia.*symmetric"),
        ("inertia", [5.0, -1.0, 5.0], "inertia.*positive definite"),
        ("inertia", [5.0, 5.0], "inertia"),
        ("r_g", [0.0, 0.0], "r_g"),
        ("added_mass", np.ones((5, 5)), "added_mass"),
        ("added_mass", [-1.0, 0, 0, 0, 0, 0], "added_mass.*semi-definite"),
        ("d_lin", [1.0] * 5, "d_lin"),
        ("d_lin", 0.0, "d_lin"),
        ("d_quad", -1.0, "d_quad"),
    ],
)
def test_bad_vehicle_names_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        vehicle.make_vehicle(**dict(GOOD, **{field: value}))


def test_toml_unknown_and_missing_keys(tmp_path):
    lines = [f"{k} = {v!r}".replace("'", '"') for k, v in GOOD.items()]
    good = tmp_path / "good.toml"
    good.write_text("[vehicle]\n" + "\n".join(lines) + "\n")
    assert vehicle.load_vehicle_toml(good).name == "odin"
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[vehicle]\n" + "\n".join(lines) + "\nmasss = 3.0\n")
    with pytest.raises(ValueError, match=r"vehicle\.masss: unknown key"):
        vehicle.load_vehicle_toml(unknown)
    missing = tmp_path / "missing.toml"
    missing.write_text("[vehicle]\n" + "\n".join(x for x in lines if not x.startswith("rho")))
    with pytest.raises(ValueError, match=r"vehicle\.rho: missing key"):
        vehicle.load_vehicle_toml(missing)
    broken = tmp_path / "broken.toml"
    broken.write_text("[vehicle\nmass=")
    with pytest.raises(ValueError, match="invalid TOML"):
        vehicle.load_vehicle_toml(broken)
    with pytest.raises(ValueError, match="unknown preset"):
        vehicle.preset("nautilus")


@pytest.mark.parametrize(
    "eta0, match",
    [
        ([0, 0, 0, 0, np.pi / 2, 0], "theta"),
        ([0, 0, 0, 0, -1.6, 0], "theta"),
        ([0, np.nan, 0, 0, 0, 0], "finite"),
        ([0, np.inf, 0, 0, 0, 0], "finite"),
        ([0, 0, 0, 0, 0], "6 values"),
    ],
)
def test_bad_initial_pose(eta0, match):
    system = A.make_system(A.odin(), A.paper_controller())
    with pytest.raises(ValueError, match=f"eta0.*{match}"):
        A.initial_state(system, eta0)
    batch = [[1.0, 0, 0, 0, 0, 0], eta0] if len(eta0) == 6 else [eta0]
    with pytest.raises(ValueError, match=f"eta0.*{match}"):
        A.initial_states(system, np.array(batch))


def test_unknown_names():
    with pytest.raises(ValueError, match="law"):
        A.paper_controller(law="pid")
    with pytest.raises(ValueError, match="inner"):
        A.paper_controller(inner="outer")
    with pytest.raises(ValueError, match="mode"):
        regions.sphere([0, 0, 0], 1.0, 1.0, mode="sideways")
    with pytest.raises(ValueError, match="integrator"):
        integrators.get("rk45")
    with pytest.raises(ValueError, match="hi"):
        regions.band(2.0, 1.0, 1.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(k_d=-1.0), "k_d"),
        (dict(k_v=[1.0, 2.0]), "k_v"),
        (dict(lam=0.0), "lam"),
        (dict(alpha=-0.5), "alpha"),
        (dict(alpha=[0.5, 0.5]), "alpha"),
        (dict(delta=float("inf")), "delta"),
    ],
)
def test_bad_gains(kwargs, match):
    with pytest.raises(ValueError, match=match):
        controller.make_gains(**kwargs)


def test_bad_target_and_save_grid():
    with pytest.raises(ValueError, match="target"):
        controller.make_controller(controller.make_gains(), (), [0, 0, 0, 0, 2.0, 0])
    system = A.make_system(A.odin(), A.paper_controller())
    with pytest.raises(ValueError, match="save_every"):
        A.rollout(system, A.initial_state(system, np.zeros(6)), 0.01, 100, sim=A.Sim(save_every=7))
