"""The notebooks: committed without outputs, and each executes top to bottom in a fresh kernel.

Every notebook runs at its small default size (its parameter cell) while the docs site builds
(``docs/hooks/generate.py``, the session's ``site`` fixture): a failing cell, including the
assertions each notebook ends with, fails the build. The tests here read the executed copies
and the rendered pages back from the site.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
TIMES_DIR = NOTEBOOK_DIR.parent / "benchmarks" / "results" / "notebook_times"
EXPECTED = (
    "01_paper_reproduction.ipynb",
    "02_monte_carlo.ipynb",
    "03_gain_tuning.ipynb",
    "04_sensing_and_disturbances.ipynb",
    "05_gain_explorer.ipynb",
    "06_identify_your_vehicle.ipynb",
)
NOTEBOOKS = sorted(p.name for p in NOTEBOOK_DIR.glob("*.ipynb"))
KERNEL = "python3"
#: Where nbclient stores an executed notebook's widgets (their models and states).
WIDGET_STATE = "application/vnd.jupyter.widget-state+json"


def _read(name: str):
    return nbformat.read(NOTEBOOK_DIR / name, as_version=4)


def test_every_expected_notebook_exists():
    assert set(EXPECTED) <= set(NOTEBOOKS), sorted(set(EXPECTED) - set(NOTEBOOKS))


def test_kernelspec_found(tmp_path):
    # ipykernel installs the python3 spec into the environment; its "python" is started as this
    # interpreter (the one with auvjax installed), whatever PATH holds
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager

    spec = KernelSpecManager().get_kernel_spec(KERNEL)
    assert spec.language == "python"
    assert "ipykernel" in " ".join(spec.argv)
    km = KernelManager(kernel_name=KERNEL)
    km.connection_file = str(tmp_path / "kernel.json")
    assert Path(km.format_kernel_cmd()[0]).resolve() == Path(sys.executable).resolve()


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_without_outputs(name):
    book = _read(name)
    nbformat.validate(book)
    code = [c for c in book.cells if c.cell_type == "code"]
    assert code, name
    assert all(c.outputs == [] and c.execution_count is None for c in code), name


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_has_title_purpose_and_parameter_cell(name):
    book = _read(name)
    first = book.cells[0]
    assert first.cell_type == "markdown"
    lines = [ln for ln in first.source.splitlines() if ln.strip()]
    assert lines[0].startswith("# ") and len(lines) >= 2, "title and one-line purpose"
    assert book.metadata.kernelspec.name == KERNEL
    # the parameter cell: upper-case assignments, each documented by a comment
    params = [
        c
        for c in book.cells
        if c.cell_type == "code"
        and c.source.strip()
        and all(ln[:1].isupper() and "=" in ln and "#" in ln for ln in c.source.splitlines())
    ]
    assert len(params) == 1, "exactly one parameter cell of documented upper-case knobs"


def _duration(seconds: float) -> str:
    """A run time as the notebooks and the notebooks page state it."""
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_states_its_measured_run_times(name):
    """The first cell says how long the small and the full size took, as stored by
    ``benchmarks/notebook_times.py`` (its newest run)."""
    runs = [json.loads(p.read_text()) for p in sorted(TIMES_DIR.glob("*.json"))]
    assert runs, f"no stored notebook timings in {TIMES_DIR}"
    res = max(runs, key=lambda r: r["metadata"]["created_utc"])
    sizes = res["notebooks"][Path(name).stem]
    intro = " ".join(_read(name).cells[0].source.split())
    for size in ("small", "full"):
        assert f"about {_duration(sizes[size]['seconds'])}" in intro, (size, intro)


@pytest.mark.slow
@pytest.mark.xdist_group("site")
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_executes_top_to_bottom(name, site):
    page = site / "notebooks" / Path(name).stem
    book = nbformat.read(page / name, as_version=4)  # the executed copy the site offers
    code = [c for c in book.cells if c.cell_type == "code"]
    assert len(code) == len([c for c in _read(name).cells if c.cell_type == "code"])
    assert all(c.execution_count is not None for c in code)
    errors = [o for c in code for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    images = [o for c in code for o in c.outputs if "image/png" in o.get("data", {})]
    assert images, f"{name} shows no figure"
    # the page shows the outputs, figures included
    html = (page / "index.html").read_text()
    assert html.count("data:image/png") >= len(images), name
    timings = json.loads((site / "notebooks" / "timings.json").read_text())
    assert timings[name] > 0
    # no Output widget (ipywidgets' Output, or interact, which holds one): nbclient, under the
    # docs' build and Voila, echoes each of its outputs to the kernel on the socket it waits on
    # for the cell's reply, and now and then missed the reply until the cell's timeout
    # (docs/development.md#the-explorers-stall-and-its-cause)
    state = book.metadata.get("widgets", {}).get(WIDGET_STATE, {}).get("state", {})
    if any("ipywidgets" in c.source for c in code):
        assert state, f"{name} shows widgets but its executed copy records none"
    outputs = [k for k, v in state.items() if v.get("model_name") == "OutputModel"]
    assert not outputs, f"{name} shows {len(outputs)} Output widget(s)"
