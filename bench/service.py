"""Service benchmark: the running wynda service against raw Zenoh, side by side in one run.

    .venv/bin/python bench/service.py            # full: 10,000 plants, a few minutes
    .venv/bin/python bench/service.py --quick    # smoke run: 2,000 plants, smaller N, < 60 s
    .venv/bin/python bench/service.py --tiny     # seconds: 100 plants; only checks that it runs

Every party is its own process (``subprocess.Popen``): the service is ``python -m wynda serve``
(a Zenoh router; default settings apart from ``--listen`` and ``--data-dir``), and the raw
baselines, the devices (publisher), the ParamUpdate subscriber and the getter are roles of
``bench/_service_roles.py``. All traffic is on 127.0.0.1, ports are picked by binding port 0,
data dirs are temporary, every process is stopped by its PID at the end (also on errors), and
every wait is bounded. This process only orchestrates: it registers the plants, polls the
service's stats queryable and collects the children's reports. The measuring code it shares
with ``bench/soak.py`` and ``bench/scaling.py`` (registration, the timed ingest, the raw run, the
latency phase, the report table and its JSON form) is in ``_service_procs.py``.

Device modes. The target scenario has the devices use *declared* publishers (one per plant
key, BLOCK). The ingest, latency and batch measurements are also run with devices that call
``session.put`` (BLOCK) without declaring publishers: a router holding thousands of declared
publishers routes other keys more slowly (with plant-first keys this had cost ≈ 2–3 ms per
ParamUpdate at 10⁴ plants, with ``params/<id>`` 30–42 µs, with ``params/plant/<id>`` 7 µs;
docs/ARCHITECTURE.md), and the second mode keeps that cost apart from the service's own. Each
mode has its own raw baseline with the same publisher program and the same N and runs, and
the raw and the service runs alternate (raw, service, raw, service, ...): the ratio is the
median of the ratios of runs side by side, not of figures taken minutes apart (a run of the
baselines first had measured raw 311k/s, and the service 97k/s three minutes later, on a
machine whose speed had halved meanwhile). The session.put mode runs first.

What is measured, per device mode:

1. Raw baseline: a raw zenoh-python router process with one wildcard subscriber on
   ``wynda/@v1/sample/plant/*`` whose callback only counts, and the publisher process putting
   N single messages round-robin over the plant keys. The payloads are the very Sample bytes
   of (2). Rate = (N - 1) / (last - first arrival), stamped in the subscriber. Its router and
   publisher (a process of its own, beside the service's devices) are up only for the
   single-sample runs, each run just before a service run.
2. Service ingest of single Samples over the registered (2, 6) plants (Ψ sent by the device):
   N canonical Sample payloads, pre-encoded before timing, seq increasing per plant,
   round-robin. This process polls ``samples_applied`` at a fixed cadence (20 ms) and fits
   the steady slope: a
   least-squares line through the first poll of each new counter value between 10 % and 90 %
   of N (the counter moves in micro-batch steps). With fewer than 4 such points it uses the
   end-to-end rate N / (t_all_applied - t_first_sent), which is printed in any case.
   queue_dropped and samples_rejected must stay 0.
3. SampleBatches of 100 samples to 1,000 of the plants: samples applied per second,
   end-to-end (a batch run is only a few micro-batches, too few steps for a slope). As many
   runs as the single-sample rows, and their median: the first run of a mode comes after a
   calm spell in which the service handed its freed heap back (`service._app._Trim`), and
   it faults in anew the pages that hold the ~250 MB the devices send ahead (measured: ≈ 80,000
   page faults and 0.5–0.9 s more service CPU than the next run, 0.78–1.07M against
   1.09–1.6M samples/s; with two runs their median was the mean of a cold and a warm one).
4. Latency: the publisher paces single Samples at half the rate of (2) round-robin over all
   plants, with ``t = time.time()`` at send; a subscriber process on ``…/params/plant/*``
   records time.time() - update.t for every ParamUpdate (default schedule: every 10th sample,
   at most 20 Hz per plant). p50 / p99 / max of each phase; the row is the phase with the
   median p99 of 3 back-to-back phases (the others' p99 beside it), as the rates are the median
   of 3 runs: on these shared 2-vCPU machines one phase's p99 is a sample of the machine's
   moment (identical consecutive phases in one service measured 7.7–27.5 ms) more than of the
   service. Before the first phase, plant i gets i % 10 untimed
   extra samples, so that the plants' publish schedules are staggered as in a fleet whose
   devices did not all start together (otherwise every plant's 10th sample falls in the same
   round and all ParamUpdates come in one burst). Each phase also reports the CPU that the
   service, the devices and the subscriber used while the publisher paced (cores, from
   /proc: the service's Python threads apart from Zenoh's), since all of them share this
   machine's cores: the typical phase's figures are a row of the table.
4'. Latency floor (declared publishers): each service phase is followed at once by a phase
   of the same publisher program, pacing and ParamUpdate subscriber through a raw
   zenoh-python relay (role ``raw-relay``: a router whose wildcard subscriber feeds a FIFO
   channel, a worker thread that answers every 10th sample of a plant with a ParamUpdate
   carrying that sample's t, put from a client session on the router, as the service does),
   with devices and a subscriber of its own, at the same rate, the median likewise (with the
   relay's CPU and the devices'). Phase by phase, so that each pair meets the machine in the
   same moment (run minutes after the service's phases, the floor's p99 had measured
   3.8–12.8 ms in one run and 20–51 ms in another). The idle side of a pair costs nothing
   but memory. No target: it shows how much of the latency is Zenoh, a Python thread and
   the machine at that moment, and how much is the service.

Independent of the mode (measured with no device connected):

5. Model get: p50 round trip of sequential ``get(…/model/plant/<id>)`` against the service vs
   a raw queryable process replying a payload of the same bytes (a real ModelSnapshot), from
   one getter process with a client session to each, in alternating blocks after a warm-up.
6. Memory: the service's VmRSS (/proc/<pid>/status) with 0 plants, after 1 plant and one
   sample (which loads the numba kernels), after half the plants with one sample each and
   after all of them — each read every 0.5 s for 12 s (more than the default 10 s snapshot
   interval, so the checkpoint that serialises every newly dirty plant has run) and taken at
   the end. The target ("per plant beyond a fixed base") is the growth per plant over the
   second half, (RSS_all - RSS_half) / (plants - half): what one more plant costs, without
   what grows once with the first plants (SQLite's page cache up to its cap, the threads'
   malloc arenas). (RSS_all - RSS_0) / plants and the same without the one-time kernel load,
   (RSS_all - RSS_1) / (plants - 1), are reported too.

Registration (gets on ``…/register``, 32 in flight, before any device connects) is timed for
information, and the service's log is scanned for warnings and errors.

Sizes (full / --quick): 10,000 / 2,000 plants; N = 200,000 / 100,000 single samples, 3 / 1
runs per device mode; batches: 1,000 plants x 20 / 4 batches x 100 samples, 3 / 1 runs; latency
3 / 1 phases of 10 / 3 s. Runs in the table are medians with the (min-max) of the runs. ``--tiny``
(100 plants, N = 500, 20 plants x 1 batch, 0.5 s latency phases, 1 run each; ~15 s) only proves
that every process starts, measures and stops: its figures are far from the targets' scenario
and its verdicts mean nothing (the exit status still follows them).

``--json PATH`` also writes the table as a `_results.Results` (bench "service"): one section per
``[title]`` row; the raw baseline is the peer ("raw Zenoh") of the service's single-sample row
and of the model-get row, with their ratio; ``value`` is the row's number in SI units (samples/s,
s, bytes, counts) and ``limit`` its target in those units. ``--plots`` is accepted (for
``python -m bench``) but this script draws no plot.

Reading the output: one line per run as it happens, then the table with pass/FAIL against the
targets. INCOMPLETE means that not all samples were applied within the run's time bound; its
rate is what was applied by then. The latency lines also give the worst latency of each 0.5 s
of the phase, which shows whether a tail comes from one stall (e.g. a checkpoint) or from
everywhere. Exit status: 0 all targets met, 2 some missed, 1 the benchmark itself failed.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, NamedTuple

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _results
import numpy as np
from _service_common import (
    DT,
    ENCODING,
    N_PARAMS,
    N_STATES,
    SEQ0,
    SampleFactory,
    plant_id,
    sample_key,
)
from _service_procs import (
    BenchError,
    Child,
    Ingest,
    Latency,
    Report,
    ServiceProcess,
    cpu_figures,
    describe_cpu,
    describe_latency,
    endpoint,
    ingest,
    latency_run,
    log_findings,
    raw_baseline,
    register,
    relay_run,
    run_reported,
    spread,
    stagger,
)
from _service_procs import fmt_k as _k

from schemas import keys
from schemas.messages import PlantSpec

TARGETS: Final = {"ratio": 0.5, "batch": 1_000_000.0, "p99_ms": 10.0, "get_ratio": 2.0,
                  "bytes_per_plant": 3000.0}
K_BATCH: Final = 100


class _Floor(NamedTuple):
    """The raw relay's processes for the latency's floor, and its plants' next seq."""

    relay: Child
    pub: Child
    params: Child
    seq: np.ndarray


