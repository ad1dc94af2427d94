"""The command line's persistent compilation cache: where it goes, how it is moved or disabled,
and that a second process loads what the first compiled instead of compiling it again."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from auvjax.cli import cache


def test_the_folder_follows_the_environment(tmp_path):
    home = {"XDG_CACHE_HOME": str(tmp_path / "xdg")}
    assert cache.chosen_dir(home) == tmp_path / "xdg" / "auvjax" / "xla"
    assert cache.chosen_dir({**home, cache.ENV: str(tmp_path / "mine")}) == tmp_path / "mine"
    for off in ("off", "OFF", "0", "", " no "):
        assert cache.chosen_dir({**home, cache.ENV: off}) is None, off
    # JAX's own variable: JAX decides, even over ours
    assert cache.chosen_dir({**home, cache.ENV: "x", "JAX_COMPILATION_CACHE_DIR": "y"}) is None
    assert cache.default_dir({}) == Path.home() / ".cache" / "auvjax" / "xla"


def test_a_folder_that_cannot_be_made_turns_the_cache_off(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cache.configure({cache.ENV: str(blocker / "sub")}) is None
    err = capsys.readouterr().err
    assert "compilation cache off" in err and cache.ENV in err


def test_clear_deletes_the_entries_and_the_traced_programs_and_nothing_else(tmp_path):
    (tmp_path / "a").write_bytes(b"12345")
    (tmp_path / cache.TRACED).mkdir()
    (tmp_path / cache.TRACED / "p.jaxexport").write_bytes(b"123")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "kept").write_text("x")
    assert cache.size(tmp_path) == (2, 8)
    assert cache.clear(tmp_path) == (2, 8)
    assert cache.size(tmp_path) == (0, 0) and (tmp_path / "sub" / "kept").exists()


def test_the_bench_times_compilation_without_the_cache():
    from auvjax.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["bench", "--quick"]).compile_cache is False
    assert getattr(parser.parse_args(["montecarlo", "--out", "x"]), "compile_cache", True)


def _auvjax(args, env, cwd):
    script = Path(sys.executable).with_name("auvjax")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "auvjax.cli"]
    return subprocess.run(cmd + args, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_a_second_process_compiles_nothing_new(tmp_path):
    """The console command writes its programs to AUVJAX_CACHE_DIR; a second identical run finds
    every one of them (no new entry: each program it builds hits) and gives the same summary;
    with the cache off nothing is written."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    folder = tmp_path / "cache"
    env[cache.ENV] = str(folder)
    args = [
        "montecarlo",
        "--n",
        "16",
        "--seed",
        "2",
        "--set",
        "sim.t_final=2.0",
        "--quiet",
        "--no-figures",
    ]
    first = _auvjax(args + ["--out", "one"], env, tmp_path)
    assert first.returncode == 0, first.stderr
    entries = sorted(p.name for p in folder.iterdir())
    assert len(entries) >= 3, entries
    second = _auvjax(args + ["--out", "two"], env, tmp_path)
    assert second.returncode == 0, second.stderr
    assert sorted(p.name for p in folder.iterdir()) == entries
    with (
        np.load(tmp_path / "one" / "montecarlo.npz") as a,
        np.load(tmp_path / "two" / "montecarlo.npz") as b,
    ):
        assert sorted(a.files) == sorted(b.files)
        for key in set(a.files) - {"metadata"}:  # the same executables: bit for bit
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    env[cache.ENV] = "off"
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    third = _auvjax(args + ["--out", "three"], env, tmp_path)
    assert third.returncode == 0, third.stderr
    assert not (tmp_path / "xdg" / "auvjax").exists()
