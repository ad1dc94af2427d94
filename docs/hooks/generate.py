"""MkDocs hooks: the parts of the site that are generated from the code and the stored results.

- ``<!-- generated: config-table -->`` (configuration page): every config section with each
  key's default, kind and comment, read from ``auvjax.config.sections()`` after
  ``tuning.config.register()`` has added ``[tuning]``, so the table is what ``auvjax config show``
  prints.
- ``<!-- generated: bench-run -->``, ``<!-- generated: bench-table -->`` and
  ``<!-- generated: bench-goals -->`` (performance page): the newest ``auvjax bench --json`` file
  in ``benchmarks/results/``: its metadata, the tables ``auvjax bench`` prints
  (``auvjax.experiments.bench.format_table``) and the goals against its numbers.
- ``<!-- generated: explorer-update -->`` and ``<!-- generated: notebook-times -->`` (notebooks
  page): the newest stored run of ``benchmarks/explorer_update.py`` (in
  ``benchmarks/results/explorer_update/``) and of ``benchmarks/notebook_times.py`` (in
  ``benchmarks/results/notebook_times/``), with where and when each was measured.
- Figures: the pages link the PNGs where they live, under ``notebooks/figures/`` (so the Markdown
  renders on a code host too); the site gets a copy of each under ``figures/`` and the links are
  rewritten to it.
- Notebooks: every ``notebooks/*.ipynb`` is run top to bottom in a fresh kernel at its small
  default size (its parameter cell) while the site builds, one after the other sharing one XLA
  compilation cache, and the executed copy
  becomes the page ``notebooks/<name>/`` (rendered by mkdocs-jupyter, which also offers the
  executed ``.ipynb`` for download there). A failing cell fails the build. The stored notebooks
  stay without outputs; the seconds each run took are written to ``notebooks/timings.json`` in the
  site.
- Rendered docstrings: their Sphinx roles (``:func:`x```) are shown as plain code.
"""

from __future__ import annotations

import html
import json
import os
import re
import shutil
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import nbclient
import nbformat
from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = ROOT / "notebooks"
FIGURES = NOTEBOOKS / "figures"
RESULTS = ROOT / "benchmarks" / "results"

if str(ROOT) not in sys.path:  # the checkout's code, also when the package is installed elsewhere
    sys.path.insert(0, str(ROOT))

BENCH_RESULTS = RESULTS / "bench"
C_CEILING_RESULTS = RESULTS / "c_ceiling"
EXPLORER_RESULTS = RESULTS / "explorer_update"
NOTEBOOK_RESULTS = RESULTS / "notebook_times"

CONFIG_TABLE = "<!-- generated: config-table -->"
RENAMED_TABLE = "<!-- generated: renamed-keys -->"
EXPLORER_UPDATE = "<!-- generated: explorer-update -->"
NOTEBOOK_TIMES = "<!-- generated: notebook-times -->"
BENCH_RUN = "<!-- generated: bench-run -->"
BENCH_TABLE = "<!-- generated: bench-table -->"
BENCH_GOALS = "<!-- generated: bench-goals -->"


# ---- configuration ------------------------------------------------------------------------------


def config_sections() -> dict:
    """Every config section: the built-in ones in written order, then ``[tuning]`` and
    ``[identify]``."""
    import tuning.config
    import tuning.identify.config
    from auvjax import config

    tuning.config.register()
    tuning.identify.config.register()
    return config.sections()


def config_table() -> str:
    """One HTML table per section and nested table: key, default (as TOML), kind, the key's
    doc, all read from the section's dataclass (``auvjax.config.schema.keys``); then the keys
    of earlier versions with their places now."""
    from auvjax.config import schema

    out = []
    for name, sec in config_sections().items():
        for path, cls in schema.tables_of(sec.cls):
            full = f"{name}.{path}" if path else name
            out.append(f"### `[{full}]` {{#section-{full.replace('.', '-')}}}\n")
            out.append(html.escape(cls.__config_doc__) + "\n")
            rows = [
                "<table>",
                "<thead><tr><th>key</th><th>default</th><th>kind</th><th>meaning</th></tr></thead>",
                "<tbody>",
            ]
            own = [k for k in schema.keys(cls) if "." not in k.path]
            for key in own:
                default = schema._toml_value(schema.to_table(cls())[key.path])
                rows.append(
                    f'<tr id="{html.escape(full)}.{html.escape(key.path)}">'
                    f"<td><code>{html.escape(key.path)}</code></td>"
                    f"<td><code>{html.escape(default)}</code></td>"
                    f"<td>{html.escape(key.kind)}</td>"
                    f"<td>{html.escape(key.doc)}</td></tr>"
                )
            rows += ["</tbody>", "</table>", ""]
            out.append("\n".join(rows))
    return "\n".join(out)


