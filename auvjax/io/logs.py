"""Vehicle run logs: the measured motion and the applied force of one run, read and written.

One file per run, CSV (a header row, then one row per sample) or NPZ (the same names as keys,
one 1-D array each). The columns (docs/log-format.md):

- ``t``: time, s, strictly increasing (the spacing need not be uniform);
- ``x, y, z``: NED position, m;
- the attitude, body to NED: ZYX Euler angles ``phi, theta, psi`` (rad) or a unit quaternion
  ``qw, qx, qy, qz`` (scalar first; normalised on reading);
- the applied force: body-frame ``tau_surge .. tau_yaw`` (N, N m) or thruster forces
  ``f_1 .. f_k`` (N), mapped to tau by an allocation matrix with :func:`force`;
- optionally the measured body velocities ``u, v, w, p, q, r`` (m/s, rad/s), all six or none.

:func:`read_log` validates everything and raises a one-line ``ValueError`` naming the file and
the row or column at fault. Rows are counted from 1 at the first data row (the row under the
header); a CSV message also gives the line of the file (the header is line 1).
"""

from __future__ import annotations

import csv
import difflib
import io
import math
import os
import re
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from auvjax.io.results import _atomic_write_bytes, write_npz
from auvjax.kinematics import (
    ATTITUDES,
    PITCH_LIMIT,
    Attitude,
    euler_from_rotation,
    quat_from_euler,
    quat_rotation,
)
from auvjax.vehicle import AXES, FORCE_AXES

#: The fewest samples a log may have (one step, so that the spacing is defined).
MIN_SAMPLES = 2
#: Slack, rad, of the check that angles are radians: a log is refused as "degrees?" when some
#: |phi| or |psi| exceeds 2 pi + this, or some |theta| exceeds pi/2 + this.
DEGREE_MARGIN = 0.1
#: The range the norm of a logged quaternion must lie in (it is then normalised); a norm
#: outside it is not rounding but a wrong column or a wrong convention.
QUAT_NORM_RANGE = (0.9, 1.1)
#: Suffixes a log may have.
SUFFIXES = (".csv", ".npz")

TIME = "t"
POSITION = AXES[:3]
EULER = AXES[3:]
QUATERNION = ("qw", "qx", "qy", "qz")
TAU = tuple(f"tau_{a}" for a in FORCE_AXES)
VELOCITY = ("u", "v", "w", "p", "q", "r")
_THRUST = re.compile(r"f_([1-9][0-9]*)")
_KNOWN = (TIME, *POSITION, *EULER, *QUATERNION, *TAU, *VELOCITY)
#: Longest cell text quoted in a message.
_QUOTE_CHARS = 40


class Log(NamedTuple):
    """One run, as read from a log file (float64 NumPy arrays, n samples).

    path: the file it came from, as given.
    t: (n,) time, s, strictly increasing, not necessarily uniformly spaced.
    eta: (n, 6) pose: NED position x, y, z (m) and ZYX Euler angles phi, theta, psi (rad), the
    angles unwrapped along time (``np.unwrap``) so that they are continuous.
    tau: (n, 6) body-frame force and moment [surge, sway, heave, roll, pitch, yaw], N and N m;
    None when the log gives thrust.
    thrust: (n, k) thruster forces f_1..f_k, N; None when the log gives tau.
    nu: (n, 6) measured body-frame velocity [u, v, w, p, q, r], m/s and rad/s; None when the
    log has none.
    """

    path: str
    t: np.ndarray
    eta: np.ndarray
    tau: np.ndarray | None
    thrust: np.ndarray | None
    nu: np.ndarray | None

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.t.shape[0])

    @property
    def dt(self) -> float:
        """Median sample spacing, s (``np.diff(log.t)`` gives every step)."""
        return float(np.median(np.diff(self.t)))


