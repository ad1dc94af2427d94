"""The plain-NumPy reference reproduces the independent test vectors (docs/development.md) to
1e-9 relative."""

import json
from pathlib import Path

import numpy as np
import pytest
import reference as ref

# docs/development.md: the vectors are float64 values from an independent implementation.
# Two float64 implementations of each stage (17 digits stored): eps times the stage's
# condition (M^-1 with cond(M) ~ 1e2, gains up to 400): ~1e-12, to 1e-9 with room for
# formulas that group terms differently.
RTOL = 1e-9
# Entries that are analytically zero come out as ~1e-15 round-off in either implementation.
ATOL = 1e-9
# Batched and looped rollouts do the same float64 arithmetic in a different order: eps
# times the right-hand side's condition (~1e2) and 50 steps: 1e-12 of the value; the atol for
# components near zero against forces ~1e3.
BATCH_RTOL = 1e-12
BATCH_ATOL = 1e-10

# The stage vectors of the independent implementation (tests/data/README.md says where from).
VECTORS_PATH = Path(__file__).resolve().parent / "data" / "odin_paper_vectors.json"

LAW_INNER = [(law, inner) for law in ("passive", "printed") for inner in ref.INNER_FORMS]


@pytest.fixture(scope="module")
def vectors():
    return json.loads(VECTORS_PATH.read_text())


@pytest.fixture(scope="module")
def params():
    return ref.odin_params()


@pytest.fixture(scope="module")
def gains():
    return ref.paper_controller()


def _cases(vectors):
    return [
        {k: np.asarray(v, dtype=float) if isinstance(v, list) else v for k, v in case.items()}
        for case in vectors["cases"]
    ]


def _close(actual, desired):
    np.testing.assert_allclose(actual, desired, rtol=RTOL, atol=ATOL)


def test_vectors_have_cases(vectors):
    assert len(vectors["cases"]) > 0


def test_mass_weight_buoyancy(vectors, params):
    _close(ref.mass_matrix(params), np.asarray(vectors["M"]))
    _close(params["W"], vectors["W"])
    _close(params["B"], vectors["B"])


def test_kinematics_and_dynamics_terms(vectors, params):
    for case in _cases(vectors):
        eta, nu = case["eta"], case["nu"]
        _close(ref.jacobian(eta), case["J"])
        _close(ref.coriolis(params, nu) @ nu, case["C_nu"])
        _close(ref.damping(params, nu) @ nu, case["D_nu"])
        _close(ref.restoring(params, eta), case["g"])
        _close(ref.nu_dot(params, eta, nu, case["tau"]), case["nu_dot"])


def test_filter_output(vectors, gains):
    for case in _cases(vectors):
        eps = case["zf"] + gains["k_filt"] * (case["eta"] - gains["eta_d"])
        _close(eps, case["eps"])


@pytest.mark.parametrize(("law", "inner"), LAW_INNER)
def test_control_force(vectors, params, gains, law, inner):
    for case in _cases(vectors):
        tau, _ = ref.control(params, gains, case["eta"], case["zf"], law, inner, nu=case["nu"])
        _close(tau, case[f"tau_{law}_{inner}"])


@pytest.mark.parametrize("inner", ref.INNER_FORMS)
def test_lyapunov(vectors, params, gains, inner):
    for case in _cases(vectors):
        V = ref.lyapunov(params, gains, case["eta"], case["nu"], case["zf"], inner)
        _close(V, case[f"V_{inner}"])


@pytest.mark.parametrize("law", ref.LAWS)
@pytest.mark.parametrize("inner", ref.INNER_FORMS)
def test_batch_rhs_equals_single_rhs(vectors, params, gains, law, inner):
    X = np.stack([np.concatenate([c["eta"], c["nu"], c["zf"]]) for c in _cases(vectors)])
    batch = ref.closed_loop_rhs_batch(params, gains, X, law, inner)
    single = np.stack([ref.closed_loop_rhs(params, gains, x, law, inner) for x in X])
    np.testing.assert_allclose(batch, single, rtol=BATCH_RTOL, atol=BATCH_ATOL)


@pytest.mark.parametrize("law", ref.LAWS)
def test_simulate_batch_equals_loop(params, gains, law):
    rng = np.random.default_rng(0)
    n = 3
    eta0 = np.array([1.5, 0.0, 1.0, 0.0, 0.0, 0.0]) + rng.normal(scale=0.5, size=(n, 6))
    nu0 = rng.normal(scale=0.2, size=(n, 6))
    # eps(0) = 0, i.e. zf(0) = -K eb(0) (docs/model.md).
    zf0 = -gains["k_filt"] * (eta0 - gains["eta_d"])
    x0 = np.concatenate([eta0, nu0, zf0], axis=1)
    dt, n_steps = 0.01, 50

    batch = ref.simulate_batch(params, gains, x0, dt, n_steps, law)
    looped = np.stack([ref.simulate(params, gains, x, dt, n_steps, law) for x in x0])
    assert batch.shape == (n, n_steps + 1, 18)
    assert np.all(np.isfinite(batch))
    np.testing.assert_allclose(batch, looped, rtol=BATCH_RTOL, atol=BATCH_ATOL)

    final = ref.simulate_batch(params, gains, x0, dt, n_steps, law, store=False)
    np.testing.assert_allclose(final, looped[:, -1], rtol=BATCH_RTOL, atol=BATCH_ATOL)
