"""Vehicle run logs (auvjax.io.logs): CSV and NPZ round trips for each alternative (Euler or
quaternion attitude, tau or thrust, measured velocities or none), the quaternion conversion
against an independent NumPy one, the force of a thrust log through the ODIN allocation, and
one test per bad log: a ValueError of one line naming the file and the row or column."""

from __future__ import annotations

import itertools
import math
import os
from pathlib import Path

import numpy as np
import pytest

from auvjax import kinematics
from auvjax.actuators import load_thrusters
from auvjax.io import logs

#: Samples of the round-trip logs.
N = 60
#: float64 rounding of an angle wrapped on writing and unwrapped on reading, or taken through a
#: quaternion and its rotation matrix, rad.
#: eps (2.2e-16) times the 2 pi k added and removed (yaw up to ~8 rad) or the few operations
#: of the rotation: ~1e-15, 1e-12.
ANGLE_TOL = 1e-12
#: Rounding of B f for thrusts of a few tens of N.
#: eps times 8 products of |B| ~ 1 and |f| ~ 1e2 (std 30 N): ~1e-13, 1e-12.
FORCE_TOL = 1e-12


def _motion(n: int = N, seed: int = 0):
    """t (n,) unevenly spaced, eta (n, 6) with a yaw that crosses +-pi and goes on past 2 pi
    (so wrapping on writing and unwrapping on reading are both exercised), tau (n, 6), thrust
    (n, 8), nu (n, 6)."""
    rng = np.random.default_rng(seed)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.05, 0.15, n - 1))])
    s = np.linspace(0.0, 1.0, n)
    eta = np.column_stack(
        [
            2.0 * s,
            np.sin(3 * s),
            1.0 + 0.5 * s,
            0.3 * np.sin(7 * s),
            0.4 * np.cos(5 * s),
            2.6 + 5.0 * s,
        ]
    )
    tau = rng.normal(0.0, 20.0, (n, 6))
    thrust = rng.normal(0.0, 30.0, (n, 8))
    nu = rng.normal(0.0, 0.5, (n, 6))
    return t, eta, tau, thrust, nu