@dataclass
class Mode:
    """The results of one device mode."""

    name: str
    raw: list[float] = field(default_factory=list)
    singles: list[Ingest] = field(default_factory=list)
    batches: list[Ingest] = field(default_factory=list)
    latency: list[Latency] = field(default_factory=list)  # its phases, in order
    relay: list[Latency] = field(default_factory=list)  # the raw relay's (the floor)
    declare_s: float = 0.0

    @property
    def ratio(self) -> float:
        """The median of service/raw over the runs side by side."""
        return statistics.median(s.rate / r for s, r in zip(self.singles, self.raw, strict=True))

    @property
    def single_rate(self) -> float:
        return statistics.median(s.rate for s in self.singles)

    @property
    def batch_rate(self) -> float:
        return statistics.median(b.rate for b in self.batches)


# --- report ---------------------------------------------------------------------------------


def mode_rows(report: Report, mode: Mode, spec: bool) -> None:
    """The table rows of one device mode. In the JSON results the raw baseline is the peer
    of the service's single-sample row (one row with both figures and the ratio), not a row
    of its own."""
    methods = sorted({s.method for s in mode.singles})
    report.section(mode.name + (" — the target scenario" if spec else " — diagnostic"))
    raw = spread(mode.raw)
    report.row("raw pub->sub, single msgs", raw, json=False)
    single_figure = f"service applied, single ({'/'.join(methods)})"
    single = (spread([s.rate for s in mode.singles])
              + ("" if all(s.complete for s in mode.singles) else " INCOMPLETE"))
    report.row(single_figure, single, json=False)
    ratio = mode.ratio
    report.row("  ratio service/raw", f"{ratio:.2f}", f">= {TARGETS['ratio']}",
               ratio >= TARGETS["ratio"], figure=single_figure, wynda=single,
               peers={"raw Zenoh": raw}, ratio=f"{ratio:.2f}", value=mode.single_rate,
               # (the limit the pairs' ratio implies, so that value / limit = ratio / target)
               limit=TARGETS["ratio"] * mode.single_rate / ratio, sense="min")
    dropped = sum(s.dropped for s in mode.singles)
    rejected = sum(s.rejected for s in mode.singles)
    report.row("  queue_dropped / samples_rejected", f"{dropped} / {rejected}", "0 / 0",
               dropped == 0 and rejected == 0, value=dropped + rejected)
    report.row("service applied, batches of 100 (end-to-end)",
               spread([b.rate for b in mode.batches], " samples/s")
               + ("" if all(b.complete for b in mode.batches) else " INCOMPLETE"),
               f">= {_k(TARGETS['batch'])}/s", mode.batch_rate >= TARGETS["batch"],
               value=mode.batch_rate, limit=TARGETS["batch"], sense="min")
    lat, relay = _typical(mode.latency), _typical(mode.relay)
    if lat is not None:
        s = lat.summary
        figure = f"ParamUpdate latency at {_k(lat.sent_rate)} samples/s"
        measured = _latency_figures(lat, mode.latency)
        floor = {} if relay is None else {"raw Zenoh relay": _latency_figures(relay, mode.relay)}
        report.row(figure, measured, f"p99 <= {TARGETS['p99_ms']:g} ms",
                   s["p99"] <= TARGETS["p99_ms"], figure=figure, wynda=measured, peers=floor,
                   value=s["p99"] * 1e-3, limit=TARGETS["p99_ms"] * 1e-3)
        if floor:
            report.row("  raw Zenoh relay, same devices and rate, phase by phase (floor)",
                       floor["raw Zenoh relay"], json=False)
        if lat.cpu:  # the machine's share: how close to saturation that phase ran
            figure = "  CPU during that latency phase, cores"
            cpu = cpu_figures(lat.cpu)
            relay_cpu = {} if relay is None or not relay.cpu else {
                "raw Zenoh relay": cpu_figures(relay.cpu)}
            report.row(figure, cpu, figure=figure.strip(), wynda=cpu, peers=relay_cpu)
    else:
        report.row("ParamUpdate latency", "no ParamUpdate received", "p99 <= 10 ms", False)


