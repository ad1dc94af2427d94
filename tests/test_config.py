"""Scenario configs: the schema (one dataclass per section: defaults, docs, checks), round trip
through TOML, dotted overrides, errors naming the key's path, keys of earlier versions."""

import dataclasses
import importlib.util
import tomllib
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import tuning
from auvjax import config
from auvjax.cli import main
from auvjax.config import schema
from auvjax.config.sections import Sim as SimTable

BUILTINS = tuple(config.BUILTIN)


def _run(capsys, argv):
    status = main(argv)
    out, err = capsys.readouterr()
    return status, out, err


@pytest.mark.parametrize("name", BUILTINS)
def test_config_show_round_trips(tmp_path, capsys, name):
    status, text, err = _run(capsys, ["config", "show", name])
    assert status == 0, err
    path = tmp_path / "cfg.toml"
    path.write_text(text)
    assert config.load_config(path) == config.builtin(name)
    status, again, _ = _run(capsys, ["config", "show", "--config", str(path)])
    assert status == 0
    assert tomllib.loads(again) == tomllib.loads(text)


def test_default_is_the_paper_scenario():
    cfg = config.load_config()
    assert cfg.controller.law == "passive"
    assert cfg.regions.inner == "printed"
    assert cfg.target.eta_d == (8.0, 0.0, 5.0, 0.2, 0.15, 0.2)
    assert cfg.initial.eta0 == (1.5, 0.0, 1.0, 0.0, 0.0, 0.0)
    assert (cfg.sim.dt, cfg.sim.t_final, cfg.sim.dtype) == (0.01, 60.0, "float32")
    c, r = cfg.controller, cfg.regions
    assert (c.k_d, c.k_v, c.lam, c.delta, c.k_filt, c.alpha) == (
        300.0,
        400.0,
        1.0,
        1.0,
        1.0,
        0.5,
    )
    assert (r.k1, r.k2, r.r1, r.r2) == (18.0, 9.4, 1.0, 1.0)


def test_show_applies_overrides(capsys):
    status, text, _ = _run(
        capsys, ["config", "show", "--set", "controller.k_d=[1,2,3,4,5,6]", "--set", "sim.dt=0.02"]
    )
    assert status == 0
    data = tomllib.loads(text)
    assert data["controller"]["k_d"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert data["sim"]["dt"] == 0.02


@pytest.mark.parametrize(
    ("argv", "key"),
    [
        (["--set", "controller.kd=3"], "controller.kd"),
        (["--set", "controller.k_d=abc"], "controller.k_d"),
        (["--set", "controller.k_d=[1,2]"], "controller.k_d"),
        (["--set", "controller.k_d=-1"], "controller.k_d"),
        (["--set", "sim.save_every=1.5"], "sim.save_every"),
        (["--set", "sim.dt=0.007"], "sim.t_final"),
        (["--set", "regions.inner=outer"], "regions.inner"),
        (["--set", "nosuch.key=1"], "nosuch"),
        (["--set", "initial.eta0=[0,0,0,0,nan,0]"], "initial.eta0"),
        (["--set", "initial.eta0=[0,0,0,0,1.6,0]"], "initial.eta0"),
        (["--set", "vehicle.preset=submarine"], "vehicle.preset"),
        (
            ["--set", 'regions.extra=[{type = "sphere", center = [1, 2], radius = 1, k = 1}]'],
            "regions.extra[0].center",
        ),  # fmt: skip
        (["--set", 'regions.extra=[{type = "cone", k = 1}]'], "regions.extra[0].type"),
        (["--set", "justtext"], "section.key=value"),
        (["--set", "tuning.minmax.q=2.0"], "tuning.minmax.q"),
        (["--set", "tuning.minmax.nosuch=1"], "tuning.minmax.nosuch"),
        (["--set", "tuning.minmax=3"], "tuning.minmax"),
        (["--set", "tuning.bounds.k_d=[5.0, 1.0]"], "tuning.bounds.k_d"),
        (["--set", "tuning.cost.segment=7"], "tuning.cost.segment"),
        (["--set", "montecarlo.verify.levels=1"], "montecarlo.verify.levels"),
    ],
)
def test_bad_values_fail_naming_the_key(capsys, argv, key):
    status, out, err = _run(capsys, ["config", "show", *argv])
    assert status == 2
    assert out == ""
    assert err.startswith("auvjax: error: ")
    assert key in err
    assert err.count("\n") == 1  # one line, no traceback


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[controller]\nkd = 3\n", "controller.kd"),
        ("[controller]\nalpha = 'fast'\n", "controller.alpha"),
        ("[sim]\ndt = true\n", "sim.dt"),
        ("[foo]\nx = 1\n", "foo"),
        ("controller = 3\n", "controller"),
        ("[sim\n", "invalid TOML"),
    ],
)
def test_bad_files_fail_naming_the_key(tmp_path, capsys, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=key):
        config.load_config(path)
    status, _, err = _run(capsys, ["paper", "--config", str(path), "--out", str(tmp_path / "o")])
    assert status == 2
    assert key in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_missing_config_file(tmp_path, capsys):
    status, _, err = _run(capsys, ["config", "show", "--config", str(tmp_path / "nope.toml")])
    assert status == 2 and "not found" in err


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("sim.dt=0.02", ("sim.dt", 0.02)),
        ("controller.law=printed", ("controller.law", "printed")),
        ('controller.law="printed"', ("controller.law", "printed")),
        ("sim.save_every = 10", ("sim.save_every", 10)),
        ("target.eta_d=[1, 2, 3, 0, 0, 0]", ("target.eta_d", [1, 2, 3, 0, 0, 0])),
        ("tuning.minmax.every=5", ("tuning.minmax.every", 5)),
    ],
)
def test_parse_override(text, expected):
    assert config.parse_override(text) == expected


