"""What an identification writes: the fitted vehicle as a vehicle file, ``identify.json``, and
the printed table.

``vehicle.toml`` is the vehicle-file format of docs/vehicles.md (load it with ``--set
vehicle.file=...``); its ``[source]`` table names the logs, the fit and each parameter's
standard error, and loading ignores it.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from auvjax.io.presets import vehicle_toml
from tuning.identify import model as mdl


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(float(x)) else None


def parameters(model: mdl.Model, fitted, baseline: dict | None = None) -> list[dict]:
    """One entry per fitted parameter: name, start, value, standard error, its share of the
    scale, determined, on its bound, and the baseline's value where one ran."""
    scale = mdl.scales(model, fitted.values)
    out = []
    for k, p in enumerate(model.params):
        e = dict(
            name=p.name,
            start=p.start,
            value=float(fitted.values[k]),
            se=_finite(fitted.se[k]),
            relative_se=_finite(fitted.se[k] / scale[k]),
            determined=bool(fitted.determined[k]),
            at_bound=bool(fitted.at_bound[k]),
            bounds=[p.lo, p.hi],
        )
        if baseline is not None:
            e["equation_error"] = float(baseline["values"][k])
            e["equation_error_raw"] = float(baseline["raw"][k])
        out.append(e)
    return out


def fitted_vehicle(model: mdl.Model, values):
    """The base vehicle with the fitted ``values`` (a :class:`auvjax.vehicle.Vehicle`)."""
    return mdl.apply(model, jnp.asarray(values, model.base.m_a.dtype))


def vehicle_file(model: mdl.Model, fitted, logs: list[str], when: str, version: str) -> str:
    """The text of ``vehicle.toml``."""
    veh = fitted_vehicle(model, fitted.values)
    se = {p.name: _finite(fitted.se[k]) for k, p in enumerate(model.params)}
    undetermined = [p.name for p, ok in zip(model.params, fitted.determined, strict=True) if not ok]
    header = (
        f"Identified by auvjax {version} on {when} from {len(logs)} log(s) (auvjax identify,\n"
        "docs/identify.md): output error over multiple shooting segments, Levenberg-Marquardt.\n"
        "The numbers not fitted are the starting vehicle's; [source] has the standard errors."
    )
    source = dict(
        method="output-error fit, multiple shooting, Levenberg-Marquardt (auvjax identify)",
        logs=list(logs),
        starting_vehicle=model.base.name,
        fitted=list(model.names),
        undetermined=undetermined,
        sigma=float(fitted.sigma),
        standard_errors={k: ("nan" if v is None else v) for k, v in se.items()},
    )
    return vehicle_toml(
        veh,
        header,
        description=f"{model.base.name} identified from {len(logs)} log(s)",
        source=source,
    )


def table(model: mdl.Model, fitted, baseline: dict | None = None) -> str:
    """The printed table: each parameter's start, fit, standard error and flags."""
    head = f"{'parameter':<26} {'start':>11} {'fitted':>11} {'std err':>10} {'rel':>7}"
    if baseline is not None:
        head += f" {'eq. error':>11}"
    lines = [head]
    for e in parameters(model, fitted, baseline):
        rel = "inf" if e["relative_se"] is None else f"{100 * e['relative_se']:.2f}%"
        se = "inf" if e["se"] is None else f"{e['se']:.4g}"
        flag = "" if e["determined"] else ("  on bound" if e["at_bound"] else "  undetermined")
        line = f"{e['name']:<26} {e['start']:>11.5g} {e['value']:>11.5g} {se:>10} {rel:>7}"
        if baseline is not None:
            line += f" {e['equation_error']:>11.5g}"
        lines.append(line + flag)
    return "\n".join(lines)


def strongest_correlations(model: mdl.Model, corr: np.ndarray, n: int = 5) -> list[dict]:
    """The ``n`` largest |correlations| between two parameters."""
    p = model.size
    pairs = [
        (abs(corr[i, j]), i, j)
        for i in range(p)
        for j in range(i + 1, p)
        if np.isfinite(corr[i, j])
    ]
    pairs.sort(reverse=True)
    return [
        dict(a=model.names[i], b=model.names[j], correlation=float(corr[i, j]))
        for _, i, j in pairs[:n]
    ]
