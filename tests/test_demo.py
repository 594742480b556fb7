"""`wynda demo` end to end, as a user runs it: the console command in a child process (real
service on a free loopback port, real SQLite in a temporary directory, the simulated fleet),
with a shortened duration. The child is waited for and, on a timeout, killed by its PID."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
from matplotlib import image

ACCURATE = ("lorenz", "lotka_volterra", "van_der_pol", "maglev")  # within 1 % (the issue)


def run_demo(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    process = subprocess.Popen(
        # 8 s of wall time for the fleet's 20 s of plant time (2.5× real time; the drifting
        # plants have 5 s of data): the drift comes at 2.5 s of plant time and its "cleared"
        # 1.2-1.4 s later (3.73 and 3.90 s, seen in repeated runs here). How
        # much later depends on how the device batches fell into micro-batches (a detector's
        # action applies after the micro-batch of its alarm), so on the machine's load: with
        # 5 s, one fresh-clone CI run saw one plant's "cleared" miss the end of its data.
        [sys.executable, "-m", "wynda", "demo", "--duration", "8", "--out",
         str(tmp_path / "out"), *args],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "COLUMNS": "200"})
    try:
        out, err = process.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.kill(process.pid, signal.SIGKILL)
        process.communicate()
        raise
    return subprocess.CompletedProcess(process.args, process.returncode, out, err)


def table_rows(stdout: str) -> list[list[str]]:
    """The rows of the printed "true vs identified" table (system, term, …, worst %)."""
    rows = []
    for line in stdout.splitlines():
        cells = line.split()
        if len(cells) >= 9 and cells[-1] == "%" and cells[-3] == "%":
            rows.append(cells)
    return rows


def test_the_demo_identifies_the_fleet_reports_the_drift_and_draws(tmp_path: Path) -> None:
    result = run_demo(tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    rows = table_rows(result.stdout)
    systems = {row[0] for row in rows}
    assert {"msd", "lorenz", "rossler", "lotka_volterra", "van_der_pol", "dc_motor", "maglev",
            "drifting_msd"} <= systems, result.stdout
    for row in rows:
        if row[0] in ACCURATE:
            worst = float(row[-2])
            assert worst < 1.0, f"{row[0]} {row[1]}: {worst} % (worst in the fleet)"
    # The drift alert, for the drifting plant, naming the stiffness term.
    alerts = re.findall(r"drift alert: (\S+) at t = ([0-9.]+) s.*changed: (\S+?)[;,]",
                        result.stdout)
    assert alerts, result.stdout[-2000:]
    # Exactly one alert per drifting plant (two per system by default), none elsewhere.
    assert sorted(plant for plant, _, _ in alerts) == ["drifting-msd-000", "drifting-msd-001"]
    assert all(term.startswith("x2':") for _, _, term in alerts)  # the spring's equation
    assert all(2.5 <= float(t) <= 2.6 for _, t, _ in alerts)  # within 100 ms of the change
    # Each alert is followed by its "cleared", once k̂ has settled near the new stiffness.
    cleared = re.findall(r"drift cleared: (\S+) at t = [0-9.]+ s; x2':x1 ([-0-9.]+) → ([-0-9.]+)",
                         result.stdout)
    assert sorted(plant for plant, _, _ in cleared) == ["drifting-msd-000", "drifting-msd-001"], \
        result.stdout[-3000:]
    assert all(float(now) > -50.0 and float(before) < -70.0 for _, before, now in cleared)
    # The plots: three non-trivial PNG images.
    for name in ("convergence.png", "drift.png", "throughput.png"):
        path = tmp_path / "out" / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert path.stat().st_size > 20_000, name
        pixels = image.imread(path)
        assert pixels.shape[0] > 300
        assert pixels.shape[1] > 600
        assert float(np.std(pixels)) > 0.05, name
    # Nothing left behind but the plots: the store was a temporary directory.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
