"""Tuning's solvers and the gradient methods: the residual form and its Gauss-Newton matrix
against central finite differences (float64), the Levenberg-Marquardt step and its acceptance on
a problem with a known solution, one compile of the linearisation program per run, the history's
timing split, the linearisation in parts, and one held-out evaluation per point. (Every method's
exact resume after SIGKILL: test_resume.py.)"""

import json
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tuning_cases
from jax.flatten_util import ravel_pytree

import tuning
from tuning import checkpoint, members, run
from tuning.methods import gradient, solvers

#: residual-form derivatives vs central finite differences, relative to the largest entry
#: (float64, FD_STEP = 1e-5: truncation h^2 ~ 1e-10 times the third derivative, rounding
#: eps |r| / h ~ 2e-11; 1e-5 leaves room for the third derivative's size)
FD_RTOL = 1e-5
#: central-difference step in the unconstrained parameters
FD_STEP = 1e-5
#: the two forms of the cost and gradient agree to round-off (float64): eps times the terms
#: summed (steps x members, gains ~1e2 to 1e3), ~1e-12: 1e-10
FORM_RTOL = 1e-10


@pytest.fixture(scope="module")
def small():
    return tuning_cases.problem(jnp.float32)


@pytest.fixture(scope="module")
def small64():
    return tuning_cases.problem(jnp.float64, params="k_d k_v lam delta alpha k1")


def _theta_off_paper(pr):
    theta = tuning.initial_theta(pr)
    # away from the paper's gains, so that no symmetry makes an entry vanish by accident
    return {k: v + 0.1 * (i + 1) for i, (k, v) in enumerate(theta.items())}


@pytest.mark.slow
def test_residual_form_and_gauss_newton_matrix_equal_finite_differences(small64):
    pr, _ = small64
    theta = _theta_off_paper(pr)
    x, unravel = ravel_pytree(theta)
    p = x.shape[0]
    target = np.asarray(pr.system.ctrl.eta_d)
    eta0 = jnp.asarray(
        np.stack([target + [3, -1.5, 2, 0.2, -0.15, 0.25], target + [-2, 1, 0, 0, 0.1, 0]])
    )
    mem = members.tangent_members(eta0, None, p, x.dtype)
    lin_r = jax.jit(lambda xx: members.linearise(pr, xx, unravel, *mem, residual_form=True))(x)
    lin_m = jax.jit(lambda xx: members.linearise(pr, xx, unravel, *mem))(x)

    # the cost is the sum of squared residuals, and both forms give the same gradient
    np.testing.assert_allclose(float(lin_r.cost), float(lin_m.cost), rtol=FORM_RTOL)
    # the gradient as 2 J^T r against the reverse-mode one: round-off times the cancellation
    # in J^T r (terms of |J| |r| summing to a smaller gradient): 1e-8
    np.testing.assert_allclose(lin_r.grad, lin_m.grad, rtol=1e-8, atol=1e-12)

    @jax.jit
    def resid(xx):
        th_m = members.broadcast(unravel(xx), eta0.shape[0])
        return members.residuals(pr, th_m, eta0).r.reshape(-1) / jnp.sqrt(eta0.shape[0])

    cols = []
    for i in range(p):
        e = np.zeros(p)
        e[i] = FD_STEP
        cols.append((np.asarray(resid(x + e)) - np.asarray(resid(x - e))) / (2 * FD_STEP))
    jac = np.stack(cols, axis=1)
    r = np.asarray(resid(x))
    gn_fd, grad_fd = 2 * jac.T @ jac, 2 * jac.T @ r
    assert np.all(np.isfinite(lin_r.gn)) and np.linalg.norm(grad_fd) > 1e-6
    np.testing.assert_allclose(lin_r.gn, gn_fd, rtol=0, atol=FD_RTOL * np.abs(gn_fd).max())
    np.testing.assert_allclose(lin_r.grad, grad_fd, rtol=0, atol=FD_RTOL * np.abs(grad_fd).max())
    # the line search's value function differentiates to the same gradient (custom_vjp)
    f = solvers._value_fn(pr, unravel)
    g = jax.jit(jax.grad(f))(x, eta0, None)
    # the custom_vjp returns the same float64 gradient, by another program: round-off, 1e-10
    np.testing.assert_allclose(g, lin_m.grad, rtol=1e-10, atol=1e-14)


def test_lm_direction_solves_the_damped_normal_equations():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((7, 4))
    gn, grad, mu = 2 * a.T @ a, rng.standard_normal(4), 0.3
    dx = np.asarray(solvers.lm_direction(jnp.asarray(grad), jnp.asarray(gn), jnp.asarray(mu)))
    d = np.diag(gn)
    lhs = (gn + np.diag(mu * d + solvers.LM_RIDGE * d.max())) @ dx
    # a float64 solve: residual eps cond |grad| with cond <~ 1e3 for this 7 x 4 system, ~1e-13
    np.testing.assert_allclose(lhs, -grad, rtol=1e-5, atol=1e-6)


