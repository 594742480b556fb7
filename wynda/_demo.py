"""``wynda demo``: the whole product in one command, on one machine.

    embedded service (router on a free 127.0.0.1 port, SQLite in a temporary directory)
        ▲ samples (AdvancedPublishers)          │ params, alerts
    WyndaClient ◀───────────────────────────────┘
        ▲
    simulated fleet: every benchmark system, plus the drifting mass-spring-damper

The fleet streams in real time scaled so that the longest run (Rössler and Lotka–Volterra,
20 s of plant time) takes ``--duration`` seconds of wall time; every plant sends its own
trajectory at its own rate. Then the demo prints true vs identified parameters, the drift
alert(s), and writes the plots. Everything it started (the service, its port, the temporary
data directory) is stopped and removed before it returns, also on Ctrl-C.

This module is where the client and the service meet (see docs/ARCHITECTURE.md): the demo is
an application of both, and neither package imports the other.
"""

from __future__ import annotations

import argparse
import logging
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from client import WyndaClient
from client.simulate import SimulatedPlant, Streamer, simulated_fleet
from client.systems import SYSTEMS
from schemas.messages import DriftAlert, ModelSnapshot
from wynda._commands import register_fresh
from wynda._output import as_json, console, print_json, print_table, progress

if TYPE_CHECKING:
    from client.plots import Recording

__all__ = ["DemoResult", "ParameterRow", "add_demo", "run_demo"]

log = logging.getLogger("wynda.demo")

DRIFTING: Final = "drifting_msd"
DEFAULT_DURATION_S: Final = 20.0
SETTLE_TIMEOUT_S: Final = 60.0  # the service applies what was sent within this long


@dataclass(frozen=True)
class ParameterRow:
    """One identified parameter of one system, against the truth."""

    system: str
    plant_id: str
    term: str
    true: float
    estimate: float
    std: float
    rel_error: float
    worst_rel_error: float  # the largest relative error of this term across the system's plants


@dataclass
class DemoResult:
    rows: list[ParameterRow]
    alerts: list[DriftAlert]
    files: list[Path]
    samples: int
    plants: int
    elapsed_s: float
    drifting: list[str] = field(default_factory=list)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _fleet(per_system: int, seed: int) -> list[SimulatedPlant]:
    plants: list[SimulatedPlant] = []
    for index, name in enumerate(SYSTEMS):
        plants += simulated_fleet(name, per_system, seed=seed + index)
    return plants


def _truth(plant: SimulatedPlant) -> np.ndarray:
    """What the model should have at the end: θ after the drift for a drifting plant."""
    after = plant.theta_after
    return np.asarray(plant.theta if after is None else after)


def _rows(plants: Sequence[SimulatedPlant], models: dict[str, ModelSnapshot]
          ) -> list[ParameterRow]:
    """One row per nonzero true term of each system's first plant; the worst relative error
    of that term over all plants of the system."""
    by_system: dict[str, list[SimulatedPlant]] = {}
    for plant in plants:
        by_system.setdefault(plant.system_name, []).append(plant)
    rows = []
    for system, members in by_system.items():
        first = members[0]
        truth = _truth(first)
        terms = np.flatnonzero(truth != 0.0)  # a system's terms are nonzero in every plant
        errors = np.array([np.abs(models[p.plant_id].theta - _truth(p))[terms]
                           / np.abs(_truth(p)[terms]) for p in members])
        model = models[first.plant_id]
        for column, j in enumerate(terms.tolist()):
            rows.append(ParameterRow(
                system=system, plant_id=first.plant_id, term=first.term_names[j],
                true=float(truth[j]), estimate=float(model.theta[j]),
                std=float(model.theta_std[j]),
                rel_error=float(abs(model.theta[j] - truth[j]) / abs(truth[j])),
                worst_rel_error=float(errors[:, column].max())))
    return rows


