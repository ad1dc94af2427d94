"""System identification of a vehicle from logged runs (docs/identify.md): its settings
(``config``), the fitted parameters (``model``), the output-error problem (``problem``), the
equation-error baseline (``equation_error``), the excitation design (``design``), runs, reports
and figures (``run``, ``report``, ``figures``); the fit itself is a method of the tuning's one
driver (``tuning.methods.identify``).

The curated API::

    from auvjax.io.logs import read_logs
    import tuning.identify as ident
    problem = ident.make_problem(vehicle, read_logs(paths), ident.settings())
    fitted = ident.fit(problem)                 # values, se, corr, determined, ...
    vehicle = ident.fitted_vehicle(problem.model, fitted.values)
"""

from tuning.identify.config import Identify as Identify, settings as settings
from tuning.identify.report import fitted_vehicle as fitted_vehicle
from tuning.identify.run import (
    Fit as Fit,
    fit as fit,
    holdout_errors as holdout_errors,
    make_problem as make_problem,
    undetermined_warning as undetermined_warning,
)

__all__ = [
    "Fit",
    "Identify",
    "fit",
    "fitted_vehicle",
    "holdout_errors",
    "make_problem",
    "settings",
    "undetermined_warning",
]