def _typical(phases: list[Latency]) -> Latency | None:
    """The phase with the median p99 of those that received ParamUpdates (of an even number,
    the higher of the two middle ones), or None."""
    measured = sorted((p for p in phases if "p99" in p.summary), key=lambda p: p.summary["p99"])
    return measured[len(measured) // 2] if measured else None


def _latency_figures(lat: Latency, phases: list[Latency]) -> str:
    """The table's figure of the typical phase `lat`, with every phase's p99 when several."""
    s = lat.summary
    each = [f"{p.summary['p99']:.2f}" for p in phases if "p99" in p.summary]
    spread_ = f" (phases {', '.join(each)})" if len(each) > 1 else ""
    return f"p50 {s['p50']:.2f} ms, p99 {s['p99']:.2f} ms{spread_}, max {s['max']:.1f} ms"


def _phase_label(name: str, phase: int, phases: int) -> str:
    return f"{name}, phase {phase + 1}" if phases > 1 else name


# --- the run --------------------------------------------------------------------------------


class Bench:
    """The state of one run: its processes, the plants' next seq, the settings."""

    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        self.args = args
        self.P: int = args.plants
        self.work = work
        self.logs = work / "logs"
        self.logs.mkdir()
        self.children: list[Child] = []
        self.services: list[ServiceProcess] = []
        self.next_seq = np.full(self.P, SEQ0, dtype=np.int64)
        self.per_plant = max(1, args.n // self.P)
        self.n_single = self.per_plant * self.P

    def child(self, name: str, *args: str) -> Child:
        child = Child(name, list(args), self.logs)
        self.children.append(child)
        return child

    def pub(self, name: str, ep: str, undeclared: bool) -> tuple[Child, dict[str, Any]]:
        extra = ["--undeclared"] if undeclared else []
        pub = self.child(name, "pub", "--connect", ep, "--plants", str(self.P), *extra)
        return pub, pub.wait("ready", 300.0)

    def stop_all(self) -> None:
        for child in self.children:
            child.stop()
        for svc in self.services:
            svc.stop()

    # --- phases -----------------------------------------------------------------------------

    def single(self, svc: ServiceProcess, pub: Child, mode: Mode, undeclared: bool,
               runs: int, per_plant: int, poll_s: float) -> None:
        """`runs` single-sample runs through the service, each just after a raw baseline run
        with the same publisher program and N (its router and publisher up for these only)."""
        ep = endpoint()
        tag = mode.name.split()[0]
        raw_sub = self.child(f"raw-sub-{tag}", "raw-sub", "--listen", ep)
        raw_sub.wait("ready", 60.0)
        raw_pub, ready = self.pub(f"raw-pub-{tag}", ep, undeclared)
        for _ in range(runs):
            r = raw_baseline(raw_pub, raw_sub, self.n_single, self.next_seq)
            mode.raw.append(r["rate"])
            print(f"raw pub->sub, {mode.name}: {_k(r['rate'])}/s, publisher "
                  f"{_k(r['pub_rate'])}/s, {ready['size']} B payloads, lost "
                  f"{self.n_single - r['count']}; publisher setup {ready['declare_s']:.1f} s",
                  flush=True)
            s = ingest(svc, pub, {"cmd": "single", "lo": 0, "seq": self.next_seq.tolist(),
                                  "per_plant": per_plant}, per_plant * self.P,
                       self.args.run_timeout, poll_s)
            self.next_seq += per_plant
            mode.singles.append(s)
            print(f"service single, {mode.name}: {_k(s.rate)}/s ({s.method}), end-to-end "
                  f"{_k(s.e2e)}/s{'' if s.complete else ' INCOMPLETE'}, publisher "
                  f"{_k(s.pub_rate)}/s, queue max {s.max_depth:,}, drained {s.drain_s:.2f} s "
                  f"after the last put, {s.params:,} ParamUpdates; dropped {s.dropped}, "
                  f"rejected {s.rejected}, dup {s.duplicates}, gaps {s.gaps}", flush=True)
            if not svc.settle(self.args.run_timeout):
                print("  the service did not settle", flush=True)
        raw_pub.stop()
        raw_sub.stop()

    def batches(self, svc: ServiceProcess, pub: Child, mode: Mode, runs: int, batches: int,
                poll_s: float) -> None:
        bp = self.args.batch_plants
        for _ in range(runs):
            b = ingest(svc, pub, {"cmd": "batch", "lo": 0, "seq": self.next_seq[:bp].tolist(),
                                  "K": K_BATCH, "batches": batches},
                       bp * batches * K_BATCH, self.args.run_timeout, poll_s, slope=False)
            self.next_seq[:bp] += batches * K_BATCH
            mode.batches.append(b)
            print(f"service batches, {mode.name}: {_k(b.rate)} samples/s end-to-end"
                  f"{'' if b.complete else ' INCOMPLETE'} ({bp:,} plants x {batches} x "
                  f"{K_BATCH}), publisher {_k(b.pub_rate)} batches/s, {b.params:,} "
                  f"ParamUpdates; dropped {b.dropped} messages, rejected {b.rejected}, "
                  f"gaps {b.gaps}", flush=True)
            svc.settle(self.args.run_timeout)

    def latency(self, svc: ServiceProcess, pub: Child, params: Child, mode: Mode,
                floor: _Floor | None = None) -> None:
        """The mode's paced phases at half its single rate; with `floor`, each followed at
        once by a phase of the raw relay at the same rate (the floor of that moment)."""
        if not stagger(svc, pub, self.next_seq, self.args.run_timeout):
            print("  the stagger samples did not settle", flush=True)
        rate = 0.5 * mode.single_rate
        phases = self.args.latency_phases
        for phase in range(phases):
            lat = latency_run(svc, pub, params, self.next_seq, rate, self.args.latency_s,
                              self.args.run_timeout)
            mode.latency.append(lat)
            print(describe_latency(_phase_label(mode.name, phase, phases), lat), flush=True)
            if floor is not None:
                self.floor_phase(floor, mode, rate, _phase_label(mode.name, phase, phases))

    def start_floor(self, undeclared: bool) -> _Floor:
        """The latency's floor: the raw relay (`_service_roles.raw_relay`), a devices process
        and a ParamUpdate subscriber of its own, ready for `floor_phase`."""
        every = PlantSpec(n_states=N_STATES, n_params=N_PARAMS, dt=DT).publish.every
        ep = endpoint()
        relay = self.child("raw-relay", "raw-relay", "--listen", ep, "--every", str(every))
        relay.wait("ready", 60.0)
        pub, _ = self.pub("relay-pub", ep, undeclared)
        params = self.child("relay-params", "params-sub", "--connect", ep)
        params.wait("ready", 60.0)
        return _Floor(relay, pub, params, np.full(self.P, SEQ0, dtype=np.int64))

    def floor_phase(self, floor: _Floor, mode: Mode, rate: float, label: str) -> None:
        """One paced phase through the raw relay, the same devices program and rate as the
        service phase just before it."""
        lat = relay_run(floor.relay, floor.pub, floor.params, floor.seq, rate,
                        self.args.latency_s)
        mode.relay.append(lat)
        s = lat.summary
        figures = (f"p50 {s['p50']:.2f} ms, p90 {s['p90']:.2f} ms, p99 {s['p99']:.2f} ms, "
                   f"max {s['max']:.1f} ms; ") if "p99" in s else ""
        print(f"latency, raw Zenoh relay ({label}): {figures}paced {_k(lat.sent_rate)}/s for "
              f"{lat.seconds:.1f} s, {s['used']:,} ParamUpdates{describe_cpu(lat.cpu)}",
              flush=True)

    def model_gets(self, svc: ServiceProcess) -> tuple[float, float, dict[str, Any]]:
        assert svc.session is not None
        replies = list(svc.session.get(keys.plant_key(plant_id(0), "model"), timeout=5.0))
        ok = [r.ok for r in replies if r.ok is not None]
        if not ok:
            raise BenchError("service: no model reply")
        payload_file = self.work / "model.bin"
        payload_file.write_bytes(ok[0].payload.to_bytes())
        q_ep = endpoint()
        rawq = self.child("raw-queryable", "raw-queryable", "--listen", q_ep, "--payload-file",
                          str(payload_file))
        rawq.wait("ready", 60.0)
        getter = self.child("getter", "getter", "--service", svc.endpoint, "--raw", q_ep)
        getter.wait("ready", 60.0)
        getter.send(cmd="run", plants=list(range(0, self.P, max(1, self.P // 200))),
                    warmup=self.args.warmup, blocks=self.args.blocks, per_block=50)
        gets = getter.wait("result", 300.0)
        getter.stop()
        rawq.stop()
        rtt_s = np.asarray(gets["rtt_us"]["service"])
        rtt_r = np.asarray(gets["rtt_us"]["raw"])
        if rtt_s.size == 0 or rtt_r.size == 0:
            raise BenchError(f"model gets failed: {gets['failed']}")
        p50_s, p50_r = float(np.median(rtt_s)), float(np.median(rtt_r))
        print(f"model get: service p50 {p50_s:.0f} µs p99 {np.percentile(rtt_s, 99):.0f} µs, "
              f"raw p50 {p50_r:.0f} µs p99 {np.percentile(rtt_r, 99):.0f} µs ({rtt_s.size} + "
              f"{rtt_r.size} gets, {gets['size']['service']} / {gets['size']['raw']} B, "
              f"failed {gets['failed']})", flush=True)
        return p50_s, p50_r, gets

    def log_tails(self) -> list[str]:
        return [svc.log_tail() for svc in self.services]

    def measure(self, report: Report) -> None:
        args, P = self.args, self.P
        mode = _results.mode_name(args)
        print(f"wynda service benchmark{'' if mode == 'full' else f' ({mode})'}: {P:,} plants of "
              f"({N_STATES}, {N_PARAMS}), N = {self.n_single:,} single samples x "
              f"{args.repeats}, batches {args.batch_plants:,} plants x {args.batches} x "
              f"{K_BATCH}; Python {platform.python_version()}, {os.cpu_count()} CPUs; "
              f"logs in {self.logs}", flush=True)
        declared = Mode("declared publishers")
        undeclared = Mode("session.put devices")

        # 6. memory, while the service is fresh; registration before any device connects
        svc = ServiceProcess(endpoint(), self.work / "data", self.logs)
        self.services.append(svc)
        svc.start()
        assert svc.session is not None
        time.sleep(1.0)
        rss0 = svc.rss()
        register(svc, 0, 1)
        svc.session.put(sample_key(0), SampleFactory(1).payload(0, SEQ0, SEQ0 * DT),
                        encoding=ENCODING)
        self.next_seq[0] += 1
        first = time.monotonic()
        svc.wait_applied(1, 120.0)
        first_s = time.monotonic() - first
        time.sleep(0.5)
        rss1 = svc.rss()
        pub, _ = self.pub("pub-put", svc.endpoint, undeclared=True)
        # Two halves, RSS after each: the second half's growth per plant is the marginal cost
        # of a plant — "beyond a fixed base" — free of what grows once with the first plants
        # (SQLite's page cache up to its 2 MiB cap, the threads' malloc arenas, Zenoh tables).
        half = max(2, P // 2)
        elapsed, failed, why = 0.0, 0, ""
        rss_at: list[int] = []
        rss_seen: list[int] = []
        for lo, hi in ((1, half), (half, P)):
            took, bad, reason = register(svc, lo, hi)
            elapsed, failed, why = elapsed + took, failed + bad, why or reason
            one_each = ingest(svc, pub, {"cmd": "single", "lo": lo,
                                         "seq": self.next_seq[lo:hi].tolist(), "per_plant": 1},
                              hi - lo, args.run_timeout, 0.02)
            self.next_seq[lo:hi] += 1
            svc.settle(30.0)
            # Every new plant is dirty now: the next periodic checkpoint serialises them. Read
            # RSS through one snapshot interval and use the last value, after that checkpoint.
            rss_seen = []
            until = time.monotonic() + args.rss_window_s
            while time.monotonic() < until:
                time.sleep(0.5)
                rss_seen.append(svc.rss())
            rss_at.append(rss_seen[-1])
        reg_rate = (P - 1) / elapsed
        print(f"registration: {P - 1:,} plants in {elapsed:.1f} s ({_k(reg_rate)}/s), "
              f"{failed} failed {why}; first sample applied after {first_s:.2f} s", flush=True)
        st = svc.stats()
        rss_half, rss2 = rss_at
        if st.plants != P or st.samples_applied != P:
            report.notes.append(f"memory phase: {st.plants} plants, {st.samples_applied} "
                                f"applied (expected {P} each)")
        per_plant = (rss2 - rss0) / P
        per_plant_warm = (rss2 - rss1) / (P - 1)
        marginal = (rss2 - rss_half) / (P - half)
        print(f"memory: RSS {rss0 / 2**20:.1f} MiB at 0 plants, {rss1 / 2**20:.1f} MiB after "
              f"1 plant + 1 sample, {rss_half / 2**20:.1f} MiB at {half:,}, "
              f"{rss2 / 2**20:.1f} MiB at {P:,} plants + 1 sample each "
              f"(range {min(rss_seen) / 2**20:.1f}-{max(rss_seen) / 2**20:.1f} MiB over the "
              f"last {args.rss_window_s:g} s; that ingest: {_k(one_each.e2e)}/s end-to-end)",
              flush=True)

        # 2-4 with session.put devices (the service's own capacity)
        params = self.child("params-sub", "params-sub", "--connect", svc.endpoint)
        params.wait("ready", 60.0)
        self.single(svc, pub, undeclared, True, args.repeats, self.per_plant, 0.02)
        self.latency(svc, pub, params, undeclared)
        self.batches(svc, pub, undeclared, args.repeats, args.batches, 0.02)
        pub.stop()

        # 5. model gets with no device connected
        p50_s, p50_r, _ = self.model_gets(svc)

        # 2-4 with declared publishers (the target scenario)
        pub, ready = self.pub("pub-declared", svc.endpoint, undeclared=False)
        declared.declare_s = float(ready["declare_s"])
        print(f"declared {P:,} publishers on the service in {declared.declare_s:.1f} s",
              flush=True)
        self.single(svc, pub, declared, False, args.repeats, self.per_plant, 0.02)
        floor = self.start_floor(undeclared=False)
        self.latency(svc, pub, params, declared, floor)
        for child in (floor.params, floor.pub, floor.relay):
            child.stop()
        self.batches(svc, pub, declared, args.repeats, args.batches, 0.02)
        pub.stop()
        params.stop()

        final = svc.stats()
        svc.stop()
        findings = log_findings(svc.log_path)

        # --- table ---------------------------------------------------------------------------
        mode_rows(report, declared, spec=True)
        mode_rows(report, undeclared, spec=False)
        report.section("no device connected")
        ratio = p50_s / p50_r
        report.row("model get p50, service/raw", f"{ratio:.2f} ({p50_s:.0f} / {p50_r:.0f} µs)",
                   f"<= {TARGETS['get_ratio']:g}x", ratio <= TARGETS["get_ratio"],
                   figure="model get p50", wynda=f"{p50_s:.0f} µs",
                   peers={"raw Zenoh": f"{p50_r:.0f} µs"}, ratio=f"{ratio:.2f}",
                   value=p50_s * 1e-6, limit=TARGETS["get_ratio"] * p50_r * 1e-6)
        report.row("memory per plant beyond a fixed base (RSS growth per plant, 2nd half)",
                   f"{_k(marginal)} B", f"<= {_k(TARGETS['bytes_per_plant'])} B",
                   marginal <= TARGETS["bytes_per_plant"], value=marginal,
                   limit=TARGETS["bytes_per_plant"])
        report.row("  all of it: (RSS - RSS at 0 plants) / plants", f"{_k(per_plant)} B",
                   value=per_plant, figure="memory per plant, RSS - RSS at 0 plants")
        report.row("  without the one-time kernel load", f"{_k(per_plant_warm)} B",
                   value=per_plant_warm,
                   figure="memory per plant without the one-time kernel load")
        report.row("registration", f"{_k(reg_rate)} plants/s", value=reg_rate)
        report.section("whole run")
        total_bad = final.queue_dropped + final.samples_rejected + final.gaps \
            + final.duplicates
        report.row("dropped / rejected / gaps / duplicates",
                   f"{final.queue_dropped} / {final.samples_rejected} / {final.gaps} / "
                   f"{final.duplicates}", "0", total_bad == 0, value=total_bad)
        report.row("service log warnings/errors", str(len(findings)), "0", not findings,
                   value=len(findings))
        report.notes.append(
            f"{final.samples_applied:,} samples applied, {final.params_published:,} "
            f"ParamUpdates published; the service stopped {svc.stop_s:.1f} s after SIGINT "
            f"(final checkpoint of {P:,} plants)")
        report.notes.extend(f"service log: {line}" for line in findings[:10])
        report.how = (
            f"Every party is its own process on 127.0.0.1: the service (python -m wynda "
            f"serve), raw Zenoh router/subscriber, devices, ParamUpdate subscriber and getter; "
            f"{P:,} plants of ({N_STATES}, {N_PARAMS}). Single-sample rates are the median "
            f"(min-max) of {args.repeats} run(s) of {self.n_single:,} samples (the steady slope "
            f"of samples_applied, end-to-end when too few polls: the row says which), batches "
            f"of {args.repeats} run(s) (end-to-end), "
            f"per device mode; latency is the phase of median p99 of {args.latency_phases} "
            f"paced phase(s) of {args.latency_s:g} s at half the single rate; model get p50 of "
            f"{args.blocks} x 50 alternating gets per side.")
        if mode == "tiny":
            report.notes.append("--tiny: sizes far below the targets' scenario; it only "
                                "checks that the benchmark runs, its verdicts mean nothing")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    _results.add_output_args(parser)
    parser.add_argument("--keep", action="store_true", help="keep the temporary directory")
    parser.add_argument("--plants", type=int, help="default 10,000 (quick: 2,000; tiny: 100)")
    args = parser.parse_args()
    quick, tiny = args.quick, args.tiny
    args.plants = args.plants or (100 if tiny else 2_000 if quick else 10_000)
    if args.plants < 2:
        parser.error("--plants must be >= 2")
    args.n = 500 if tiny else 100_000 if quick else 200_000
    args.repeats = 1 if quick or tiny else 3
    args.batch_plants = min(20 if tiny else 1_000, args.plants)
    args.batches = 1 if tiny else 4 if quick else 20
    args.latency_s = 0.5 if tiny else 3.0 if quick else 10.0
    args.latency_phases = 1 if quick or tiny else 3
    args.warmup = 5 if tiny else 20 if quick else 50
    args.blocks = 2 if quick or tiny else 6
    args.run_timeout = 20.0 if tiny else 60.0 if quick else 180.0
    args.rss_window_s = 0.5 if tiny else 2.0 if quick else 12.0

    return run_reported("benchmark", "wynda-bench-service-", args.keep,
                        lambda work: Bench(args, work), bench="service",
                        title="The running service against raw Zenoh", json_path=args.json)


if __name__ == "__main__":
    sys.exit(main())
