"""The house's floors, read from the source with stdlib ``ast`` (every import node counts, those
inside functions too), and the curated API.

The rule: ``cli -> experiments -> io -> config -> analysis -> core``, and ``tuning`` above all of
them, with floors of its own (:data:`TUNING_FLOORS`: its settings, the problem and its pieces,
the methods, the driver, the runs and reports, the curated API, the commands). A module imports
only modules on its own floor or below. The core (the physics and the rollout machinery: the
top-level modules of ``auvjax``) imports nothing above it and none of argparse, matplotlib, tqdm
or tuning. An import inside a function is allowed only for an outside library that one path
alone uses (an optional extra, or a slow import every other run would pay), listed in
:data:`DEFERRED_OK`. No import cycle exists among the modules of either package. No function
of ``tuning`` is longer than :data:`MAX_FUNCTION_LINES`, and the driver names no method.
"""

from __future__ import annotations

import ast
import importlib.metadata
import inspect
import os
import re
import subprocess
import sys
import tokenize
from pathlib import Path

import pytest

import auvjax as A
from auvjax import actuators, config, controller, integrators, regions, rollouts, sensing

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("auvjax", "tuning")

#: Floors, bottom up; a module's floor is that of its sub-package (top-level modules: core);
#: ``tuning``'s modules sit above all of them, on the floors of :data:`TUNING_FLOORS`.
FLOORS = ("core", "analysis", "config", "io", "experiments", "cli", "tuning")
#: The floors of ``tuning``, bottom up, each with its modules (a sub-package: every module in it).
TUNING_FLOORS = {
    "settings": ("tuning.config", "tuning.identify.config"),
    "problem": (
        "tuning.params",
        "tuning.cost",
        "tuning.sampling",
        "tuning.members",
        "tuning.problem",
        "tuning.worst",
        "tuning.identify.model",
        "tuning.identify.problem",
        "tuning.identify.equation_error",
        "tuning.identify.design",
    ),
    "methods": ("tuning.methods",),
    "loop": ("tuning.loop", "tuning.checkpoint"),
    "runs": (
        "tuning.run",
        "tuning.report",
        "tuning.figures",
        "tuning.identify.run",
        "tuning.identify.report",
        "tuning.identify.figures",
    ),
    "api": ("tuning", "tuning.identify"),
    "cli": ("tuning.cli",),
}
#: Outside packages a floor may import only from the given floor up (by name, not by module).
EXTERNAL_FROM = {"argparse": "cli", "matplotlib": "io", "tqdm": "experiments", "tuning": "tuning"}
#: The only imports allowed inside functions: outside libraries of one path, which every other
#: command's cold start would otherwise import (docs/configuration.md#the-compilation-cache):
#: the optional CMA-ES packages, diffrax with optimistix for the adaptive integrators, and
#: matplotlib for the tuning's figures (drawn at a run's end, not before its first step).
DEFERRED_OK: set[str] = {"cma", "evosax", "diffrax", "optimistix", "matplotlib"}
#: The longest a function of ``tuning`` may be, in lines.
MAX_FUNCTION_LINES = 80


def _modules() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the two packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def tuning_floor(module: str) -> str:
    """The floor of a module of ``tuning`` (a module on no floor fails the test that places
    them)."""
    for name, members in TUNING_FLOORS.items():
        if any(module == m or (m != "tuning" and module.startswith(m + ".")) for m in members):
            return name
    raise KeyError(module)


def floor(module: str) -> float:
    """The floor of a module, as a number: the auvjax floors 0, 1, ...; tuning's above them,
    in steps of a tenth from ``FLOORS.index("tuning")``."""
    parts = module.split(".")
    if parts[0] == "tuning":
        return FLOORS.index("tuning") + list(TUNING_FLOORS).index(tuning_floor(module)) / 10
    if len(parts) > 1 and parts[1] in FLOORS:
        return FLOORS.index(parts[1])
    return FLOORS.index("core")


def floor_name(module: str) -> str:
    if module.split(".")[0] == "tuning":
        return f"tuning/{tuning_floor(module)}"
    return FLOORS[int(floor(module))]


