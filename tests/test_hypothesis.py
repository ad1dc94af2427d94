"""Property-based tests of the command line: bad input fails cleanly, good input writes finite
results.

Generated bad configs (``--set`` overrides and ``--config`` files: wrong types, unknown sections
and keys, non-finite numbers, negative gains, radii and tolerances, start poses with
|theta| >= pi/2, unknown law/region/method names, inconsistent dt/t_final, bad vehicle files) and
bad command-line flags must end in exit status 2 with ONE line ``auvjax: error: ...`` on stderr
that names the offending field, and must write no result. Valid random gains, laws and start
poses must give a run that writes only finite arrays and strict JSON.

``auvjax.cli.main`` runs in-process, so the jitted rollouts compile once per structure. Examples
are derandomised (a fixed seed) and bounded, so the test is reproducible in CI.
"""

from __future__ import annotations

import io
import json
import math
import string
import tempfile
import tomllib
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import (  # noqa: E402
    HealthCheck,
    given,
    settings,
    strategies as st,  # noqa: E402
)

from auvjax import cli, config, vehicle  # noqa: E402
from auvjax.experiments import paper  # noqa: E402
from auvjax.kinematics import PITCH_LIMIT  # noqa: E402

try:  # [tuning] is registered by `auvjax tune`'s module; register it here so the order of the
    # tests does not matter
    from tuning import config as tuning_config

    tuning_config.register()
except ImportError:  # pragma: no cover - the tuning package is optional for these tests
    tuning_config = None

