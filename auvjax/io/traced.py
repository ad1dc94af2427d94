"""Traced programs kept between runs, so that a later process skips tracing them.

XLA's persistent compilation cache (:mod:`auvjax.cli.cache`) stores compiled executables, but its
key is computed from the traced program, so every process still traces: for a tuning run's
linearisation that is about half of a warm start. :func:`jit` is ``jax.jit`` whose traced and
lowered program (``jax.export``, StableHLO) is written to a file the first time it is built and
read back by every later process that builds the same program, which then calls it without
tracing (and loads its executable from the compilation cache).

The file's key holds everything the program is built from: the caller's ``identity`` (data:
arrays by their bytes, dataclasses and named tuples field by field; anything else, a function
say, is refused and the program is simply not stored), the source files of the packages whose
code it runs, the versions of JAX, jaxlib and NumPy, JAX's numerics flags, the backend and its
devices, ``jax.jit``'s options and the arguments' shapes, dtypes and placements. A change to any
of them builds and stores a new program beside the old one. A program spread over several
devices is not stored (its call would need the mesh it was built on). :func:`configure` sets
the folder (the console command puts it inside its compilation cache's folder); no folder, no
storing. What it saves: docs/configuration.md#the-compilation-cache.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.util
import os
import pickle
import sys
import threading
import warnings
from pathlib import Path
from typing import Any

import jax
import jaxlib
import numpy as np

#: The folder of the stored programs (:func:`configure`); None: nothing is stored.
_FOLDER: list[Path | None] = [None]
#: JAX flags that change a traced program's numerics or its shapes.
_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion")


def configure(folder: Path | None) -> None:
    """Store traced programs in ``folder`` (created at the first store); None: none stored."""
    _FOLDER[0] = None if folder is None else Path(folder)


def folder() -> Path | None:
    """The folder :func:`configure` set, or None."""
    return _FOLDER[0]


class NotStored(UserWarning):
    """A program that could not be stored (it runs all the same, traced in every process)."""


class Unhashable(TypeError):
    """An identity holds something that is not data (a function, an object of no known kind)."""


def _feed(h, obj) -> None:
    """Hash ``obj`` into ``h`` by its value (see the module docstring); :class:`Unhashable`."""
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        h.update(f"{type(obj).__name__}:{obj!r};".encode())
    elif isinstance(obj, (np.ndarray, np.generic, jax.Array)):
        a = np.asarray(obj)
        h.update(f"array:{a.dtype.str}:{a.shape};".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    elif isinstance(obj, (jax.sharding.Sharding, np.dtype)):
        h.update(f"{type(obj).__name__}:{obj!r};".encode())
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(f"dataclass:{type(obj).__module__}.{type(obj).__qualname__}(".encode())
        for f in dataclasses.fields(obj):
            h.update(f"{f.name}=".encode())
            _feed(h, getattr(obj, f.name))
        h.update(b")")
    elif isinstance(obj, (tuple, list)):
        h.update(f"{type(obj).__module__}.{type(obj).__qualname__}:{len(obj)}(".encode())
        for x in obj:
            _feed(h, x)
        h.update(b")")
    elif isinstance(obj, dict):
        h.update(f"dict:{len(obj)}(".encode())
        for k in sorted(obj, key=repr):
            _feed(h, k)
            _feed(h, obj[k])
        h.update(b")")
    else:
        raise Unhashable(f"{type(obj).__module__}.{type(obj).__qualname__}")


def digest(obj) -> str:
    """The hex digest of ``obj``'s value (:class:`Unhashable` where it is not data)."""
    h = hashlib.sha256()
    _feed(h, obj)
    return h.hexdigest()


@functools.cache
def source_digest(packages: tuple[str, ...]) -> str:
    """The digest of every ``.py`` file of ``packages`` (importable names), by path and bytes."""
    h = hashlib.sha256()
    for name in packages:
        spec = importlib.util.find_spec(name)
        roots = list(spec.submodule_search_locations or []) if spec else []
        if not roots:
            raise Unhashable(f"package {name!r} has no source folder")
        for root in roots:
            for path in sorted(Path(root).rglob("*.py")):
                h.update(str(path.relative_to(root)).encode() + b"\0")
                h.update(path.read_bytes())
    return h.hexdigest()


def _environment() -> tuple:
    devs = jax.devices()
    return (
        sys.version_info[:2],
        jax.__version__,
        jaxlib.__version__,
        np.__version__,
        tuple((f, str(getattr(jax.config, f))) for f in _FLAGS),
        devs[0].platform,
        devs[0].device_kind,
        len(devs),
    )


def _spec(leaf) -> tuple:
    aval = jax.typeof(leaf)
    committed = isinstance(leaf, jax.Array) and leaf.committed
    return (aval.str_short(), bool(getattr(aval, "weak_type", False)), committed and leaf.sharding)