def _box_linear_problem(z_star, seed=1):
    """Residuals r = A z - b, linear in the box coordinates z = sigmoid(x) that LM steps in,
    with their least-squares solution at ``z_star`` (P,): one Gauss-Newton step in z is exact.
    Returns ``lin_at(x)`` (cost, gradient and Gauss-Newton matrix with respect to x)."""
    rng = np.random.default_rng(seed)
    p = len(z_star)
    a = jnp.asarray(rng.standard_normal((3 * p, p)))
    # b: A z* plus a residual orthogonal to A's columns, so that z* is the least-squares point
    q, _ = np.linalg.qr(np.asarray(a), mode="complete")
    b = a @ jnp.asarray(z_star) + 0.1 * jnp.asarray(q[:, p])

    def lin_at(x):
        z = jax.nn.sigmoid(x)
        d = z * (1.0 - z)
        r = a @ z - b
        ok = jnp.zeros(1, bool)
        g, h = 2 * a.T @ r, 2 * a.T @ a
        return members.Linearisation(r @ r, d * g, h * jnp.outer(d, d), r @ r, ok, ~ok)

    return lin_at


def _run_lm(lin_at, p, iterations):
    sv = solvers.lm(1e-6)
    state, pt = sv.init(jnp.zeros(p)), jnp.zeros(p)
    fresh = jnp.asarray(True)
    costs = []
    for _ in range(iterations):
        state, info, pt = sv.update(state, lin_at(pt), fresh, jnp.asarray(False))
        fresh = jnp.asarray(False)
        costs.append(float(state.cost))
    return sv, state, pt, costs


def test_lm_solves_a_least_squares_problem_in_its_box_and_rejects_bad_steps():
    """Residuals linear in the box coordinates: with little damping one step is exact, so LM
    reaches the solution within a few iterations; a step that raises the cost is rejected and
    the damping grows."""
    z_star = np.array([0.3, 0.55, 0.8])
    lin_at = _box_linear_problem(z_star)
    sv, state, pt, costs = _run_lm(lin_at, 3, 6)
    # Gauss-Newton through the sigmoid converges quadratically: after 6 iterations only the
    # initial damping's 1e-6 bias (and the solve's round-off, ~1e-14) is left
    np.testing.assert_allclose(jax.nn.sigmoid(state.x), z_star, rtol=0, atol=1e-6)
    assert all(b <= a for a, b in zip(costs, costs[1:], strict=False))
    # a linearisation that claims a higher cost is rejected: x and cost stay, mu grows
    worse = lin_at(pt)._replace(cost=state.cost + 1.0)
    new, info, _ = sv.update(state, worse, jnp.asarray(False), jnp.asarray(False))
    assert not bool(info["accepted"]) and float(new.mu) > float(state.mu)
    # bit-identical: a rejected step keeps x
    np.testing.assert_array_equal(new.x, state.x)


def test_lm_update_is_numpy_on_the_host():
    """The LM update touches no device: with every transfer to one refused, two iterations run
    on NumPy linearisations and give NumPy state, info and point (an eager JAX operation in
    them would transfer its operands, and compile a program of its own)."""
    lin_at = _box_linear_problem(np.array([0.3, 0.55, 0.8]))
    host = lambda lin: members.Linearisation(*(np.asarray(a) for a in lin))  # noqa: E731
    sv = solvers.lm(1e-6)
    state, pt = sv.init(np.zeros(3, np.float32)), np.zeros(3, np.float32)
    for fresh in (True, False):
        lin = host(lin_at(jnp.asarray(pt)))
        with jax.transfer_guard("disallow"):
            state, info, pt = sv.update(state, lin, fresh, False)
        leaves = [*state, *info.values(), pt]
        assert all(isinstance(a, (np.ndarray, np.generic, bool, int)) for a in leaves), leaves
    assert pt.dtype == np.float32 and state.x.dtype == np.float32
    assert bool(info["accepted"]) and float(state.cost) < float(lin_at(jnp.zeros(3)).cost)


