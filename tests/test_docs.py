"""The documentation: the README is a front page, and the site builds in strict mode with its
generated parts (config tables, the stored bench run) matching the code and the stored files."""

from __future__ import annotations

import html
import json
import re
from pathlib import Path

import pytest

from auvjax import config
from auvjax.experiments import bench

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
COMMANDS = (
    "pip install . && auvjax paper --out out/paper",
    'pip install ".[test]" && python -m pytest',
)
#: Measured timings have no place on the front page (they live on the docs pages).
TIMING = re.compile(
    r"\d(?:\.\d+)? ?(?:s|ms|µs|M/s|GB|MB) (?:against|vs\.?|->)"
    r"|\d(?:\.\d+)?x (?:the cost|faster|slower)"
    r"|\d(?:\.\d+)? ?M(?: vehicle-steps)?/s"
    r"|\d+ min \d+ s"
)


def test_readme_is_a_front_page():
    text = README.read_text()
    lines = text.splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines"
    blocks = re.findall(r"```bash\n(.*?)\n```", text, flags=re.S)
    for command in COMMANDS:
        assert command in blocks, f"README.md lacks the code block {command!r}"
    assert "*Region Reaching Controller for Autonomous" in text
    assert not TIMING.findall(text), TIMING.findall(text)
    for link in re.findall(r"\]\((docs/[^)#]+)", text):
        assert (ROOT / link).is_file(), link


def _newest_bench() -> dict:
    # the dated runs of auvjax bench (benchmarks/README.md: one folder per producer)
    dated = sorted((ROOT / "benchmarks/results/bench").glob("[0-9][0-9][0-9][0-9]-*.json"))
    runs = [json.loads(p.read_text()) for p in dated]
    assert runs, "no stored bench run"
    return max(runs, key=lambda r: r["metadata"]["created_utc"])


def _cells(row: str) -> list[str]:
    return [c.strip() for c in row.strip().strip("|").split("|")]


def _has_row(page: str, cells: list[str]) -> bool:
    pattern = r"<tr>\s*" + r"\s*".join(
        rf"<td[^>]*>{re.escape(html.escape(c, quote=False))}</td>" for c in cells
    )
    return re.search(pattern, page) is not None


@pytest.mark.slow
@pytest.mark.xdist_group("site")
def test_site_builds_with_every_config_key(site):
    """Every table of every section (nested ones included) has its heading, and each of its
    keys a row with the key, its default as ``config show`` writes it, its kind and its doc."""
    import tomllib

    import tuning  # noqa: F401  (registers [tuning])
    from auvjax.config import schema

    page = (site / "configuration" / "index.html").read_text()
    shown = tomllib.loads(schema.config_to_toml(config.defaults()))
    sections = config.sections()
    assert "tuning" in sections and len(sections) > 10
    n_rows = 0
    for name, sec in sections.items():
        for path, cls in schema.tables_of(sec.cls):
            full = f"{name}.{path}" if path else name
            assert f'id="section-{full.replace(".", "-")}"' in page, full
            table = shown[name]
            for part in path.split(".") if path else ():
                table = table[part]
            for key in (k for k in schema.keys(cls) if "." not in k.path):
                row = re.search(
                    rf'<tr id="{re.escape(full)}\.{re.escape(key.path)}">(.*?)</tr>', page
                )
                assert row, f"{full}.{key.path} missing from the configuration page"
                cells = row.group(1)
                assert f"<code>{html.escape(key.path)}</code>" in cells
                default = schema._toml_value(table[key.path])
                assert f"<code>{html.escape(default)}</code>" in cells, (full, key.path)
                assert f"<td>{html.escape(key.kind)}</td>" in cells
                assert html.escape(key.doc) in cells
                n_rows += 1
    assert n_rows == len(re.findall(r'<tr id="(?!renamed-)[a-z0-9_.]+">', page))


@pytest.mark.slow
@pytest.mark.xdist_group("site")
def test_site_performance_page_shows_the_newest_bench_run(site):
    page = (site / "performance" / "index.html").read_text()
    res = _newest_bench()
    meta = res["metadata"]
    # the headline number, formatted as the bench's own table formats it
    v = f"{res['forward_vsps_f32_n1024'] / 1e6:.3f}"
    assert _has_row(page, ["float32", "1024", v, f"{res['forward_s_f32_n1024']:.3f}"]), v
    # every row of the tables `auvjax bench` prints
    rows = [r for r in bench.format_table(res).splitlines() if r.startswith("| ")]
    body = [r for r in rows if not r.startswith(("| dtype", "| gradient"))]
    assert len(body) >= 8
    for row in body:
        assert _has_row(page, _cells(row)), row
    # where and when it was measured
    assert meta["git_commit"].removesuffix("-dirty") in page
    for field in ("created_utc", "jax_version", "cpu"):
        assert html.escape(str(meta[field])) in page, field
    assert f"{res['device_count']} device" in page
    for name in ("design/fence", "scaling", "tuning"):
        assert (site / name / "index.html").is_file(), name


@pytest.mark.slow
@pytest.mark.xdist_group("site")
def test_site_has_every_page_and_anchor_the_code_links_to(site):
    links = set()
    for pkg in ("auvjax", "tuning"):
        for path in (ROOT / pkg).rglob("*.py"):
            links.update(re.findall(r"docs/([\w/-]+)\.md(?:#([\w-]+))?", path.read_text()))
    assert ("performance", "reverse-mode-components-by-unstack-steps-checkpointed") in links
    for page, anchor in sorted(links):
        built = site / page / "index.html"
        assert built.is_file(), f"docs/{page}.md"
        if anchor:
            assert f'id="{anchor}"' in built.read_text(), f"docs/{page}.md#{anchor}"


def _newest(folder: Path) -> dict:
    runs = [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]
    assert runs, f"no stored run in {folder}"
    return max(runs, key=lambda r: r["metadata"]["created_utc"])


@pytest.mark.slow
@pytest.mark.xdist_group("site")
def test_site_notebooks_page_shows_the_stored_timings_and_every_notebook(site):
    page = (site / "notebooks" / "index.html").read_text()
    for folder, number in (
        ("explorer_update", lambda r: f"{r['update']['median_s']:.3f} s"),
        ("notebook_times", lambda r: "notebook_times.py"),
    ):
        res = _newest(ROOT / "benchmarks" / "results" / folder)
        meta = res["metadata"]
        assert number(res) in page, folder
        assert meta["git_commit"].removesuffix("-dirty") in page, folder
        for field in ("created_utc", "jax_version", "cpu"):
            assert html.escape(str(meta[field])) in page, (folder, field)
    for book in sorted((ROOT / "notebooks").glob("*.ipynb")):
        assert (site / "notebooks" / book.stem / "index.html").is_file(), book.name
        assert f'href="{book.stem}/"' in page, book.name