def _resolve(node: ast.ImportFrom | ast.Import, module: str) -> list[str]:
    """The modules an import node brings in (``from a import b`` is ``a.b`` when that is a
    module, else ``a``)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    if node.level:
        pkg = module.split(".")
        is_pkg = MODULES.get(module, Path()).name == "__init__.py"
        keep = len(pkg) - node.level + (1 if is_pkg else 0)
        base = ".".join(pkg[:keep] + ([base] if base else []))
    out = []
    for alias in node.names:
        full = f"{base}.{alias.name}"
        out.append(full if full in MODULES else base)
    return out


def _imports():
    """(module, line, imported module, deferred) for every import node of every module."""
    rows = []
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(), str(path))
        parents = {}
        for node in ast.walk(tree):
            for child in ast.iter_child_nodes(node):
                parents[child] = node
        for node in ast.walk(tree):
            if not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            up, deferred = parents.get(node), False
            while up is not None:
                if isinstance(up, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                    deferred = True
                up = parents.get(up)
            for target in _resolve(node, module):
                rows.append((module, node.lineno, target, deferred))
    return rows


IMPORTS = _imports()


def test_every_floor_has_modules():
    """The floors exist (a renamed folder must not turn this test into a check of nothing), and
    every module of ``tuning`` is on one of its floors."""
    seen = {FLOORS[int(floor(m))] for m in MODULES}
    assert seen == set(FLOORS)
    assert len(IMPORTS) > 200
    tuning_modules = [m for m in MODULES if m.split(".")[0] == "tuning"]
    placed = {tuning_floor(m) for m in tuning_modules}  # KeyError names a module on no floor
    assert placed == set(TUNING_FLOORS)


def test_imports_point_only_down():
    bad = []
    for module, line, target, _ in IMPORTS:
        top = target.split(".")[0]
        if top in PACKAGES:
            if floor(target) > floor(module):
                bad.append(f"{module}:{line} imports {target} (floor {floor_name(target)})")
        elif top in EXTERNAL_FROM and floor(module) < FLOORS.index(EXTERNAL_FROM[top]):
            bad.append(f"{module}:{line} imports {target} below floor {EXTERNAL_FROM[top]}")
    assert not bad, "\n".join(bad)


def test_deferred_imports_are_optional_dependencies_only():
    bad = [
        f"{m}:{line} imports {t} inside a function"
        for m, line, t, deferred in IMPORTS
        if deferred and t.split(".")[0] not in DEFERRED_OK
    ]
    assert not bad, "\n".join(bad)
    # the allow-list names imports that exist (an unused entry would hide nothing)
    used = {t.split(".")[0] for _, _, t, deferred in IMPORTS if deferred}
    assert used == DEFERRED_OK


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_cycle(package):
    graph: dict[str, set[str]] = {m: set() for m in MODULES if m.split(".")[0] == package}
    for module, _, target, _ in IMPORTS:
        if module in graph and target in graph and target != module:
            graph[module].add(target)
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycle = stack[stack.index(t) :] + [t]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_importing_the_core_loads_no_upper_floor():
    """In a fresh interpreter ``import auvjax`` loads the core only (and nothing like argparse's
    users: matplotlib, tqdm, tuning)."""
    code = (
        "import sys, auvjax\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('matplotlib', 'tqdm', 'tuning') or m.startswith(('auvjax.analysis', 'auvjax.config', "
        "'auvjax.io', 'auvjax.experiments', 'auvjax.cli')))\n"
        "print(bad)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_a_command_builds_its_own_parser_and_imports_no_other_commands_modules():
    """``auvjax tune ...`` registers the tune command alone (and ``auvjax`` with no known
    command every one); its process imports neither matplotlib nor another command's module
    before it runs."""
    from auvjax import cli

    def names(parser):
        return set(next(a for a in parser._actions if a.dest == "command").choices)

    every = names(cli.build_parser())
    assert {"tune", "paper", "sensing", "mismatch", "cache"} <= every
    assert names(cli.build_parser("tune")) == {"tune"}
    assert names(cli.build_parser("mismatch")) == {"sensing", "mismatch"}  # one module, both
    assert names(cli.build_parser("nonsense")) == every == names(cli.build_parser(None))
    code = (
        "import os, sys\n"
        "from auvjax.cli import main\n"
        "sys.argv = ['auvjax', *sys.argv[1:]]\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] == 'matplotlib' or m in "
        "('auvjax.cli.paper', 'auvjax.experiments.paper', 'auvjax.io.plots', 'tuning.cli.worst'))\n"
        "print(bad, os.environ.get('MPLBACKEND'), file=sys.stderr)\n"
    )
    env = {
        k: v for k, v in os.environ.items() if k not in ("MPLBACKEND", "JAX_COMPILATION_CACHE_DIR")
    }
    env["AUVJAX_CACHE_DIR"] = "off"
    for words, backend in ((["tune", "--help"], "None"), (["cache"], "Agg")):
        out = subprocess.run(
            [sys.executable, "-c", code, *words], capture_output=True, text=True, env=env
        )
        assert f"auvjax {words[0]}" in out.stdout or "compilation cache" in out.stdout
        # no figure module imported, and the file backend chosen for when one is
        assert out.stderr.strip().splitlines()[-1] == f"[] {backend}", out.stderr


# ---- the curated API ----------------------------------------------------------------------------


def test_rollout_is_a_function_with_keyword_only_options():
    system = A.make_system(A.odin(), A.paper_controller())
    x0 = A.initial_state(system, [1.5, 0.0, 1.0, 0.0, 0.0, 0.0])
    traj, summary = A.rollout(system, x0, dt=0.01, n_steps=10)
    assert traj.eta.shape == (11, 6) and not bool(summary.diverged)
    for fn, first_option in ((A.rollout, "sim"), (A.rollout_batch, "sim")):
        params = inspect.signature(fn).parameters
        names = list(params)
        assert names[:4] == ["system", "x0", "dt", "n_steps"]
        assert names[4] == first_option
        assert all(params[n].kind is inspect.Parameter.KEYWORD_ONLY for n in names[4:])
    with pytest.raises(TypeError):
        A.rollout(system, x0, 0.01, 10, A.Sim())


def test_version_comes_from_the_package_metadata():
    assert A.__version__ == importlib.metadata.version("auvjax")


def test_mode_names_are_defined_once():
    """Every list of mode names is one object, spelled out once (its ``Literal`` type, where
    the mode is implemented) and nowhere else in the packages (the NumPy reference of the tests
    keeps its own copies: it is independent of the package by design)."""
    assert config.LAW_NAMES is controller.LAWS
    assert config.INNER_NAMES is regions.INNER_FORMS
    assert config.METHOD_NAMES is integrators.METHODS
    from tuning import config as tuning_config

    assert tuning_config.METHODS is integrators.METHODS
    assert tuning_config.GRAD_MODES is rollouts.GRAD_MODES
    lists = {
        tuple(v): name
        for name, v in (
            ("laws", controller.LAWS),
            ("inner forms", regions.INNER_FORMS),
            ("methods", integrators.METHODS),
            ("saturations", actuators.SATURATIONS),
            ("velocity sources", sensing.VELOCITY_SOURCES),
            ("gradient modes", rollouts.GRAD_MODES),
        )
    }
    spelled: dict[str, list[str]] = {name: [] for name in lists.values()}
    for module, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Tuple | ast.List) and node.elts:
                if all(isinstance(e, ast.Constant) and isinstance(e.value, str) for e in node.elts):
                    key = tuple(e.value for e in node.elts)
                    if key in lists:
                        spelled[lists[key]].append(f"{module}:{node.lineno}")
    assert all(len(places) == 1 for places in spelled.values()), spelled


# ---- numbers live on their docs page, not in the code --------------------------------------------

TIMING = re.compile(
    r"\d(?:\.\d+)? ?(?:s|ms|us|µs|M/s|GB|MB) (?:against|vs\.?|->)"
    r"|\d(?:\.\d+)?x (?:the cost|faster|slower)"
    r"|\d(?:\.\d+)? ?M(?: vehicle-steps)?/s"
    r"|\d(?:\.\d+)? ?(?:ms|µs|us)\b"
    r"|\d+(?:\.\d+)? ?% (?:faster|slower)"
    r"|\bon a \d-core\b"
)


def _comments_and_strings(path: Path):
    with path.open("rb") as fh:
        for tok in tokenize.tokenize(fh.readline):
            if tok.type in (tokenize.COMMENT, tokenize.STRING):
                yield tok.start[0], tok.string


def test_no_timings_in_comments_or_docstrings():
    bad = [
        f"{path.relative_to(ROOT)}:{line}: {m.group(0)!r}"
        for path in MODULES.values()
        for line, text in _comments_and_strings(path)
        for m in TIMING.finditer(" ".join(text.split()))
    ]
    assert not bad, "\n".join(bad)


def test_no_timings_in_help(capsys):
    from auvjax import cli

    parser = cli.build_parser()
    texts = [parser.format_help()]
    sub = next(a for a in parser._actions if a.dest == "command")
    texts += [p.format_help() for p in sub.choices.values()]
    bad = [m.group(0) for t in texts for m in TIMING.finditer(" ".join(t.split()))]
    assert not bad
    assert len(texts) >= 9  # every command was read


def test_timing_pattern_catches_what_it_is_for():
    for text in (
        "1.21 s against 1.30 s",
        "9.95x -> 4.0x the cost",
        "5.48 M/s",
        "0.74 ms each",
        "(33 s on a 2-core AMD EPYC)",
        "5-8 % faster",
    ):
        assert TIMING.search(text), text
    for text in ("dt 0.01 s, 60 s, float32", "a 50 Hz pose fix", "every 25 steps"):
        assert not TIMING.search(text), text


# ---- tuning: short functions, and a driver that names no method --------------------------------


def test_no_function_of_tuning_is_longer_than_the_limit():
    long = []
    for module, path in MODULES.items():
        if module.split(".")[0] != "tuning":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{module}:{node.lineno} {node.name}: {n} lines")
    assert not long, "\n".join(long)


def test_the_driver_names_no_method():
    """The driver (``tuning.loop``) imports no method's module (only the shape,
    ``tuning.methods.base``) and holds no method's name: it cannot branch on which one runs."""
    from tuning.config import OPTIMIZERS
    from tuning.methods import worst as worst_methods

    names = set(OPTIMIZERS) | set(worst_methods.METHODS) | {"solver", "evosax", "cma", "pycma"}
    tree = ast.parse(MODULES["tuning.loop"].read_text())
    imported = {t for m, _, t, _ in IMPORTS if m == "tuning.loop" and t.startswith("tuning.")}
    assert imported == {"tuning.checkpoint", "tuning.methods.base"}, imported
    said = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            said.update(node.value.replace(".", " ").replace("_", " ").split())
        elif isinstance(node, ast.Name | ast.arg):
            said.add(getattr(node, "id", None) or node.arg)
        elif isinstance(node, ast.Attribute):
            said.add(node.attr)
    assert not names & said, names & said


