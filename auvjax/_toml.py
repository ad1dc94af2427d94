"""Reading TOML files: the one place where a file becomes a dict (stdlib only).

Every TOML file the package reads (scenario configs, vehicle and thruster files) goes through
:func:`read_toml`, so a missing, unreadable or malformed file is one ``ValueError`` that names the
file, never a traceback.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any


def read_toml(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """Read a TOML file; ValueError starting with ``what`` and the path (not a traceback) for a
    missing, unreadable or malformed file."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{what} {path}: not found") from None
    except IsADirectoryError:
        raise ValueError(f"{what} {path}: is a directory") from None
    except UnicodeDecodeError:
        raise ValueError(f"{what} {path}: not a text file") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{what} {path}: invalid TOML ({e})") from None
