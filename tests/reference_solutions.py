"""Solutions of the independent NumPy closed loop (``reference.py`` beside it) by scipy's DOP853 at
tight tolerance: the reference trajectories the integrator tests compare against. A helper
module of the tests (imported as ``reference_solutions``; pytest puts this folder on the path)."""

import numpy as np
import reference
from scipy.integrate import solve_ivp


def dop853(eta0, t_eval, t_final, c=None, law="passive", inner="printed", p=None):
    """Pose (len(t_eval), 6) of the reference closed loop from rest at ``eta0`` with the
    filter started at zero output, at the times ``t_eval``; ``c`` the reference controller
    (default: the paper's), ``p`` the vehicle (default: ODIN), rtol 1e-10, atol 1e-12."""
    p = reference.odin_params() if p is None else p
    c = reference.paper_controller() if c is None else c
    x0 = np.concatenate([eta0, np.zeros(6), -c["k_filt"] * (eta0 - c["eta_d"])])
    sol = solve_ivp(
        lambda t, x: reference.closed_loop_rhs(p, c, x, law, inner),
        (0.0, t_final),
        x0,
        method="DOP853",
        rtol=1e-10,
        atol=1e-12,
        t_eval=t_eval,
    )
    assert sol.success
    return sol.y[:6].T