def renamed_table() -> str:
    """The keys of earlier versions (each table's ``Rename`` list): old key, its place now."""
    from auvjax.config import schema

    rows = [
        "<table>",
        "<thead><tr><th>earlier key</th><th>now</th></tr></thead>",
        "<tbody>",
    ]
    for name, sec in config_sections().items():
        for path, cls in schema.tables_of(sec.cls):
            full = f"{name}.{path}" if path else name
            for r in cls.__config_renamed__:
                now = f"<code>{html.escape(full)}.{html.escape(r.new)}</code>" if r.new else ""
                if r.convert is not None:
                    now += " (the value converted)"
                if r.also is not None:
                    now += " (and what the old value implied)"
                if r.note:
                    now += html.escape(("; " if now else "") + r.note)
                rows.append(
                    f'<tr id="renamed-{html.escape(full)}.{html.escape(r.old)}">'
                    f"<td><code>{html.escape(full)}.{html.escape(r.old)}</code></td>"
                    f"<td>{now}</td></tr>"
                )
    rows += ["</tbody>", "</table>", ""]
    return "\n".join(rows)


# ---- bench --------------------------------------------------------------------------------------


def newest_bench(folder: Path = BENCH_RESULTS) -> tuple[Path, dict]:
    """The stored run in ``folder`` with the latest ``metadata.created_utc`` (file name breaks
    ties). A stored run is named by its date (``YYYY-MM-DD-<machine>-<devices>dev.json``, the
    naming rule of ``benchmarks/README.md``) and holds one JSON object with its ``metadata``."""
    runs = []
    for path in sorted(folder.glob("[0-9][0-9][0-9][0-9]-[0-9][0-9]-[0-9][0-9]-*.json")):
        res = json.loads(path.read_text())
        if not isinstance(res, dict) or "metadata" not in res:
            continue
        runs.append((res.get("metadata", {}).get("created_utc") or "", path.name, path, res))
    if not runs:
        raise RuntimeError(f"no stored run in {folder}")
    _, _, path, res = max(runs)
    return path, res