class _Source(NamedTuple):
    """Where values came from, to name it in messages: the file, what its columns are called
    (CSV columns, NPZ keys) and, for CSV, the file line of each data row."""

    path: str
    label: str
    lines: list[int] | None = None

    def row(self, i: int) -> str:
        """Data row i (0-based), as a message names it: counted from 1."""
        if self.lines is None:
            return f"row {i + 1}"
        return f"row {i + 1} (line {self.lines[i]})"

    def col(self, name: str) -> str:
        return f"{self.label} {name!r}"

    def error(self, *parts: str) -> ValueError:
        return ValueError(": ".join((self.path, *parts)))


class _Layout(NamedTuple):
    """Which alternatives a log's columns take."""

    attitude: Attitude
    thrust: tuple[str, ...]  # f_1..f_k in order; empty when the log gives tau
    velocity: bool


def _quote(text: str) -> str:
    text = text if len(text) <= _QUOTE_CHARS else text[: _QUOTE_CHARS - 3] + "..."
    return repr(text)


def _first_missing(src: _Source, names: set[str], group: tuple[str, ...], what: str):
    for name in group:
        if name not in names:
            raise src.error(src.col(name), f"missing ({what})")


def _layout(src: _Source, names: list[str]) -> _Layout:
    """Check the column names (unknown, repeated, missing, mixed, partial); returns the layout."""
    seen: set[str] = set()
    for j, name in enumerate(names):
        if not name:
            raise src.error(f"{src.label} {j + 1} has an empty name")
        if name in seen:
            raise src.error(src.col(name), "appears twice")
        seen.add(name)
        if name not in _KNOWN and not _THRUST.fullmatch(name):
            close = difflib.get_close_matches(name, _KNOWN, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else " (see docs/log-format.md)"
            raise src.error(src.col(name), "unknown" + hint)
    _first_missing(src, seen, (TIME, *POSITION), "required")

    euler, quat = seen.intersection(EULER), seen.intersection(QUATERNION)
    if euler and quat:
        first = next(n for n in names if n in euler or n in quat)
        second = next(n for n in names if n in (quat if first in euler else euler))
        raise src.error(
            src.col(second),
            "both Euler (phi, theta, psi) and quaternion (qw, qx, qy, qz) columns; give one",
        )
    attitude_help = "the attitude is phi, theta, psi or qw, qx, qy, qz"
    _first_missing(src, seen, QUATERNION if quat else EULER, attitude_help)

    thrust = sorted((n for n in names if _THRUST.fullmatch(n)), key=lambda n: int(n[2:]))
    tau = seen.intersection(TAU)
    if thrust and tau:
        first = next(n for n in names if n in tau or n in thrust)
        second = next(n for n in names if (n in thrust if first in tau else n in tau))
        raise src.error(
            src.col(second), "tau and thrust columns mixed; give tau_surge..tau_yaw or f_1..f_k"
        )
    if thrust:
        numbers = [int(n[2:]) for n in thrust]
        gap = next(i for i in range(1, len(numbers) + 2) if i not in numbers)
        if gap <= numbers[-1]:
            raise src.error(
                src.col(f"f_{gap}"),
                f"missing; thrust columns are f_1..f_k without gaps (the log has "
                f"{', '.join(thrust)})",
            )
    else:
        _first_missing(src, seen, TAU, "the force is tau_surge..tau_yaw or f_1..f_k")

    velocity = seen.intersection(VELOCITY)
    if velocity:
        _first_missing(src, seen, VELOCITY, "measured velocities are all of u..r or none")
    return _Layout("quaternion" if quat else "euler", tuple(thrust), bool(velocity))


def _read_csv(path: str) -> tuple[list[str], dict[str, np.ndarray], _Source]:
    try:
        # utf-8-sig: a spreadsheet's export may begin with a byte-order mark
        text = Path(path).read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text CSV file (not UTF-8)") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    reader = csv.reader(io.StringIO(text))
    header: list[str] | None = None
    rows: list[list[float]] = []
    lines: list[int] = []
    src = _Source(path, "column", lines)
    try:
        for cells in reader:
            if len(cells) <= 1 and not "".join(cells).strip():
                continue  # a blank line
            if header is None:
                header = [c.strip() for c in cells]
                _layout(src, header)
                continue
            lines.append(reader.line_num)
            if len(cells) != len(header):
                raise src.error(
                    src.row(len(rows)), f"{len(cells)} cells, the header has {len(header)}"
                )
            try:
                rows.append([float(c) for c in cells])
            except ValueError:
                j = next(j for j, c in enumerate(cells) if not _is_number(c))
                raise src.error(
                    src.row(len(rows)), src.col(header[j]), f"{_quote(cells[j])} is not a number"
                ) from None
    except csv.Error as e:
        where = f"line {reader.line_num}"
        where = where if header is None else f"row {len(rows) + 1} ({where})"
        raise ValueError(f"{path}: {where}: not valid CSV ({e})") from None
    if header is None:
        raise ValueError(f"{path}: empty file")
    data = np.array(rows, dtype=np.float64).reshape(len(rows), len(header))
    return header, {name: data[:, j] for j, name in enumerate(header)}, src


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _read_npz(path: str) -> tuple[list[str], dict[str, np.ndarray], _Source]:
    src = _Source(path, "key")
    try:
        archive = np.load(path, allow_pickle=False)
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    except (ValueError, EOFError, zipfile.BadZipFile):
        raise ValueError(f"{path}: not an NPZ archive (named arrays, np.savez)") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not an NPZ archive (one array, not named arrays)")
    with archive:
        names = list(archive.files)
        _layout(src, names)
        arrays = {}
        for name in names:
            try:
                arrays[name] = archive[name]
            except (ValueError, OSError, zipfile.BadZipFile):
                raise src.error(src.col(name), "not a readable numeric array") from None
    for name in names:
        a = arrays[name]
        if a.ndim != 1:
            raise src.error(src.col(name), f"shape {a.shape}, expected a 1-D array")
        if a.dtype.kind not in "iuf":
            raise src.error(src.col(name), f"dtype {a.dtype}, expected numbers")
    n = arrays[TIME].shape[0]
    for name in names:
        a = arrays[name]
        if a.shape[0] != n:
            raise src.error(src.col(name), f"{a.shape[0]} values, {TIME!r} has {n}")
    return names, {k: a.astype(np.float64) for k, a in arrays.items()}, src


def _euler_of_quaternions(q: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (n, 3), rad, of unit quaternions q (n, 4) [w, x, y, z], in float64
    whatever JAX's default precision."""
    with jax.enable_x64(True):
        angles = euler_from_rotation(quat_rotation(q.T))
    return np.asarray(angles, dtype=np.float64).T


def _check_pitch(src: _Source, theta: np.ndarray, origin: str):
    bad = np.abs(theta) >= PITCH_LIMIT
    if np.any(bad):
        i = int(np.argmax(bad))
        raise src.error(
            src.row(i),
            f"pitch theta {theta[i]:.6g} rad ({math.degrees(theta[i]):.4g} deg){origin} is at "
            "the Euler singularity "
            f"(|theta| must be below {PITCH_LIMIT:.6g} rad)",
        )


def _angles(src: _Source, cols: Mapping[str, np.ndarray], attitude: Attitude) -> np.ndarray:
    """The ZYX Euler angles (n, 3), rad, before unwrapping, checked."""
    if attitude == "quaternion":
        q = np.column_stack([cols[k] for k in QUATERNION])
        norm = np.linalg.norm(q, axis=1)
        lo, hi = QUAT_NORM_RANGE
        bad = (norm < lo) | (norm > hi)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise src.error(
                src.row(i), f"quaternion norm {norm[i]:.6g} is outside [{lo:g}, {hi:g}]"
            )
        angles = _euler_of_quaternions(q / norm[:, None])
        _check_pitch(src, angles[:, 1], " (from the quaternion)")
        return angles
    for name, bound, text in (
        ("phi", 2 * math.pi, "2 pi"),
        ("theta", math.pi / 2, "pi/2"),
        ("psi", 2 * math.pi, "2 pi"),
    ):
        a = cols[name]
        i = int(np.argmax(np.abs(a)))
        if abs(a[i]) > bound + DEGREE_MARGIN:
            raise src.error(
                src.col(name),
                f"degrees? it reaches {a[i]:.6g}, beyond +-({text} + {DEGREE_MARGIN:g}) rad "
                "(angles are in radians)",
            )
    _check_pitch(src, cols["theta"], "")
    return np.column_stack([cols[k] for k in EULER])


def _build(src: _Source, names: list[str], cols: Mapping[str, np.ndarray]) -> Log:
    """The :class:`Log` of validated column names and their (n,) float64 values."""
    layout = _layout(src, names)
    t = cols[TIME]
    n = t.shape[0]
    if n < MIN_SAMPLES:
        raise src.error(f"{n} data row{'s' * (n != 1)}; a log needs at least {MIN_SAMPLES}")
    data = np.column_stack([cols[k] for k in names])
    bad = ~np.isfinite(data)
    if np.any(bad):
        i = int(np.argmax(bad.any(axis=1)))
        j = int(np.argmax(bad[i]))
        raise src.error(src.row(i), src.col(names[j]), f"{data[i, j]} (values must be finite)")
    step = np.diff(t)
    if np.any(step <= 0):
        i = int(np.argmax(step <= 0)) + 1
        raise src.error(
            src.row(i),
            src.col(TIME),
            f"{float(t[i])!r} does not follow {float(t[i - 1])!r} (t must increase strictly)",
        )
    angles = np.unwrap(_angles(src, cols, layout.attitude), axis=0)
    position = np.column_stack([cols[k] for k in POSITION])
    return Log(
        path=src.path,
        t=np.array(t),  # a copy: a CSV's columns are views of one table
        eta=np.column_stack([position, angles]),
        tau=None if layout.thrust else np.column_stack([cols[k] for k in TAU]),
        thrust=np.column_stack([cols[k] for k in layout.thrust]) if layout.thrust else None,
        nu=np.column_stack([cols[k] for k in VELOCITY]) if layout.velocity else None,
    )


def _suffix(path: str) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"{path}: unknown suffix {Path(path).suffix!r} (a log is .csv or .npz)")
    return suffix


def read_log(path: str | os.PathLike) -> Log:
    """Read and validate one log file (``.csv`` or ``.npz``, by suffix).

    Returns a :class:`Log` of float64 arrays; a quaternion attitude is normalised and converted
    to ZYX Euler angles, and the angles are unwrapped along time. Raises ``ValueError`` (one
    line naming the file and the row or column) for an unreadable, empty or malformed file,
    missing, unknown or mixed columns, non-finite values, a ``t`` that does not increase
    strictly, angles that look like degrees, a quaternion far from unit norm, or a pitch at the
    Euler singularity (docs/log-format.md#validation).
    """
    path = os.fspath(path)
    reader = _read_csv if _suffix(path) == ".csv" else _read_npz
    names, cols, src = reader(path)
    return _build(src, names, cols)


def read_logs(paths: Iterable[str | os.PathLike]) -> list[Log]:
    """:func:`read_log` of each path, in order (a single path is taken as one)."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    logs = [read_log(p) for p in paths]
    if not logs:
        raise ValueError("no log files given")
    return logs


def force(log: Log, allocation: np.ndarray | None) -> np.ndarray:
    """The applied body-frame force and moment tau (n, 6), N and N m, of a log.

    A log that gives tau returns it (``allocation`` is not used); a log of thruster forces
    f (n, k) returns ``f @ B.T`` for the allocation matrix ``allocation`` = B (6, k)
    (:attr:`auvjax.actuators.Thrusters.b`, tau = B f). Raises ``ValueError`` naming the file
    when a thrust log has no allocation matrix or one with other than k columns.
    """
    if log.tau is not None:
        return log.tau
    k = log.thrust.shape[1]
    if allocation is None:
        raise ValueError(
            f"{log.path}: the log gives thruster forces f_1..f_{k}, not tau; set [actuators] "
            "thrusters to the vehicle's thruster layout to map them to tau"
        )
    b = np.asarray(allocation, dtype=np.float64)
    if b.shape != (6, k):
        raise ValueError(
            f"{log.path}: the log has {k} thruster columns f_1..f_{k} but the allocation matrix "
            f"has shape {b.shape}, not (6, {k}); set [actuators] thrusters to the layout the "
            "vehicle ran with"
        )
    return log.thrust @ b.T


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles (rad) outside [-pi, pi] brought into it; those inside kept to the bit."""
    return np.where(np.abs(a) <= math.pi, a, np.mod(a + math.pi, 2 * math.pi) - math.pi)


def _shaped(path: Path, name: str, value, shape: tuple, want: str) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` (None: any length), else a ValueError."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != len(shape) or any(s not in (None, d) for s, d in zip(shape, a.shape, strict=True)):
        raise ValueError(f"{path}: {name} has shape {a.shape}, expected {want}")
    return a


def write_log(
    path: str | os.PathLike,
    t,
    eta,
    tau=None,
    thrust=None,
    nu=None,
    attitude: Attitude = "euler",
) -> Path:
    """Write a log that :func:`read_log` reads back; CSV or NPZ by the suffix of ``path``.

    t: (n,) s, strictly increasing. eta: (n, 6) NED position (m) and ZYX Euler angles (rad);
    phi and psi are written wrapped into [-pi, pi] (reading unwraps them again).
    tau: (n, 6) body-frame force and moment, N and N m; or thrust: (n, k) thruster forces f_1..f_k,
    N (exactly one of the two). nu: optional (n, 6) measured body velocity, m/s and rad/s.
    attitude: "euler" writes phi, theta, psi; "quaternion" writes qw, qx, qy, qz.
    CSV values are written to full float64 precision (``repr``). The write is atomic (a
    temporary file renamed over ``path``); what :func:`read_log` would refuse is refused here
    first, with the same message. Returns the path.
    """
    path = Path(path)
    suffix = _suffix(str(path))
    if attitude not in ATTITUDES:
        raise ValueError(
            f"{path}: attitude must be one of {', '.join(ATTITUDES)}, got {attitude!r}"
        )
    if (tau is None) == (thrust is None):
        raise ValueError(f"{path}: give exactly one of tau and thrust")
    t = _shaped(path, "t", t, (None,), "(n,)")
    n = t.shape[0]
    eta = _shaped(path, "eta", eta, (n, 6), f"(n, 6), n = {n}")
    cols: dict[str, np.ndarray] = {TIME: t}
    cols.update(zip(POSITION, eta[:, :3].T, strict=True))
    if attitude == "euler":
        angles = eta[:, 3:].copy()
        angles[:, [0, 2]] = _wrap(angles[:, [0, 2]])
        cols.update(zip(EULER, angles.T, strict=True))
    else:
        with jax.enable_x64(True):
            q = np.asarray(quat_from_euler(eta[:, 3:].T), dtype=np.float64)
        cols.update(zip(QUATERNION, q, strict=True))
    if tau is not None:
        cols.update(zip(TAU, _shaped(path, "tau", tau, (n, 6), f"(n, 6), n = {n}").T, strict=True))
    else:
        f = _shaped(path, "thrust", thrust, (n, None), f"(n, k), n = {n}")
        cols.update((f"f_{i + 1}", f[:, i]) for i in range(f.shape[1]))
    if nu is not None:
        cols.update(
            zip(VELOCITY, _shaped(path, "nu", nu, (n, 6), f"(n, 6), n = {n}").T, strict=True)
        )
    names = list(cols)
    _build(_Source(str(path), "column"), names, cols)
    if suffix == ".npz":
        return write_npz(path, **cols)
    data = np.column_stack([cols[k] for k in names]).tolist()
    text = "\n".join([",".join(names), *(",".join(map(repr, row)) for row in data)]) + "\n"
    return _atomic_write_bytes(path, text.encode())