SETTINGS = settings(
    derandomize=True,
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
FEW = settings(SETTINGS, max_examples=15)

#: A two-step scenario: the bad value is checked before anything is simulated, and if a check
#: were missing the run would still be cheap.
SHORT = ["--set", "sim.t_final=0.1", "--set", "sim.dt=0.05"]
PRESET_DIR = vehicle.PRESET_DIR


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``auvjax ARGV`` in-process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            code = cli.main(argv)
        except SystemExit as e:  # main returns its status; argparse may still exit
            code = e.code
    return int(code or 0), out.getvalue(), err.getvalue()


def assert_one_line_error(code: int, err: str, names: tuple[str, ...], argv) -> None:
    lines = err.strip().splitlines()
    assert code == 2, (argv, code, err)
    assert "Traceback" not in err, (argv, err)
    assert len(lines) == 1, (argv, err)
    assert lines[0].startswith("auvjax: error: "), (argv, err)
    assert any(n in lines[0] for n in names), (argv, names, err)


def assert_nothing_written(out: Path) -> None:
    assert not out.exists() or not any(out.iterdir()), sorted(out.iterdir())


# ---- generated bad values ----------------------------------------------------------------------

NON_FINITE = ("nan", "inf", "-inf")
#: TOML text of a value of the wrong type for each kind of key.
WRONG_TYPE = {
    "bool": ("1", "1.5", '"yes"', "[true]"),
    "int": ("1.5", '"three"', "true", "[1]", "nan"),
    "number": ('"abc"', "true", "[1.0]", "{a = 1}"),
    "string": ("1", "2.5", "true", '["x"]'),
    "vector": ('"abc"', "1.0", '["a", "b", "c"]', "[true, false, true]", "{a = 1}"),
    "gain": ('"abc"', "true", "[1.0, 2.0]", "[1, 2, 3, 4, 5, 6, 7]", '["a"]'),
    "tables": ("1", '"x"', "[1, 2]", "true"),
    "names": ("1", "2.5", "true", "[1]"),
}
#: key -> "pos" (must be > 0) or "nonneg" (must be >= 0); negative values are never valid.
SIGNED = {
    **{f"controller.{k}": "pos" for k in (*config.GAIN_NAMES, "alpha")},
    "controller.k_i": "pos",
    "controller.iota_max": "pos",
    "controller.beta": "nonneg",
    "controller.leak_rate": "nonneg",
    "regions.k1": "nonneg",
    "regions.k2": "nonneg",
    "regions.r1": "pos",
    "regions.r2": "pos",
    "sim.dt": "pos",
    "sim.t_final": "pos",
    "sim.save_every": "pos",
    "poses.angle": "nonneg",
    "montecarlo.n": "pos",
    "montecarlo.chunk": "pos",
    "montecarlo.save_every": "pos",
    "montecarlo.seed": "nonneg",
    **{f"settle.{k}": "pos" for k in ("pos_tol", "ang_tol", "v_rtol32", "v_rtol64")},
    "actuators.tau_max": "pos",
    "mismatch.mass_scale": "pos",
    "mismatch.volume_scale": "pos",
}
#: key -> the values it accepts.
CHOICES = {
    "controller.law": config.LAW_NAMES,
    "controller.compensation": config.COMPENSATION_NAMES,
    "controller.leakage": config.LEAKAGE_NAMES,
    "regions.inner": config.INNER_NAMES,
    "sim.method": config.METHOD_NAMES,
    "sim.dtype": config.DTYPE_NAMES,
    "vehicle.preset": ("odin", "remus100"),
    "actuators.saturation": ("none", "clip", "tanh"),
    "sensing.velocity": ("sensor", "difference"),
}
POSE_KEYS = ("initial.eta0", "target.eta_d")
#: Values of features that are off by default (sensing, current, actuators): each must still be
#: checked while the feature stays off (a NaN noise level is an error, not "no sensor").
DISABLED_FEATURE_VALUES = (
    *((f"sensing.{k}", v) for k in ("position_std", "angular_rate_std") for v in ("nan", "-1.0")),
    ("sensing.attitude_std", "-inf"),
    ("sensing.period", "0"),
    ("current.drift_std", "[-1.0, 0.0, 0.0]"),
    ("current.drift_std", "[nan, 0.0, 0.0]"),
    ("current.time_constant", "-1.0"),
    ("current.time_constant", "nan"),
    ("actuators.tau_max", "nan"),
    ("actuators.tau_max", "-inf"),
    ("actuators.thrust_max", "-1.0"),
    ("actuators.t_lag", "nan"),
)


def _fields(only: str | None = None) -> list[tuple[str, str, object]]:
    # [tuning] is checked by `auvjax tune` alone (test_bad_tuning_value); whether it is
    # registered yet depends on what was imported before, so it is left out here
    return [
        (f"{name}.{key.path}", key.kind, key.default)
        for name, sec in config.sections().items()
        if (name == only if only else name != "tuning")
        for key in config.keys(sec.cls)
    ]


#: every key's kind (dotted path -> kind)
KINDS = {field: kind for field, kind, _ in _fields()}


FIELDS = _fields()
NUMERIC = [(f, k, d) for f, k, d in FIELDS if k in ("number", "gain", "vector")]


def _toml_list(values) -> str:
    return "[" + ", ".join(values) + "]"


@st.composite
def bad_value(draw) -> tuple[str, str]:
    """(field, TOML text of a value the field must reject)."""
    case = draw(
        st.sampled_from(
            ("type", "non_finite", "negative", "choice", "pose", "length", "steps", "unknown")
        )
    )
    if case == "type":
        field, kind, _ = draw(st.sampled_from(FIELDS))
        return field, draw(st.sampled_from(WRONG_TYPE[kind]))
    if case == "non_finite":
        field, kind, default = draw(st.sampled_from(NUMERIC))
        bad = draw(st.sampled_from(NON_FINITE))
        if bad == "inf" and default == math.inf:
            bad = "nan"  # +inf is this key's "no limit"
        if kind == "vector":
            n = len(default)
            i = draw(st.integers(0, n - 1))
            return field, _toml_list(bad if j == i else "0.0" for j in range(n))
        return field, bad
    if case == "negative":
        field = draw(st.sampled_from(sorted(SIGNED)))
        kind = KINDS[field]
        if kind == "int":
            hi = 0 if SIGNED[field] == "pos" else -1
            return field, str(draw(st.integers(-(10**6), hi)))
        x = -draw(st.floats(1e-6, 1e6)) if SIGNED[field] == "nonneg" else -draw(st.floats(0, 1e6))
        return field, repr(x) if x != 0 else "0.0"
    if case == "choice":
        field = draw(st.sampled_from(sorted(CHOICES)))
        word = draw(st.text(string.ascii_letters + "_-", min_size=1, max_size=10))
        if word in CHOICES[field]:
            word = word + "x"
        return field, json.dumps(word)
    if case == "pose":
        field = draw(st.sampled_from(POSE_KEYS))
        theta = draw(st.floats(PITCH_LIMIT, 100.0)) * draw(st.sampled_from((1.0, -1.0)))
        return field, _toml_list(["8.0", "0.0", "5.0", "0.1", repr(theta), "0.2"])
    if case == "length":
        field = draw(st.sampled_from((*POSE_KEYS, "initial.nu0", "current.velocity")))
        n = draw(st.sampled_from((0, 1, 2, 4, 5, 7)))
        return field, _toml_list(["0.1"] * n)
    if case == "steps":
        if draw(st.booleans()):  # more steps than a run can hold (SHORT sets t_final = 0.1)
            return "sim.dt", repr(draw(st.sampled_from((5e-324, 1e-300, 1e-12, 4e-11))))
        # a horizon that is not a whole number of steps (SHORT sets dt = 0.05)
        k = draw(st.integers(1, 40))
        frac = draw(st.floats(0.05, 0.95))
        return "sim.t_final", repr(round((k + frac) * 0.05, 6))
    section = draw(st.sampled_from([*config.sections(), "bogus"]))
    key = draw(st.text(string.ascii_lowercase + "_", min_size=1, max_size=8))
    if f"{section}.{key}" in KINDS or (section in config.sections() and key == "verify"):
        key = key + "_x"
    return f"{section}.{key}", "1.0"


def _names(field: str) -> tuple[str, ...]:
    section = field.split(".")[0]
    return (field,) if section in config.sections() else (section,)


@pytest.fixture(scope="module")
def workdir():
    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


def _fresh(workdir: Path, name: str) -> Path:
    out = workdir / name
    if out.exists():
        for p in sorted(out.rglob("*"), reverse=True):
            p.unlink() if p.is_file() else p.rmdir()
    return out


@SETTINGS
@given(bad=bad_value(), via=st.sampled_from(("set", "file")))
def test_bad_config_value_is_one_line_naming_the_field(bad, via, workdir):
    field, text = bad
    out = _fresh(workdir, "out")
    argv = ["paper", "--out", str(out), "--no-figures"]
    if via == "set":
        argv += [*SHORT, "--set", f"{field}={text}"]
    else:
        section, key = field.rsplit(".", 1)
        path = workdir / "bad.toml"
        path.write_text(f"[{section}]\n{key} = {text}\n")
        # --set is applied after the file: leave out the one that would replace the bad value
        short = [
            a
            for pair in zip(SHORT[::2], SHORT[1::2], strict=True)
            for a in pair
            if not pair[1].startswith(f"{field}=")
        ]
        argv += ["--config", str(path), *short]
    code, _, err = run_cli(argv)
    assert_one_line_error(code, err, _names(field), argv)
    assert_nothing_written(out)


@SETTINGS
@given(
    text=st.one_of(
        st.text(string.ascii_lowercase + "_", min_size=1, max_size=12),  # no "="
        st.builds(
            lambda k, v: f"{k}={v}",
            st.sampled_from(("k_d", ".k_d", "controller.", "a..b")),
            st.sampled_from(("1", "2.5")),
        ),
        st.builds(
            lambda v: f"controller.k_d={v}", st.sampled_from(("[1,", '"abc', "{", "1,2", "="))
        ),
    )
)
def test_malformed_override_is_one_line(text):
    argv = ["config", "show", "--set", text]
    code, stdout, err = run_cli(argv)
    lhs = text.split("=", 1)[0]
    assert_one_line_error(code, err, (text, repr(text), lhs), argv)
    assert stdout == ""


#: key of the REMUS 100 [vehicle] table -> generators of values it must reject.
VEHICLE_BAD = {
    "mass": ("-1.0", "0.0", "nan", "inf", '"heavy"'),
    "volume": ("-0.01", "0.0", "nan"),
    "rho": ("-1030.0", "0.0", "inf"),
    "gravity": ("0.0", "-9.81", "nan"),
    "r_g": ("[0.0, 0.0]", "[nan, 0.0, 0.0]", "[0.0, inf, 0.0]"),
    "r_b": ("[0.0]", "[0.0, 0.0, -inf]"),
    "inertia": (
        "[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]",
        "[1.0, 2.0]",
        "[[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]",
        "[nan, 1.0, 1.0]",
    ),
    "added_mass": (
        "[1.0, 1.0, 1.0]",
        "[-1000.0, 1.0, 1.0, 1.0, 1.0, 1.0]",
        "[nan, 1.0, 1.0, 1.0, 1.0, 1.0]",
    ),
    "d_lin": (
        "[0.0, 1.0, 1.0, 1.0, 1.0, 1.0]",
        "[-1.0, 1.0, 1.0, 1.0, 1.0, 1.0]",
        "[1.0, 1.0]",
        "[inf, 1.0, 1.0, 1.0, 1.0, 1.0]",
    ),
    "d_quad": ("[-1.0, 1.0, 1.0, 1.0, 1.0, 1.0]", "[1.0]", "[nan, 1.0, 1.0, 1.0, 1.0, 1.0]"),
}


def _remus_table() -> dict:
    return tomllib.loads((PRESET_DIR / "remus100.toml").read_text())["vehicle"]


@FEW
@given(key=st.sampled_from(sorted(VEHICLE_BAD)), data=st.data())
def test_bad_vehicle_file_names_the_parameter(key, data, workdir):
    text = data.draw(st.sampled_from(VEHICLE_BAD[key]))
    table = _remus_table()
    lines = [f"{k} = {config._toml_value(v)}" for k, v in table.items() if k != key]
    path = workdir / "vehicle.toml"
    path.write_text("[vehicle]\n" + "\n".join([*lines, f"{key} = {text}"]) + "\n")
    out = _fresh(workdir, "out")
    argv = ["paper", "--out", str(out), "--no-figures", *SHORT, "--set", f'vehicle.file="{path}"']
    code, _, err = run_cli(argv)
    # a matrix that fails positive definiteness of M = M_RB + M_A is reported as "inertia"
    names = (f"vehicle.{key}", "vehicle.inertia") if key == "added_mass" else (f"vehicle.{key}",)
    assert_one_line_error(code, err, names, argv)
    assert "vehicle.file" in err
    assert_nothing_written(out)


@pytest.mark.parametrize("what", ("missing", "directory", "binary", "empty", "not_toml"))
@pytest.mark.parametrize("via", ("--config", "vehicle.file"))
def test_unreadable_file_is_one_line(what, via, workdir):
    path = {
        "missing": workdir / "missing.toml",
        "directory": workdir,
        "binary": workdir / "binary.toml",
        "empty": workdir / "empty.toml",
        "not_toml": workdir / "not.toml",
    }[what]
    (workdir / "binary.toml").write_bytes(bytes(range(256)))
    (workdir / "empty.toml").write_text("")
    (workdir / "not.toml").write_text("[vehicle\nmass = = 3\n")
    out = _fresh(workdir, "out")
    argv = ["paper", "--out", str(out), "--no-figures", *SHORT]
    if via == "--config":
        argv += ["--config", str(path)]
        names = ("config file",)
    else:
        argv += ["--set", f'vehicle.file="{path}"']
        names = ("vehicle.file",)
    code, _, err = run_cli(argv)
    if what == "empty" and via == "--config":  # an empty config is the default scenario
        assert code == 0, err
        return
    assert_one_line_error(code, err, names, argv)
    assert_nothing_written(out)


#: (command, flag) -> bad values; argparse type errors and values the config rejects.
FLAG_BAD = {
    ("paper", "--dt"): ("abc", "nan", "inf", "-0.01", "0", "0.03"),
    ("paper", "--t-final"): ("x", "nan", "-inf", "-1", "0", "0.125"),
    ("paper", "--decimate"): ("1.5", "zero", "0", "-2", "3"),
    ("paper", "--law"): ("foo", "PASSIVE", ""),
    ("paper", "--inner"): ("outer", "1"),
    ("montecarlo", "--n"): ("0", "-5", "2.5", "many"),
    ("montecarlo", "--seed"): ("-1", "1e3", "s"),
    ("montecarlo", "--chunk"): ("0", "-1", "half"),
    ("montecarlo", "--save-every"): ("0", "-25", "3", "x"),
    ("sensing", "--n"): ("0", "-3", "x"),
    ("sensing", "--t-final"): ("nan", "-1", "0.123"),
    ("mismatch", "--n"): ("0", "1.5"),
    ("mismatch", "--levels"): ("a,b", "-0.1", "nan", "", "inf", "0.1,,0.2"),
}
FLAG_FIELD = {
    "--dt": ("sim.dt", "sim.t_final"),
    "--t-final": ("sim.t_final",),
    "--decimate": ("sim.save_every", "decimate"),
    "--n": ("montecarlo.n",),
    "--seed": ("montecarlo.seed",),
    "--chunk": ("montecarlo.chunk",),
    "--save-every": ("montecarlo.save_every",),
}


@SETTINGS
@given(flag=st.sampled_from(sorted(FLAG_BAD)), data=st.data())
def test_bad_flag_exits_2_naming_it(flag, data, workdir):
    command, name = flag
    value = data.draw(st.sampled_from(FLAG_BAD[flag]))
    out = _fresh(workdir, "out")
    if command == "paper":
        short = {"--dt": ["--t-final", "0.1"], "--t-final": ["--dt", "0.05"]}.get(name, [])
        short = short or ["--t-final", "0.1", "--dt", "0.05"]
    else:
        short = [*SHORT, "--set", "montecarlo.save_every=1"] if name != "--save-every" else SHORT
    argv = [command, "--out", str(out), "--no-figures", *short, f"{name}={value}"]
    code, _, err = run_cli(argv)
    lines = err.strip().splitlines()
    assert code == 2, (argv, code, err)
    assert "Traceback" not in err, (argv, err)
    last = lines[-1]
    if last.startswith("auvjax: error: "):  # a value the config rejects: one line, nothing else
        assert len(lines) == 1, (argv, err)
        assert any(n in last for n in (name, *FLAG_FIELD.get(name, ()))), (argv, err)
    else:  # argparse: its usage line, then one line naming the argument
        assert last.startswith(f"auvjax {command}: error: argument {name}"), (argv, err)
    assert_nothing_written(out)


@st.composite
def bad_tuning_value(draw) -> tuple[str, str]:
    """(tuning.key, TOML text it must reject): wrong types, non-finite or negative numbers,
    unknown names."""
    fields = _fields("tuning")
    field, kind, default = draw(st.sampled_from(fields))
    case = draw(st.sampled_from(("type", "bad_number", "name", "steps")))
    if case == "steps":  # more steps than one rollout can hold
        field = draw(st.sampled_from(("tuning.cost.dt", "tuning.cost.t_final")))
        return field, repr(
            draw(st.sampled_from((1e-300, 1e-12))) if field == "tuning.cost.dt" else 1e300
        )
    if case == "name" or kind == "string":
        method = "tuning.cost.method"
        field = draw(st.sampled_from(["tuning.params", "tuning.per_axis", method]))
        word = draw(st.text(string.ascii_lowercase, min_size=1, max_size=8))
        return field, json.dumps(f"k_d {word}x" if field != method else word + "x")
    if case == "type" or kind in ("bool", "tables"):
        return field, draw(st.sampled_from(WRONG_TYPE[kind]))
    if kind == "int":
        return field, str(draw(st.integers(-(10**6), -1)))
    bad = draw(st.sampled_from((*NON_FINITE, repr(-draw(st.floats(1e-6, 1e6))))))
    if kind == "vector":
        i = draw(st.integers(0, len(default) - 1))
        return field, _toml_list(bad if j == i else repr(v) for j, v in enumerate(default))
    return field, bad


@FEW
@given(bad=bad_tuning_value())
@pytest.mark.skipif(tuning_config is None, reason="the tuning package is not installed")
def test_bad_tuning_value_is_one_line_naming_the_field(bad, workdir):
    field, text = bad
    out = _fresh(workdir, "tune")
    # the smoke preset keeps a run that a missing check let through short
    argv = ["tune", "--out", str(out), "--preset", "smoke", "--no-progress"]
    argv += ["--set", f"{field}={text}"]
    code, _, err = run_cli(argv)
    assert_one_line_error(code, err, (field,), argv)
    assert_nothing_written(out)


@pytest.mark.parametrize("field,text", sorted(DISABLED_FEATURE_VALUES))
def test_values_of_disabled_features_are_checked(field, text, workdir):
    out = _fresh(workdir, "gap")
    argv = ["paper", "--out", str(out), "--no-figures", *SHORT, "--set", f"{field}={text}"]
    code, _, err = run_cli(argv)
    assert_one_line_error(code, err, (field,), argv)


# ---- valid random inputs -----------------------------------------------------------------------


def _strict_json(path: Path):
    def reject(name):
        raise AssertionError(f"{path.name} holds {name}")

    return json.loads(path.read_text(), parse_constant=reject)


def _assert_finite_npz(path: Path, allow: tuple[str, ...] = ()) -> None:
    with np.load(path) as z:
        assert z.files
        for k in z.files:
            a = z[k]
            if np.issubdtype(a.dtype, np.floating) and k not in allow:
                assert np.all(np.isfinite(a)), (path.name, k)


def _g(lo: float, hi: float):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def valid_paper_args(draw) -> list[str]:
    """--set overrides of a valid scenario: random gains (scalar or per axis), law, start pose."""
    sets = []
    for key, (lo, hi) in {
        "k_d": (1.0, 1000.0),
        "k_v": (1.0, 1000.0),
        "lam": (0.05, 5.0),
        "delta": (0.05, 5.0),
        "k_filt": (0.05, 5.0),
        "k_nu": (1.0, 500.0),
    }.items():
        if draw(st.booleans()):
            value = repr(draw(_g(lo, hi)))
        else:
            value = _toml_list(repr(draw(_g(lo, hi))) for _ in range(6))
        sets.append(f"controller.{key}={value}")
    sets.append(f"controller.alpha={draw(_g(0.05, 2.0))!r}")
    sets.append(f"controller.law={json.dumps(draw(st.sampled_from(config.LAW_NAMES)))}")
    for key in ("k1", "k2"):
        sets.append(f"regions.{key}={draw(_g(0.0, 50.0))!r}")
    sets.append(f"regions.inner={json.dumps(draw(st.sampled_from(config.INNER_NAMES)))}")
    pos = [draw(_g(-10.0, 15.0)) for _ in range(3)]
    ang = [draw(_g(-3.0, 3.0)), draw(_g(-1.4, 1.4)), draw(_g(-3.0, 3.0))]
    sets.append(f"initial.eta0={_toml_list(repr(v) for v in pos + ang)}")
    return [a for s in sets for a in ("--set", s)]


# gains are traced data, but every law x inner-region structure compiles its own rollout, so few
# examples
@pytest.mark.slow
@settings(SETTINGS, max_examples=10)
@given(args=valid_paper_args())
def test_valid_paper_run_writes_finite_results(args, workdir):
    out = _fresh(workdir, "ok")
    argv = ["paper", "--out", str(out), "--no-figures", "--t-final", "0.5", "--dt", "0.05", *args]
    code, stdout, err = run_cli(argv)
    assert code == 0, (argv, err)
    assert "wrote" in stdout
    _assert_finite_npz(out / "trajectory.npz")
    summary = _strict_json(out / "summary.json")
    # 10 steps of 0.05 in float64: round-off ~1e-16, far inside approx's default rel 1e-6
    assert summary["final_time_s"] == pytest.approx(0.5)
    # the run used the values it was given: every --set is echoed in the written settings
    # (law and inner region by name, gains as passed) and the trajectory starts at eta0
    given = {}
    for s in args[1::2]:
        dotted, value = s.split("=", 1)
        given[dotted] = tomllib.loads(f"v = {value}")["v"]
        section, key = dotted.split(".")
        assert summary["settings"][section][key] == given[dotted], (dotted, value)
    # and the written trajectory is the rollout of those values: the config built here from
    # the same --set strings, simulated by the library, gives the same trajectory (a run that
    # drops or replaces the law or a gain differs here even where its summary echoes them)
    sets = [*args[1::2], "sim.t_final=0.5", "sim.dt=0.05"]
    cfg = config.apply_overrides(config.load_config(), sets)
    ref = paper.simulate(cfg, config.dtype_of(cfg, False))["trajectory"]
    with np.load(out / "trajectory.npz") as npz:
        # stored in float32: the start to its rounding (eps32 6e-8 of |eta0| <= 15: 1e-6)
        np.testing.assert_allclose(npz["eta"][0], given["initial.eta0"], rtol=1e-6, atol=1e-6)
        for name in ("eta", "nu", "tau"):
            # bit-identical: the same rollout program, dtype and inputs as the command's
            np.testing.assert_array_equal(npz[name], ref[name], err_msg=name)


@settings(SETTINGS, max_examples=10)
@given(
    seed=st.integers(0, 2**31 - 1),
    radius=_g(0.0, 20.0),
    angle=_g(0.0, 1.5),
)
@pytest.mark.slow
def test_valid_montecarlo_run_writes_finite_results(seed, radius, angle, workdir):
    n = 3  # one batch shape: one compilation
    out = _fresh(workdir, "mc")
    argv = ["montecarlo", "--out", str(out), "--no-figures", "--quiet", *SHORT]
    argv += ["--n", str(n), "--chunk", "3", "--seed", str(seed), "--save-every", "1"]
    argv += ["--set", f"poses.distance=[0.0, {radius!r}]", "--set", f"poses.angle={angle!r}"]
    code, _, err = run_cli(argv)
    assert code == 0, (argv, err)
    # settling times are inf when a rollout has not settled: the only non-finite arrays allowed
    _assert_finite_npz(
        out / "montecarlo.npz", allow=("settle_time", "settle_time_axis", "target_set_time")
    )
    summary = _strict_json(out / "summary.json")
    assert summary["statistics"]["n"] == n
