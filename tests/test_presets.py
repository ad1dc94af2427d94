"""Each vehicle preset's matrices match its cited numbers; ``auvjax vehicles`` lists and shows.

No preset value was found wrong; the REMUS file rounds its derived values to 6-8 digits."""

import tomllib

import numpy as np
import pytest

from auvjax import cli, dynamics, vehicle
from auvjax.io import presets as vehicles_cli

#: SPEC 2.1's table prints 6-7 significant digits.
TABLE_RTOL = 5e-6
#: Numbers derived here from the same published inputs: rounding only.
EXACT_RTOL = 1e-12
#: The preset file stores its derived values with 6-8 significant digits.
FILE_RTOL = 2e-6
#: d_lin is stored with 6 significant digits (1.57046 for 1.570455...).
D_LIN_RTOL = 5e-6


def test_odin_matches_spec_table():
    """SPEC 2.1: the ODIN-derived sphere from the paper's m, r_G, rho, rho_v, g."""
    v = vehicle.odin()
    np.testing.assert_allclose(float(v.volume), 0.129534, rtol=TABLE_RTOL)
    np.testing.assert_allclose(float(v.weight), 1226.25, rtol=TABLE_RTOL)
    np.testing.assert_allclose(float(v.buoyancy), 1270.725, rtol=TABLE_RTOL)
    np.testing.assert_allclose(np.asarray(v.r_g), [0, 0, 0.05])
    np.testing.assert_allclose(np.asarray(v.r_b), [0, 0, 0])
    np.testing.assert_allclose(np.asarray(v.i_g), 4.926 * np.eye(3), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(v.m_a), np.diag([64.767] * 3 + [0] * 3), rtol=TABLE_RTOL)
    np.testing.assert_allclose(np.asarray(v.d_quad), [77.378] * 3 + [4.0] * 3, rtol=TABLE_RTOL)
    np.testing.assert_allclose(np.asarray(v.d_lin), [5, 5, 5, 1, 1, 1])


def test_odin_matches_spec_formulas():
    m, rho, rho_v, g, cd = 125.0, 1000.0, 965.0, 9.81, 0.5
    vol = m / rho_v
    a = (3 * vol / (4 * np.pi)) ** (1 / 3)
    v = vehicle.odin()
    np.testing.assert_allclose(float(v.buoyancy), rho * g * vol, rtol=EXACT_RTOL)
    np.testing.assert_allclose(np.asarray(v.i_g), 0.4 * m * a**2 * np.eye(3), rtol=EXACT_RTOL)
    np.testing.assert_allclose(np.asarray(v.m_a)[0, 0], rho * vol / 2, rtol=EXACT_RTOL)
    np.testing.assert_allclose(
        np.asarray(v.d_quad)[0], rho * cd * np.pi * a**2 / 2, rtol=EXACT_RTOL
    )
    # M_RB about the origin with r_G = [0, 0, z_g] (Fossen (2021) eq. 3.44)
    zg = 0.05
    m_rb = np.asarray(dynamics.rigid_body_mass(v))
    assert m_rb[0, 4] == pytest.approx(m * zg) and m_rb[1, 3] == pytest.approx(-m * zg)
    assert m_rb[3, 3] == pytest.approx(0.4 * m * a**2 + m * zg**2)


@pytest.fixture(scope="module")
def remus_source():
    path = vehicle.PRESET_DIR / "remus100.toml"
    return tomllib.loads(path.read_text())