#: The naming rule of benchmarks/README.md: a run file, or a measurement file rewritten whole.
RUN_FILE = re.compile(r"(\d{4}-\d{2}-\d{2})-([a-z0-9]+)-(\d+)dev\.json")
MEASUREMENT_FILE = re.compile(r"[a-z][a-z0-9]*(?:-[a-z0-9]+)*\.json")


def _result_problems(results: Path, producers: set[str]) -> list[str]:
    import json

    bad = []
    for path in sorted(p for p in results.rglob("*") if p.is_file()):
        rel = path.relative_to(results)
        if len(rel.parts) != 2 or rel.parts[0] not in producers:
            bad.append(f"{rel}: not in a folder named after its producer")
            continue
        run = RUN_FILE.fullmatch(rel.name)
        if run is None:
            if not MEASUREMENT_FILE.fullmatch(rel.name):
                bad.append(f"{rel}: neither a run file nor a measurement file")
            continue
        meta = json.loads(path.read_text()).get("metadata", {})
        day, devices = run.group(1), int(run.group(3))
        if not str(meta.get("created_utc", "")).startswith(day):
            bad.append(f"{rel}: its date is not its metadata.created_utc's")
        if meta.get("device_count") != devices:
            bad.append(f"{rel}: {devices} devices, its metadata says {meta.get('device_count')}")
    return bad


