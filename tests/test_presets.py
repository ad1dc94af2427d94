"""Each vehicle preset's matrices match its cited numbers; ``auvjax vehicles`` lists and shows.

No preset value was found wrong; the REMUS file rounds its derived values to 6-8 digits."""

import tomllib

import numpy as np
import pytest

from auvjax import actuators, cli, dynamics, vehicle
from auvjax.io import presets as vehicles_cli

#: The ODIN table of docs/model.md prints 6-7 significant digits (half a unit in the last
#: printed digit: 3.9e-6 of 0.129534, 4e-7 of 1270.725; of the 5-digit 64.767 and 77.378,
#: 7.7e-6 and 6.5e-6, which their values, 2.5e-6 and 4.1e-6 off, do not reach).
TABLE_RTOL = 5e-6
#: Numbers derived here from the same published inputs: rounding only (a few float64
#: operations, a few eps (2.2e-16): ~1e-15).
EXACT_RTOL = 1e-12
#: The preset file stores its derived values with 6-8 significant digits (mass, volume and
#: inertia keep 8: half a unit in the last is at most 3e-8 of each; d_lin's 6: D_LIN_RTOL).
FILE_RTOL = 2e-6
#: d_lin is stored with 6 significant digits (1.57046 for 1.570455...).
D_LIN_RTOL = 5e-6


def test_odin_matches_spec_table():
    """docs/model.md: the ODIN-derived sphere from the paper's m, r_G, rho, rho_v, g."""
    v = vehicle.odin()
    np.testing.assert_allclose(float(v.volume), 0.129534, rtol=TABLE_RTOL)
    np.testing.assert_allclose(float(v.weight), 1226.25, rtol=TABLE_RTOL)
    np.testing.assert_allclose(float(v.buoyancy), 1270.725, rtol=TABLE_RTOL)
    # the CG and CB and d_lin are the paper's numbers as given: exact (allclose's rtol 1e-7)
    np.testing.assert_allclose(np.asarray(v.r_g), [0, 0, 0.05])
    np.testing.assert_allclose(np.asarray(v.r_b), [0, 0, 0])
    # the table prints 4.926, 4 digits: half a unit in the last is 1.0e-4 of it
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
    # a float64 product or two: a few ulp, inside approx's default rel 1e-6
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
    # copied from the file's numbers: exact (allclose's default rtol 1e-7)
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
        # the text writes repr (17 digits): the same float64 numbers, exact (1e-15: a few ulp)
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


# --- BlueROV2 Heavy (von Benzon et al. 2022) ---

#: The BlueROV2 Heavy files print the published numbers as they are; derived values (thrust in N,
#: the lag time constant) are stored with 8-9 significant digits.
BLUEROV_FILE_RTOL = 1e-8
#: Tab. A1 rotates the first thruster by angles rounded to two decimals; the file stores the exact
#: mirror positions, within 0.005 rad times the 0.25 m arm of J3(rounded angle) r_1 (0.82 mm seen).
ANGLE_ROUNDING_ATOL = 1.25e-3
KGF = 9.80665  # N per kgf


@pytest.fixture(scope="module")
def bluerov_source():
    path = vehicle.PRESET_DIR / "bluerov2_heavy.toml"
    return tomllib.loads(path.read_text())


@pytest.fixture(scope="module")
def bluerov_thruster_file():
    path = actuators.THRUSTER_DIR / "bluerov2_heavy.toml"
    return tomllib.loads(path.read_text())