def euler_of_quaternion(q: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (n, 3) of unit quaternions q (n, 4) [w, x, y, z], body to NED: the
    textbook closed form, independent of the package."""
    w, x, y, z = q.T
    return np.column_stack(
        [
            np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
            np.arcsin(np.clip(2 * (w * y - x * z), -1.0, 1.0)),
            np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)),
        ]
    )


def _write_csv(path: Path, cols: dict[str, list]) -> Path:
    """A CSV written by hand (not by write_log): a header and the cells as given (repr of a
    number)."""
    names = list(cols)
    rows = zip(*(cols[k] for k in names), strict=True)
    cells = [[c if isinstance(c, str) else repr(float(c)) for c in row] for row in rows]
    path.write_text("\n".join(",".join(r) for r in [names, *cells]) + "\n")
    return path


@pytest.mark.parametrize(
    "suffix, attitude, kind, with_nu",
    list(itertools.product((".csv", ".npz"), ("euler", "quaternion"), ("tau", "thrust"), (0, 1))),
)
def test_round_trip(tmp_path, suffix, attitude, kind, with_nu):
    t, eta, tau, thrust, nu = _motion()
    forces = {"tau": tau} if kind == "tau" else {"thrust": thrust}
    path = logs.write_log(
        tmp_path / f"run{suffix}", t, eta, nu=nu if with_nu else None, attitude=attitude, **forces
    )
    assert path == tmp_path / f"run{suffix}"
    log = logs.read_log(path)
    assert log.path == str(path)
    assert log.n == N and log.dt == np.median(np.diff(t))
    # every column but the angles comes back to the bit (CSV: full precision)
    np.testing.assert_array_equal(log.t, t)
    np.testing.assert_array_equal(log.eta[:, :3], eta[:, :3])
    np.testing.assert_allclose(log.eta[:, 3:], eta[:, 3:], rtol=0, atol=ANGLE_TOL)
    assert np.abs(np.diff(log.eta[:, 5])).max() < 0.2  # unwrapped: no 2 pi jump
    if kind == "tau":
        assert log.thrust is None
        np.testing.assert_array_equal(log.tau, tau)
    else:
        assert log.tau is None
        np.testing.assert_array_equal(log.thrust, thrust)
    if with_nu:
        np.testing.assert_array_equal(log.nu, nu)
    else:
        assert log.nu is None
    for a in (log.t, log.eta, log.tau, log.thrust, log.nu):
        assert a is None or a.dtype == np.float64


def test_csv_keeps_full_precision(tmp_path):
    t, eta, tau, _, _ = _motion(4)
    eta[:, 0] = [0.1 + 0.2, 1 / 3, math.pi * 1e-7, 2.0**-40]
    log = logs.read_log(logs.write_log(tmp_path / "p.csv", t, eta, tau=tau))
    # bit-identical: the shortest repr reads back to the same float64
    np.testing.assert_array_equal(log.eta[:, 0], eta[:, 0])
    assert "0.30000000000000004" in (tmp_path / "p.csv").read_text()


def test_quaternion_log_matches_an_independent_conversion(tmp_path):
    """A hand-written quaternion CSV (from quat_from_euler, norms 0.93..1.07, sign flipped on
    every other row, yaw crossing +-pi) reads back as the known Euler angles, as the NumPy
    closed form gives them once unwrapped."""
    n = 50
    s = np.linspace(0.0, 1.0, n)
    angles = np.column_stack([0.5 * np.sin(4 * s), 0.6 * s - 0.3, 2.9 + 0.8 * s])
    q = np.array(kinematics.quat_from_euler(angles.T)).T
    q *= np.linspace(0.93, 1.07, n)[:, None] * np.where(np.arange(n) % 2, -1.0, 1.0)[:, None]
    cols = {"t": 0.1 * np.arange(n), "x": s, "y": s, "z": s}
    cols |= dict(zip(logs.QUATERNION, q.T, strict=True))
    cols |= {name: np.zeros(n) for name in logs.TAU}
    log = logs.read_log(_write_csv(tmp_path / "q.csv", cols))
    unit = q / np.linalg.norm(q, axis=1, keepdims=True)
    expected = np.unwrap(euler_of_quaternion(unit), axis=0)
    np.testing.assert_allclose(log.eta[:, 3:], expected, rtol=0, atol=ANGLE_TOL)
    np.testing.assert_allclose(log.eta[:, 3:], angles, rtol=0, atol=ANGLE_TOL)
    assert log.eta[-1, 5] > math.pi  # went past +pi without a jump to -pi


def test_spreadsheet_csv_reads(tmp_path):
    """A byte-order mark, CRLF line ends, spaces around cells and blank lines at the end."""
    t, eta, tau, _, _ = _motion(5)
    path = logs.write_log(tmp_path / "a.csv", t, eta, tau=tau)
    text = path.read_text().replace(",", " , ").replace("\n", "\r\n")
    path.write_bytes(b"\xef\xbb\xbf" + (text + "\r\n\r\n").encode())
    log = logs.read_log(path)
    # bit-identical: the same digits, spaced and terminated differently
    np.testing.assert_array_equal(log.t, t)
    np.testing.assert_array_equal(log.tau, tau)


def test_force_of_a_thrust_log_through_the_odin_allocation(tmp_path):
    b = np.asarray(load_thrusters("odin").b)
    t, eta, tau, _, _ = _motion()
    thrust = np.random.default_rng(1).normal(0.0, 30.0, (N, b.shape[1]))
    log = logs.read_log(logs.write_log(tmp_path / "f.npz", t, eta, thrust=thrust))
    expected = np.array([b @ f for f in thrust])  # tau = B f, sample by sample
    np.testing.assert_allclose(logs.force(log, b), expected, rtol=0, atol=FORCE_TOL)
    tau_log = logs.read_log(logs.write_log(tmp_path / "t.npz", t, eta, tau=tau))
    # bit-identical: a logged tau is returned as stored
    np.testing.assert_array_equal(logs.force(tau_log, None), tau)
    np.testing.assert_array_equal(logs.force(tau_log, b), tau)


@pytest.mark.parametrize("allocation", ["none", "narrow", "not 6 rows"])
def test_force_without_the_right_allocation_says_what_to_set(tmp_path, allocation):
    b = np.asarray(load_thrusters("odin").b)
    t, eta, _, _, _ = _motion()
    path = logs.write_log(tmp_path / "f.csv", t, eta, thrust=np.ones((N, b.shape[1])))
    given = {"none": None, "narrow": b[:, :-1], "not 6 rows": b[:5]}[allocation]
    with pytest.raises(ValueError) as err:
        logs.force(logs.read_log(path), given)
    msg = str(err.value)
    assert str(path) in msg and "[actuators] thrusters" in msg and "\n" not in msg
    if allocation == "none":
        assert f"gives thruster forces f_1..f_{b.shape[1]}, not tau" in msg
    else:
        assert f"not (6, {b.shape[1]})" in msg


def test_read_logs(tmp_path):
    t, eta, tau, thrust, _ = _motion()
    a = logs.write_log(tmp_path / "a.csv", t, eta, tau=tau)
    b = logs.write_log(tmp_path / "b.npz", t + 1.0, eta, thrust=thrust)
    got = logs.read_logs([b, str(a)])
    assert [g.path for g in got] == [str(b), str(a)]
    assert got[0].t[0] == 1.0 and got[1].tau is not None
    assert [g.path for g in logs.read_logs(a)] == [str(a)]
    with pytest.raises(ValueError, match="no log files"):
        logs.read_logs([])


# ---- bad logs -----------------------------------------------------------------------------------


def _cols(n: int = 5, attitude: str = "euler", kind: str = "tau", nu: bool = False):
    """Columns of a valid log, as lists of numbers (a case then edits them); the yaw wrapped
    into (-pi, pi] as a logger writes it."""
    t, eta, tau, thrust, vel = _motion(n)
    eta[:, 5] = np.angle(np.exp(1j * eta[:, 5]))
    cols = {"t": list(t), "x": list(eta[:, 0]), "y": list(eta[:, 1]), "z": list(eta[:, 2])}
    if attitude == "euler":
        cols |= {k: list(v) for k, v in zip(logs.EULER, eta[:, 3:].T, strict=True)}
    else:
        q = np.asarray(kinematics.quat_from_euler(eta[:, 3:].T))
        cols |= {k: list(v) for k, v in zip(logs.QUATERNION, q, strict=True)}
    if kind == "tau":
        cols |= {k: list(v) for k, v in zip(logs.TAU, tau.T, strict=True)}
    else:
        cols |= {f"f_{i + 1}": list(thrust[:, i]) for i in range(thrust.shape[1])}
    if nu:
        cols |= {k: list(v) for k, v in zip(logs.VELOCITY, vel.T, strict=True)}
    return cols


def _edit(cols, drop=(), add=None, cell=None):
    for k in drop:
        del cols[k]
    for k, v in (add or {}).items():
        cols[k] = v
    if cell is not None:
        name, row, value = cell  # row: 1-based data row
        cols[name][row - 1] = value
    return cols


def _csv(**kw):
    layout = _layout(kw)

    def make(path):
        return _write_csv(path.with_suffix(".csv"), _edit(_cols(**layout), **kw))

    return make


def _npz(**kw):
    layout = _layout(kw)

    def make(path):
        cols = _edit(_cols(**layout), **kw)
        path = path.with_suffix(".npz")
        np.savez(path, **{k: np.asarray(v) for k, v in cols.items()})
        return path

    return make


def _layout(kw):
    return {k: kw.pop(k) for k in ("n", "attitude", "kind", "nu") if k in kw}


def _text(text: str | bytes, suffix: str = ".csv"):
    def make(path):
        path = path.with_suffix(suffix)
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
        return path

    return make


def _lines(edit):
    """A valid CSV's text, edited line by line (``edit(lines)``, line 0 the header)."""

    def make(path):
        path = _write_csv(path.with_suffix(".csv"), _cols())
        lines = path.read_text().splitlines()
        edit(lines)
        path.write_text("\n".join(lines) + "\n")
        return path

    return make


def _quat(row: int, q):
    """Quaternion log with row ``row`` (1-based) set to the quaternion q."""

    def make(path):
        cols = _cols(attitude="quaternion")
        for k, v in zip(logs.QUATERNION, q, strict=True):
            cols[k][row - 1] = float(v)
        return _write_csv(path.with_suffix(".csv"), cols)

    return make


def _missing(path):
    return path.with_suffix(".csv")


def _a_single_array(path):
    path = path.with_suffix(".npz")
    with open(path, "wb") as fh:
        np.save(fh, np.zeros(3))
    return path


_Q_VERTICAL = np.asarray(kinematics.quat_from_euler(np.array([0.2, math.pi / 2, 0.1])))
_DEG = np.degrees(np.column_stack([_cols()[k] for k in logs.EULER]))

BAD = {
    "unknown suffix": (_text("t,x\n1,2\n", ".txt"), ["unknown suffix '.txt'"]),
    "no such file": (_missing, ["cannot read"]),
    "empty file": (_text(""), ["empty file"]),
    "blank lines only": (_text("\n  \n\n"), ["empty file"]),
    "header only": (
        _lines(lambda ls: ls.__delitem__(slice(1, None))),
        ["0 data rows", f"at least {logs.MIN_SAMPLES}"],
    ),
    "one row": (
        _lines(lambda ls: ls.__delitem__(slice(2, None))),
        ["1 data row;", f"at least {logs.MIN_SAMPLES}"],
    ),
    "not UTF-8": (_text(b"t,x\n\xff\xfe\x00\n"), ["not a text CSV"]),
    "not a number": (_csv(cell=("x", 3, "1.2.3")), ["row 3 (line 4)", "column 'x'", "'1.2.3'"]),
    "empty cell": (_csv(cell=("tau_heave", 2, "")), ["row 2 (line 3)", "column 'tau_heave'"]),
    "extra cell": (_lines(lambda ls: ls.__setitem__(2, ls[2] + ",0.5")), ["row 2 (line 3)"]),
    "missing cell": (
        _lines(lambda ls: ls.__setitem__(4, ls[4].rsplit(",", 1)[0])),
        ["row 4 (line 5)", "12 cells, the header has 13"],
    ),
    "blank line inside": (
        _lines(lambda ls: ls.__setitem__(3, "\n" + ls[3] + ",1")),
        ["row 3 (line 5)"],  # the blank line is skipped, not counted as a row
    ),
    "huge cell": (
        _csv(cell=("x", 2, "1" * (1 << 18))),
        ["row 2 (line 3)", "not valid CSV", "field larger than field limit"],
    ),
    "nan": (_csv(cell=("y", 4, "nan")), ["row 4 (line 5)", "column 'y'", "nan", "finite"]),
    "inf": (_csv(cell=("tau_yaw", 2, "-inf")), ["row 2 (line 3)", "column 'tau_yaw'", "-inf"]),
    "t repeated": (_lines(lambda ls: ls.__setitem__(3, ls[2])), ["row 3 (line 4)", "column 't'"]),
    "t decreasing": (_csv(cell=("t", 5, -1.0)), ["row 5 (line 6)", "column 't'", "-1.0"]),
    "missing x": (_csv(drop=["x"]), ["column 'x'", "missing"]),
    "missing t": (_csv(drop=["t"]), ["column 't'", "missing"]),
    "unknown column": (_csv(add={"speed": [0] * 5}), ["column 'speed'", "unknown"]),
    "misspelled column": (_csv(add={"Psi": [0] * 5}, drop=["psi"]), ["'Psi'", "'psi'?"]),
    "empty column name": (
        _lines(lambda ls: ls.__setitem__(0, ls[0] + ",")),
        ["column 14 has an empty name"],
    ),
    "column twice": (
        _lines(lambda ls: ls.__setitem__(0, ls[0].replace("y", "x", 1))),
        ["column 'x'", "twice"],
    ),
    "tau and thrust": (_csv(add={"f_1": [0] * 5}), ["column 'f_1'", "mixed"]),
    "thrust and tau": (
        _csv(kind="thrust", add={"tau_yaw": [0] * 5}),
        ["column 'tau_yaw'", "mixed"],
    ),
    "euler and quaternion": (
        _csv(add={k: [0.5] * 5 for k in logs.QUATERNION}),
        ["column 'qw'", "both Euler"],
    ),
    "no attitude": (_csv(drop=logs.EULER), ["column 'phi'", "missing"]),
    "partial euler": (_csv(drop=["psi"]), ["column 'psi'", "missing"]),
    "partial quaternion": (_csv(attitude="quaternion", drop=["qz"]), ["column 'qz'"]),
    "partial tau": (_csv(drop=["tau_pitch", "tau_yaw"]), ["column 'tau_pitch'", "missing"]),
    "no force": (_csv(drop=logs.TAU), ["column 'tau_surge'", "missing"]),
    "partial velocities": (_csv(nu=True, drop=["p", "q", "r"]), ["column 'p'", "u..r or none"]),
    "thrust gap": (_csv(kind="thrust", drop=["f_2"]), ["column 'f_2'", "f_1, f_3"]),
    "thrust from 2": (_csv(kind="thrust", drop=["f_1"]), ["column 'f_1'", "missing"]),
    "phi in degrees": (
        _csv(drop=["phi"], add={"phi": list(_DEG[:, 0] + 30)}),
        ["column 'phi'", "degrees?", f"{(_DEG[:, 0] + 30).max():.6g}"],
    ),
    "theta in degrees": (
        _csv(drop=["theta"], add={"theta": list(_DEG[:, 1])}),
        ["column 'theta'", "degrees?", f"{_DEG[np.argmax(np.abs(_DEG[:, 1])), 1]:.6g}"],
    ),
    "psi in degrees": (
        _csv(drop=["psi"], add={"psi": list(_DEG[:, 2])}),
        ["column 'psi'", "degrees?", f"{_DEG[:, 2].max():.6g}"],
    ),
    "euler pitch at the limit": (
        _csv(cell=("theta", 3, logs.PITCH_LIMIT)),
        ["row 3 (line 4)", "pitch", "singularity"],
    ),
    "quaternion norm high": (_quat(2, [1.2, 0.0, 0.0, 0.0]), ["row 2 (line 3)", "norm 1.2"]),
    "quaternion zero": (_quat(4, [0.0, 0.0, 0.0, 0.0]), ["row 4 (line 5)", "norm 0"]),
    "quaternion vertical": (_quat(3, _Q_VERTICAL), ["row 3 (line 4)", "pitch", "quaternion"]),
    "npz not an archive": (_text(b"not a zip file at all", ".npz"), ["not an NPZ"]),
    "npz one array": (_a_single_array, ["not an NPZ"]),
    "npz unknown key": (_npz(add={"foo": [0.0] * 5}), ["key 'foo'", "unknown"]),
    "npz 2-D key": (_npz(add={"y": [[0.0, 1.0]] * 5}), ["key 'y'", "1-D"]),
    "npz short key": (_npz(add={"z": [0.0] * 4}), ["key 'z'", "4 values", "'t' has 5"]),
    "npz text key": (_npz(add={"x": ["a"] * 5}), ["key 'x'", "numbers"]),
    "npz nan": (_npz(cell=("z", 3, np.nan)), ["row 3: key 'z'", "finite"]),
    "npz t repeated": (_npz(cell=("t", 2, 0.0)), ["row 2: key 't'"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_log_names_the_file_and_the_place(tmp_path, case):
    make, expected = BAD[case]
    path = make(tmp_path / "run")
    with pytest.raises(ValueError) as err:
        logs.read_log(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: "), msg
    assert "\n" not in msg, msg
    for part in expected:
        assert part in msg, (part, msg)


# ---- writing ------------------------------------------------------------------------------------


def _nan_at(row: int, col: int) -> np.ndarray:
    eta = np.zeros((5, 6))
    eta[row - 1, col] = np.nan
    return eta


WRITE_BAD = {
    "tau and thrust": ({"thrust": np.ones((5, 8))}, ["exactly one of tau and thrust"]),
    "no force": ({"tau": None}, ["exactly one of tau and thrust"]),
    "eta shape": ({"eta": np.zeros((5, 5))}, ["eta has shape (5, 5)", "(n, 6), n = 5"]),
    "tau shape": ({"tau": np.zeros((4, 6))}, ["tau has shape (4, 6)"]),
    "t shape": ({"t": np.zeros((5, 1))}, ["t has shape (5, 1)"]),
    "attitude": ({"attitude": "matrix"}, ["attitude must be one of"]),
    "t not increasing": ({"t": [0.0, 1.0, 1.0, 2.0, 3.0]}, ["row 3", "column 't'"]),
    "nan": ({"eta": _nan_at(2, 3)}, ["row 2", "column 'phi'", "finite"]),
    "nan in a quaternion log": (
        {"eta": _nan_at(4, 5), "attitude": "quaternion"},
        ["row 4", "column 'qw'", "finite"],
    ),
    "pitch": ({"eta": np.eye(5, 6, 4) * math.pi / 2}, ["row 1", "pitch"]),
}


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
@pytest.mark.parametrize("case", list(WRITE_BAD))
def test_write_refuses_what_read_would(tmp_path, case, suffix):
    """The refusal names the file; a file already there is left as it was, with no temporary
    file beside it."""
    change, expected = WRITE_BAD[case]
    base = {"tau": np.zeros((5, 6))}
    path = tmp_path / f"out{suffix}"
    path.write_bytes(b"before")
    with pytest.raises(ValueError) as err:
        logs.write_log(path, **({"t": np.arange(5.0), "eta": np.zeros((5, 6))} | base | change))
    msg = str(err.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg, msg
    for part in expected:
        assert part in msg, (part, msg)
    assert path.read_bytes() == b"before"
    assert os.listdir(tmp_path) == [path.name]


def test_write_unknown_suffix(tmp_path):
    t, eta, tau, _, _ = _motion(5)
    with pytest.raises(ValueError, match=r"out\.txt: unknown suffix '\.txt'"):
        logs.write_log(tmp_path / "out.txt", t, eta, tau=tau)


def test_write_is_atomic_and_replaces(tmp_path):
    t, eta, tau, thrust, _ = _motion(5)
    path = tmp_path / "sub" / "run.csv"
    logs.write_log(path, t, eta, tau=tau)
    logs.write_log(path, t, eta, thrust=thrust)
    assert os.listdir(path.parent) == ["run.csv"]
    assert logs.read_log(path).thrust.shape == (5, 8)
