"""Scaling curves: what a plant-step, a sample and a ParamUpdate cost as the fleet grows.

    .venv/bin/python bench/scaling.py            # full: ~5-6 min on 2 cores
    .venv/bin/python bench/scaling.py --quick    # ~1.5 min
    .venv/bin/python bench/scaling.py --tiny     # seconds: only checks that it runs
    ... [--json PATH] [--plots DIR] [--keep]

Four curves (issue 8, item 3), each a section of the results and a plot in ``--plots DIR``:

1. Engine, in this process, before any other process is started: the cost per plant-step of
   one ``ObserverBank.step`` over B plants of (2, 6), B = 1 … 100,000 (tiny: 1, 10, 100),
   against a Python loop over B ``pywynda.WyNDAObserver`` (0.1.2) doing one ``step(y, Ψ)``
   each, both built identically (``bench/engine.py``'s `observer_args`). A timed chunk is as
   many calls as take about `chunk_s` (calibrated; at least one call), the figure is chunk
   time / (calls x B), median (min-max) of the repeats, the bank's and the loop's chunks
   interleaved. The data cycle through a pool of random (y, Ψ) so that every observer stays
   excited, and when a chunk is several calls both sides start every repeat from fresh
   observers (pywynda has no safeguards: after ~26k steps its Pθ drifts, benchmarks.md §1).
   ``--quick`` caps the pywynda loop at 10,000 plants (100,000 take ~3 s per step round and
   ~2 s to build). Plot: ``bench-scaling-engine.png`` (µs per plant-step, log-log).
2. Service throughput vs plants: the running service (``python -m wynda serve``) and its
   devices exactly as in ``bench/service.py`` (``_service_procs``): one device process with
   ``session.put`` (BLOCK, no declared publishers: the service's own capacity, not Zenoh's
   declared-publisher routing cost), single Samples round-robin over plants 0 … P-1 of the
   registered (2, 6) plants, N samples per run, rate = the steady slope of samples_applied
   (end-to-end when there are too few polls). Plants are registered incrementally, so the
   service at the P point holds exactly P plants; each new plant gets one untimed sample
   first (a plant's first sample is far dearer than the next ones), then the service idles
   until its registry writes are done. The raw baseline, measured before the
   service starts, is the same publisher program putting the same payloads to a raw Zenoh
   router whose wildcard subscriber only counts. Every 10 s the service checkpoints every plant
   that got samples (≈ 50 µs of GIL per plant, spread over a few seconds): a run at 10⁴ plants
   may or may not overlap one, which is part of its steady state; the min-max of the repeats
   shows it. Plot: ``bench-scaling-throughput-plants.png``.
3. Service throughput vs batch size: SampleBatches of K = 1, 10, 100, 1,000 samples, S samples
   per run over min(1,000, S / K, P) plants, samples applied per second end-to-end (a run of
   big batches is a few micro-batches, too few for a slope); the raw baseline is the same
   batches pub->sub, also end-to-end (messages / (last arrival - first put) x K: a run of a
   few hundred big messages arrives in bursts, so the span between its arrivals would
   overstate it). Plot: ``bench-scaling-throughput-batch.png``.
4. Latency vs load: sample -> ParamUpdate latency p50 / p99 at 10, 25, 50, 75 % (tiny: 50 %)
   of the service's sustained single-sample rate at the largest plant count of (2) (its median
   there), measured as ``bench/service.py``'s latency phase: paced single Samples with
   ``t = time.time()`` at send, a subscriber process records receipt - update.t, the plants'
   publish schedules staggered once before the first point. Plot: ``bench-scaling-latency.png``.

All processes are on 127.0.0.1 with ports from binding port 0, data dirs are temporary, every
process is stopped by its PID (also on errors and Ctrl-C/SIGTERM) and every wait is bounded.
No figure has a target; the "whole run" rows (nothing dropped, rejected, lost or logged as a
warning) do, since the curves mean nothing otherwise. Exit status: 0 all clean, 2 a "whole
run" check failed, 1 the benchmark itself failed.
"""

from __future__ import annotations