class _Throughput:
    """Samples applied per second, sampled from the service's counters in a thread."""

    def __init__(self, read: Any, period: float = 0.5) -> None:
        self.times: list[float] = []
        self.applied: list[int] = []
        self._read, self._period = read, period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="wynda-demo-stats", daemon=True)

    def __enter__(self) -> _Throughput:
        self._start = time.monotonic()
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while True:
            self.times.append(time.monotonic() - self._start)
            self.applied.append(int(self._read()))
            if self._stop.wait(self._period):
                return

    def rates(self) -> tuple[np.ndarray, np.ndarray]:
        t, n = np.asarray(self.times), np.asarray(self.applied, dtype=np.float64)
        if t.size < 2:
            return np.zeros(1), np.zeros(1)
        return t[1:], np.diff(n) / np.diff(t)


def run_demo(*, out_dir: Path, duration_s: float = DEFAULT_DURATION_S,
             per_system: int = 2, seed: int = 0, data_dir: Path | None = None,
             show_progress: bool = True) -> DemoResult:
    """Run the demo and write its plots to `out_dir`; see the module docstring."""
    from service import ServiceSettings, WyndaService  # the service's runtime, only here

    out_dir.mkdir(parents=True, exist_ok=True)
    plants = _fleet(per_system, seed)
    horizon = max(plant.duration_s for plant in plants)
    streamer = Streamer(plants, batch=50, speed=horizon / duration_s)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with tempfile.TemporaryDirectory(prefix="wynda-demo-") as scratch:
        settings = ServiceSettings(listen=[endpoint], data_dir=data_dir or Path(scratch),
                                   log_level="WARNING", stats_interval_s=3600.0)
        from client.plots import Recording  # matplotlib: only when the demo runs

        recording = Recording()
        started = time.monotonic()
        with WyndaService(settings) as service, WyndaClient(endpoint, timeout=10.0) as client:
            client.wait_for_service()
            for plant in plants:
                register_fresh(client, plant)
            client.subscribe_params("*", recording.add_param)
            client.subscribe_alerts("*", recording.add_alert)
            time.sleep(0.3)  # let the subscriptions reach the router before data flows
            with _Throughput(lambda: service.counters.applied) as meter:
                if show_progress:
                    with progress(f"streaming {len(plants)} plants", streamer.total_samples
                                  ) as update:
                        report = streamer.run(client, realtime=True,
                                              progress=lambda sent, _total: update(sent))
                else:
                    report = streamer.run(client, realtime=True)
                models = _settled(client, plants)
            time.sleep(0.3)  # the last updates and alerts are in flight
        elapsed = time.monotonic() - started
    rows = _rows(plants, models)
    drifting = [p for p in plants if p.t_change is not None]
    files = _plots(out_dir, plants, drifting, recording, meter)
    alerts = [alert for pid in recording.plant_ids for alert in recording.alerts(pid)]
    return DemoResult(rows=rows, alerts=alerts, files=files, samples=report.samples,
                      plants=len(plants), elapsed_s=elapsed,
                      drifting=[p.plant_id for p in drifting])


def _settled(client: WyndaClient, plants: Sequence[SimulatedPlant]) -> dict[str, ModelSnapshot]:
    """Every plant's model once the service has applied all it was sent (bounded wait)."""
    deadline = time.monotonic() + SETTLE_TIMEOUT_S
    return {plant.plant_id: client.wait_applied(
        plant.plant_id, timeout=max(deadline - time.monotonic(), 1.0)) for plant in plants}


def _plots(out_dir: Path, plants: Sequence[SimulatedPlant], drifting: Sequence[SimulatedPlant],
           recording: Recording, meter: _Throughput) -> list[Path]:
    from client.plots import plot_convergence, plot_drift, plot_throughput

    firsts: dict[str, SimulatedPlant] = {}
    for plant in plants:
        firsts.setdefault(plant.system_name, plant)
    files = [plot_convergence(
        recording, {p.plant_id: p.theta for p in firsts.values() if p.t_change is None},
        out_dir / "convergence.png", {p.plant_id: p.term_names for p in firsts.values()},
        title="parameter convergence (θ̂ ± 2σ; truth dashed)")]
    for plant in drifting[:1]:
        after = plant.theta_after
        assert after is not None
        assert plant.t_change is not None
        j = int(np.argmax(np.abs(after - plant.theta)))  # the term that drifts most
        files.append(plot_drift(recording, plant.plant_id, plant.theta, after,
                                plant.t_change, None, out_dir / "drift.png", term=j,
                                term_names=plant.term_names))
    times, rates = meter.rates()
    files.append(plot_throughput(times, rates, out_dir / "throughput.png",
                                 title="fleet throughput (samples applied per second)"))
    return files


