"""numba's on-disk cache and the functions a compiled function calls in other modules
(`service._singles.flush_if_changed`): after a callee's module changes, the caller must not run
the old callee from its cache."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

from service import _singles
from service._singles import flush_if_changed

ROOT = Path(__file__).resolve().parents[1]

_CALLEE = """
import numba as nb

@nb.njit(cache=True)
def value():
    return {value}
"""

_CALLER = """
import numba as nb

import callee
from service._singles import flush_if_changed

@nb.njit(cache=True)
def call():
    return callee.value()

if {guarded}:
    flush_if_changed((call,), (callee.__file__,), "caller.depends")
"""


def _run_caller(folder: Path) -> str:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join((str(folder), str(ROOT))))
    done = subprocess.run([sys.executable, "-c", "import caller; print(caller.call())"],
                          cwd=folder, env=env, capture_output=True, text=True, timeout=120,
                          check=True)
    return done.stdout.strip()


def _caller_after_the_callee_changed(folder: Path, *, guarded: bool) -> str:
    folder.mkdir()
    (folder / "callee.py").write_text(_CALLEE.format(value=1))
    (folder / "caller.py").write_text(_CALLER.format(guarded=guarded))
    assert _run_caller(folder) == "1"  # compiled and cached
    assert _run_caller(folder) == "1"  # from the cache
    callee = folder / "callee.py"
    callee.write_text(_CALLEE.format(value=2))  # an update that leaves caller.py as it was
    stat = callee.stat()
    os.utime(callee, ns=(stat.st_atime_ns, stat.st_mtime_ns + 2_000_000_000))
    return _run_caller(folder)


def test_a_caller_runs_the_changed_callee(tmp_path: Path) -> None:
    assert _caller_after_the_callee_changed(tmp_path / "guarded", guarded=True) == "2"


def test_without_the_guard_numba_runs_the_stale_callee(tmp_path: Path) -> None:
    """What the guard is for: numba alone keeps the caller's cached copy of the old callee."""
    assert _caller_after_the_callee_changed(tmp_path / "plain", guarded=False) == "1"


def test_flushes_only_when_a_source_changed(tmp_path: Path) -> None:
    flushed: list[str] = []

    class FakeCache:
        cache_path = str(tmp_path)

        def __init__(self, name: str) -> None:
            self.name = name

        def flush(self) -> None:
            flushed.append(self.name)

    source = tmp_path / "kernel.py"
    source.write_text("x = 1\n")
    dispatchers = [SimpleNamespace(_cache=FakeCache("a")), SimpleNamespace(_cache=FakeCache("b"))]
    assert flush_if_changed(dispatchers, [source], "t.depends")  # no stamp yet
    assert flushed == ["a", "b"]
    assert (tmp_path / "t.depends").exists()
    assert not flush_if_changed(dispatchers, [source], "t.depends")
    assert flushed == ["a", "b"]
    source.write_text("x = 2\n")
    assert flush_if_changed(dispatchers, [source], "t.depends")
    assert flushed == ["a", "b", "a", "b"]


def test_the_service_kernels_are_guarded() -> None:
    stamp = Path(_singles.step_singles._cache.cache_path) / "_singles.depends"
    assert stamp.exists()
    assert not flush_if_changed((_singles.step_singles, _singles._decode_rows),
                                (_singles._kernel.__file__, _singles._drift.__file__,
                                 _singles._layout.__file__), "_singles.depends")