def test_numbers_accept_integers_and_gains_accept_vectors():
    cfg = config.load_config({"controller": {"k_d": 250, "k_v": [1, 2, 3, 4, 5, 6]}})
    assert cfg.controller.k_d == 250.0 and isinstance(cfg.controller.k_d, float)
    system = config.build_system(cfg, jnp.float64)
    # bit-identical: integers and short decimals convert to float64 exactly, copied unchanged
    np.testing.assert_array_equal(system.ctrl.gains.k_d, np.full(6, 250.0))
    np.testing.assert_array_equal(system.ctrl.gains.k_v, np.arange(1.0, 7.0))


def test_build_system_matches_paper_controller():
    from auvjax.controller import paper_controller

    for inner in ("printed", "repulsive"):
        cfg = config.load_config(overrides=[f"regions.inner={inner}"])
        system = config.build_system(cfg, jnp.float64)
        ref = paper_controller("passive", inner, dtype=jnp.float64)
        assert system.ctrl.law == ref.law
        assert [r.mode for r in system.ctrl.regions] == [r.mode for r in ref.regions]
        for a, b in zip(system.ctrl.regions, ref.regions, strict=True):
            # bit-identical: the same constructor on the same float64 values
            np.testing.assert_array_equal(a.center, b.center)
            np.testing.assert_array_equal(a.radius, b.radius)
            np.testing.assert_array_equal(a.k, b.k)
        np.testing.assert_array_equal(system.ctrl.eta_d, ref.eta_d)
        assert system.plant.name == "odin"
        assert system.ctrl.eta_d.dtype == jnp.float64


def test_extra_regions_are_built():
    cfg = config.load_config(
        {
            "regions": {
                "extra": [
                    {
                        "type": "sphere",
                        "center": [5, 0, 3],
                        "radius": 1.0,
                        "k": 5.0,
                        "mode": "repel",
                    },
                    {"type": "band", "lo": 2.0, "hi": 6.0, "k": 3.0},
                    {"type": "box", "lo": [0, -5, 0], "hi": [10, 5, 8], "k": 1.0},
                ]
            }
        }
    )
    system = config.build_system(cfg, jnp.float32)
    assert len(system.ctrl.regions) == 2 + 1 + 1 + 3
    assert system.ctrl.regions[2].mode == "repel"


def test_vehicle_file_and_its_errors(tmp_path):
    from auvjax.vehicle import PRESET_DIR

    cfg = config.load_config({"vehicle": {"file": str(PRESET_DIR / "remus100.toml")}})
    assert config.build_vehicle(cfg).name != "odin"
    bad = tmp_path / "v.toml"
    bad.write_text("[vehicle]\nmass = -1\n")
    cfg = config.load_config({"vehicle": {"file": str(bad)}})
    with pytest.raises(ValueError, match="vehicle.file"):
        config.build_vehicle(cfg)