import argparse
import functools
import importlib.metadata
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

# The repository root first: ``service`` must be the wynda package, not bench/service.py.
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import _results
import numpy as np
import pywynda
from _service_common import N_PARAMS, N_STATES, SEQ0
from _service_procs import (
    BenchError,
    Child,
    Ingest,
    Latency,
    Report,
    ServiceProcess,
    describe_latency,
    endpoint,
    fmt_k,
    ingest,
    latency_run,
    log_findings,
    raw_run,
    register,
    run_reported,
    spread,
    stagger,
)
from engine import observer_args
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from service.engine import ObserverBank, WyNDAObserver

PYWYNDA: Final = f"pywynda {importlib.metadata.version('pywynda')}"
RAW: Final = "raw Zenoh"
POLL_S: Final = 0.02  # samples_applied poll cadence of the ingest runs (as bench/service.py)
REGISTER_PAUSE_S: Final = 0.5  # idle after registering, + per new plant (see plants_curve)
REGISTER_PAUSE_PER_PLANT_S: Final = 3e-4


@dataclass(frozen=True)
class Sizes:
    """What one mode measures."""

    engine_plants: tuple[int, ...]
    loop_cap: int  # the largest B the pywynda loop runs at
    engine_repeats: int
    chunk_s: float
    plants: tuple[int, ...]
    n_single: int  # samples per run of curve 2
    batch_ks: tuple[int, ...]
    batch_samples: int  # samples per run of curve 3, at least
    batch_messages: int  # messages per run of curve 3, at least (big K: S / K is a handful)
    repeats: int  # runs per point of curves 2 and 3
    fractions: tuple[float, ...]
    latency_s: float
    run_timeout: float


SIZES: Final = {
    "tiny": Sizes((1, 10, 100), 100, 1, 0.01, (100,), 2_000, (1, 10, 100, 1_000), 2_000, 2, 1,
                  (0.5,), 0.5, 20.0),
    "quick": Sizes((1, 10, 100, 1_000, 10_000, 100_000), 10_000, 3, 0.03, (100, 1_000, 10_000),
                   100_000, (1, 10, 100, 1_000), 50_000, 200, 2, (0.1, 0.25, 0.5, 0.75), 3.0,
                   60.0),
    "full": Sizes((1, 10, 100, 1_000, 10_000, 100_000), 100_000, 5, 0.1,
                  (100, 300, 1_000, 3_000, 10_000), 200_000, (1, 10, 100, 1_000), 200_000, 500,
                  3, (0.1, 0.25, 0.5, 0.75), 10.0, 180.0),
}


# --- 1. engine ------------------------------------------------------------------------------


@dataclass
class EnginePoint:
    plants: int
    bank: list[float]  # seconds per plant-step, one per repeat
    loop: list[float]
    calls: tuple[int, int]  # calls per chunk: bank, loop


def _timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _calls_per_chunk(run: Callable[[int], object], chunk_s: float) -> int:
    """Calls that take about `chunk_s`, after one untimed warm-up call (which also loads the
    compiled kernels: timing it would make a small bank look slow)."""
    run(1)
    calls, took = 1, _timed(lambda: run(1))
    while took < chunk_s / 4 and calls < 1 << 20:
        calls *= 4
        took = _timed(functools.partial(run, calls))
    return max(1, math.ceil(calls * chunk_s / max(took, 1e-9)))