def _count(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def _commit(meta: dict) -> str:
    commit = meta.get("git_commit") or "not recorded"
    if commit.endswith("-dirty"):
        return f"`{commit.removesuffix('-dirty')}` with uncommitted changes"
    return f"`{commit}`" if meta.get("git_commit") else commit


def _measured(kind: str, path: Path, meta: dict) -> str:
    """The opening of a line that says where and when a stored run was measured."""
    return (
        f"Measured with {kind}, stored as `{path.relative_to(ROOT).as_posix()}`: "
        f"created {meta.get('created_utc', 'at a time not recorded')}, commit {_commit(meta)}, "
        f"JAX {meta.get('jax_version', 'version not recorded')}, "
        f"CPU {meta.get('cpu') or 'not recorded'}"
    )


def bench_run(path: Path, res: dict) -> str:
    """The line that says where and when the stored run was measured."""
    meta = res.get("metadata", {})
    kind = "`auvjax bench --quick`" if res.get("quick") else "`auvjax bench` (full workload)"
    return (
        f"{_measured(kind, path, meta)}, platform {res['platform']}, "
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


#: (goal, target, dtype, least rate) of the forward rollout against the hand-written C kernel: the
#: newest ``benchmarks/c_ceiling.py`` run's own interleaved pairs (JAX's rate / C's).
C_GOALS = (
    ("forward, float32, N = 1024, against the C kernel", ">= 0.7 of its rate", "f32", 0.7),
    ("forward, float64, N = 1024, against the C kernel", ">= 0.6 of its rate", "f64", 0.6),
)


def bench_goals(res: dict, ceiling: dict | None = None) -> str:
    """The goals table against the stored run (and, where given, the newest C-ceiling run)."""
    lines = ["| goal | target | measured | met |", "|---|---|---:|---|"]
    for goal, target, dtype, least in C_GOALS if ceiling else ():
        rate = 1.0 / ceiling[f"ratio_jax_over_c_{dtype}"]
        lines.append(f"| {goal} | {target} | {rate:.2f} | {'yes' if rate >= least else 'no'} |")
    for goal, target, key, ok, fmt in GOALS:
        if key in res:
            lines.append(
                f"| {goal} | {target} | {fmt(res[key])} | {'yes' if ok(res[key]) else 'no'} |"
            )
    return "\n".join(lines)


# ---- notebooks page ------------------------------------------------------------------------------


def _load(res: dict) -> str:
    before, after = res["load_average_before"][0], res["load_average_after"][0]
    return f"{before:.1f} before, {after:.1f} after"


def explorer_update(path: Path, res: dict) -> str:
    """Where and when the stored explorer benchmark ran, and its numbers."""
    meta = res.get("metadata", {})
    u, s, d = res["update"], res["simulate"], res["draw"]
    lines = [
        f"{_measured('`python benchmarks/explorer_update.py`', path, meta)}, "
        f"{_count(meta.get('device_count') or 1, 'device', 'devices')}, {res['cores']} cores, "
        f"1-minute load average {_load(res)}.",
        "",
        f"The workload: {res['rollouts_per_move']} rollouts per move (the start and "
        f"{res['n_batch']} random starts) of {res['t_final_s']:g} s at dt = {res['dt_s']:g} s "
        f"({res['n_steps']} RK4 steps), float32; {u['n']} moves.",
        "",
        "| per slider move | median | 10th percentile | 90th percentile |",
        "|---|---:|---:|---:|",
    ]
    for what, r in (
        ("update: rollouts, numbers, figures' data (`explore(..., reuse=figures)`)", u),
        ("the rollouts and numbers alone (`explore(..., figures=False)`)", s),
        ("drawing both figures to PNG (what showing them adds)", d),
    ):
        lines.append(
            f"| {what} | {r['median_s']:.3f} s | {r['p10_s']:.3f} s | {r['p90_s']:.3f} s |"
        )
    if "update_big_batch" in res:
        b = res["update_big_batch"]
        lines.append(
            f"| update with a batch of {res['big_batch']} starts | {b['median_s']:.3f} s | "
            f"{b['p10_s']:.3f} s | {b['p90_s']:.3f} s |"
        )
    lines += [
        "",
        f"The first call, which compiles the program, took {res['first_call_s']:.1f} s.",
    ]
    return "\n".join(lines)


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def notebook_times(path: Path, res: dict) -> str:
    """Where and when the stored notebook timings ran, and the table of them."""
    meta = res.get("metadata", {})
    lines = [
        f"{_measured('`python benchmarks/notebook_times.py`', path, meta)}, "
        f"{_count(meta.get('device_count') or 1, 'device', 'devices')}, {res['cores']} cores. "
        "Each run: a fresh kernel with an empty compilation cache, one notebook at a time.",
        "",
        "| notebook | small (as stored) | load | full size | load | measured |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for name, sizes in sorted(res["notebooks"].items()):
        cells = [f"[`{name}`](notebooks/{name}.ipynb)"]
        for size in ("small", "full"):
            r = sizes.get(size)
            cells += [_duration(r["seconds"]), _load(r)] if r else ["not measured", ""]
        # an entry kept from an earlier run by a merge names that run
        m = next((r.get("measured") for r in sizes.values() if r.get("measured")), None) or {}
        when = (m.get("created_utc") or meta.get("created_utc") or "")[:10]
        cpu = m.get("cpu") or meta.get("cpu") or ""
        commit = (m.get("git_commit") or meta.get("git_commit") or "")[:7]
        cells.append(f"{when}, {cpu}, {commit}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---- figures ------------------------------------------------------------------------------------

_FIGURE_LINK = re.compile(r"\]\(((?:\.\./)+)notebooks/figures/")


# ---- notebooks ----------------------------------------------------------------------------------

#: Kernel of the notebooks, and how long one cell may run while the site builds.
KERNEL = "python3"
CELL_TIMEOUT_S = 600
#: Notebooks run at once (each in its own kernel): one. With two, a notebook once waited 600 s
#: between two cells; that was nbclient's Output-widget wait
#: (docs/development.md#the-explorers-stall-and-its-cause), and two have not been timed since.
PARALLEL = 1

_executed: dict[str, object] = {}


#: The kernels' IPython configuration: ipykernel (6 and later) captures the process's own stdout
#: and stderr file descriptors into the cells' outputs; off, XLA's C++ warnings (a slow compile
#: on a loaded machine) go to the build's log, not into the pages. Python-level output is still
#: captured.
KERNEL_CONFIG = "c.IPKernelApp.capture_fd_output = False\n"


def kernel_profile(folder: Path) -> Path:
    """An ``IPYTHONDIR`` in ``folder`` whose default profile holds :data:`KERNEL_CONFIG`."""
    profile = Path(folder) / "profile_default"
    profile.mkdir(parents=True, exist_ok=True)
    (profile / "ipython_kernel_config.py").write_text(KERNEL_CONFIG)
    return Path(folder)


def kernel_env(cache: Path) -> dict[str, str]:
    """The kernels' environment: this one, with this checkout first on the path, a backend that
    needs no display, the IPython configuration of :func:`kernel_profile` (next to ``cache``)
    and one XLA compilation cache for all of them (``cache``, unless
    ``JAX_COMPILATION_CACHE_DIR`` is set already): notebooks that compile the same program (the
    tuning problem of 03 and of the explorer's button) compile it once."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "PYTHONPATH": path, "MPLBACKEND": "Agg"}
    env["IPYTHONDIR"] = str(kernel_profile(Path(cache).parent / "ipython"))
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(cache))
    return env


def execute_notebook(src: Path, dest: Path, env: dict[str, str]) -> float:
    """Run ``src`` top to bottom in a fresh kernel (in its own folder, environment ``env``) and
    write the executed copy to ``dest``; returns the seconds it took. A failing cell raises."""
    book = nbformat.read(src, as_version=4)
    client = nbclient.NotebookClient(
        book,
        kernel_name=KERNEL,
        timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(src.parent)}},
    )
    t0 = time.perf_counter()
    client.execute(env=env)
    took = time.perf_counter() - t0
    nbformat.write(book, dest)
    return took


def _expected_seconds() -> dict[str, float]:
    """Each notebook's small-size run time in the newest stored timings (empty if none)."""
    try:
        _, res = newest_bench(NOTEBOOK_RESULTS)
    except RuntimeError:
        return {}
    return {f"{k}.ipynb": v["small"]["seconds"] for k, v in res["notebooks"].items()}


def execute_notebooks(out: Path, cache: Path) -> dict[str, float]:
    """Every stored notebook executed into ``out``; name -> seconds. The longest (by the stored
    timings) start first, which finishes the set soonest."""
    expected = _expected_seconds()
    books = sorted(NOTEBOOKS.glob("*.ipynb"), key=lambda b: (-expected.get(b.name, 0.0), b.name))
    env = kernel_env(cache)
    with ThreadPoolExecutor(max_workers=PARALLEL) as pool:
        runs = {b.name: pool.submit(execute_notebook, b, out / b.name, env) for b in books}
        return {name: runs[name].result() for name in sorted(runs)}


@event_priority(50)  # before mkdocs-jupyter turns the .ipynb files into pages
def on_files(files, config):
    for png in sorted(FIGURES.rglob("*.png")):
        uri = "figures/" + png.relative_to(FIGURES).as_posix()
        files.append(File.generated(config, uri, abs_src_path=str(png)))
    root = Path(tempfile.mkdtemp(prefix="auvjax-docs-notebooks-"))
    _executed["dir"] = root
    (root / "notebooks").mkdir()
    t0 = time.perf_counter()
    timings = execute_notebooks(root / "notebooks", root / "xla-cache")
    timings["all, as run in parallel"] = time.perf_counter() - t0
    for name in sorted(n for n in timings if n.endswith(".ipynb")):
        # a file under a source folder of its own (mkdocs-jupyter reads the page's path from it)
        files.append(
            File(
                f"notebooks/{name}",
                src_dir=str(root),
                dest_dir=config["site_dir"],
                use_directory_urls=config["use_directory_urls"],
            )
        )
    files.append(
        File.generated(config, "notebooks/timings.json", content=json.dumps(timings, indent=2))
    )
    return files


def on_post_build(config):
    out = _executed.pop("dir", None)
    if out is not None:
        shutil.rmtree(out, ignore_errors=True)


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
    if RENAMED_TABLE in markdown:
        markdown = markdown.replace(RENAMED_TABLE, renamed_table())
    if EXPLORER_UPDATE in markdown:
        markdown = markdown.replace(
            EXPLORER_UPDATE, explorer_update(*newest_bench(EXPLORER_RESULTS))
        )
    if NOTEBOOK_TIMES in markdown:
        markdown = markdown.replace(NOTEBOOK_TIMES, notebook_times(*newest_bench(NOTEBOOK_RESULTS)))
    if BENCH_RUN in markdown or BENCH_TABLE in markdown or BENCH_GOALS in markdown:
        path, res = newest_bench()
        markdown = markdown.replace(BENCH_RUN, bench_run(path, res))
        markdown = markdown.replace(BENCH_TABLE, bench_table(res))
        ceiling = newest_bench(C_CEILING_RESULTS)[1] if C_CEILING_RESULTS.is_dir() else None
        markdown = markdown.replace(BENCH_GOALS, bench_goals(res, ceiling))
    return markdown


_ROLE = re.compile(r":(?:func|mod|class|data|attr|meth|obj):<code>~?")


def on_page_content(html_text, page, config, files):
    return _ROLE.sub("<code>", html_text)