def test_registered_section_with_apply_hook():
    @schema.table("test section")
    class Scale:
        scale: float = schema.number(1.0, "mass factor")

    def apply(section, system):
        if section.scale <= 0:
            raise ValueError("scale: must be positive")
        plant = dataclasses.replace(system.plant, mass=system.plant.mass * section.scale)
        return dataclasses.replace(system, plant=plant)

    config.register("testscale", Scale, apply=apply)
    try:
        cfg = config.load_config(overrides=["testscale.scale=2"])
        assert float(config.build_system(cfg, jnp.float64).plant.mass) == 250.0
        assert "[testscale]" in config.config_to_toml(cfg)
        with pytest.raises(ValueError, match="testscale.scale"):
            config.load_config(overrides=["testscale.scale=true"])
        with pytest.raises(ValueError, match="testscale: scale"):
            config.build_system(config.load_config(overrides=["testscale.scale=-1"]))
    finally:
        config._SECTIONS.pop("testscale")


def test_toml_writer_round_trips_awkward_values():
    extra = [{"type": "band", "lo": -1e-7, "hi": 1e300, "k": 0.5, "axis": 1}]
    cfg = config.load_config({"regions": {"extra": extra}})
    text = config.config_to_toml(cfg)
    assert config.load_config(tomllib.loads(text)) == cfg
    assert cfg.regions.extra[0]["hi"] == 1e300


# ---- one schema: Python, config show, the docs and validation read the same fields ---------------


def _walk(table: dict, prefix: str = ""):
    """(dotted key, value) of every leaf of a nested table."""
    for key, value in table.items():
        if isinstance(value, dict):
            yield from _walk(value, f"{prefix}{key}.")
        else:
            yield prefix + key, value


def test_python_defaults_equal_config_show_field_by_field(capsys):
    """Every key ``config show`` prints, [tuning] and its nested tables included, has the value of
    the Python default of its field (the class instantiated with no arguments), and the other
    way round; a TOML list and a tuple compare as the values they hold."""
    status, text, err = _run(capsys, ["config", "show"])
    assert status == 0, err
    shown = tomllib.loads(text)
    assert "tuning" in shown and "minmax" in shown["tuning"]
    for name, sec in config.sections().items():
        python = dict(_walk(schema.to_table(sec.cls())))
        printed = dict(_walk(shown[name]))
        assert set(printed) == set(python), name
        for key, value in python.items():
            assert printed[key] == value, f"{name}.{key}: {printed[key]!r} != {value!r}"
            field = {k.path: k for k in schema.keys(sec.cls)}[key]
            field_default = field.default
            as_table = list(field_default) if isinstance(field_default, tuple) else field_default
            if field.kind == "names":  # written as one string of names
                as_table = " ".join(field_default)
            assert as_table == value, f"{name}.{key}"
    # the objects a Python caller builds are the objects the command line builds
    assert tuning.Tuning() == config.load_config().tuning
    assert tuning.settings({"cost.t_final": 10.0, "cost.segment": 5, "minmax.every": 7}) == (
        config.load_config(
            overrides=["tuning.cost.t_final=10", "tuning.cost.segment=5", "tuning.minmax.every=7"]
        ).tuning
    )


