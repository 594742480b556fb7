"""Soak of the running wynda service: a fleet at 100 Hz per plant for a minute, twice.

    .venv/bin/python bench/soak.py            # full: 1,000 and 10,000 plants, 60 s each, ~3 min
    .venv/bin/python bench/soak.py --quick    # smoke run: 200 and 2,000 plants, 10 s each
    .venv/bin/python bench/soak.py --tiny     # seconds: 50 and 100 plants, 2 s each; it only
                                              # checks that the soak runs (verdicts mean nothing)

Phase 1: P1 plants x 100 Hz of single Samples (P1 x 100 messages/s). Phase 2: P2 other plants
x 100 Hz in SampleBatches of 10 samples (P2 x 10 messages/s, P2 x 100 samples/s). Plants are
(2, 6) with device Ψ, as in ``bench/service.py``; one service (``python -m wynda serve``, default
settings apart from ``--listen`` and ``--data-dir``) serves both phases. Processes, ports and
stops are those of ``bench/service.py`` (``_service_procs``): everything on 127.0.0.1, ports by
binding port 0, multicast scouting off, a temporary data dir, every process stopped by its PID at
the end, also on errors and Ctrl-C, every wait bounded. The devices are ``_soak_devices.py``
processes (session.put, BLOCK); ``--devices`` splits each phase's plants over several.

During a phase this process reads the service's ServiceStats every 0.5 s (queue depth, the
counters) and its VmRSS every second. After the phase it waits (bounded) until the queue is empty
and samples_applied stands still. Per phase:

* asked rate (plants x 100 Hz), offered rate (what the device processes managed to send; they
  share the machine's cores with the service), sustained rate: the least-squares slope of
  samples_applied over the polls between the end of the warm-up and the end of the phase.
* RSS flat: growth < 5 % between the median of the first third of the RSS readings after the
  warm-up and the median of the last third (`Run.rss_windows` says why medians: a full queue
  makes single readings swing by ±15 %); the least-squares trend over them (%/min) and the
  growth between the two single readings at the warm-up's end and the phase's end are
  reported too.
* queue bounded: the largest polled queue_depth <= queue_capacity (queue_size).
* drops. If the queue never overflowed (queue_dropped = 0), the load was below what the service
  sustains and everything must be applied: dropped, rejected, gaps = 0 and applied = sent. If it
  overflowed, the drops must be counted, not lost or kept in memory: after the drain every sent
  sample is applied, rejected, a duplicate or in a dropped message (sent = applied + rejected
  + duplicates + queue_dropped x K), gaps <= dropped samples, samples_rejected = 0; and a
  recovery run at half the sustained rate on the same plants (their seq continuing) must then
  add no drop and apply everything it sends. The holes a plant got after its last applied
  sample of the overload show as gaps only with its next sample, i.e. in the recovery run:
  once every plant has sent again, the gaps of both runs add up to the dropped samples.

Service log: no warning or error, except the one overload warning ("ingest queue overflowing:
reordering off") in a run whose queue overflowed, which is counted apart.

Warm-up: 15 s of the 60 s phases (quick: 3 s of 10 s; tiny: 0.5 s of 2 s, RSS every 0.5 s).
Exit status: 0 every criterion met, 2 some missed, 1 the benchmark itself failed.

``--json PATH`` also writes the table as a `_results.Results` (bench "soak"; one section per
phase, ``value`` the row's number: samples/s, the RSS growth as a fraction, counts);
``--plots DIR`` saves ``bench-soak-timeline.png``, the applied rate and queue depth of every run
over its time.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _results
import numpy as np
from _service_common import N_PARAMS, N_STATES
from _service_procs import (
    BenchError,
    Child,
    Report,
    ServiceProcess,
    endpoint,
    log_findings,
    register,
    run_reported,
)
from _service_procs import fmt_k as _k

from schemas.messages import ServiceStats

DEVICES: Final = Path(__file__).resolve().parent / "_soak_devices.py"
HZ: Final = 100.0
STATS_S: Final = 0.5
RSS_GROWTH: Final = 0.05
_OVERLOAD_WARNING: Final = "ingest queue overflowing: reordering off"  # the service's words


@dataclass
class Run:
    """One paced run of a set of device processes against the service."""

    name: str
    plants: int
    K: int
    msg_rate: float  # asked, messages/s over all devices
    seconds: float
    warmup: float
    polls: list[tuple[float, ServiceStats]] = field(default_factory=list)
    rss: list[tuple[float, int]] = field(default_factory=list)
    before: ServiceStats | None = None
    after: ServiceStats | None = None
    sent: int = 0  # messages
    first: float = 0.0
    last: float = 0.0
    max_backlog: int = 0
    per_s: list[int] = field(default_factory=list)
    drained: bool = False
    drain_s: float = 0.0

    @property
    def asked(self) -> float:
        return self.msg_rate * self.K

    @property
    def offered(self) -> float:
        return self.sent * self.K / max(self.last - self.first, 1e-9)

    @property
    def sent_samples(self) -> int:
        return self.sent * self.K

    def delta(self, name: str) -> int:
        assert self.before is not None
        assert self.after is not None
        return int(getattr(self.after, name) - getattr(self.before, name))

    def sustained(self) -> float:
        """Slope of samples_applied over the polls in [warm-up, end of the phase]."""
        pts = [(t, s.samples_applied) for t, s in self.polls
               if self.warmup <= t <= self.seconds + 1e-6]
        if len(pts) < 3:
            pts = [(t, s.samples_applied) for t, s in self.polls if t <= self.seconds + 1e-6]
        if len(pts) < 2:
            return float("nan")
        t, a = np.array(pts, dtype=np.float64).T
        return float(np.polyfit(t, a, 1)[0])

    def rss_at_warmup(self) -> tuple[float, int]:
        return next(((t, r) for t, r in self.rss if t >= self.warmup), self.rss[-1])

    def rss_at_end(self) -> tuple[float, int]:
        return [(t, r) for t, r in self.rss if t <= self.seconds + 1.0][-1]

    def rss_windows(self) -> tuple[float, float, float]:
        """RSS flat, read robustly: (median of the first third of the readings after the
        warm-up, median of the last third, least-squares trend over all of them as a
        fraction of the first median per minute).

        Why not two single readings: with the ingest queue full (an overloaded phase holds
        ~200,000 messages, ~0.3 GB) a reading lands anywhere between a trim that has just
        returned freed memory and the queue's refill, and two such readings 45 s apart
        differed by up to ±15 % while the readings in between rose and fell with no trend.
        A window's median is what memory holds, not where the last trim left it."""
        after = [(t, r) for t, r in self.rss if self.warmup <= t <= self.seconds + 1.0]
        if len(after) < 3:
            after = self.rss[-3:]
        third = max(1, len(after) // 3)
        first = float(np.median([r for _, r in after[:third]]))
        last = float(np.median([r for _, r in after[-third:]]))
        t, r = np.array(after, dtype=np.float64).T
        slope = float(np.polyfit(t, r, 1)[0]) if np.ptp(t) > 0 else 0.0
        return first, last, slope * 60.0 / first

    @property
    def max_depth(self) -> int:
        return max((s.queue_depth for _, s in self.polls), default=0)


class Soak:
    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        self.args = args
        self.work = work
        self.logs = work / "logs"
        self.logs.mkdir()
        self.children: list[Child] = []
        self.svc: ServiceProcess | None = None

    def stop_all(self) -> None:
        for child in self.children:
            child.stop()
        if self.svc is not None:
            self.svc.stop()

    def start_devices(self, tag: str, lo: int, plants: int, K: int) -> list[tuple[Child, int]]:
        """`--devices` processes over plants [lo, lo + plants): (child, its plant count)."""
        assert self.svc is not None
        n = max(1, min(self.args.devices, plants))
        bounds = [lo + plants * k // n for k in range(n + 1)]
        devs: list[tuple[Child, int]] = []
        for k in range(n):
            count = bounds[k + 1] - bounds[k]
            child = Child(f"{tag}-dev{k}", ["--connect", self.svc.endpoint, "--lo",
                                            str(bounds[k]), "--plants", str(count), "--K",
                                            str(K)], self.logs, script=DEVICES)
            self.children.append(child)
            devs.append((child, count))
        for child, _ in devs:
            ready = child.wait("ready", 300.0)
            if not ready["spliced"]:
                print(f"  {child.name}: payloads encoded by the codec (layout changed)",
                      flush=True)
        return devs

    def run(self, devs: list[tuple[Child, int]], run: Run) -> Run:
        """Send run.msg_rate messages/s for run.seconds, polling stats and RSS; then drain."""
        svc = self.svc
        assert svc is not None
        for child, count in devs:
            child.send(cmd="run", msg_rate=run.msg_rate * count / run.plants,
                       seconds=run.seconds)
        for child, _ in devs:
            child.wait("prepared", 60.0)
        run.before = svc.stats()
        for child, _ in devs:
            child.send(cmd="go")
        t0 = time.monotonic()
        run.rss.append((0.0, svc.rss()))
        next_rss = self.args.rss_s
        tick = t0
        while True:  # bounded: run.seconds + 0.5 s, one poll per 0.5 s
            now = time.monotonic() - t0
            if now >= run.seconds + 0.25:
                break
            if now >= next_rss - 0.01:
                run.rss.append((now, svc.rss()))
                next_rss += self.args.rss_s
            st = svc.stats()
            run.polls.append((time.monotonic() - t0, st))
            tick += STATS_S
            time.sleep(max(0.0, tick - time.monotonic()))
        run.rss.append((time.monotonic() - t0, svc.rss()))
        done = [child.wait("done", 60.0) for child, _ in devs]
        run.sent = sum(int(d["n"]) for d in done)
        run.first = min(float(d["first"]) for d in done)
        run.last = max(float(d["last"]) for d in done)
        run.max_backlog = max(int(d["max_backlog"]) for d in done)
        width = max(len(d["per_s"]) for d in done)
        run.per_s = [sum(d["per_s"][k] for d in done if k < len(d["per_s"])) * run.K
                     for k in range(width)]
        ended = time.monotonic()
        run.drained = svc.settle(self.args.drain_timeout)
        run.drain_s = time.monotonic() - ended
        run.after = svc.stats()
        run.rss.append((time.monotonic() - t0, svc.rss()))
        return run

    def phase(self, name: str, lo: int, plants: int, K: int) -> tuple[Run, Run | None]:
        assert self.svc is not None
        args = self.args
        elapsed, failed, why = register(self.svc, lo, lo + plants)
        if failed:
            raise BenchError(f"{name}: {failed} registrations failed, e.g. {why}")
        print(f"{name}: registered {plants:,} plants in {elapsed:.1f} s", flush=True)
        devs = self.start_devices(name.split()[0].lower(), lo, plants, K)
        run = self.run(devs, Run(name, plants, K, plants * HZ / K, args.seconds, args.warmup))
        print_run(run)
        recovery = None
        if run.delta("queue_dropped") > 0:
            rate = 0.5 * run.sustained()
            if rate == rate and rate > 0:
                recovery = self.run(devs, Run(f"{name} recovery", plants, K, rate / K,
                                              args.recovery_s, 0.0))
                print_run(recovery)
        for child, _ in devs:
            child.stop()
        return run, recovery

    def log_tails(self) -> list[str]:
        return [] if self.svc is None else [self.svc.log_tail()]

    def measure(self, report: Report) -> None:
        args = self.args
        mode = _results.mode_name(args)
        print(f"wynda soak{'' if mode == 'full' else f' ({mode})'}: phase 1 {args.p1:,} plants x "
              f"{HZ:g} Hz single Samples, phase 2 {args.p2:,} plants x {HZ:g} Hz in batches of "
              f"{args.k2}, {args.seconds:g} s each (warm-up {args.warmup:g} s); ({N_STATES}, "
              f"{N_PARAMS}) plants with device Ψ; {args.devices} device process(es) per phase; "
              f"Python {platform.python_version()}, {os.cpu_count()} CPUs; logs in {self.logs}",
              flush=True)
        self.svc = ServiceProcess(endpoint(), self.work / "data", self.logs)
        self.svc.start()
        p1 = self.phase("Phase 1", 0, args.p1, 1)
        p2 = self.phase("Phase 2", args.p1, args.p2, args.k2)
        final = self.svc.stats()
        self.svc.stop()
        findings = log_findings(self.svc.log_path)
        # An overloaded phase is meant to overflow the queue, and the service says so (one
        # warning each time it switches reordering off): expected there, counted apart.
        overloaded = any(run.delta("queue_dropped") > 0 for run, _ in (p1, p2))
        expected = [line for line in findings if overloaded and _OVERLOAD_WARNING in line]
        findings = [line for line in findings if line not in expected]
        for run, recovery in (p1, p2):
            phase_rows(report, run, recovery)
        report.section("whole run")
        report.row("service log warnings/errors", str(len(findings)), "0", not findings,
                   value=len(findings))
        if expected:
            report.row("  and the overload warning of an overloaded phase", str(len(expected)),
                       value=len(expected))
        report.notes.append(
            f"{final.samples_applied:,} samples applied, {final.queue_dropped:,} messages "
            f"dropped, {final.gaps:,} gaps, {final.params_published:,} ParamUpdates published; "
            f"the service stopped {self.svc.stop_s:.1f} s after SIGINT")
        report.notes.append("queue depth is polled every 0.5 s (a sampled maximum); the "
                            "queue's bound itself is enforced on every arrival")
        report.notes.extend(f"service log: {line}" for line in (findings + expected)[:10])
        report.how = (
            f"One service process (python -m wynda serve) and {args.devices} device "
            f"process(es) per phase (session.put, BLOCK) on 127.0.0.1; each phase is one paced "
            f"run of {args.seconds:g} s (no repeats). Sustained = least-squares slope of "
            f"samples_applied (ServiceStats polled every {STATS_S:g} s) after a "
            f"{args.warmup:g} s warm-up; RSS (VmRSS) read every {args.rss_s:g} s.")
        if mode == "tiny":
            report.notes.append("--tiny: seconds-long phases of few plants; it only checks "
                                "that the soak runs, its verdicts mean nothing")
        if args.plots is not None:
            report.plots.append(plot_timeline(args.plots, [r for pair in (p1, p2)
                                                           for r in pair if r is not None]))


def _mib(x: int) -> str:
    return f"{x / 2**20:.1f}"


def print_run(run: Run) -> None:
    assert run.after is not None
    print(f"{run.name}: asked {_k(run.asked)} samples/s ({_k(run.msg_rate)} msgs/s), offered "
          f"{_k(run.offered)} samples/s (device backlog max {run.max_backlog:,} msgs), "
          f"sustained {_k(run.sustained())} samples/s applied; queue max {run.max_depth:,}/"
          f"{run.after.queue_capacity:,}; dropped {run.delta('queue_dropped'):,} msgs, rejected "
          f"{run.delta('samples_rejected'):,}, dup {run.delta('duplicates'):,}, gaps "
          f"{run.delta('gaps'):,}; applied {run.delta('samples_applied'):,} of "
          f"{run.sent_samples:,} sent; drained {run.drain_s:.1f} s after the end"
          f"{'' if run.drained else ' (NOT settled)'}", flush=True)
    print(f"  offered samples per second: {[_k(x) for x in run.per_s[: int(run.seconds)]]}",
          flush=True)
    applied = [s.samples_applied for _, s in run.polls]
    times = [t for t, _ in run.polls]
    rates = [(b - a) / (t1 - t0) for a, b, t0, t1 in
             zip(applied[:-1], applied[1:], times[:-1], times[1:], strict=True)
             if t1 > t0]
    per2 = [float(np.mean(rates[k : k + 4])) for k in range(0, len(rates), 4)]
    print(f"  applied samples/s per 2 s: {[_k(x) for x in per2]}", flush=True)
    print(f"  RSS MiB (t s): {', '.join(f'{_mib(r)} ({t:.0f})' for t, r in run.rss)}",
          flush=True)
    depth = [s.queue_depth for _, s in run.polls]
    print(f"  queue depth, max per 2 s: {[max(depth[k : k + 4]) for k in range(0, len(depth), 4)]}",
          flush=True)


def phase_rows(report: Report, run: Run, recovery: Run | None) -> None:
    assert run.after is not None
    report.section(f"{run.name}: {run.plants:,} plants x {HZ:g} Hz, "
                   f"{'single Samples' if run.K == 1 else f'batches of {run.K}'}, "
                   f"{run.seconds:g} s")
    sustained = run.sustained()
    report.row("asked / offered by the devices", f"{_k(run.asked)} / {_k(run.offered)} samples/s",
               value=run.offered)
    kept_up = run.delta("queue_dropped") == 0
    report.row("sustained (applied, slope after warm-up)", f"{_k(sustained)} samples/s = "
               f"{sustained / run.asked:.0%} of asked"
               + (" (kept up: capacity >= offered)" if kept_up else " (overloaded)"),
               value=sustained)
    first, last, trend = run.rss_windows()
    growth = (last - first) / first
    report.row("RSS growth after warm-up (medians: first -> last third)",
               f"{growth:+.1%} ({_mib(first)} -> {_mib(last)} MiB, max "
               f"{_mib(max(r for _, r in run.rss))}; trend {trend:+.1%}/min)",
               f"< {RSS_GROWTH:.0%}", growth < RSS_GROWTH, value=growth, limit=RSS_GROWTH)
    (tw, rw), (te, re) = run.rss_at_warmup(), run.rss_at_end()
    report.row(f"  single readings, warm-up end ({tw:.0f} s) -> end ({te:.0f} s)",
               f"{(re - rw) / rw:+.1%} ({_mib(rw)} -> {_mib(re)} MiB)",
               value=(re - rw) / rw, figure="RSS growth between two single readings")
    cap = run.after.queue_capacity
    report.row("queue depth max (polled)", f"{run.max_depth:,} / {cap:,}", "<= queue_size",
               run.max_depth <= cap, value=run.max_depth, limit=cap)
    dropped, rejected = run.delta("queue_dropped"), run.delta("samples_rejected")
    gaps, dup, applied = run.delta("gaps"), run.delta("duplicates"), run.delta("samples_applied")
    report.row("queue_dropped msgs / samples_rejected / gaps",
               f"{dropped:,} / {rejected:,} / {gaps:,}",
               "0 / 0 / 0" if dropped == 0 else "counted", None if dropped else
               rejected == 0 and gaps == 0, value=dropped)
    if dropped == 0:
        report.row("  kept up: applied = sent", f"{applied:,} = {run.sent_samples:,}"
                   + ("" if run.drained else " (not drained)"), "equal",
                   applied == run.sent_samples and dup == 0, value=applied)
        return
    counted = applied + rejected + dup + dropped * run.K
    report.row("  overloaded: sent = applied + rej + dup + dropped x K",
               f"{run.sent_samples:,} = {applied:,} + {rejected} + {dup} + "
               f"{dropped:,} x {run.K}" + ("" if run.drained else " (not drained)"),
               "equal", counted == run.sent_samples and run.drained, value=counted)
    report.row("  gaps <= dropped samples, rejected = 0", f"{gaps:,} <= {dropped * run.K:,}",
               "yes", gaps <= dropped * run.K and rejected == 0, value=gaps)
    if recovery is None:
        report.row("  recovery at half the sustained rate", "not run", "0 drops", False)
        return
    # The holes a plant got at the end of the overload (after its last applied sample) show as
    # gaps only when its next sample arrives: in the recovery run. Once every plant has sent
    # again, the gaps of both runs together are exactly the dropped samples.
    r_drop, r_gaps = recovery.delta("queue_dropped"), recovery.delta("gaps")
    r_applied = recovery.delta("samples_applied")
    everyone = recovery.sent >= recovery.plants
    late_ok = gaps + r_gaps == dropped * run.K if everyone else gaps + r_gaps <= dropped * run.K
    report.row(f"  recovery at {_k(recovery.asked)} samples/s, {recovery.seconds:g} s: "
               "drops, applied", f"{r_drop}, {r_applied:,} of {recovery.sent_samples:,}",
               "0, all", r_drop == 0 and r_applied == recovery.sent_samples, value=r_drop)
    report.row("  gaps of overload + recovery = dropped samples",
               f"{gaps:,} + {r_gaps:,} = {gaps + r_gaps:,} vs {dropped * run.K:,}",
               "equal" if everyone else "<=", late_ok, value=gaps + r_gaps)


def plot_timeline(directory: Path, runs: list[Run]) -> str:
    """Applied samples/s (between polls) and the polled queue depth of every run over its
    time, one panel per run: ``bench-soak-timeline.png`` in `directory`; returns its name."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    name = "bench-soak-timeline.png"
    fig = Figure(figsize=(7.0, 2.4 * max(1, len(runs))), layout="constrained")
    FigureCanvasAgg(fig)
    ax = None
    for k, run in enumerate(runs):
        ax = fig.add_subplot(len(runs), 1, k + 1)
        t = np.array([p[0] for p in run.polls])
        applied = np.array([p[1].samples_applied for p in run.polls], dtype=np.float64)
        if t.size > 1:
            rate = np.diff(applied) / np.maximum(np.diff(t), 1e-9)
            ax.step(t[1:], rate, where="pre", label="applied samples/s")
        ax.axhline(run.asked, color="grey", linestyle="--", linewidth=0.8, label="asked")
        ax.set_title(f"{run.name}: {run.plants:,} plants, K = {run.K}", fontsize=9)
        ax.set_ylabel("samples/s")
        ax.axvline(run.warmup, color="grey", linestyle=":", linewidth=0.8)
        depth = ax.twinx()
        depth.plot(t, [p[1].queue_depth for p in run.polls], color="tab:red", linewidth=0.8,
                   label="queue depth")
        depth.set_ylabel("queue depth (msgs)", color="tab:red")
        ax.legend(loc="lower right", fontsize=7)
    if ax is not None:
        ax.set_xlabel("s since the run's start")
    directory.mkdir(parents=True, exist_ok=True)
    fig.savefig(directory / name, dpi=110)
    return name


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    _results.add_output_args(parser)
    parser.add_argument("--keep", action="store_true", help="keep the temporary directory")
    parser.add_argument("--devices", type=int, default=1,
                        help="device processes per phase (default 1; the machine's cores are "
                        "shared with the service)")
    parser.add_argument("--seconds", type=float,
                        help="phase length (default 60; quick 10; tiny 2)")
    args = parser.parse_args()
    quick, tiny = args.quick, args.tiny
    args.p1 = 50 if tiny else 200 if quick else 1_000
    args.p2 = 100 if tiny else 2_000 if quick else 10_000
    args.k2 = 10
    args.seconds = args.seconds or (2.0 if tiny else 10.0 if quick else 60.0)
    if tiny:
        args.warmup = args.seconds / 4
    else:
        args.warmup = args.seconds / 4 if quick else min(15.0, args.seconds / 4)
        args.warmup = max(args.warmup, min(3.0, args.seconds / 2))
    args.rss_s = 0.5 if tiny else 1.0  # the tiny phases would see one reading only
    args.recovery_s = 1.0 if tiny else 5.0 if quick else 10.0
    args.drain_timeout = 10.0 if tiny else 30.0 if quick else 60.0
    if args.devices < 1 or args.seconds <= 0:
        parser.error("--devices must be >= 1 and --seconds > 0")

    return run_reported("soak", "wynda-bench-soak-", args.keep, lambda work: Soak(args, work),
                        bench="soak", title="A fleet at 100 Hz per plant (soak)",
                        json_path=args.json)


if __name__ == "__main__":
    sys.exit(main())
