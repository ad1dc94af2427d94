"""Traced programs kept between runs (``auvjax.io.traced``): the key is the value of what a
program is built from, a second build with the same key reads the program back instead of
tracing it and gives the same results bit for bit, and any change to the key builds anew."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tuning_cases

import tuning
from auvjax import mismatch
from auvjax.io import traced
from tuning import run


@pytest.fixture
def folder(tmp_path):
    traced.configure(tmp_path / "traced")
    yield tmp_path / "traced"
    traced.configure(None)


def _stored(folder):
    return sorted(p.name for p in folder.iterdir()) if folder.is_dir() else []


def _no_tracing(*args, **kwargs):
    raise AssertionError("traced again: the stored program was not read back")


@dataclasses.dataclass(frozen=True)
class _Gains:
    k: np.ndarray
    mode: str


def test_the_digest_is_the_value():
    a = np.arange(2000.0)
    b = a.copy()
    b[1234] += 1e-9  # beyond what an array's repr shows
    assert traced.digest(a) == traced.digest(a.copy())
    assert traced.digest(a) != traced.digest(b)
    assert traced.digest(a) != traced.digest(a.astype(np.float32))
    assert traced.digest(a) != traced.digest(a.reshape(2, 1000))
    g = _Gains(np.array([1.0, 2.0]), "x")
    assert traced.digest(g) == traced.digest(_Gains(np.array([1.0, 2.0]), "x"))
    assert traced.digest(g) != traced.digest(_Gains(np.array([1.0, 2.0]), "y"))
    assert traced.digest({"a": 1, "b": 2}) == traced.digest({"b": 2, "a": 1})
    assert traced.digest((1, 2)) != traced.digest([1, 2])
    assert traced.digest(1) != traced.digest(1.0)
    with pytest.raises(traced.Unhashable):
        traced.digest((1, lambda x: x))


def _program(scale):
    def fn(x, extra):
        return {"y": jnp.sin(x) * scale + extra["c"], "n": jnp.sum(x)}

    return fn


def test_a_second_build_reads_the_program_back_and_any_change_builds_anew(folder, monkeypatch):
    scale = np.array([1.5, -2.0, 3.0])
    x, extra = np.linspace(0.1, 0.9, 3), {"c": np.float64(0.25)}
    first = traced.jit(_program(scale), name="t", identity=scale)
    want = jax.jit(_program(scale))(x, extra)
    got = first(x, extra)
    assert first.stored == 1 and len(_stored(folder)) == 1
    for k in want:  # the same program: bit for bit
        np.testing.assert_array_equal(got[k], want[k])
    # a fresh closure of the same identity, in what could be a new process: read back
    monkeypatch.setattr(jax.export, "export", _no_tracing)
    second = traced.jit(_program(scale.copy()), name="t", identity=scale.copy())
    again = second(x, extra)
    assert second.loaded == 1 and second.stored == 0 and set(again) == {"y", "n"}
    for k in want:
        np.testing.assert_array_equal(again[k], want[k])
    second.lower(x, extra).compile()  # ahead of the call, as the tuning loop compiles
    np.testing.assert_array_equal(second(x, extra)["y"], want["y"])
    monkeypatch.undo()
    # another identity: a program of its own, with its own values
    third = traced.jit(_program(2 * scale), name="t", identity=2 * scale)
    np.testing.assert_array_equal(third(x, extra)["y"], jnp.sin(x) * 2 * scale + 0.25)
    assert third.stored == 1 and len(_stored(folder)) == 2
    # other argument shapes, or another jit option: programs of their own
    first(np.tile(x, (2, 1)), extra)
    assert first.stored == 2 and len(_stored(folder)) == 3
    opts = traced.jit(_program(scale), name="t", identity=scale, compiler_options={})
    opts(x, extra)
    assert opts.stored == 1 and len(_stored(folder)) == 4


def test_nothing_is_stored_without_a_folder_or_for_an_identity_that_is_not_data(folder):
    x = np.ones(3)
    f = traced.jit(lambda y: y * 2.0, name="t", identity=(1, print))
    np.testing.assert_array_equal(f(x), 2 * x)
    assert f.stored == 0 and _stored(folder) == []
    traced.configure(None)
    g = traced.jit(lambda y: y * 3.0, name="t", identity=1)
    np.testing.assert_array_equal(g(x), 3 * x)
    assert g.stored == 0 and _stored(folder) == []


def test_a_program_that_cannot_be_exported_runs_and_says_so(folder):
    def host(y):
        return jax.pure_callback(lambda a: np.asarray(a) * 2.0, jax.typeof(y), y)

    f = traced.jit(host, name="callback", identity=1)
    with pytest.warns(traced.NotStored, match="callback: not kept between runs"):
        np.testing.assert_array_equal(f(np.ones(3)), 2.0 * np.ones(3))
    assert f.stored == 0 and _stored(folder) == []


def test_a_damaged_file_is_built_anew(folder):
    x = np.ones(3)
    traced.jit(lambda y: y + 1.0, name="t", identity=1)(x)
    (path,) = folder.iterdir()
    path.write_bytes(b"not a program")
    f = traced.jit(lambda y: y + 1.0, name="t", identity=1)
    np.testing.assert_array_equal(f(x), x + 1.0)
    assert f.loaded == 0 and f.stored == 1 and path.read_bytes() != b"not a program"


def test_the_source_digest_follows_the_code(tmp_path, monkeypatch):
    pkg = tmp_path / "tracedpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("A = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    before = traced.source_digest(("tracedpkg",))
    (pkg / "__init__.py").write_text("A = 2\n")
    traced.source_digest.cache_clear()
    assert traced.source_digest(("tracedpkg",)) != before
    (pkg / "__init__.py").write_text("A = 1\n")
    traced.source_digest.cache_clear()
    assert traced.source_digest(("tracedpkg",)) == before


@pytest.mark.slow
def test_a_tuning_run_reads_its_programs_back_with_the_same_results(folder, monkeypatch):
    """LM on the small problem: the first run stores its programs (the linearisation, the
    held-out evaluation); a run of a problem built anew reads them back (exporting is made to
    fail) and retraces neither; both give the plain programs' history bit for bit."""
    over = dict(optimizer="lm", iterations=2, eval_every=1)
    a = run.tune(*tuning_cases.problem(**over), progress=False)
    assert [n.split("-")[0] for n in _stored(folder)] == ["evaluate", "linearisation"]
    monkeypatch.setattr(jax.export, "export", _no_tracing)
    b = run.tune(*tuning_cases.problem(**over), progress=False)
    monkeypatch.undo()
    traced.configure(None)
    plain = run.tune(*tuning_cases.problem(**over), progress=False)
    for res in (a, b):
        for k in plain.best_theta:
            np.testing.assert_array_equal(res.best_theta[k], plain.best_theta[k])
        assert [h["heldout_cost"] for h in res.history] == [
            h["heldout_cost"] for h in plain.history
        ]
    # another cost weight, another plant: programs of their own
    traced.configure(folder)
    run.tune(*tuning_cases.problem(**over, **{"cost.w_torque": 0.5}), progress=False)
    assert len(_stored(folder)) == 4
    pr, settings = tuning_cases.problem(**over)
    heavier = dataclasses.replace(pr.system, plant=mismatch.perturb(pr.system.plant, mass=1.1))
    run.tune(tuning.make_problem(heavier, pr.space, pr.cs), settings, progress=False)
    assert len(_stored(folder)) == 6