def _docs_hooks():
    path = Path(__file__).resolve().parents[1] / "docs" / "hooks" / "generate.py"
    spec = importlib.util.spec_from_file_location("docs_hooks", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_field_added_to_a_class_shows_in_config_show_the_docs_and_validation(capsys):
    """One field added to the ``[sim]`` class, nothing else edited: ``config show`` writes it with
    its doc, the docs' key table has its row, its check refuses a bad value naming its key, and
    ``cfg.sim`` carries it; a nested table added to ``[tuning]`` likewise, under its path."""

    @schema.table(SimTable.__config_doc__)
    class Sim(SimTable):
        added_key: float = schema.number(2.5, "a key added by the test", schema.positive)

    @schema.table("a table added by the test")
    class Added:
        depth: int = schema.integer(3, "an integer of the added table", schema.at_least(1))

    @schema.table(tuning.Tuning.__config_doc__, renamed=tuning.Tuning.__config_renamed__)
    class Tuning(tuning.Tuning):
        added: Added = schema.sub(Added)

    saved = dict(config._SECTIONS)
    try:
        config.register("sim", Sim)
        config.register("tuning", Tuning)
        status, text, err = _run(capsys, ["config", "show"])
        assert status == 0, err
        assert "# a key added by the test\nadded_key = 2.5" in text
        assert "[tuning.added]\n# an integer of the added table\ndepth = 3" in text
        table = _docs_hooks().config_table()
        assert (
            '<tr id="sim.added_key"><td><code>added_key</code></td><td><code>2.5</code></td>'
            in table
        )
        assert '<tr id="tuning.added.depth">' in table and "{#section-tuning-added}" in table
        for bad, key in (
            ("sim.added_key=-1", "sim.added_key"),
            ("tuning.added.depth=0", "tuning.added.depth"),
        ):
            status, _, err = _run(capsys, ["config", "show", "--set", bad])
            assert status == 2 and err.startswith(f"auvjax: error: {key}: "), err
        cfg = config.load_config(overrides=["sim.added_key=4", "tuning.added.depth=5"])
        assert cfg.sim.added_key == 4.0 and cfg.tuning.added.depth == 5
    finally:
        config._SECTIONS.clear()
        config._SECTIONS.update(saved)


#: A config file of the previous version: flat [tuning] keys, and keys that were renamed.
OLD_CONFIG = """
[controller]
sigma = 0.1

[poses]
radius = 4.0

[current]
sigma = [0.01, 0.0, 0.0]

[montecarlo]
verify = false
verify_rtol = 1e-5

[tuning]
horizon = 10.0
segment = 5
bounds_k_d = [5.0, 500.0]
minmax_every = 3
minmax_pool = 8
learning_rate = 0.3
baseline = "cmaes"
baseline_sigma = 0.3
perturb_drag = 0.4
perturb_buoyancy = 0.05
pose_distance = [2.0, 6.0]
"""

#: What the earlier keys above are now.
OLD_AT_NEW_PLACE = {
    "controller.leak_rate": 0.1,
    "poses.distance": [0.0, 4.0],
    "current.drift_std": [0.01, 0.0, 0.0],
    "montecarlo.verify.enabled": False,
    "montecarlo.verify.rtol": 1e-5,
    "tuning.cost.t_final": 10.0,
    "tuning.cost.segment": 5,
    "tuning.bounds.k_d": [5.0, 500.0],
    "tuning.minmax.every": 3,
    "tuning.optimizer": "minmax",
    "tuning.robust": False,
    "tuning.minmax.pool": 8,
    "tuning.adam.learning_rate": 0.3,
    "tuning.baseline.method": "cmaes",
    "tuning.baseline.sigma": 0.3,
    "tuning.perturb.damping": 0.4,
    "tuning.perturb.volume": 0.05,
    "tuning.poses.distance": [2.0, 6.0],
}


def test_a_config_of_the_previous_version_loads_each_old_key_with_a_note(tmp_path, capsys):
    path = tmp_path / "old.toml"
    path.write_text(OLD_CONFIG)
    status, text, err = _run(capsys, ["config", "show", "--config", str(path), "--no-comments"])
    assert status == 0, err
    now = dict(_walk(tomllib.loads(text)))
    for key, value in OLD_AT_NEW_PLACE.items():
        assert now[key] == value, key
    notes = err.strip().splitlines()
    old_keys = [line for line in OLD_CONFIG.splitlines() if "=" in line]
    assert len(notes) == len(old_keys), notes
    assert all(n.startswith("auvjax: note: ") and str(path) in n for n in notes)
    assert (
        f"auvjax: note: tuning.minmax_every ({path}) is now tuning.minmax.every and "
        'tuning.optimizer = "minmax" and tuning.robust = false'
    ) in notes
    assert f"auvjax: note: poses.radius ({path}) is now poses.distance = [0.0, 4.0]" in notes
    # a ball of radius 4 as before: the same poses
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", config.RenamedKey)
        old = config.load_config(path)
    assert old.poses.kind == "ball" and old.poses.distance == (0.0, 4.0)


def test_gains_toml_of_the_previous_version_loads(tmp_path):
    """A ``gains.toml`` as ``auvjax tune`` wrote it before the schema (float and per-axis gains,
    a region gain) loads as a config, and its gains reach the closed loop."""
    path = tmp_path / "gains.toml"
    path.write_text(
        "[controller]\nk_d = [250.5, 260.0, 270.0, 20.0, 21.0, 22.0]\nk_v = 410.25\n"
        "lam = 0.8\nalpha = 0.45\n\n[regions]\nk1 = 17.5\n"
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no key of it was renamed
        cfg = config.load_config(path)
    system = config.build_system(cfg, jnp.float64)
    # bit-identical: binary-exact values (halves, quarters, integers) copied unchanged
    np.testing.assert_array_equal(system.ctrl.gains.k_d, [250.5, 260.0, 270.0, 20.0, 21.0, 22.0])
    assert float(system.ctrl.gains.k_v[0]) == 410.25 and float(system.ctrl.regions[0].k) == 17.5