def test_checkpoint_keeps_a_host_solvers_state_numpy(tmp_path):
    """A host solver's state comes back from the checkpoint as the NumPy arrays it was, float64
    bit for bit (through jnp it would become device arrays, and float32 where x64 is off, as it
    is outside the tests); a JAX leaf comes back a JAX array of its dtype, a Python scalar as
    itself."""
    state = solvers.lm(1e-3).init(np.zeros(3, np.float32))._replace(mu=np.asarray(1 / 3))
    carry = (state, jnp.zeros(3, jnp.float32), 7, 0.25)
    x = np.zeros(3, np.float32)
    checkpoint.save(tmp_path, {"iteration": 1}, *checkpoint.frozen(carry, x), None)
    _, (loaded, pt, n, f), best = checkpoint.load(tmp_path, carry, x)
    for new, old in zip(loaded, state, strict=True):
        assert isinstance(new, np.ndarray) and new.dtype == old.dtype, (new, old)
        # bit-identical: the checkpoint stores the arrays exactly
        np.testing.assert_array_equal(new, old)
    assert isinstance(pt, jax.Array) and pt.dtype == jnp.float32
    assert (n, f) == (7, 0.25) and type(n) is int and type(f) is float
    assert isinstance(best, np.ndarray) and best.dtype == np.float32


def test_lm_holds_an_unknown_on_its_bound():
    """A least-squares point outside the box: the unknown whose optimum lies beyond its bound
    ends on the bound and the others at the minimum with it held there (the active set of
    ``solvers.box_step``), in a few iterations."""
    z_star = np.array([0.4, 1.3, 0.6])
    lin_at = _box_linear_problem(z_star, seed=2)
    _, state, _, costs = _run_lm(lin_at, 3, 8)
    z = np.asarray(jax.nn.sigmoid(state.x))
    assert 1.0 - z[1] < 3 * solvers.LM_BOX_EPS, z
    # the constrained minimum: z[1] on its bound, the others by least squares given it
    rng = np.random.default_rng(2)
    a = rng.standard_normal((9, 3))
    q, _ = np.linalg.qr(a, mode="complete")
    b = a @ z_star + 0.1 * q[:, 3]
    free = [0, 2]
    zf = np.linalg.lstsq(a[:, free], b - a[:, 1] * (1.0 - solvers.LM_BOX_EPS), rcond=None)[0]
    # the bound unknown sits within 3 LM_BOX_EPS (3e-6) of 1, not at 1 - LM_BOX_EPS: the free
    # ones move by that times the least-squares solve's gain (~1): 1e-5
    np.testing.assert_allclose(z[free], zf, rtol=0, atol=1e-5)
    assert all(b_ <= a_ for a_, b_ in zip(costs, costs[1:], strict=False))


@pytest.mark.slow
def test_linearisation_compiles_once_serves_the_heldout_set_and_no_draw_compiles(caplog):
    # a problem of its own: no program compiled before
    pr, settings = tuning_cases.problem(jnp.float32, heldout_program="shared", iterations=6)
    # the global flag, not the context manager: the programs compile in threads of their own
    # (gradient._Compiler), which a thread-local setting would not reach
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING):
            res = run.tune(pr, settings, progress=False)
    finally:
        jax.config.update("jax_log_compiles", False)
    programs = [
        r.getMessage().split(" of ")[1].split(" in ")[0]
        for r in caplog.records
        if r.getMessage().startswith("Finished XLA compilation of ")
    ]
    assert programs.count("jit(lin)") == 1, programs
    # LM's update is NumPy on the host: no program of its own
    # (test_lm_update_is_numpy_on_the_host: nor any eager JAX operation)
    assert "jit(update)" not in programs, programs
    assert set(res.compile_s) == {"linearisation"}
    # the poses are drawn on the host: no program of the run draws them
    assert not any("draw" in p for p in programs), programs
    assert res.compile_s["linearisation"] > 0
    assert all(h["heldout_cost"] is not None for h in res.history if h["iteration"] % 2 == 0)


@pytest.mark.slow
def test_history_records_compile_times_and_the_split_of_each_iteration(small, tmp_path):
    pr, settings = small
    res = run.tune(pr, settings, tmp_path, progress=False)
    saved = json.loads((tmp_path / "history.json").read_text())
    # JSON keeps float64 to 17 digits: equal up to approx's default rel 1e-6
    assert saved["compile_s"] == pytest.approx(res.compile_s)
    entries = saved["iterations"][1:]
    assert len(entries) == settings.iterations
    for h in entries:
        assert set(h["split"]) == {"compute_s", "heldout_s", "host_s"}
        assert all(v >= 0 for v in h["split"].values())
    walls = [h["wall_s"] for h in saved["iterations"]]
    assert walls == sorted(walls)