def engine_point(plants: int, loop: bool, repeats: int, chunk_s: float) -> EnginePoint:
    n, p = N_STATES, N_PARAMS
    rng = np.random.default_rng(plants)
    pool = max(1, min(32, 4096 // plants))  # distinct (y, Ψ) rounds, cycled
    Y = rng.normal(size=(pool, plants, n))
    Psi = 0.1 * rng.normal(size=(pool, plants, n, p))
    template = WyNDAObserver(*observer_args(n, p))  # type: ignore[arg-type]
    state: dict[str, Any] = {}

    def fresh_bank() -> None:
        bank = ObserverBank(n, p, capacity=plants)
        state["bank"] = bank
        state["slots"] = np.array([bank.add(template) for _ in range(plants)])

    def fresh_loop() -> None:
        state["loop"] = [pywynda.WyNDAObserver(*observer_args(n, p))  # type: ignore[arg-type]
                         for _ in range(plants)]

    def run_bank(calls: int) -> None:
        bank, slots = state["bank"], state["slots"]
        for c in range(calls):
            bank.step(slots, Y[c % pool], Psi[c % pool])

    def run_loop(calls: int) -> None:
        observers = state["loop"]
        for c in range(calls):
            y, psi = Y[c % pool], Psi[c % pool]
            for i, observer in enumerate(observers):
                observer.step(y[i], psi[i])

    fresh_bank()
    bank_calls = _calls_per_chunk(run_bank, chunk_s)
    loop_calls = 0
    if loop:
        fresh_loop()
        loop_calls = _calls_per_chunk(run_loop, chunk_s)
    point = EnginePoint(plants, [], [], (bank_calls, loop_calls))
    for _ in range(repeats):  # interleaved, so that machine noise hits both alike
        if bank_calls > 1:
            fresh_bank()
        point.bank.append(_timed(lambda: run_bank(bank_calls)) / (bank_calls * plants))
        if loop:
            if loop_calls > 1:
                fresh_loop()
            point.loop.append(_timed(lambda: run_loop(loop_calls)) / (loop_calls * plants))
    return point


def _us(values: Sequence[float]) -> str:
    """Median (min-max) of seconds, in µs with 3 significant digits."""
    def f(x: float) -> str:
        return f"{x * 1e6:.3g}"
    if len(values) == 1:
        return f"{f(values[0])} µs"
    return f"{f(statistics.median(values))} µs ({f(min(values))}-{f(max(values))})"


# --- 2-4. the service -----------------------------------------------------------------------


@dataclass
class ThroughputPoint:
    label: str
    samples: int  # per run
    K: int
    service: list[Ingest] = field(default_factory=list)
    raw: list[float] = field(default_factory=list)  # samples/s

    @property
    def rate(self) -> float:
        return statistics.median(s.rate for s in self.service)

    @property
    def raw_rate(self) -> float:
        return statistics.median(self.raw) if self.raw else float("nan")


@dataclass
class LatencyPoint:
    fraction: float
    latency: Latency


class Scaling:
    """The state of one run: the engine points, its processes and the plants' next seq."""

    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        self.args = args
        self.mode: str = _results.mode_name(args)
        self.sizes: Sizes = SIZES[self.mode]
        self.work = work
        self.logs = work / "logs"
        self.logs.mkdir()
        self.children: list[Child] = []
        self.services: list[ServiceProcess] = []
        self.P = max(self.sizes.plants)
        self.next_seq = np.full(self.P, SEQ0, dtype=np.int64)
        self.batch_plants = min(1_000, self.P)

    def child(self, name: str, *args: str) -> Child:
        child = Child(name, list(args), self.logs)
        self.children.append(child)
        return child

    def stop_all(self) -> None:
        for child in self.children:
            child.stop()
        for svc in self.services:
            svc.stop()

    def log_tails(self) -> list[str]:
        return [svc.log_tail() for svc in self.services]

    def batch_shape(self, K: int) -> tuple[int, int]:
        """(plants, batches per plant) of a curve-3 run of about max(batch_samples,
        batch_messages x K) samples."""
        samples = max(self.sizes.batch_samples, self.sizes.batch_messages * K)
        plants = max(1, min(self.batch_plants, samples // K))
        return plants, max(1, samples // (plants * K))

    # --- phases -----------------------------------------------------------------------------

    def engine(self) -> list[EnginePoint]:
        z = self.sizes
        points = []
        for plants in z.engine_plants:
            pt = engine_point(plants, plants <= z.loop_cap, z.engine_repeats, z.chunk_s)
            points.append(pt)
            ratio = (f", ratio {statistics.median(pt.bank) / statistics.median(pt.loop):.3f}"
                     if pt.loop else "")
            print(f"engine, {_plants(plants)}: bank {_us(pt.bank)} per plant-step "
                  f"({pt.calls[0]:,} calls per chunk), pywynda loop "
                  f"{_us(pt.loop) if pt.loop else 'not run'}"
                  f"{f' ({pt.calls[1]:,} calls per chunk)' if pt.loop else ''}{ratio}",
                  flush=True)
        return points

    def raw_curves(self, plants: list[ThroughputPoint], batches: list[ThroughputPoint]) -> None:
        """The raw pub->sub baselines of curves 2 and 3, before the service starts."""
        ep = endpoint()
        sub = self.child("raw-sub", "raw-sub", "--listen", ep)
        sub.wait("ready", 60.0)
        pub = self.child("raw-pub", "pub", "--connect", ep, "--plants", str(self.P),
                         "--undeclared")
        pub.wait("ready", 300.0)
        for pt, P in zip(plants, self.sizes.plants, strict=True):
            per_plant = pt.samples // P
            for _ in range(self.sizes.repeats):
                r = raw_run(pub, sub, {"cmd": "single", "lo": 0,
                                       "seq": self.next_seq[:P].tolist(),
                                       "per_plant": per_plant}, per_plant * P)
                pt.raw.append(r["rate"])
            print(f"raw pub->sub, {pt.label}: {spread(pt.raw)}", flush=True)
        for pt in batches:
            bp, nb = self.batch_shape(pt.K)
            for _ in range(self.sizes.repeats):
                r = raw_run(pub, sub, {"cmd": "batch", "lo": 0,
                                       "seq": self.next_seq[:bp].tolist(), "K": pt.K,
                                       "batches": nb}, bp * nb)
                pt.raw.append(r["e2e"] * pt.K)  # end-to-end, as the service's figure
            print(f"raw pub->sub, {pt.label}: {spread(pt.raw, ' samples/s')}", flush=True)
        pub.stop()
        sub.stop()

    def plants_curve(self, svc: ServiceProcess, pub: Child, points: list[ThroughputPoint]
                     ) -> None:
        registered = 0
        for pt, P in zip(points, self.sizes.plants, strict=True):
            elapsed, failed, why = register(svc, registered, P)
            if failed:
                raise BenchError(f"{failed} registrations failed, e.g. {why}")
            # A plant's first sample costs far more than the next ones (bench/service.py's
            # memory phase applies ~5k first samples/s): give every new plant one, untimed, as
            # bench/service.py does before its timed runs.
            first = ingest(svc, pub, {"cmd": "single", "lo": registered,
                                      "seq": self.next_seq[registered:P].tolist(),
                                      "per_plant": 1}, P - registered, self.sizes.run_timeout,
                           POLL_S, slope=False)
            self.next_seq[registered:P] += 1
            # The service saves new registrations to SQLite within ~0.25 s, and its writer
            # spreads that work (≈ 50 µs of GIL per plant) over about five times as long: let
            # it finish, or the first run at a new size measures the registry write instead.
            pause = REGISTER_PAUSE_S + REGISTER_PAUSE_PER_PLANT_S * (P - registered)
            time.sleep(pause)
            svc.settle(self.sizes.run_timeout)
            print(f"registered plants {registered:,}-{P - 1:,} in {elapsed:.1f} s, their first "
                  f"samples applied at {fmt_k(first.e2e)}/s (then {pause:.1f} s idle)",
                  flush=True)
            registered = P
            per_plant = pt.samples // P
            for _ in range(self.sizes.repeats):
                run = ingest(svc, pub, {"cmd": "single", "lo": 0,
                                        "seq": self.next_seq[:P].tolist(),
                                        "per_plant": per_plant},
                             per_plant * P, self.sizes.run_timeout, POLL_S)
                self.next_seq[:P] += per_plant
                pt.service.append(run)
                _print_run(f"service, {pt.label}", run)
                svc.settle(self.sizes.run_timeout)

    def batch_curve(self, svc: ServiceProcess, pub: Child, points: list[ThroughputPoint]
                    ) -> None:
        for pt in points:
            bp, nb = self.batch_shape(pt.K)
            for _ in range(self.sizes.repeats):
                run = ingest(svc, pub, {"cmd": "batch", "lo": 0,
                                        "seq": self.next_seq[:bp].tolist(), "K": pt.K,
                                        "batches": nb},
                             bp * nb * pt.K, self.sizes.run_timeout, POLL_S, slope=False)
                self.next_seq[:bp] += nb * pt.K
                pt.service.append(run)
                _print_run(f"service, {pt.label}", run)
                svc.settle(self.sizes.run_timeout)

    def latency_curve(self, svc: ServiceProcess, pub: Child, params: Child, sustained: float
                      ) -> list[LatencyPoint]:
        z = self.sizes
        seq = self.next_seq[: self.P]  # a view: the runs advance self.next_seq
        if not stagger(svc, pub, seq, z.run_timeout):
            print("  the stagger samples did not settle", flush=True)
        points = []
        for fraction in z.fractions:
            lat = latency_run(svc, pub, params, seq, fraction * sustained, z.latency_s,
                              z.run_timeout)
            points.append(LatencyPoint(fraction, lat))
            print(describe_latency(f"{fraction:.0%} of {fmt_k(sustained)}/s", lat), flush=True)
        return points

    def measure(self, report: Report) -> None:
        z = self.sizes
        print(f"wynda scaling benchmark ({self.mode}): engine at {list(z.engine_plants)} "
              f"plants, service at {list(z.plants)} plants and K = {list(z.batch_ks)}, latency "
              f"at {[f'{f:.0%}' for f in z.fractions]} of the sustained rate; Python "
              f"{platform.python_version()}, {os.cpu_count()} CPUs; logs in {self.logs}",
              flush=True)
        engine = self.engine()

        plants = [ThroughputPoint(_plants(P), (z.n_single // P) * P, 1)
                  for P in z.plants]
        batches = []
        for K in z.batch_ks:
            bp, nb = self.batch_shape(K)
            batches.append(ThroughputPoint(f"K = {K:,} ({bp:,} plants x {nb:,})", bp * nb * K,
                                           K))
        self.raw_curves(plants, batches)

        svc = ServiceProcess(endpoint(), self.work / "data", self.logs)
        self.services.append(svc)
        svc.start()
        # The ParamUpdate subscriber is connected through the throughput runs too, as in
        # bench/service.py: a subscriber changes what the router has to deliver.
        params = self.child("params-sub", "params-sub", "--connect", svc.endpoint)
        params.wait("ready", 60.0)
        pub = self.child("pub-put", "pub", "--connect", svc.endpoint, "--plants", str(self.P),
                         "--undeclared")
        pub.wait("ready", 300.0)
        self.plants_curve(svc, pub, plants)
        self.batch_curve(svc, pub, batches)
        sustained = plants[-1].rate
        latency = self.latency_curve(svc, pub, params, sustained)
        pub.stop()
        params.stop()
        final = svc.stats()
        svc.stop()
        findings = log_findings(svc.log_path)

        self.rows(report, engine, plants, batches, latency, sustained)
        report.section("whole run")
        bad = final.queue_dropped + final.samples_rejected + final.gaps + final.duplicates
        report.row("dropped / rejected / gaps / duplicates",
                   f"{final.queue_dropped} / {final.samples_rejected} / {final.gaps} / "
                   f"{final.duplicates}", "0", bad == 0, value=bad)
        incomplete = sum(not run.complete for pt in plants + batches for run in pt.service)
        report.row("runs with samples not all applied in time", str(incomplete), "0",
                   incomplete == 0, value=incomplete)
        report.row("service log warnings/errors", str(len(findings)), "0", not findings,
                   value=len(findings))
        report.notes.append(f"{final.samples_applied:,} samples applied, "
                            f"{final.params_published:,} ParamUpdates published; the service "
                            f"stopped {svc.stop_s:.1f} s after SIGINT")
        report.notes.extend(f"service log: {line}" for line in findings[:10])
        if self.mode == "tiny":
            report.notes.append("--tiny: a few points of few samples; it only checks that the "
                                "benchmark runs, its figures mean nothing")
        if self.args.plots is not None:
            report.plots.extend(self.plots(self.args.plots, engine, plants, batches, latency))

    # --- results ----------------------------------------------------------------------------

    def rows(self, report: Report, engine: list[EnginePoint], plants: list[ThroughputPoint],
             batches: list[ThroughputPoint], latency: list[LatencyPoint],
             sustained: float) -> None:
        z = self.sizes
        report.section("per-plant step cost vs plants: ObserverBank.step vs a pywynda loop")
        for e in engine:
            bank = statistics.median(e.bank)
            peers, ratio = {}, ""
            if e.loop:
                loop = statistics.median(e.loop)
                peers, ratio = {PYWYNDA: _us(e.loop)}, f"{bank / loop:.3f}"
            report.row(_plants(e.plants), _us(e.bank)
                       + (f"; {PYWYNDA} {peers[PYWYNDA]}; ratio {ratio}" if e.loop else
                          f"; {PYWYNDA} not run (above the cap)"),
                       wynda=_us(e.bank), peers=peers, ratio=ratio, value=bank)

        for title, points in (("service throughput vs plants: single Samples, session.put "
                               "devices", plants),
                              ("service throughput vs batch size: SampleBatches of K samples, "
                               "end-to-end", batches)):
            report.section(title)
            for pt in points:
                figure = spread([s.rate for s in pt.service], " samples/s") + (
                    "" if all(s.complete for s in pt.service) else " INCOMPLETE")
                raw = spread(pt.raw, " samples/s")
                ratio = f"{pt.rate / pt.raw_rate:.2f}"
                methods = "/".join(sorted({s.method for s in pt.service}))
                label = pt.label if points is batches else f"{pt.label} ({methods})"
                report.row(label, f"{figure}; raw {raw}; ratio {ratio}",
                           wynda=figure, peers={RAW: raw}, ratio=ratio, value=pt.rate)

        report.section(f"ParamUpdate latency vs load: {self.P:,} plants, paced single Samples")
        for lp in latency:
            s = lp.latency.summary
            figure = (f"p50 {s['p50']:.2f} ms, p99 {s['p99']:.2f} ms, max {s['max']:.1f} ms"
                      if "p99" in s else "no ParamUpdate received")
            if lp.latency.sent_rate < 0.95 * lp.latency.asked:
                # the device process shares the cores: past its own limit the latency is
                # mostly its backlog, and the point stands at the rate it did send
                figure += (f" (the device sent {fmt_k(lp.latency.sent_rate)} of "
                           f"{fmt_k(lp.latency.asked)}/s asked, backlog up to "
                           f"{lp.latency.backlog:,})")
            report.row(f"{lp.fraction:.0%} of the sustained rate "
                       f"({fmt_k(lp.latency.sent_rate)} samples/s)", figure,
                       value=s["p99"] * 1e-3 if "p99" in s else None)

        cap = ("" if z.loop_cap >= max(z.engine_plants) else
               f"; the pywynda loop is capped at {z.loop_cap:,} plants in this mode")
        report.how = (
            f"Engine: in this process before any other starts, median (min-max) of "
            f"{z.engine_repeats} interleaved chunk(s) of ≈ {z.chunk_s * 1e3:g} ms each{cap}. "
            f"Service: every party its own process on 127.0.0.1 (python -m wynda serve, one "
            f"session.put device process, a ParamUpdate subscriber; the raw baseline a raw "
            f"Zenoh router with a counting wildcard subscriber, measured first); median "
            f"(min-max) of {z.repeats} run(s) per point; latency: {z.latency_s:g} s paced "
            f"phases at fractions of the {fmt_k(sustained)} samples/s sustained at "
            f"{self.P:,} plants.")
        report.notes.append(
            "engine: figure = time per plant-step (one step of every plant in one call, divided "
            "by the plants); a small bank's figure is its per-call overhead")

    def plots(self, directory: Path, engine: list[EnginePoint],
              plants: list[ThroughputPoint], batches: list[ThroughputPoint],
              latency: list[LatencyPoint]) -> list[str]:
        directory.mkdir(parents=True, exist_ok=True)
        saved = []

        fig, ax = _figure()
        _curve(ax, [e.plants for e in engine], [[x * 1e6 for x in e.bank] for e in engine],
               "wynda ObserverBank.step")
        looped = [e for e in engine if e.loop]
        _curve(ax, [e.plants for e in looped], [[x * 1e6 for x in e.loop] for e in looped],
               f"{PYWYNDA}, Python loop")
        ax.set(xscale="log", yscale="log", xlabel="plants (2, 6) stepped per round",
               ylabel="µs per plant-step",
               title="Engine: cost per plant-step vs fleet size (median, min-max)")
        saved.append(_save(fig, ax, directory / "bench-scaling-engine.png"))

        # Rates against plants stay within a factor of a few: a linear axis from 0 shows
        # them honestly; against K they span decades.
        for points, name, xlabel, x, yscale, title in (
                (plants, "plants", "plants (single Samples round-robin)",
                 list(self.sizes.plants), "linear",
                 "Service throughput vs plants (session.put devices)"),
                (batches, "batch", "samples per SampleBatch (K)", [pt.K for pt in batches],
                 "log", "Service throughput vs batch size (end-to-end)")):
            fig, ax = _figure()
            _curve(ax, x, [[s.rate for s in pt.service] for pt in points], "wynda service")
            _curve(ax, x, [pt.raw for pt in points], "raw Zenoh pub->sub")
            ax.set(xscale="log", yscale=yscale, xlabel=xlabel, ylabel="samples/s", title=title)
            if yscale == "linear":
                ax.set_ylim(bottom=0)
            saved.append(_save(fig, ax, directory / f"bench-scaling-throughput-{name}.png"))

        fig, ax = _figure()
        got = [lp for lp in latency if "p99" in lp.latency.summary]
        rate = [lp.latency.sent_rate for lp in got]
        for q, marker in (("p50", "o"), ("p99", "s")):
            ax.plot(rate, [lp.latency.summary[q] for lp in got], marker=marker, label=q)
        ax.set(yscale="log", xlabel="offered samples/s (paced)",
               ylabel="sample -> ParamUpdate latency, ms",
               title=f"Latency vs load, {self.P:,} plants")
        saved.append(_save(fig, ax, directory / "bench-scaling-latency.png"))
        return saved


def _plants(count: int) -> str:
    return f"{count:,} plant{'' if count == 1 else 's'}"


def _print_run(label: str, run: Ingest) -> None:
    print(f"{label}: {fmt_k(run.rate)} samples/s ({run.method}), end-to-end "
          f"{fmt_k(run.e2e)}/s{'' if run.complete else ' INCOMPLETE'}, publisher "
          f"{fmt_k(run.pub_rate)} msgs/s, queue max {run.max_depth:,}; dropped {run.dropped}, "
          f"rejected {run.rejected}, gaps {run.gaps}", flush=True)


def _figure() -> tuple[Figure, Any]:
    fig = Figure(figsize=(6.4, 4.0), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _curve(ax: Any, x: Sequence[float], runs: Sequence[Sequence[float]], label: str) -> None:
    """Medians joined by a line, the min-max of the runs as error bars."""
    keep = [(xi, r) for xi, r in zip(x, runs, strict=True) if len(r)]
    if not keep:
        return
    xs = [k[0] for k in keep]
    med = np.array([statistics.median(r) for _, r in keep])
    lo = med - np.array([min(r) for _, r in keep])
    hi = np.array([max(r) for _, r in keep]) - med
    ax.errorbar(xs, med, yerr=[lo, hi], marker="o", capsize=3, label=label)


def _save(fig: Figure, ax: Any, path: Path) -> str:
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=110)
    return path.name


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    _results.add_output_args(parser)
    parser.add_argument("--keep", action="store_true", help="keep the temporary directory")
    args = parser.parse_args()
    return run_reported("scaling", "wynda-bench-scaling-", args.keep,
                        lambda work: Scaling(args, work), bench="scaling",
                        title="Scaling: fleet size, batch size and load", json_path=args.json)


if __name__ == "__main__":
    sys.exit(main())
