"""MkDocs hooks: the parts of the site that are generated from the code and the stored results.

- ``<!-- generated: config-table -->`` (configuration page): every config section with each
  key's default, kind and comment, read from ``auvjax.config.sections()`` after
  ``tuning.config.register()`` has added ``[tuning]``, so the table is what ``auvjax config show``
  prints.
- ``<!-- generated: bench-run -->``, ``<!-- generated: bench-table -->`` and
  ``<!-- generated: bench-goals -->`` (performance page): the newest ``auvjax bench --json`` file
  in ``benchmarks/results/``: its metadata, the tables ``auvjax bench`` prints
  (``auvjax.experiments.bench.format_table``) and the goals against its numbers.
- Figures: the pages link the PNGs where they live, under ``notebooks/figures/`` (so the Markdown
  renders on a code host too); the site gets a copy of each under ``figures/`` and the links are
  rewritten to it.
- Rendered docstrings: their Sphinx roles (``:func:`x```) are shown as plain code.
"""

from __future__ import annotations

import html
import json
import re
import sys
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[2]
FIGURES = ROOT / "notebooks" / "figures"
RESULTS = ROOT / "benchmarks" / "results"

if str(ROOT) not in sys.path:  # the checkout's code, also when the package is installed elsewhere
    sys.path.insert(0, str(ROOT))

CONFIG_TABLE = "<!-- generated: config-table -->"
BENCH_RUN = "<!-- generated: bench-run -->"
BENCH_TABLE = "<!-- generated: bench-table -->"
BENCH_GOALS = "<!-- generated: bench-goals -->"


# ---- configuration ------------------------------------------------------------------------------


def config_sections() -> dict:
    """Every config section: the built-in ones in written order, then ``[tuning]``."""
    import tuning.config
    from auvjax import config

    tuning.config.register()
    return config.sections()


def config_table() -> str:
    """One HTML table per section: key, default (as TOML), kind, the key's comment."""
    from auvjax import config

    out = []
    for name, sec in config_sections().items():
        out.append(f"### `[{name}]` {{#section-{name}}}\n")
        out.append(html.escape(sec.doc) + "\n")
        rows = [
            "<table>",
            "<thead><tr><th>key</th><th>default</th><th>kind</th><th>meaning</th></tr></thead>",
            "<tbody>",
        ]
        for key, value in sec.defaults.items():
            default = config._toml_value(value)
            doc = sec.key_docs.get(key, "")
            rows.append(
                f'<tr id="{html.escape(name)}.{html.escape(key)}">'
                f"<td><code>{html.escape(key)}</code></td>"
                f"<td><code>{html.escape(default)}</code></td>"
                f"<td>{html.escape(sec.kinds[key])}</td>"
                f"<td>{html.escape(doc)}</td></tr>"
            )
        rows += ["</tbody>", "</table>", ""]
        out.append("\n".join(rows))
    return "\n".join(out)


# ---- bench --------------------------------------------------------------------------------------


def newest_bench() -> tuple[Path, dict]:
    """The stored bench run with the latest ``metadata.created_utc`` (file name breaks ties)."""
    runs = []
    for path in sorted(RESULTS.glob("*.json")):
        res = json.loads(path.read_text())
        runs.append((res.get("metadata", {}).get("created_utc") or "", path.name, path, res))
    if not runs:
        raise RuntimeError(f"no stored bench run in {RESULTS}")
    _, _, path, res = max(runs)
    return path, res