def test_bluerov2_vehicle_table_agrees_with_its_source_table(bluerov_source):
    """The [vehicle] table is rebuilt from the raw numbers of its [source] table (Tab. A1 as
    printed, magnitudes): every published value exactly; the three linear-damping entries that
    Tab. A1 gives as zero are the named assumption values instead, and the zeros stay recorded."""
    s = bluerov_source["source"]
    assumed = s["linear_damping_assumptions"]
    v = vehicle.preset("bluerov2_heavy")
    # copies of the printed numbers: exact up to EXACT_RTOL's rounding
    np.testing.assert_allclose(float(v.mass), s["m"], rtol=EXACT_RTOL)
    np.testing.assert_allclose(float(v.volume), s["V"], rtol=EXACT_RTOL)
    np.testing.assert_allclose(float(v.rho), s["rho"], rtol=EXACT_RTOL)
    np.testing.assert_allclose(float(v.gravity), s["g"], rtol=EXACT_RTOL)
    np.testing.assert_allclose(np.asarray(v.r_g), [s["x_g"], s["y_g"], s["z_g"]])
    np.testing.assert_allclose(np.asarray(v.r_b), [s["x_b"], s["y_b"], s["z_b"]], rtol=EXACT_RTOL)
    np.testing.assert_allclose(
        np.asarray(v.i_g), np.diag([s["Ix"], s["Iy"], s["Iz"]]), rtol=EXACT_RTOL
    )
    keys = ("X_udot", "Y_vdot", "Z_wdot", "K_pdot", "M_qdot", "N_rdot")
    np.testing.assert_allclose(np.asarray(v.m_a), np.diag([s[k] for k in keys]), rtol=EXACT_RTOL)
    d_quad = [s[k] for k in ("X_uu", "Y_vv", "Z_ww", "K_pp", "M_qq", "N_rr")]
    np.testing.assert_allclose(np.asarray(v.d_quad), d_quad, rtol=EXACT_RTOL)
    # d_lin: published where Tab. A1 gives a value, the named assumption where it gives 0
    assert [s["Y_v"], s["K_p"], s["N_r"]] == [0.0, 0.0, 0.0]
    d_lin = [
        s["X_u"],
        assumed["Y_v_wu2018"],
        s["Z_w"],
        assumed["K_p_wu2018"],
        s["M_q"],
        assumed["N_r_wu2018"],
    ]
    np.testing.assert_allclose(np.asarray(v.d_lin), d_lin, rtol=EXACT_RTOL)


#: Values transcribed by hand from von Benzon et al. (2022), Tab. A1 (magnitudes, as printed), and
#: the assumed linear damping of Wu (2018): the preset must carry them (typed here, not read from
#: the preset's own file). SI units.
VON_BENZON = {
    "g": (9.82, "m/s^2"),
    "rho": (1000.0, "fresh water, kg/m^3"),
    "m": (13.5, "experimental, kg"),
    "V": (0.0134, "experimental, m^3"),
    "I": ((0.26, 0.23, 0.37), "CAD, about the CG, kg m^2"),
    "r_b": ((0.0, 0.0, -0.01), "CAD, CB 1 cm above the CG, m"),
    "M_A": ((6.36, 7.12, 18.68, 0.189, 0.135, 0.222), "Eidsvik's method, kg and kg m^2"),
    "D_lin": ((13.7, 0.0, 33.0, 0.0, 0.8, 0.0), "experimental, N s/m and N m s/rad"),
    "D_quad": ((141.0, 217.0, 190.0, 1.19, 0.47, 1.5), "experimental"),
}
WU2018_LINEAR = {1: 6.22, 3: 0.07, 5: 0.07}  # sway, roll, yaw: -Y_v, -K_p, -N_r (assumption)


