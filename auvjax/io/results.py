"""Result files: atomic writers and the metadata every result file records.

Each writer puts its bytes into a temporary file in the destination folder and then renames it over
the destination with ``os.replace``, so an interrupted run never leaves a half-written result.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import io
import json
import math
import os
import platform
import subprocess
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import jax
import numpy as np

from auvjax import __version__
from auvjax.config import schema

try:  # Unix only
    import resource
except ImportError:  # pragma: no cover - not on every platform
    resource = None


def _atomic_write(path: str | Path, write: Callable[[BinaryIO], None]) -> Path:
    """Call ``write(file)`` on a temporary file next to ``path``, then rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a result file is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def _atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    return _atomic_write(path, lambda fh: fh.write(data))


def to_jsonable(obj: Any) -> Any:
    """Plain JSON types from NumPy/JAX scalars and arrays, tuples and paths.

    Non-finite floats become ``None`` (JSON has no NaN/Infinity): a reader sees ``null`` rather
    than a value that strict parsers reject.
    """
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        # a config table as config show writes it; any other dataclass field by field
        if hasattr(obj, "__config_doc__"):
            return to_jsonable(schema.to_table(obj))
        return to_jsonable({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if hasattr(obj, "__array__"):
        arr = np.asarray(obj)
        return to_jsonable(arr.item() if arr.ndim == 0 else arr.tolist())
    return obj


def write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically. Returns the path."""
    text = json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n"
    return _atomic_write_bytes(path, text.encode())


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8), atomically. Returns the path."""
    return _atomic_write_bytes(path, text.encode())


def write_npz(path: str | Path, **arrays: Any) -> Path:
    """Write arrays to a compressed ``.npz`` file, atomically. Returns the path.

    Refuses non-finite floating values unless the array's name is listed in ``allow_nonfinite``
    (a tuple of names passed as keyword), so no NaN is written silently. A ``metadata`` keyword
    (a dict, e.g. :func:`run_metadata`) is stored as the JSON string entry ``metadata``; read it
    back with :func:`npz_metadata`.
    """
    allow = set(arrays.pop("allow_nonfinite", ()))
    metadata = arrays.pop("metadata", None)
    np_arrays = {k: np.asarray(v) for k, v in arrays.items()}
    if metadata is not None:
        # a 0-d unicode array: readable with np.load's default allow_pickle=False
        np_arrays["metadata"] = np.asarray(
            json.dumps(to_jsonable(metadata), allow_nan=False, sort_keys=True)
        )
    for k, a in np_arrays.items():
        if np.issubdtype(a.dtype, np.floating) and k not in allow and not np.all(np.isfinite(a)):
            raise ValueError(f"{k}: refusing to write non-finite values to {Path(path).name}")
    # streamed into the temporary file: a large batch is not held twice in memory
    return _atomic_write(path, lambda fh: np.savez_compressed(fh, **np_arrays))


def npz_metadata(path: str | Path) -> dict[str, Any] | None:
    """The ``metadata`` dict stored by :func:`write_npz` in ``path`` (None if it has none)."""
    with np.load(path) as z:
        if "metadata" not in z.files:
            return None
        return json.loads(str(z["metadata"]))


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Save a Matplotlib figure atomically (format from the suffix). Returns the path."""
    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".") or "png", dpi=dpi, bbox_inches="tight")
    return _atomic_write_bytes(path, buf.getvalue())


def git_commit(where: str | Path | None = None) -> str | None:
    """The git commit of the source tree holding this package, or None if not in a git checkout."""
    where = Path(where) if where is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    if not commit:
        return None
    try:
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        dirty = ""
    return commit + ("-dirty" if dirty else "")


def cpu_model() -> str | None:
    """The host CPU's model name (Linux ``/proc/cpuinfo``), or None where it is not known."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def run_metadata(cfg: Mapping[str, Any] | None, seed: int | None, dtype: Any) -> dict[str, Any]:
    """What produced a result: package version, git commit (if any), JAX version, device and
    device count, host CPU, dtype, seed, the full config, the Python version and the UTC time."""
    try:
        devs = jax.devices()
        device = f"{devs[0].platform}:{getattr(devs[0], 'device_kind', '')}".rstrip(":")
        n_devices = len(devs)
    except RuntimeError:
        device, n_devices = "unknown", None
    return {
        "package": "auvjax",
        "version": __version__,
        "git_commit": git_commit(),
        "jax_version": jax.__version__,
        "device": device,
        "device_count": n_devices,
        "cpu": cpu_model(),
        "dtype": str(np.dtype(dtype)) if dtype is not None else None,
        "seed": seed,
        "python": platform.python_version(),
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "config": to_jsonable(cfg) if cfg is not None else None,
    }


def peak_rss_mb() -> float | None:
    """Peak resident memory of this process so far, MB (None where the platform does not say)."""
    if resource is None:
        return None
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB
