"""In a real browser (headless Chromium through Playwright): the docs site's pages show their
images and their links within the site resolve, and the gain explorer's sliders redraw its
figure.

Both tests are skipped, with the reason, where ``/usr/bin/chromium`` or the ``playwright``
package is missing (the explorer's also where ``voila`` is); Playwright drives the system's
Chromium (no browser download).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import http.server
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator
from html.parser import HTMLParser
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
#: Headless, and nothing that reaches out to a network (updates, sync, background fetches).
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
EXPLORER = ROOT / "notebooks" / "05_gain_explorer.ipynb"
#: Parameters of the explorer's notebook set for the browser run: the tuning button's run at the
#: end of the notebook is not what the test looks at, and would add its time.
EXPLORER_PARAMETERS = {"RUN_TUNING": "False"}
#: The gain slider the explorer test moves (its description) and the keys that move it.
SLIDER = "k_d"
SLIDER_KEYS = ("PageUp",)
#: Seconds to wait for the explorer's page (Voila runs the whole notebook before the widgets
#: appear) and for one redraw after a move.
PAGE_TIMEOUT_S = 180
REDRAW_TIMEOUT_S = 60


@pytest.fixture(scope="session")
def browser():
    """Headless Chromium (session-wide, and set up before the docs site, so that a missing
    browser skips without building the site)."""
    if not CHROMIUM.is_file():
        pytest.skip(f"no Chromium at {CHROMIUM} (Debian: apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("the playwright package is not installed (pip install playwright)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


# ---- the docs site -------------------------------------------------------------------------------


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@contextlib.contextmanager
def _serve(folder: Path) -> Iterator[str]:
    """``folder`` served on localhost (a free port), in a thread; yields the base URL."""
    handler = functools.partial(_Quiet, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


def _nav_pages() -> list[str]:
    """The pages at the top of the site's navigation (mkdocs.yml's ``nav``): the top-level pages
    and the pages directly inside a top-level section, as paths relative to the site's root."""
    import yaml

    nav = yaml.safe_load((ROOT / "mkdocs.yml").read_text())["nav"]

    def entries(items):
        for item in items:
            yield from (item.values() if isinstance(item, dict) else [item])

    files = []
    for value in entries(nav):
        if isinstance(value, str):
            files.append(value)
        else:
            files.extend(v for v in entries(value) if isinstance(v, str))
    pages = []
    for f in files:
        stem = re.sub(r"\.(md|ipynb)$", "", f)
        pages.append("" if stem == "index" else re.sub(r"(^|/)index$", "", stem) + "/")
    return pages


class _Ids(HTMLParser):
    """The targets of a page's fragments: every ``id``, and the ``name`` of every ``a``."""

    def __init__(self):
        super().__init__()
        self.ids: set[str] = set()

    def handle_starttag(self, tag, attrs):
        for key, value in attrs:
            if value and (key == "id" or (tag == "a" and key == "name")):
                self.ids.add(value)


def _fetch(url: str) -> tuple[int, set[str]]:
    """The status of ``url`` and, if it is an HTML page, its fragment targets."""
    try:
        with urllib.request.urlopen(url, timeout=30) as r:
            body, kind = r.read(), r.headers.get_content_type()
            status = r.status
    except urllib.error.HTTPError as e:
        return e.code, set()
    ids = _Ids()
    if kind == "text/html":
        ids.feed(body.decode("utf-8", "replace"))
    return status, ids.ids


#: Every ``<img>`` of the page that has not loaded: lazy ones are asked to load first.
_UNLOADED_IMAGES = """async () => {
    const imgs = Array.from(document.images);
    await Promise.all(imgs.map((i) => { i.loading = "eager"; return i.decode().catch(() => {}); }));
    return imgs.filter((i) => !(i.complete && i.naturalWidth > 0)).map((i) => i.src);
}"""


@pytest.mark.slow
@pytest.mark.xdist_group("site")
def test_site_pages_show_their_images_and_their_links_resolve(browser, site):
    pages = _nav_pages()
    assert "" in pages and "getting-started/" in pages, pages
    broken_images, broken_links = [], []
    fetched: dict[str, tuple[int, set[str]]] = {}
    with _serve(site) as base:
        page = browser.new_page()
        try:
            for name in pages:
                response = page.goto(base + name, wait_until="load")
                assert response is not None and response.status == 200, name
                broken_images += [(name, src) for src in page.evaluate(_UNLOADED_IMAGES)]
                hrefs = page.eval_on_selector_all("a[href]", "els => els.map((a) => a.href)")
                for href in sorted(set(hrefs)):
                    if not href.startswith(base):
                        continue
                    target, _, fragment = href.partition("#")
                    if target not in fetched:
                        fetched[target] = _fetch(target)
                    status, ids = fetched[target]
                    if status != 200:
                        broken_links.append((name, href[len(base) :], status))
                    elif fragment and urllib.parse.unquote(fragment) not in ids:
                        broken_links.append((name, href[len(base) :], "no such id"))
        finally:
            page.close()
    assert not (broken_images or broken_links), (
        f"images that did not load (page, src): {broken_images}; "
        f"links within the site that do not resolve (page, link, why): {broken_links}"
    )


# ---- the gain explorer ---------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _explorer_copy(folder: Path) -> Path:
    """A copy of the explorer's notebook with :data:`EXPLORER_PARAMETERS` set in its parameter
    cell."""
    book = json.loads(EXPLORER.read_text())
    for key, value in EXPLORER_PARAMETERS.items():
        hits = 0
        for cell in book["cells"]:
            if cell["cell_type"] != "code":
                continue
            source = "".join(cell["source"])
            source, n = re.subn(rf"^{key} = \S+", f"{key} = {value}", source, flags=re.M)
            cell["source"], hits = source, hits + n
        assert hits == 1, f"{EXPLORER.name}: {hits} assignments of the parameter {key}"
    out = folder / EXPLORER.name
    out.write_text(json.dumps(book))
    return out


def _hooks():
    """The docs build's hooks module (docs/hooks/generate.py)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("docs_hooks", ROOT / "docs/hooks/generate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@contextlib.contextmanager
def _voila(notebook: Path, log: Path) -> Iterator[str]:
    """Voila serving ``notebook`` on a free localhost port; yields its URL, stops it at the end."""
    port = _free_port()
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    env = {
        **os.environ,
        "PYTHONPATH": path,
        # the notebook draws inline (%matplotlib inline) whatever the caller's backend
        "MPLBACKEND": "module://matplotlib_inline.backend_inline",
        # a compilation cache of its own, not the session's
        "JAX_COMPILATION_CACHE_DIR": str(log.parent / "xla-cache"),
        # the docs build's kernel configuration (docs/hooks/generate.py, KERNEL_CONFIG)
        "IPYTHONDIR": str(_hooks().kernel_profile(log.parent / "ipython")),
        # Voila's user files (its notebook-signing key) stay in the test's folder
        "JUPYTER_DATA_DIR": str(log.parent / "jupyter-data"),
        "JUPYTER_RUNTIME_DIR": str(log.parent / "jupyter-runtime"),
    }
    cmd = [
        *(sys.executable, "-m", "voila", str(notebook), "--no-browser", f"--port={port}"),
        *("--Voila.ip=127.0.0.1", "--show_tracebacks=True"),
    ]
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, cwd=notebook.parent, env=env, stdout=out, stderr=out)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, f"voila exited ({proc.returncode}):\n{log.read_text()}"
            assert time.monotonic() < deadline, f"voila did not listen:\n{log.read_text()}"
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        yield f"http://127.0.0.1:{port}/"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


#: The explorer's status line (the numbers, before the timing line) and its figures (the image
#: widgets of the box that holds them, ``explorer-figures``, that show an image) on the page.
_EXPLORER_STATE = """() => {
    const status = Array.from(document.querySelectorAll(".widget-html-content"))
        .map((e) => e.innerHTML).find((h) => h.includes("batch of"));
    const out = document.querySelector(".explorer-figures");
    return [
        status === undefined ? null : status.split("<br>")[0],
        out === null ? [] : Array.from(out.querySelectorAll("img"))
            .filter((i) => i.complete && i.naturalWidth > 0).map((i) => i.src),
    ];
}"""


def _explorer_state(page) -> tuple[str | None, list[str]]:
    """The status line's numbers and a digest of each figure's image."""
    numbers, images = page.evaluate(_EXPLORER_STATE)
    return numbers, [hashlib.sha256(src.encode()).hexdigest()[:16] for src in images]


@pytest.mark.slow
def test_gain_explorer_redraws_its_figure_when_a_gain_slider_moves(browser, tmp_path):
    try:
        import voila  # noqa: F401
    except ImportError:
        pytest.skip("the voila package is not installed (pip install voila)")
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    from auvjax.io.plots import EXPLORER_FIGURES

    notebook = _explorer_copy(tmp_path)
    log = tmp_path / "voila.log"
    with _voila(notebook, log) as url:
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        try:
            # Voila runs every cell before it sends the end of the page
            page.goto(url, wait_until="commit", timeout=PAGE_TIMEOUT_S * 1000)
            figure = page.locator(".explorer-figures", has=page.locator("img")).first
            try:
                figure.wait_for(timeout=PAGE_TIMEOUT_S * 1000)
            except PlaywrightTimeout:
                shown = page.evaluate("document.body ? document.body.innerText : ''")
                pytest.fail(
                    f"the explorer's figure never showed; the page ends:\n{shown[-2000:]}\n"
                    f"Voila's log ends:\n{log.read_text()[-3000:]}"
                )
            try:  # every figure drawn, not only its widget there
                page.wait_for_function(
                    f"(n) => ({_EXPLORER_STATE})()[1].length === n",
                    arg=len(EXPLORER_FIGURES),
                    timeout=REDRAW_TIMEOUT_S * 1000,
                )
            except PlaywrightTimeout:
                pass
            numbers, images = _explorer_state(page)
            assert numbers and len(images) == len(EXPLORER_FIGURES), (numbers, images)
            pixels = figure.screenshot()

            slider = page.locator(".widget-slider").filter(
                has=page.locator("label.widget-label", has_text=re.compile(rf"^{SLIDER}$"))
            )
            readout = slider.locator(".widget-readout")
            value = readout.inner_text()
            handle = slider.locator(".noUi-handle")
            handle.focus()
            for key in SLIDER_KEYS:
                handle.press(key)
            moved = f"{SLIDER} {value} -> {readout.inner_text()}"
            assert readout.inner_text() != value, f"the {SLIDER} slider did not move"
            # the status line is set last, after the figures are shown
            try:
                page.wait_for_function(
                    f"(numbers) => ({_EXPLORER_STATE})()[0] !== numbers",
                    arg=numbers,
                    timeout=REDRAW_TIMEOUT_S * 1000,
                )
            except PlaywrightTimeout:
                pass
            numbers_now, images_now = _explorer_state(page)
            same = [
                what
                for what, unchanged in (
                    (f"numbers ({numbers})", numbers_now == numbers),
                    (f"figure images {images}", images_now == images),
                    ("figure pixels", figure.screenshot() == pixels),
                )
                if unchanged
            ]
            assert not same, f"after the move {moved}, unchanged in {REDRAW_TIMEOUT_S} s: {same}"
        finally:
            page.close()
