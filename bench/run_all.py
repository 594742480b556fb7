"""Every benchmark in one run, and the report: docs/BENCHMARKS.md with its plots in docs/img/.

    python -m bench                  # full: the figures a release quotes (about an hour)
    python -m bench --quick          # a few minutes: every script in its quick mode
    python -m bench --tiny --out D   # seconds: proves every script still runs (the test)
    python -m bench --only engine,drift --quick

Each script (`SCRIPTS`) runs as a process of its own, one after the other (so that no two
measurements share the machine's two cores), with ``--json`` and ``--plots``; what it prints
goes to ``<out>/bench-logs/<script>.log`` (not kept in git), next to its JSON results. A
script that fails to run, or overruns its time bound, is reported as such in the report, with
the tail of its log; the others still run. The
soak runs in its short mode (``--quick``) even in the full run: its full mode is a separate
half-hour job (``python bench/soak.py``).

Exit status: 0 every script ran and every target was met, 2 some target was missed (the
report lists which and by how much), 1 some script failed to run.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.metadata
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _results import Results, Row

ROOT = Path(__file__).resolve().parents[1]

#: name -> (what it measures, extra arguments by mode, time bound in s by mode). The order is
#: the report's: the core first, then the peers, then the service on its own machine.
SCRIPTS: dict[str, tuple[str, dict[str, list[str]], dict[str, float]]] = {
    "engine": ("one observer and the bank against pywynda",
               {}, {"tiny": 60, "quick": 120, "full": 600}),
    "codec": ("decode and encode on the hot path",
              {}, {"tiny": 60, "quick": 120, "full": 600}),
    "compare": ("wynda, pywynda, PySINDy and EW-RLS on identical data",
                {}, {"tiny": 60, "quick": 240, "full": 1800}),
    # (full: its first 25 of 27 runs took 1,650 s here when the bound was 1,800 s, which
    # cut it off; most of it is the false-alarm runs of dc_motor and maglev, dt 0.1 ms: 600,000
    # samples a seed, ≈ 250 s each per detector)
    "drift": ("drift alerts and false alarms",
              {}, {"tiny": 60, "quick": 240, "full": 3600}),
    "scaling": ("cost and throughput against fleet size, batch size and load",
                {}, {"tiny": 90, "quick": 300, "full": 1800}),
    "service": ("the running service against raw Zenoh",
                {}, {"tiny": 90, "quick": 180, "full": 900}),
    "soak": ("a fleet at 100 Hz per plant, short mode",
             {"full": ["--quick"]}, {"tiny": 90, "quick": 150, "full": 300}),
}

PACKAGES = ("numpy", "numba", "eclipse-zenoh", "msgpack", "pydantic", "matplotlib",
            "pywynda", "pysindy", "scikit-learn", "scipy")


@dataclass
class Outcome:
    name: str
    status: int | None  # the script's exit code; None: killed at its time bound
    seconds: float
    results: Results | None
    log_tail: list[str]


def run_script(name: str, mode: str, out: Path, logs: Path) -> Outcome:
    _, extra, bounds = SCRIPTS[name]
    json_path = logs / f"{name}.json"
    json_path.unlink(missing_ok=True)
    args = {"tiny": ["--tiny"], "quick": ["--quick"], "full": []}[mode] + extra.get(mode, [])
    cmd = [sys.executable, str(ROOT / "bench" / f"{name}.py"), *args,
           "--json", str(json_path), "--plots", str(out / "img")]
    log_path = logs / f"{name}.log"
    started = time.monotonic()
    print(f"[bench] {name}: {' '.join(cmd[1:])}", flush=True)
    with log_path.open("w", encoding="utf-8") as log:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        status: int | None
        try:
            status = proc.wait(timeout=bounds[mode])
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 15)  # the script stops its own children on SIGTERM
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, 9)
                proc.wait()
            status = None
    seconds = time.monotonic() - started
    results = Results.load(json_path) if json_path.exists() else None
    tail = log_path.read_text(encoding="utf-8", errors="replace").splitlines()[-15:]
    print(f"[bench] {name}: {_status_text(status, bounds[mode])} in {seconds:.0f} s", flush=True)
    return Outcome(name, status, seconds, results, tail)


def _status_text(status: int | None, bound: float) -> str:
    if status is None:
        return f"killed at its time bound ({bound:.0f} s)"
    return {0: "every target met", 2: "some target missed"}.get(status, f"failed (exit {status})")


# --- the report -----------------------------------------------------------------------------


PROBE_REPEATS = 5


def speed_probe() -> float:
    """Seconds a fixed pure-Python loop takes, the best of PROBE_REPEATS: how fast this machine is
    at the moment of a run. The shared 2-vCPU machines here have measured 1.4–2× apart from
    one day to the next with the same code (bench/codec.py's single-Sample decode 2.36 µs on
    one day, 3.3–3.5 µs on another, and the older code as slow beside it), so two reports'
    figures compare only together with their probes."""
    best = float("inf")
    for _ in range(PROBE_REPEATS):
        began = time.perf_counter()
        total = 0
        for i in range(1_000_000):
            total += i * i
        best = min(best, time.perf_counter() - began)
    return best


def machine(probes: tuple[float, float] | None = None) -> list[tuple[str, str]]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    rows = [("CPU", f"{cpu}, {os.cpu_count()} logical cores"),
            ("OS", f"{platform.system()} {platform.release()}"),
            ("Python", platform.python_version())]
    try:
        mem = next(line for line in Path("/proc/meminfo").read_text().splitlines()
                   if line.startswith("MemTotal"))
        rows.insert(1, ("memory", f"{int(mem.split()[1]) / 2**20:.1f} GiB"))
    except (OSError, StopIteration):
        pass
    versions = []
    for package in PACKAGES:
        try:
            versions.append(f"{package} {importlib.metadata.version(package)}")
        except importlib.metadata.PackageNotFoundError:
            versions.append(f"{package} (not installed)")
    rows.append(("packages", ", ".join(versions)))
    try:
        commit = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT,
                                capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    rows.append(("wynda", commit or "(not a git checkout)"))
    if probes is not None:
        rows.append(("speed probe", f"{probes[0] * 1e3:.0f} ms before the scripts, "
                     f"{probes[1] * 1e3:.0f} ms after (`run_all.speed_probe`: a fixed "
                     f"pure-Python loop, best of {PROBE_REPEATS}; lower is faster)"))
    return rows


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ") or " "


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return lines


def _verdict(row: Row) -> str:
    if row.verdict == "FAIL":
        by = row.missed_by()
        return f"**missed**{f' ({by})' if by else ''}"
    return "met" if row.verdict == "pass" else ""


def render(outcomes: list[Outcome], mode: str, command: str, total_s: float,
           probes: tuple[float, float] | None = None) -> str:
    when = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines = ["# wynda benchmarks", "",
             f"Generated by `{command}` ({mode} mode) on {when}, in {total_s / 60:.1f} min. "
             "Regenerate with the same command; every figure below comes from that one run, "
             "each script in a process of its own, one after the other. "
             "What each script measures and how is in its docstring (`bench/<script>.py`).", ""]
    if mode != "full":
        lines += [f"> {mode.capitalize()} mode: smaller fleets, fewer repeats and shorter runs "
                  "than the full run, so timings are noisier and the targets are checked on "
                  "smaller loads; `python -m bench` gives the figures a release quotes.", ""]
    lines += ["## Machine and versions", "", *_table(["", ""], [list(r) for r in machine(probes)]),
              ""]

    targeted = [(o.name, s.title, r) for o in outcomes if o.results
                for s in o.results.sections for r in s.rows if r.verdict]
    missed = [t for t in targeted if t[2].verdict == "FAIL"]
    broken = [o for o in outcomes if o.status not in (0, 2) or o.results is None]
    lines += ["## Targets", "",
              f"{len(targeted) - len(missed)} of {len(targeted)} targeted figures meet their "
              f"target" + (f"; **{len(missed)} do not**:" if missed else "."), ""]
    if missed:
        lines += _table(["script", "figure", "measured", "target", "by how much"],
                        [[name, f"{title}: {r.figure}",
                          r.wynda + (f" (ratio {r.ratio})" if r.ratio else ""), r.target,
                          r.missed_by() or "see the measured value"]
                         for name, title, r in missed])
        lines.append("")
    for o in broken:
        lines += [f"**{o.name} did not complete** "
                  f"({_status_text(o.status, SCRIPTS[o.name][2][mode])}); the last lines of "
                  "its output:", "", "```", *o.log_tail, "```", ""]

    lines += ["## Scripts", "",
              *_table(["script", "what", "command", "time", "outcome"],
                      [[o.name, SCRIPTS[o.name][0],
                        f"`{o.results.command}`" if o.results else "",
                        f"{o.seconds:.0f} s", _status_text(o.status, SCRIPTS[o.name][2][mode])]
                       for o in outcomes]), ""]
    for o in outcomes:
        if o.results is None:
            continue
        r = o.results
        lines += [f"## {r.title}", "", f"`{r.command}` — {r.elapsed_s:.0f} s. {r.how}", ""]
        for section in r.sections:
            lines += [f"### {section.title}", ""]
            has_ratio = any(row.ratio for row in section.rows)
            has_target = any(row.target for row in section.rows)
            header = ["figure", section.column, *section.peers]
            header += ["ratio"] * has_ratio + ["target", ""] * has_target
            body = []
            for row in section.rows:
                cells = [row.figure, row.wynda, *(row.peers.get(p, "—") for p in section.peers)]
                cells += [row.ratio] * has_ratio + [row.target, _verdict(row)] * has_target
                body.append(cells)
            lines += [*_table(header, body), ""]
        lines += [f"- {note}" for note in r.notes]
        if r.notes:
            lines.append("")
        lines += [f"![{plot}](img/{plot})" for plot in r.plots]
        if r.plots:
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    mode_group = parser.add_mutually_exclusive_group()
    mode_group.add_argument("--quick", action="store_true", help="a few minutes in all")
    mode_group.add_argument("--tiny", action="store_true",
                            help="seconds per script, only to check that each still runs "
                                 "(needs --out: tiny figures do not belong in docs/)")
    parser.add_argument("--out", type=Path, default=None,
                        help="where BENCHMARKS.md and img/ go (default: docs/)")
    parser.add_argument("--only", default="", help="comma-separated scripts (default all: "
                        + ", ".join(SCRIPTS) + ")")
    args = parser.parse_args(argv)
    mode = "tiny" if args.tiny else ("quick" if args.quick else "full")
    if mode == "tiny" and args.out is None:
        parser.error("--tiny needs --out: its figures are not for docs/BENCHMARKS.md")
    names = [n.strip() for n in args.only.split(",") if n.strip()] or list(SCRIPTS)
    unknown = [n for n in names if n not in SCRIPTS]
    if unknown:
        parser.error(f"unknown script(s) {', '.join(unknown)}; choose from {', '.join(SCRIPTS)}")
    out: Path = args.out or ROOT / "docs"
    logs = out / "bench-logs"
    logs.mkdir(parents=True, exist_ok=True)
    (out / "img").mkdir(exist_ok=True)
    command = " ".join(["python -m bench", *(argv if argv is not None else sys.argv[1:])])

    before = speed_probe()
    print(f"[bench] speed probe: {before * 1e3:.0f} ms", flush=True)
    started = time.monotonic()
    outcomes = [run_script(name, mode, out, logs) for name in names]
    total = time.monotonic() - started
    after = speed_probe()
    print(f"[bench] speed probe: {after * 1e3:.0f} ms", flush=True)
    report = out / "BENCHMARKS.md"
    report.write_text(render(outcomes, mode, command, total, (before, after)),
                      encoding="utf-8")
    print(f"[bench] wrote {report} in {total / 60:.1f} min", flush=True)
    if any(o.status not in (0, 2) or o.results is None for o in outcomes):
        return 1
    return 2 if any(o.results and o.results.failed for o in outcomes) else 0


if __name__ == "__main__":
    raise SystemExit(main())