class Stored:
    """``jax.jit(fn, **jit_kwargs)`` whose traced program is kept in :func:`folder` (see
    :func:`jit`): called, or lowered with :meth:`lower`, as the jitted function is."""

    def __init__(self, fn, name: str, identity, packages: tuple[str, ...], jit_kwargs: dict):
        self._fn, self._name, self._jit_kwargs = fn, name, jit_kwargs
        self._identity, self._packages = identity, packages
        self._plain = jax.jit(fn, **jit_kwargs)
        self._lock = threading.Lock()
        self._programs: dict = {}
        self.loaded = self.stored = 0  # programs read back, programs written (for the tests)

    @functools.cached_property
    def _base(self) -> tuple | None:
        # the key's part common to every argument signature, hashed at the first build only (a
        # process that stores nothing hashes nothing); None where the identity is not data
        try:
            code = source_digest(self._packages)
            return (self._name, digest(self._identity), code, repr(self._jit_kwargs))
        except Unhashable:
            return None

    def _program(self, args) -> tuple:
        leaves, in_tree = jax.tree.flatten(args)
        sig = (in_tree, tuple(_spec(a) for a in leaves))
        with self._lock:
            hit = self._programs.get(sig)
            if hit is None:
                hit = self._programs[sig] = self._build(in_tree, sig, args)
        return hit, leaves

    def _build(self, in_tree, sig, args):
        where = folder()
        if where is None or self._base is None:
            return None
        key = digest((self._base, repr(sig), repr(_environment())))
        path = where / f"{self._name}-{key[:32]}.jaxexport"
        try:
            blob = path.read_bytes()
        except OSError:
            blob = None
        if blob is not None:
            try:
                exp_bytes, out_tree = pickle.loads(blob)
                exp = jax.export.deserialize(bytearray(exp_bytes))
            except Exception:  # noqa: BLE001 - a damaged or foreign file: build the program anew
                blob = None
            else:
                self.loaded += 1
                return jax.jit(_flat_call(exp, out_tree), **self._jit_kwargs)
        out_tree_box = []

        def flat(*leaves):
            out = self._fn(*jax.tree.unflatten(in_tree, leaves))
            out_leaves, out_tree = jax.tree.flatten(out)
            out_tree_box.append(out_tree)
            return out_leaves

        jitted = jax.jit(flat, **self._jit_kwargs)
        try:
            exp = jax.export.export(jitted)(*jax.tree.leaves(args))
            if exp.nr_devices != 1:
                # its call would need the mesh it was built on: not stored, and run as traced
                # (the export's trace is the jitted function's own, so it is not traced again)
                return jax.jit(_flat_call(jitted, out_tree_box[-1]), **self._jit_kwargs)
            blob = pickle.dumps((bytes(exp.serialize()), out_tree_box[-1]))
        except Exception as e:  # noqa: BLE001 - not exportable (a host callback, say): not stored
            first = (str(e).splitlines() or [""])[0]
            warnings.warn(NotStored(f"{self._name}: not kept between runs ({first})"), stacklevel=2)
            return None
        where.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}.{threading.get_ident()}")
        tmp.write_bytes(blob)
        os.replace(tmp, path)  # atomic: a concurrent reader sees the whole file or none
        self.stored += 1
        return jax.jit(_flat_call(exp, out_tree_box[-1]), **self._jit_kwargs)

    def __call__(self, *args):
        if folder() is None:
            return self._plain(*args)
        prog, leaves = self._program(args)
        return self._plain(*args) if prog is None else prog(*leaves)

    def lower(self, *args):
        """The lowered program: ``.compile()`` readies the calls with these arguments ahead of
        the first (a stored program's takes the arguments' leaves)."""
        if folder() is None:
            return self._plain.lower(*args)
        prog, leaves = self._program(args)
        return self._plain.lower(*args) if prog is None else prog.lower(*leaves)


def _flat_call(exp, out_tree):
    """The call of ``exp`` (an Exported, or a jitted function of leaves), its output unflattened."""
    call_leaves = exp.call if isinstance(exp, jax.export.Exported) else exp

    def call(*leaves):
        return jax.tree.unflatten(out_tree, call_leaves(*leaves))

    return call


def jit(fn, *, name: str, identity: Any, packages: tuple[str, ...] = ("auvjax",), **jit_kwargs):
    """``jax.jit(fn, **jit_kwargs)``, its traced program kept in :func:`folder` under a key of
    ``name``, ``identity`` (the data ``fn`` is built from: everything it closes over), the
    source of ``packages`` (those whose code ``fn`` runs) and the arguments; see the module
    docstring. Where nothing can be stored the jitted function itself is called."""
    return Stored(fn, name, identity, tuple(packages), jit_kwargs)