# --- the command --------------------------------------------------------------------------------


def add_demo(commands: Any) -> None:
    cmd = commands.add_parser(
        "demo", help="run the whole thing: service, simulated fleet, table and plots",
        description="Start an embedded service on a free loopback port, stream a simulated "
                    "fleet of every benchmark system plus a drifting mass-spring-damper, then "
                    "print true vs identified parameters and the drift alerts, and write "
                    "PNG plots.")
    cmd.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, metavar="S",
                     help=f"wall-clock seconds of streaming (default {DEFAULT_DURATION_S:g}; "
                          "the plant time is the same, only faster)")
    cmd.add_argument("--plants-per-system", type=int, default=2, metavar="N",
                     help="plants of each system, each with its own parameters (default 2)")
    cmd.add_argument("--seed", type=int, default=0, help="fixes parameters and noise")
    cmd.add_argument("--out", type=Path, default=Path("wynda-demo"), metavar="DIR",
                     help="where the PNG plots go (default ./wynda-demo)")
    cmd.add_argument("--data-dir", type=Path, metavar="DIR",
                     help="keep the service's SQLite store here (default: a temporary "
                          "directory, removed at the end)")
    cmd.add_argument("--json", action="store_true", help="print the results as JSON")
    cmd.set_defaults(run=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    if not (0.5 <= args.duration <= 3600):
        print("wynda: error: --duration: expected seconds in [0.5, 3600]", file=sys.stderr)
        return 2
    if not (1 <= args.plants_per_system <= 1000):
        print("wynda: error: --plants-per-system: expected 1 … 1000", file=sys.stderr)
        return 2
    logging.basicConfig(level="WARNING", stream=sys.stderr)
    result = run_demo(out_dir=args.out, duration_s=args.duration,
                      per_system=args.plants_per_system, seed=args.seed,
                      data_dir=args.data_dir, show_progress=not args.json)
    if args.json:
        print_json({
            "plants": result.plants, "samples": result.samples,
            "elapsed_s": result.elapsed_s,
            "parameters": [row.__dict__ for row in result.rows],
            "alerts": [as_json(alert) for alert in result.alerts],
            "drifting": result.drifting,
            "files": [str(path) for path in result.files],
        })
        return 0
    _print_result(result)
    return 0


def _print_result(result: DemoResult) -> None:
    out = console()
    print_table(
        f"true vs identified ({result.plants} plants, {result.samples:,} samples in "
        f"{result.elapsed_s:.1f} s)",
        ["system", "term", "true", "identified", "± σ", "rel. error", "worst in fleet"],
        [(row.system, row.term, f"{row.true:.6g}", f"{row.estimate:.6g}", f"{row.std:.3g}",
          f"{100 * row.rel_error:.3f} %", f"{100 * row.worst_rel_error:.3f} %")
         for row in result.rows],
        right=("true", "identified", "± σ", "rel. error", "worst in fleet"))
    out.print()
    raised = [a for a in result.alerts if not a.cleared]
    if not raised:
        out.print("drift: no alert was raised")
    for alert in raised:
        change = "" if alert.change_t is None else f" (change estimated at t = " \
                                                   f"{alert.change_t:.3f} s)"
        terms = ", ".join(c.term for c in alert.changes) or "-"
        out.print(f"drift alert: {alert.plant_id} at t = {alert.t:.3f} s{change}; "
                  f"{alert.detector} {alert.statistic:.1f} > {alert.threshold:.1f}; "
                  f"changed: {terms}; action {alert.action}")
    for alert in result.alerts:
        if alert.cleared:
            moved = "".join(f"; {c.term} {c.before:.4g} → {c.now:.4g} ({c.delta_sigma:+.0f} σ)"
                            for c in alert.changes[:2])
            out.print(f"drift cleared: {alert.plant_id} at t = {alert.t:.3f} s{moved}")
    out.print("plots: " + ", ".join(str(path) for path in result.files))
