"""The one shape of every method (optimiser or searcher) and of what scores its points.

A method is a value of pure functions over its state, in the manner of optax's
``GradientTransformation`` and diffrax's solvers: the driver (``tuning.loop``) calls ``init``
once, then ``step`` for each iteration, reads ``point`` to evaluate and keep the best, and saves
the state in its checkpoints. Whether a step linearises on the devices, runs NumPy on the host or
asks a library is the method's business; the driver never asks which method it runs.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from typing import Any, Literal, NamedTuple


class Method(NamedTuple):
    """One optimiser or searcher as pure functions of its state.

    name: what the history and the progress bar call it.  init() -> state: the state before the
    first step (its ``point`` is the start).  step(state, k) -> (state, info): iteration ``k``
    (0-based), a pure function of the state and ``k`` (every draw is keyed by ``k``, so a
    resumed run repeats the uninterrupted one); ``info`` is a dict of scalars for the history
    (device or host values) with ``rollouts``, the training rollouts the step spent.
    point(state): the current recommendation, a pytree of arrays (the driver evaluates it and
    keeps the best).  prepare(state, k) -> {program: seconds}: compile, ahead of time, the
    programs that the iterations from ``k`` on and the evaluator will call, and say what each
    took ({} for a method that compiles as it goes).

    The state is a pytree whose leaves are JAX arrays, NumPy arrays, Python scalars, or objects
    that pickle (a library's own optimiser state); a step may return a new state or the same
    object changed, but must leave earlier checkpoints' copies alone (the driver copies the
    state when it saves it).
    """

    name: str
    init: Callable[[], Any]
    step: Callable[[Any, int], tuple[Any, dict]]
    point: Callable[[Any], Any]
    prepare: Callable[[Any, int], dict[str, float]]


class Evaluator(NamedTuple):
    """How the driver scores a point: ``fn(point) -> {name: value}`` (host floats, recorded in
    the history), of which ``key`` is the score, better when lower (``sense = "min"``) or higher
    (``"max"``)."""

    fn: Callable[[Any], Mapping[str, float]]
    key: str = "heldout_cost"
    sense: Literal["min", "max"] = "min"


def nothing_to_prepare(state: Any, k: int) -> dict[str, float]:
    """The ``prepare`` of a method that compiles as it goes."""
    return {}


class Plan(NamedTuple):
    """What a method's builder hands the driver and its caller: the ``method``, its
    ``evaluator``, ``describe(point) -> dict`` (what the history records of a point: the gains'
    values, say), ``value(point)`` (the caller's form of a point: the gains' theta, a case) and
    ``fingerprint``, the identity of the run's settings that a resume must match."""

    method: Method
    evaluator: Evaluator
    describe: Callable[[Any], dict]
    value: Callable[[Any], Any]
    fingerprint: str


def fingerprint_of(*parts: Any) -> str:
    """A short hash of ``parts`` (JSON-able after ``str`` of what is not)."""
    blob = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