def test_remus_matches_prestero_source(remus_source):
    """REMUS 100 (Prestero 2001): every matrix rebuilt from the raw published coefficients of the
    file's [source] table, independently of the [vehicle] table."""
    s = remus_source["source"]
    v = vehicle.preset("remus100")
    mass = s["W"] / s["g"]
    np.testing.assert_allclose(float(v.mass), mass, rtol=FILE_RTOL)
    np.testing.assert_allclose(float(v.weight), s["W"], rtol=FILE_RTOL)
    np.testing.assert_allclose(float(v.buoyancy), s["B"], rtol=FILE_RTOL)
    np.testing.assert_allclose(float(v.rho), s["rho"])
    np.testing.assert_allclose(np.asarray(v.r_g), [s["x_g"], s["y_g"], s["z_g"]])
    np.testing.assert_allclose(np.asarray(v.r_b), [s["x_b"], s["y_b"], s["z_b"]])
    # Prestero's inertia is about the CB (the origin): the rigid-body mass matrix at the origin
    # must carry exactly his Ixx, Iyy, Izz and the m z_g couplings
    m_rb = np.asarray(dynamics.rigid_body_mass(v))
    np.testing.assert_allclose(np.diag(m_rb)[3:], [s["Ixx"], s["Iyy"], s["Izz"]], rtol=FILE_RTOL)
    np.testing.assert_allclose(m_rb[0, 4], mass * s["z_g"], rtol=FILE_RTOL)
    np.testing.assert_allclose(m_rb[1, 3], -mass * s["z_g"], rtol=FILE_RTOL)
    m_a = np.zeros((6, 6))
    m_a[np.diag_indices(6)] = [
        -s["X_udot"],
        -s["Y_vdot"],
        -s["Z_wdot"],
        -s["K_pdot"],
        -s["M_qdot"],
        -s["N_rdot"],
    ]
    m_a[1, 5], m_a[5, 1] = -s["Y_rdot"], -s["N_vdot"]
    m_a[2, 4], m_a[4, 2] = -s["Z_qdot"], -s["M_wdot"]
    np.testing.assert_allclose(np.asarray(v.m_a), m_a, rtol=EXACT_RTOL)
    d_quad = [-s[k] for k in ("X_uu", "Y_vv", "Z_ww", "K_pp", "M_qq", "N_rr")]
    np.testing.assert_allclose(np.asarray(v.d_quad), d_quad, rtol=EXACT_RTOL)


def test_remus_linear_damping_from_stated_assumption(remus_source):
    """d_lin follows the file's stated assumption (Fossen's MSS remus100 time constants) applied
    to Prestero's mass matrix: D_ii = M_ii / T_i (surge, sway, heave, yaw) and
    2 zeta w M_ii with w = sqrt(W z_g / M_ii) (roll, pitch)."""
    s, lin = remus_source["source"], remus_source["source"]["linear_damping_assumptions"]
    v = vehicle.preset("remus100")
    m = np.diag(np.asarray(dynamics.mass_matrix(v)))
    wz = s["W"] * s["z_g"]
    expected = [
        m[0] / lin["T_surge"],
        m[1] / lin["T_sway"],
        m[2] / lin["T_heave"],
        2 * lin["zeta_roll"] * np.sqrt(wz / m[3]) * m[3],
        2 * lin["zeta_pitch"] * np.sqrt(wz / m[4]) * m[4],
        m[5] / lin["T_yaw"],
    ]
    np.testing.assert_allclose(np.asarray(v.d_lin), expected, rtol=D_LIN_RTOL)


@pytest.mark.parametrize("name", vehicle.preset_names())
def test_vehicles_show_round_trips(name, tmp_path, capsys):
    assert cli.main(["vehicles", "show", name]) == 0
    text = capsys.readouterr().out
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    loaded, original = vehicle.load_vehicle_toml(path), vehicle.preset(name)
    for field in ("mass", "r_g", "r_b", "i_g", "m_a", "d_lin", "d_quad", "volume", "rho"):
        np.testing.assert_allclose(getattr(loaded, field), getattr(original, field), rtol=1e-15)
    assert text == vehicles_cli.preset_toml(name)


def test_vehicles_list_and_errors(capsys):
    assert cli.main(["vehicles"]) == 0
    out = capsys.readouterr().out
    assert [line.split()[0] for line in out.splitlines()] == vehicle.preset_names()
    assert cli.main(["vehicles", "show", "nosuch"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("auvjax: error: vehicles: unknown preset 'nosuch'")
    assert len(err.strip().splitlines()) == 1