def test_race_table_reports_the_time_each_method_reached_each_baseline():
    from tuning import report

    hist = [
        dict(iteration=i, wall_s=10.0 + i, heldout_cost=c) for i, c in enumerate([1.0, 0.8, 0.7])
    ]
    res = run.Tuned("lm", {}, {}, hist, 0.7, 0.7, 2, False, 64, 12.5, {"linearisation": 9.0})
    history = [
        dict(iteration=g, wall_s=2.0 * g + 5, heldout_cost=c)
        for g, c in enumerate([1.0, 0.9, 0.75])
    ]
    base = run.Tuned("cmaes", {}, {}, history, 0.75, 0.75, 2, False, 128, 9.0, {"evaluation": 4.0})
    rows = report.race_rows("lm", res, [base])
    assert [r["method"] for r in rows] == ["gradient (lm)", "cmaes"]
    # the gradient reached CMA-ES's final 0.75 at its second point; CMA-ES at its last
    assert rows[0]["reached_cmaes_s"] == 12.0 and rows[1]["reached_cmaes_s"] == 9.0
    assert rows[0]["compile_s"] == 9.0 and rows[1]["heldout"] == 0.75
    text = report.format_race(rows).splitlines()
    assert len(text) == 4 and "to cmaes final, s" in text[0] and "12.0" in text[2]


@pytest.mark.slow
def test_linearisation_in_parts_tunes_as_one_call(monkeypatch):
    """The members split into two parts, each a call of one single-device program from a
    thread of its own (gradient.lin_parts, what a CPU host with two devices runs), give the run
    of one call over all of them: the parts' Linearisations combine (members.combine: means of
    the means, per-member costs in member order, which the held-out cost reads) to the whole's,
    so the held-out costs and gains agree to rounding."""
    # 9 held-out poses: the held-out chunk's 10 members fill both parts (5 each)
    pr, settings = tuning_cases.problem(jnp.float32, optimizer="lm", heldout=9)
    one = run.tune(pr, settings, progress=False)
    monkeypatch.setattr(gradient, "lin_parts", lambda settings, n: 2)
    two = run.tune(pr, settings, progress=False)
    # the float32 per-member values are the same programs' on the same members; only the mean
    # of the parts' means rounds differently (float64 on the host, ~1e-16): 1e-9
    for a, b in zip(one.history, two.history, strict=True):
        for k in ("train_cost", "heldout_cost"):
            if a.get(k) is None:
                assert b.get(k) is None
            else:
                np.testing.assert_allclose(b[k], a[k], rtol=1e-9, err_msg=k)
    for k in one.best_theta:
        np.testing.assert_allclose(two.best_theta[k], one.best_theta[k], rtol=1e-9)
    assert one.history[-1]["values"] != one.history[0]["values"]  # the run moved


def test_heldout_set_is_evaluated_once_per_point(monkeypatch):
    """A step that leaves the iterate where it was (the first iteration's linearisation, a
    rejected LM step) reuses the held-out cost of that point: the held-out chunk is rolled out
    once per distinct point of the history, and the history is that of every evaluation."""
    calls = []
    lin_program = gradient._lin_program

    def counting(*args, **kwargs):
        lin = lin_program(*args, **kwargs)

        def wrapped(x, stack, idx, part):
            if int(part) == 0:
                calls.append(int(idx))
            return lin(x, stack, idx, part)

        wrapped.lower = lin.lower
        return wrapped

    monkeypatch.setattr(gradient, "_lin_program", counting)
    pr, settings = tuning_cases.problem(
        jnp.float32, optimizer="lm", iterations=8, heldout_program="shared", eval_every=1
    )
    res = run.tune(pr, settings, progress=False)
    values = [h["values"] for h in res.history]
    distinct = 1 + sum(a != b for a, b in zip(values, values[1:], strict=False))
    assert distinct < len(values)  # the first iteration does not move
    # entry 0 of the stack is the held-out chunk; the rest are training batches
    assert calls.count(0) == distinct, (calls, distinct)
    assert len(calls) - calls.count(0) == settings.iterations
    costs = [h["heldout_cost"] for h in res.history]
    for a, b, ca, cb in zip(values, values[1:], costs, costs[1:], strict=False):
        if a == b:
            assert ca == cb


def test_adam_decays_its_step_by_a_cosine_to_the_fraction_asked():
    """``tuning.adam.decay_to``: on a constant gradient (Adam's step is then the step size, to
    its epsilon) the step at update k is lr (f + (1 - f) (1 + cos(pi k / n)) / 2), reaching f lr
    after n updates; decay_to = 1 keeps lr. Bound: Adam's eps (1e-8) over a unit gradient."""
    lr, f, n = 0.2, 0.05, 10
    grad = jnp.full(3, 0.5)
    for decay_to in (f, 1.0):
        opt = solvers.make_adam(lr, clip_norm=10.0, decay_to=decay_to, steps=n)
        x = jnp.zeros(3)
        state = opt.init(x)
        steps = []
        for _ in range(n + 2):
            upd, state = opt.update(grad, state, x)
            steps.append(-float(upd[0]))
        k = np.arange(n + 2)
        want = lr * (decay_to + (1 - decay_to) * 0.5 * (1 + np.cos(np.pi * np.minimum(k, n) / n)))
        np.testing.assert_allclose(steps, want, rtol=1e-6)
