"""`python -m bench`: the report generator, and a tiny run of every benchmark so none can rot.

The tiny run is the real thing at toy sizes: every script runs as its own process (the service
benchmarks start real services and devices on loopback, stopped by their PIDs), writes its
JSON results and plots, and the report is rendered from them. It asserts that everything ran
and is reported, not the figures (a tiny run's timings are meaningless; the benchmarks' own
full runs are where targets are judged).
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

# The product's package first: once bench/ leads sys.path (run_all puts it there),
# bench/service.py would shadow it for every test module collected after this one.
import service  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from _results import Results  # noqa: E402
from run_all import SCRIPTS, Outcome, render  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _results() -> Results:
    r = Results("engine", "Engine", "python bench/engine.py", how="median of 3")
    s = r.section("time per step", ["pywynda"])
    s.row("step (2, 6)", "10 µs", peers={"pywynda": "80 µs"}, ratio="0.125", target="≤ 0.35",
          ok=True, value=10e-6, limit=28e-6)
    s.row("bank step", "4 ms", peers={"pywynda": "100 ms"}, ratio="0.04", target="≤ 0.02",
          ok=False, value=4e-3, limit=2e-3)
    s.row("rate", "500k/s", target="≥ 1M/s", ok=False, value=5e5, limit=1e6, sense="min")
    s.row("plain", "3")
    return r


def test_results_round_trip_through_json(tmp_path: Path) -> None:
    r = _results()
    r.section("empty")
    r.notes.append("a note")
    r.save(tmp_path / "r.json")
    json.loads((tmp_path / "r.json").read_text(encoding="utf-8"))  # plain JSON
    assert Results.load(tmp_path / "r.json") == r


def test_non_finite_values_become_null_and_bad_verdicts_are_refused() -> None:
    r = Results("x", "x", "x")
    row = r.section("s").row("f", "nan", value=float("nan"))
    assert row.value is None
    with pytest.raises(ValueError, match="verdict"):
        type(row)("f", "1", verdict="ok")


def test_report_says_which_targets_are_missed_and_by_how_much() -> None:
    outcome = Outcome("engine", 2, 3.0, _results(), [])
    text = render([outcome], "quick", "python -m bench --quick", 3.0)
    assert "1 of 3 targeted figures meet their target; **2 do not**" in text
    assert "2.00× the maximum" in text  # 4 ms against at most 2 ms
    assert "50% of the minimum" in text  # 500k/s against at least 1M/s
    assert "| step (2, 6) | 10 µs | 80 µs | 0.125 | ≤ 0.35 | met |" in text
    assert "Quick mode" in text
    assert "## Machine and versions" in text
    assert "speed probe" not in text  # (none was passed)
    probed = render([outcome], "quick", "python -m bench --quick", 3.0, (0.0514, 0.0626))
    assert "| speed probe | 51 ms before the scripts, 63 ms after" in probed


def test_report_names_a_script_that_did_not_complete() -> None:
    broken = Outcome("service", None, 90.0, None, ["Traceback (most recent call last):",
                                                    "BenchError: the service did not start"])
    text = render([Outcome("engine", 0, 1.0, _results(), []), broken], "full",
                  "python -m bench", 91.0)
    assert "**service did not complete** (killed at its time bound" in text
    assert "BenchError: the service did not start" in text


def test_latency_row_is_the_phase_of_median_p99() -> None:
    from _service_procs import Latency

    # bench/service.py by its path (the name `service` is the product's package); its own
    # sys.path entries are undone, and it is registered while it runs for its dataclasses.
    spec = importlib.util.spec_from_file_location("bench_service", ROOT / "bench" / "service.py")
    assert spec is not None
    assert spec.loader is not None
    service_bench = importlib.util.module_from_spec(spec)
    saved_path = list(sys.path)
    sys.modules["bench_service"] = service_bench
    try:
        spec.loader.exec_module(service_bench)
    finally:
        sys.path[:] = saved_path
        del sys.modules["bench_service"]

    def phase(p99: float | None) -> Latency:
        summary = {"used": 0} if p99 is None else {"p50": 1.0, "p99": p99, "max": p99 + 1.0}
        return Latency(asked=1e4, sent_rate=1e4, seconds=10.0, backlog=0, summary=summary,
                       published=0, dropped=0, rejected=0, gaps=0, settled=True)

    phases = [phase(21.7), phase(8.4), phase(None), phase(12.5)]
    typical = service_bench._typical(phases)
    assert typical is phases[3]  # 8.4, 12.5, 21.7: the middle one; the empty phase left out
    assert service_bench._typical([phase(None)]) is None
    assert service_bench._typical([]) is None
    figures = service_bench._latency_figures(typical, phases)
    assert figures == "p50 1.00 ms, p99 12.50 ms (phases 21.70, 8.40, 12.50), max 13.5 ms"
    assert "phases" not in service_bench._latency_figures(phases[1], phases[1:2])


def test_tiny_mode_needs_an_explicit_output_directory() -> None:
    proc = subprocess.run([sys.executable, "-m", "bench", "--tiny"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "--tiny needs --out" in proc.stderr


def test_tiny_run_of_every_benchmark_writes_the_report(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "bench", "--tiny", "--out", str(tmp_path)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        pytest.fail(f"python -m bench --tiny did not finish in 600 s:\n{out[-3000:]}")
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-2000:]}"
                     for p in sorted((tmp_path / "bench-logs").glob("*.log")))
    # 0: every target met; 2: some missed (normal at toy sizes); 1: a script failed to run.
    assert proc.returncode in (0, 2), f"{out}\n{logs}"
    report = (tmp_path / "BENCHMARKS.md").read_text(encoding="utf-8")
    assert "did not complete" not in report
    for name in SCRIPTS:
        results = Results.load(tmp_path / "bench-logs" / f"{name}.json")
        assert results.bench == name
        assert f"## {results.title}" in report
        rows = [r for s in results.sections for r in s.rows]
        assert rows, f"{name} reported no figures"
        assert any(r.value is not None for r in rows), f"{name} has no numeric figure"
        for plot in results.plots:
            assert f"](img/{plot})" in report
            assert (tmp_path / "img" / plot).read_bytes()[:8] == PNG_MAGIC
    expected = {"compare", "scaling"}  # the scripts whose point is a picture
    plotted = {name for name in SCRIPTS
               if Results.load(tmp_path / "bench-logs" / f"{name}.json").plots}
    assert expected <= plotted


def test_routing_benchmark_measures_both_key_layouts() -> None:
    """bench/routing.py (the figures behind the key space, docs/ARCHITECTURE.md) at toy size:
    one row per device kind, a CPU figure per layout and their ratio."""
    proc = subprocess.run([sys.executable, "bench/routing.py", "--tiny"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = [line for line in proc.stdout.splitlines()
            if line.startswith(("no device", "declared", "advanced"))]
    assert len(rows) == 3, proc.stdout
    for row in rows:
        previous, current, ratio = (float(x) for x in row.split()[-3:])
        assert previous > 0.0
        assert current > 0.0
        assert ratio == pytest.approx(current / previous, abs=0.01)


def _burn(cpu_s: float) -> None:
    """Spend `cpu_s` of this thread's CPU time, however long that takes."""
    import time

    spent = time.thread_time()
    while time.thread_time() - spent < cpu_s:
        pass


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads /proc")
def test_cpu_watch_tells_python_threads_from_the_others() -> None:
    """The latency phases' CPU figures: a thread named after the program counts as a Python
    thread's CPU, a thread with a name of its own (Zenoh's rx-0, tx-0, …) as another's."""
    import ctypes
    import ctypes.util
    import threading
    import time

    from _service_procs import CPUWatch, _cpu_ticks

    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")

    burnt, measured = threading.Event(), threading.Event()

    def other() -> None:
        libc.prctl(15, b"rx-test")  # PR_SET_NAME: the name /proc shows for this thread
        _burn(0.3)
        burnt.set()
        measured.wait(60.0)  # alive until read: an ended thread counts as a Python one

    tick = os.sysconf("SC_CLK_TCK")
    before = _cpu_ticks(os.getpid())
    watch = CPUWatch({"this": os.getpid()})
    watch.start()
    began = time.monotonic()
    _burn(0.3)
    thread = threading.Thread(target=other)
    thread.start()
    assert burnt.wait(60.0)
    used = watch.stop()["this"]
    wall = time.monotonic() - began
    after = _cpu_ticks(os.getpid())
    measured.set()
    thread.join()
    assert before is not None
    assert after is not None
    assert after[0] - before[0] >= 0.25 * tick  # the 0.3 s burnt here, at the ticks' grain
    assert after[1] - before[1] >= 0.25 * tick  # and the other thread's
    assert used.python * wall >= 0.25  # the same, as cores over the span
    assert used.other * wall >= 0.25
    assert used.total <= (os.cpu_count() or 1) + 0.1
    assert _cpu_ticks(2**22 + 12345) is None  # no such process
