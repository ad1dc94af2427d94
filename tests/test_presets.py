"""Each vehicle preset's matrices match its cited numbers; ``auvjax vehicles`` lists and shows.

No preset value was found wrong; the REMUS file rounds its derived values to 6-8 digits."""

import tomllib

import numpy as np
import pytest

from auvjax import cli, dynamics, vehicle
from auvjax.io import presets as vehicles_cli

#: The ODIN table of docs/model.md prints 6-7 significant digits.
TABLE_RTOL = 5e-6
#: Numbers derived here from the same published inputs: rounding only.
EXACT_RTOL = 1e-12
#: The preset file stores its derived values with 6-8 significant digits.
FILE_RTOL = 2e-6
#: d_lin is stored with 6 significant digits (1.57046 for 1.570455...).
D_LIN_RTOL = 5e-6


def test_odin_matches_spec_table():
    """docs/model.md: the ODIN-derived sphere from the paper's m, r_G, rho, rho_v, g."""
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


def test_remus_vehicle_table_agrees_with_its_source_table(remus_source):
    """The preset file is consistent with itself: every matrix of its [vehicle] table rebuilt from
    the raw coefficients of its [source] table (the values themselves are checked against
    Prestero's tables in :func:`test_remus_matches_prestero_tables`)."""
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


#: Values transcribed by hand from Prestero (2001), each with its table: the preset must carry them
#: (typed here, not read from the preset's own file). SI units; Prestero's sign conventions.
PRESTERO = {
    "W": (299.0, "Tab. 2.3, measured vehicle weight, N"),
    "B": (306.0, "Tab. 2.3, vehicle buoyancy, N"),
    "rho": (1030.0, "Tab. 2.7, seawater density, kg/m^3"),
    "z_g": (1.96e-2, "Tab. 2.5, CG below the CB, m"),
    "Ixx": (1.77e-1, "Tab. 2.6, about the CB, kg m^2"),
    "Iyy": (3.45, "Tab. 2.6, about the CB, kg m^2"),
    "Izz": (3.45, "Tab. 2.6, about the CB, kg m^2"),
    "X_udot": (-9.30e-1, "Tab. C.5, kg"),
    "Y_vdot": (-3.55e1, "Tab. C.5, kg"),
    "Y_rdot": (1.93, "Tab. C.5, kg m/rad"),
    "K_pdot": (-7.04e-2, "Tab. C.5, kg m^2/rad"),
    "M_qdot": (-4.88, "Tab. C.5, kg m^2/rad"),
    "X_uu": (-1.62, "Tab. C.1, X_u|u|, kg/m"),
    "N_rr": (-9.40e1, "Tab. C.2, N_r|r|, kg m^2/rad^2"),
}


def test_remus_matches_prestero_tables():
    """The REMUS 100 preset against numbers typed from Prestero's tables (not from the preset
    file): weight, buoyancy, density, CG, inertia about the CB, added mass and drag."""
    v = vehicle.preset("remus100")
    p = {k: val for k, (val, _) in PRESTERO.items()}
    np.testing.assert_allclose(float(v.weight), p["W"], rtol=FILE_RTOL)
    np.testing.assert_allclose(float(v.buoyancy), p["B"], rtol=FILE_RTOL)
    np.testing.assert_allclose(float(v.rho), p["rho"], rtol=EXACT_RTOL)
    np.testing.assert_allclose(np.asarray(v.r_g), [0.0, 0.0, p["z_g"]], rtol=EXACT_RTOL)
    # the rigid-body mass matrix at the origin (the CB) carries Prestero's inertia
    m_rb = np.asarray(dynamics.rigid_body_mass(v))
    np.testing.assert_allclose(np.diag(m_rb)[3:], [p["Ixx"], p["Iyy"], p["Izz"]], rtol=FILE_RTOL)
    m_a = np.asarray(v.m_a)
    np.testing.assert_allclose(
        [m_a[0, 0], m_a[1, 1], m_a[3, 3], m_a[4, 4], m_a[1, 5]],
        [-p["X_udot"], -p["Y_vdot"], -p["K_pdot"], -p["M_qdot"], -p["Y_rdot"]],
        rtol=EXACT_RTOL,
    )
    d_quad = np.asarray(v.d_quad)
    np.testing.assert_allclose([d_quad[0], d_quad[5]], [-p["X_uu"], -p["N_rr"]], rtol=EXACT_RTOL)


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