def _count(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def bench_run(path: Path, res: dict) -> str:
    """The line that says where and when the stored run was measured."""
    meta = res.get("metadata", {})
    kind = "`auvjax bench --quick`" if res.get("quick") else "`auvjax bench` (full workload)"
    commit = meta.get("git_commit") or "not recorded"
    if commit.endswith("-dirty"):
        commit = f"`{commit.removesuffix('-dirty')}` with uncommitted changes"
    elif meta.get("git_commit"):
        commit = f"`{commit}`"
    return (
        f"Measured with {kind}, stored as `benchmarks/results/{path.name}`: "
        f"created {meta.get('created_utc', 'at a time not recorded')}, commit {commit}, "
        f"JAX {meta.get('jax_version', 'version not recorded')}, "
        f"CPU {meta.get('cpu') or 'not recorded'}, platform {res['platform']}, "
        f"{_count(res['device_count'], 'device', 'devices')} ({res['devices']}), "
        f"{_count(res.get('process_count', 1), 'process', 'processes')}."
    )


def bench_table(res: dict) -> str:
    """The tables ``auvjax bench`` prints, and the run's other numbers."""
    from auvjax.experiments import bench

    lines = [bench.format_table(res), ""]
    tag = "f32_n1024"
    extra = []
    if f"cost_s_{tag}" in res:
        extra.append(
            f"The cost without derivatives took {res[f'cost_s_{tag}']:.3f} s (float32, N = 1024)"
        )
    if f"grad_modes_max_rel_diff_{tag}" in res:
        extra.append(
            f"the two gradient modes agree to {res[f'grad_modes_max_rel_diff_{tag}']:.1e} "
            "relative (float32)"
        )
    if f"grad_faster_mode_{tag}" in res:
        extra.append(f"the faster gradient mode was {res[f'grad_faster_mode_{tag}']} mode")
    if res.get("peak_rss_gb") is not None:
        extra.append(f"peak resident set of the process {res['peak_rss_gb']:.1f} GB")
    if extra:
        lines.append("; ".join(extra) + ".")
    return "\n".join(lines)


#: (goal, target, key, predicate, format) of the bench's goals (float32, N = 1024 x 2000 steps).
GOALS = (
    (
        "forward, float32, N = 1024",
        ">= 10 M vehicle-steps/s",
        "forward_vsps_f32_n1024",
        lambda v: v >= 10e6,
        lambda v: f"{v / 1e6:.3f} M/s",
    ),
    (
        "gradient ÷ cost without derivatives, faster mode",
        "<= 4",
        "grad_ratio_f32_n1024",
        lambda v: v <= 4,
        lambda v: f"{v:.2f}",
    ),
    (
        "gradient peak memory, N = 4096, faster mode",
        "<= 2 GB",
        "grad_peak_mem_gb_f32_n4096",
        lambda v: v <= 2,
        lambda v: f"{v:.3f} GB",
    ),
    (
        "first-call compile, forward (slowest row)",
        "<= 5 s",
        "compile_s_forward",
        lambda v: v <= 5,
        lambda v: f"{v:.2f} s",
    ),
    (
        "first-call compile, gradient (faster mode)",
        "<= 15 s",
        "compile_s_grad",
        lambda v: v <= 15,
        lambda v: f"{v:.2f} s",
    ),
)


def bench_goals(res: dict) -> str:
    """The goals table against the stored run."""
    lines = ["| goal | target | measured | met |", "|---|---|---:|---|"]
    for goal, target, key, ok, fmt in GOALS:
        if key in res:
            lines.append(
                f"| {goal} | {target} | {fmt(res[key])} | {'yes' if ok(res[key]) else 'no'} |"
            )
    return "\n".join(lines)


# ---- figures ------------------------------------------------------------------------------------

_FIGURE_LINK = re.compile(r"\]\(((?:\.\./)+)notebooks/figures/")


def on_files(files, config):
    for png in sorted(FIGURES.rglob("*.png")):
        uri = "figures/" + png.relative_to(FIGURES).as_posix()
        files.append(File.generated(config, uri, abs_src_path=str(png)))
    return files


def _figures(markdown: str, page) -> str:
    depth = page.file.src_uri.count("/")

    def sub(m: re.Match) -> str:
        if len(m.group(1)) // 3 != depth + 1:
            raise ValueError(f"{page.file.src_uri}: figure link {m.group(0)!r} is not relative")
        return "](" + "../" * depth + "figures/"

    return _FIGURE_LINK.sub(sub, markdown)


# ---- pages --------------------------------------------------------------------------------------


def on_page_markdown(markdown, page, config, files):
    markdown = _figures(markdown, page)
    if CONFIG_TABLE in markdown:
        markdown = markdown.replace(CONFIG_TABLE, config_table())
    if BENCH_RUN in markdown or BENCH_TABLE in markdown or BENCH_GOALS in markdown:
        path, res = newest_bench()
        markdown = markdown.replace(BENCH_RUN, bench_run(path, res))
        markdown = markdown.replace(BENCH_TABLE, bench_table(res))
        markdown = markdown.replace(BENCH_GOALS, bench_goals(res))
    return markdown


_ROLE = re.compile(r":(?:func|mod|class|data|attr|meth|obj):<code>~?")


def on_page_content(html_text, page, config, files):
    return _ROLE.sub("<code>", html_text)