def test_bluerov2_matches_von_benzon_table():
    """The BlueROV2 Heavy preset against numbers typed from Tab. A1: mass, volume, water, gravity,
    CG at the origin, CB, inertia, added mass, drag; M = M_RB + M_A positive definite with the
    published diagonal."""
    p = {k: val for k, (val, _) in VON_BENZON.items()}
    v = vehicle.preset("bluerov2_heavy")
    for field, key in (("mass", "m"), ("volume", "V"), ("rho", "rho"), ("gravity", "g")):
        np.testing.assert_allclose(float(getattr(v, field)), p[key], rtol=EXACT_RTOL)
    np.testing.assert_array_equal(np.asarray(v.r_g), [0.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(v.r_b), p["r_b"], rtol=EXACT_RTOL)
    np.testing.assert_allclose(np.asarray(v.i_g), np.diag(p["I"]), rtol=EXACT_RTOL)
    np.testing.assert_allclose(np.asarray(v.m_a), np.diag(p["M_A"]), rtol=EXACT_RTOL)
    np.testing.assert_allclose(np.asarray(v.d_quad), p["D_quad"], rtol=EXACT_RTOL)
    d_lin = np.asarray(v.d_lin)
    published = [i for i in range(6) if i not in WU2018_LINEAR]
    np.testing.assert_allclose(d_lin[published], np.asarray(p["D_lin"])[published], rtol=EXACT_RTOL)
    np.testing.assert_allclose(
        d_lin[list(WU2018_LINEAR)], list(WU2018_LINEAR.values()), rtol=EXACT_RTOL
    )
    m = np.asarray(dynamics.mass_matrix(v))
    expected = np.diag([p["m"]] * 3 + list(p["I"])) + np.diag(p["M_A"])
    np.testing.assert_allclose(m, expected, rtol=EXACT_RTOL)
    assert np.linalg.eigvalsh(m).min() > 0.0


def test_bluerov2_weight_exceeds_buoyancy_as_published():
    """W - B = m g - rho g V = 13.5 * 9.82 - 1000 * 9.82 * 0.0134 = +0.982 N (Tab. A1): the
    vehicle is slightly heavy and sinks (the simulator file's 0.0135 m^3 would make it neutral)."""
    p = {k: val for k, (val, _) in VON_BENZON.items()}
    v = vehicle.preset("bluerov2_heavy")
    expected = p["m"] * p["g"] - p["rho"] * p["g"] * p["V"]
    # W - B cancels 132.6 N to 0.982 N: eps (2.2e-16) times 135, 3e-14 relative, in both
    assert expected == pytest.approx(0.982, rel=1e-12)
    w_minus_b = float(v.weight) - float(v.buoyancy)
    assert w_minus_b > 0.0
    np.testing.assert_allclose(w_minus_b, expected, rtol=EXACT_RTOL)
    # g(eta) at rest is -(W - B) in heave, so M nu' = -g(eta) pushes the vehicle down (+z); the
    # CB straight above the CG gives no moment
    g0 = np.asarray(dynamics.restoring(v, np.zeros(6)))
    # terms of ~132 N and their moments: eps times those, ~3e-14
    np.testing.assert_allclose(g0, [0, 0, -expected, 0, 0, 0], atol=1e-12)


def _rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_bluerov2_thruster_layout_rebuilds_from_table_a1(bluerov_thruster_file):
    """Positions r_i = J3(a_i) r_1 and directions d_i = sign * J3(b_i) e_1 (Tab. A1, with its
    misprinted b_3 = 3pi/4 read as 3pi/2), limits from the T200's 16 V figures, lag from Eq. (19);
    the allocation matrix has rank 6 and unit force columns."""
    s = bluerov_thruster_file["source"]
    table = bluerov_thruster_file["thrusters"]
    thr = actuators.load_thrusters("bluerov2_heavy")
    b = np.asarray(thr.b)
    assert b.shape == (6, 8)
    assert np.linalg.matrix_rank(b) == 6
    # the directions are normalised when loaded: 1 to a few ulp
    np.testing.assert_allclose(np.linalg.norm(b[:3], axis=0), np.ones(8), rtol=1e-12)
    r = np.asarray(table["positions"])
    rotated = [_rot_z(a) @ s["r_horizontal"] for a in s["alpha"]]
    rotated += [_rot_z(a) @ s["r_vertical"] for a in s["gamma"]]
    np.testing.assert_allclose(r, rotated, atol=ANGLE_ROUNDING_ATOL)
    # exact mirror images of T1 and T5
    mirror = np.array([[1, 1, 1], [1, -1, 1], [-1, 1, 1], [-1, -1, 1]])
    # sign flips of the same printed numbers: exact
    np.testing.assert_allclose(r[:4], mirror * s["r_horizontal"], rtol=1e-12)
    np.testing.assert_allclose(r[4:], mirror * s["r_vertical"], rtol=1e-12)
    # the file's 16 digits of 3 pi / 2 and 3 pi / 4: a few ulp, inside approx's rel 1e-6
    assert s["beta"][2] == pytest.approx(1.5 * np.pi) and s["beta_3_printed"] == pytest.approx(
        0.75 * np.pi
    )
    e = [_rot_z(a) @ s["e_horizontal"] for a in s["beta"]] + [np.asarray(s["e_vertical"])] * 4
    d = s["sign"] * np.asarray(e)
    # the files print 1 / sqrt(2) as 0.70710678 (1.2e-9 short), B's columns are normalised;
    # the moments add the <= 0.25 m arm: 1e-8
    np.testing.assert_allclose(b[:3].T, d, atol=1e-8)
    np.testing.assert_allclose(b[3:].T, np.cross(r, d), atol=1e-8)
    np.testing.assert_allclose(
        np.asarray(thr.f_max), s["T200_forward_16V_kgf"] * s["kgf"], rtol=BLUEROV_FILE_RTOL
    )
    np.testing.assert_allclose(
        np.asarray(thr.f_min), -s["T200_reverse_16V_kgf"] * s["kgf"], rtol=BLUEROV_FILE_RTOL
    )
    (b1, b0), (_, _, a1, a0) = s["K_num"], s["K_den"]
    np.testing.assert_allclose(np.asarray(thr.t_lag), a1 / a0 - b1 / b0, rtol=BLUEROV_FILE_RTOL)


#: ArduSub's SUB_FRAME_VECTORED_6DOF motor factors (AP_Motors6DOF.cpp), typed by hand: for T1..T4
#: (forward, lateral, yaw), for T5..T8 (throttle, roll, pitch); throttle > 0 ascends (-z).
ARDUSUB_HORIZONTAL = [(-1, 1, 1), (-1, -1, -1), (1, 1, -1), (1, -1, 1)]
ARDUSUB_VERTICAL = [(-1, 1, -1), (-1, -1, -1), (-1, 1, 1), (-1, -1, 1)]


def test_bluerov2_thrust_directions_follow_ardusub_factors():
    """Positive thrust is each T200's forward thrust: the signs of the allocation matrix match
    ArduSub's Vectored_6DOF factors, which follow the direction each thruster's front points."""
    b = np.asarray(actuators.load_thrusters("bluerov2_heavy").b)
    for i, (fwd, lat, yaw) in enumerate(ARDUSUB_HORIZONTAL):
        np.testing.assert_array_equal(np.sign(b[[0, 1, 5], i]), [fwd, lat, yaw])
    for i, (thr, roll, pitch) in enumerate(ARDUSUB_VERTICAL):
        np.testing.assert_array_equal(np.sign(b[[2, 3, 4], 4 + i]), [-thr, roll, pitch])


def test_bluerov2_pure_surge_from_horizontal_thrusters():
    """Equal thrust magnitude on T1..T4, front pair reversed, rear pair forward: pure surge
    2 sqrt(2) f with no sway, heave, roll or yaw; the only other component is the pitch moment of
    a force 8.5 cm below the CG, z_h X. The verticals give pure heave."""
    thr = actuators.load_thrusters("bluerov2_heavy")
    b = np.asarray(thr.b)
    f = 10.0
    tau = b @ (f * np.array([-1.0, -1.0, 1.0, 1.0, 0, 0, 0, 0]))
    # sums of four float64 products of normalised columns: a few eps of the ~30 N, ~2 N m terms
    np.testing.assert_allclose(tau[0], 2 * np.sqrt(2) * f, rtol=1e-12)
    np.testing.assert_allclose(tau[[1, 2, 3, 5]], 0.0, atol=1e-12)
    np.testing.assert_allclose(tau[4], 0.085 * tau[0], rtol=1e-12)
    heave = b @ (f * np.array([0, 0, 0, 0, 1.0, 1.0, 1.0, 1.0]))
    np.testing.assert_allclose(heave, [0, 0, 4 * f, 0, 0, 0], atol=1e-12)
    # a pure surge command is met exactly, the verticals cancelling that pitch moment
    cmd = np.array([50.0, 0, 0, 0, 0, 0])
    alloc = np.asarray(actuators.allocate(thr, cmd))
    # B B^+ cmd in float64: eps times |cmd| = 50 N and cond(B) (~10): ~1e-13
    np.testing.assert_allclose(b @ alloc, cmd, atol=1e-9)
    assert np.all(alloc <= np.asarray(thr.f_max)) and np.all(alloc >= np.asarray(thr.f_min))
