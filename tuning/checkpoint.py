"""Checkpoints of a run of any method: the driver's record, the method's state and the best point,
written atomically, read back to the same bits.

``checkpoint.npz`` holds what a resume needs: the record as JSON (iteration, budget spent, early
stopping, history), and every leaf of the method's state and of the best point as an array (an
object that is not an array, such as a library's optimiser, pickled into bytes). NumPy leaves
come back NumPy, JAX leaves JAX on the devices their template lives on, Python scalars Python, so
a resumed run continues bit for bit. ``checkpoint.json`` is the readable copy (the record without
the history, and the run's metadata); ``history.json`` the history with the run's metadata and
compile times.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import jax
import numpy as np

from auvjax.io.results import write_json, write_npz

CHECKPOINT_NPZ = "checkpoint.npz"
CHECKPOINT_JSON = "checkpoint.json"
HISTORY_JSON = "history.json"
#: The format of ``checkpoint.npz`` (a file of another format is refused, naming the flag).
FORMAT = 2


def _kind(leaf: Any) -> str:
    if isinstance(leaf, jax.Array):
        return "jax"
    if isinstance(leaf, np.ndarray | np.generic):
        return "numpy"
    if isinstance(leaf, bool | int | float):
        return type(leaf).__name__
    return "pickle"


def freeze(tree: Any) -> tuple[list[str], list[np.ndarray]]:
    """(kinds, arrays) of the leaves of ``tree``, copied now (a method may change its state
    object after this returns): arrays as NumPy, other objects pickled into uint8 arrays."""
    kinds, arrays = [], []
    for leaf in jax.tree.leaves(tree):
        kind = _kind(leaf)
        kinds.append(kind)
        if kind == "pickle":
            arrays.append(np.frombuffer(pickle.dumps(leaf), np.uint8).copy())
        else:
            arrays.append(np.array(jax.device_get(leaf)))
    return kinds, arrays


def thaw(kinds: list[str], arrays: list[np.ndarray], template: Any) -> Any:
    """The tree of ``template``'s structure from :func:`freeze`'s (kinds, arrays): each leaf
    of the kind and dtype it was saved as, a JAX leaf placed as the template's leaf is
    (committed to its sharding, or uncommitted on the default device)."""
    leaves0, treedef = jax.tree.flatten(template)
    if len(leaves0) != len(kinds):
        raise ValueError(
            f"--resume: the checkpoint holds {len(kinds)} leaves, the run {len(leaves0)}"
        )
    out = []
    for kind, a, t in zip(kinds, arrays, leaves0, strict=True):
        if kind == "pickle":
            out.append(pickle.loads(a.tobytes()))
        elif kind == "jax":
            # committed to the template's sharding only where the template is: a leaf that
            # comes back committed where the run's was not changes the signature of every
            # jitted program it enters, and each would compile again on resume
            committed = isinstance(t, jax.Array) and t.committed
            out.append(jax.device_put(np.asarray(a), t.sharding if committed else None))
        elif kind == "numpy":
            out.append(a[()] if isinstance(t, np.generic) else np.asarray(a))
        else:
            out.append({"bool": bool, "int": int, "float": float}[kind](a.item()))
    return jax.tree.unflatten(treedef, out)


def save(out: Path, record: dict, state: Any, best: Any, metadata: dict | None) -> None:
    """Write ``checkpoint.npz`` then ``checkpoint.json`` (each atomically) into ``out``:
    ``record`` (JSON-able, with the history), the method's ``state`` and the ``best`` point, as
    :func:`frozen` returns them."""
    (s_kinds, s_arrays), (b_kinds, b_arrays) = state, best
    head = dict(record, format=FORMAT, state_kinds=s_kinds, best_kinds=b_kinds)
    arrays = {f"state__{i:03d}": a for i, a in enumerate(s_arrays)}
    arrays.update({f"best__{i:03d}": a for i, a in enumerate(b_arrays)})
    write_npz(
        out / CHECKPOINT_NPZ,
        record_json=np.asarray(json.dumps(head, allow_nan=True)),
        allow_nonfinite=tuple(arrays),
        **arrays,
    )
    readable = {k: v for k, v in record.items() if k != "history"}
    write_json(out / CHECKPOINT_JSON, {**readable, "metadata": metadata})


def frozen(state: Any, best: Any) -> tuple:
    """What :func:`save` writes, copied now: ((kinds, arrays) of the state, of the best)."""
    return freeze(state), freeze(best)


def load(out: Path, state0: Any, best0: Any) -> tuple[dict, Any, Any]:
    """(record, state, best point) of ``out/checkpoint.npz``, the trees built like ``state0``
    and ``best0``; ValueError naming ``--resume`` for a missing file or another format."""
    path = out / CHECKPOINT_NPZ
    if not path.is_file():
        raise ValueError(f"--resume: no {CHECKPOINT_NPZ} in {out}")
    with np.load(path) as z:
        if "record_json" not in z.files:
            raise ValueError(f"--resume: {path} was written by an older version; start afresh")
        head = json.loads(str(z["record_json"]))
        n_state, n_best = len(head["state_kinds"]), len(head["best_kinds"])
        s_arrays = [z[f"state__{i:03d}"] for i in range(n_state)]
        b_arrays = [z[f"best__{i:03d}"] for i in range(n_best)]
    if head.get("format") != FORMAT:
        raise ValueError(f"--resume: {path} has format {head.get('format')}, expected {FORMAT}")
    state = thaw(head.pop("state_kinds"), s_arrays, state0)
    best = thaw(head.pop("best_kinds"), b_arrays, best0)
    head.pop("format")
    return head, state, best


def write_history(out: Path, history: list, metadata: dict | None, compile_s: dict) -> None:
    """``history.json``: the run's metadata, its compile times and one entry per evaluation
    block's iterations."""
    write_json(
        out / HISTORY_JSON, {"metadata": metadata, "compile_s": compile_s, "iterations": history}
    )