def test_benchmark_results_follow_the_naming_rule(tmp_path):
    """Every stored result follows benchmarks/README.md's rule, and the rule can fail: a file
    at the top, an odd name and a run file whose date or device count its metadata contradicts
    are each caught."""
    bench = ROOT / "benchmarks"
    producers = {p.stem for p in bench.glob("*.py")} | {"bench"}
    assert _result_problems(bench / "results", producers) == []
    (tmp_path / "bench").mkdir()
    (tmp_path / "loose.json").write_text("{}")
    (tmp_path / "bench" / "Odd_Name.json").write_text("{}")
    meta = '{"metadata": {"created_utc": "2026-01-02T00:00:00", "device_count": 1}}'
    (tmp_path / "bench" / "2026-01-03-epyc-2dev.json").write_text(meta)
    assert len(_result_problems(tmp_path, producers)) == 4


def test_benchmarks_readme_lists_every_script_and_folder():
    """The README's table names each script of benchmarks/ and each folder of results/."""
    bench = ROOT / "benchmarks"
    text = (bench / "README.md").read_text()
    for script in sorted(bench.glob("*.py")):
        assert f"| `{script.name}` |" in text, script.name
    for folder in sorted(p for p in (bench / "results").iterdir() if p.is_dir()):
        assert f"`{folder.name}/" in text, folder.name
