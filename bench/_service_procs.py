"""Process handling and the shared measurements of ``bench/service.py``, ``bench/soak.py`` and
``bench/scaling.py``: free ports, role children, the service process, registration, the timed
ingest, the raw pub->sub run, the paced latency phase, and the report table with its JSON form
(`_results.Results`).

Every process is started with ``subprocess.Popen`` (no shell, so its PID is the process) and
stopped by that PID: role children get ``quit`` on stdin, then SIGTERM, then SIGKILL; the
service gets SIGINT (its clean stop writes a final checkpoint), then SIGKILL after a grace
period. Children also exit when their stdin closes, i.e. when the orchestrator dies.

The measurements are described in ``bench/service.py``'s docstring (items 1, 2 and 4); they live
here so that the three scripts measure exactly the same way.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Final, Protocol

import _results
import numpy as np
import zenoh
from _service_common import DT, ENCODING, N_PARAMS, N_STATES, client_config, plant_id

from schemas import codec, keys
from schemas.messages import ModelSnapshot, PlantSpec, ServiceStats

ROOT: Final = Path(__file__).resolve().parents[1]
ROLES: Final = ROOT / "bench" / "_service_roles.py"
POLL_S: Final = 0.02


class BenchError(RuntimeError):
    """A process did not answer as expected; the message says which and why."""


def free_port() -> int:
    """A TCP port that was free a moment ago (bind port 0 on 127.0.0.1)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def _stop_pid(proc: subprocess.Popen[Any], grace_s: float, sig: int = signal.SIGTERM) -> None:
    """Signal the process by its PID, wait `grace_s`, then SIGKILL it."""
    if proc.poll() is not None:
        return
    try:
        os.kill(proc.pid, sig)
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    except ProcessLookupError:
        pass


class Child:
    """One role process of ``_service_roles.py`` (or another `script` speaking its protocol,
    such as ``_soak_devices.py``): JSON commands in, JSON events out."""

    def __init__(self, name: str, args: Sequence[str], logs: Path,
                 script: Path = ROLES) -> None:
        self.name = name
        self.log_path = logs / f"{name}.log"
        self._log: IO[str] = self.log_path.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, str(script), *args], cwd=ROOT, stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=self._log, text=True, bufsize=1,
        )
        self._events: queue.Queue[dict[str, Any] | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, name=f"read-{name}", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                self._events.put(json.loads(line))
            except json.JSONDecodeError:
                self._events.put({"event": "noise", "line": line})
        self._events.put(None)

    def send(self, **command: Any) -> None:
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(json.dumps(command) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError as exc:
            raise BenchError(f"{self.name} exited ({self._tail()})") from exc

    def _tail(self) -> str:
        self._log.flush()
        lines = self.log_path.read_text(errors="replace").strip().splitlines()
        return " | ".join(lines[-5:]) or f"exit code {self.proc.poll()}"

    def wait(self, event: str, timeout: float) -> dict[str, Any]:
        """The next `event` line (other events are skipped); BenchError on error/exit/timeout."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BenchError(f"{self.name}: no {event!r} within {timeout:g} s")
            try:
                got = self._events.get(timeout=min(left, 1.0))
            except queue.Empty:
                continue
            if got is None:
                raise BenchError(f"{self.name} exited before {event!r} ({self._tail()})")
            if got.get("event") == "error":
                raise BenchError(f"{self.name}: {got.get('message')}")
            if got.get("event") == event:
                return got

    def poll(self, event: str) -> dict[str, Any] | None:
        """A pending `event` line, if one has arrived (others are skipped)."""
        while True:
            try:
                got = self._events.get_nowait()
            except queue.Empty:
                return None
            if got is None:
                raise BenchError(f"{self.name} exited ({self._tail()})")
            if got.get("event") == "error":
                raise BenchError(f"{self.name}: {got.get('message')}")
            if got.get("event") == event:
                return got

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                self.send(cmd="quit")
                self.proc.wait(5)
            except (BenchError, OSError, subprocess.TimeoutExpired):
                pass
        _stop_pid(self.proc, 5.0)
        self._log.close()


class ServiceProcess:
    """``python -m wynda serve`` on `ep`, and a client session of this process to it."""

    def __init__(self, ep: str, data_dir: Path, logs: Path) -> None:
        self.endpoint = ep
        self.log_path = logs / "service.log"
        self._log = self.log_path.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "wynda", "serve", "--listen", ep, "--data-dir",
             str(data_dir)], cwd=ROOT, stdin=subprocess.DEVNULL, stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        self.session: zenoh.Session | None = None
        self.stop_s = 0.0

    def start(self, timeout: float = 120.0) -> None:
        """Wait for the service's start-up log line (or 20 s), then for a stats reply."""
        started = time.monotonic()
        deadline = started + timeout
        while "listening on" not in self.log_path.read_text(errors="replace"):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise BenchError(f"service did not start: {self.log_tail()}")
            if time.monotonic() - started > 20.0:
                break  # the log line may have changed: the stats query decides
            time.sleep(0.05)
        while self.session is None:
            try:
                self.session = zenoh.open(client_config(self.endpoint))
            except zenoh.ZError as exc:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise BenchError(f"cannot connect to the service: {exc}") from exc
                time.sleep(0.5)
        while self.stats_or_none() is None:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise BenchError(f"service: no stats reply ({self.log_tail(3)})")
            time.sleep(0.05)

    def log_tail(self, lines: int = 8) -> str:
        self._log.flush()
        return " | ".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])

    def stats_or_none(self, timeout: float = 5.0) -> ServiceStats | None:
        assert self.session is not None
        found = None
        for reply in self.session.get(keys.service_wildcard(), timeout=timeout):
            if reply.ok is not None:
                found = codec.decode(reply.ok.payload.to_bytes(), ENCODING, ServiceStats)
        return found

    def stats(self) -> ServiceStats:
        got = self.stats_or_none()
        if got is None:
            raise BenchError(f"service: no stats reply ({self.log_tail(3)})")
        return got

    def rss(self) -> int:
        """VmRSS of the service process, bytes."""
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise BenchError("no VmRSS in /proc status")

    def wait_applied(self, target: int, timeout: float) -> ServiceStats:
        deadline = time.monotonic() + timeout
        while True:
            st = self.stats()
            if st.samples_applied >= target or time.monotonic() > deadline:
                return st
            time.sleep(POLL_S)

    def settle(self, timeout: float) -> bool:
        """Wait until the ingest queue is empty, no sample is held behind a hole (it is
        applied or counted as a gap when its reorder window ends) and samples_applied stands
        still."""
        deadline = time.monotonic() + timeout
        previous = -1
        while time.monotonic() < deadline:
            st = self.stats()
            if st.queue_depth == 0 and st.samples_held == 0 and \
                    st.samples_applied == previous:
                return True
            previous = st.samples_applied
            time.sleep(0.1)
        return False

    def stop(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.proc.poll() is None:
            started = time.monotonic()
            _stop_pid(self.proc, 120.0, signal.SIGINT)  # the final checkpoint of every plant
            self.stop_s = time.monotonic() - started
        self._log.close()


# --- measurements ---------------------------------------------------------------------------


def register(svc: ServiceProcess, lo: int, hi: int, window: int = 32,
             timeout: float = 20.0) -> tuple[float, int, list[str]]:
    """Register plants [lo, hi) with `window` gets in flight: (seconds, failures, examples)."""
    assert svc.session is not None
    session = svc.session
    spec = codec.encode(PlantSpec(n_states=N_STATES, n_params=N_PARAMS, dt=DT))
    pending: list[tuple[int, Any]] = []
    failures: list[str] = []

    def collect() -> None:
        index, replies = pending.pop(0)
        got = list(replies)
        ok = [r.ok for r in got if r.ok is not None]
        if len(ok) != 1:
            errors = [r.err.payload.to_bytes()[:200] for r in got if r.err is not None]
            failures.append(f"{plant_id(index)}: {len(ok)} ok replies, errors {errors}")
        elif index == lo:  # the reply is the plant's ModelSnapshot
            codec.decode(ok[0].payload.to_bytes(), ENCODING, ModelSnapshot)

    started = time.monotonic()
    for i in range(lo, hi):
        pending.append((i, session.get(keys.plant_key(plant_id(i), "register"), payload=spec,
                                       encoding=ENCODING, timeout=timeout)))
        if len(pending) >= window:
            collect()
    while pending:
        collect()
    return time.monotonic() - started, len(failures), failures[:3]


@dataclass
class Ingest:
    """One timed ingest run against the service."""

    n: int
    rate: float
    method: str  # "slope" or "end-to-end"
    e2e: float
    pub_rate: float
    complete: bool
    dropped: int
    rejected: int
    duplicates: int
    gaps: int
    max_depth: int
    drain_s: float
    params: int


def _steady_rate(t: np.ndarray, a: np.ndarray, n: int) -> float | None:
    """Slope through the first poll of each new counter value in [0.1 n, 0.9 n]."""
    new = np.ones(a.shape[0], dtype=bool)
    new[1:] = a[1:] != a[:-1]
    pick = new & (a >= 0.1 * n) & (a <= 0.9 * n)
    if pick.sum() < 4:
        return None
    return float(np.polyfit(t[pick], a[pick], 1)[0])


def ingest(svc: ServiceProcess, pub: Child, job: dict[str, Any], samples: int,
           timeout: float, poll_s: float, slope: bool = True) -> Ingest:
    """Run one publisher job and follow samples_applied until all `samples` are applied (or
    `timeout`, or 5 s without progress after the last put)."""
    pub.send(**job)
    pub.wait("prepared", 300.0)
    before = svc.stats()
    target = before.samples_applied + samples
    pub.send(cmd="go")
    polls: list[tuple[float, int]] = []
    done: dict[str, Any] | None = None
    max_depth = 0
    started = time.monotonic()
    deadline = started + timeout
    last_change, last_applied = started, before.samples_applied
    tick = started
    while True:
        st = svc.stats()
        now = time.monotonic()
        polls.append((now, st.samples_applied - before.samples_applied))
        max_depth = max(max_depth, st.queue_depth)
        if done is None:
            done = pub.poll("done")
        if st.samples_applied >= target or now > deadline:
            break
        if st.samples_applied != last_applied:
            last_change, last_applied = now, st.samples_applied
        elif done is not None and st.queue_depth == 0 and now - last_change > 5.0:
            break  # everything is sent, the queue is empty and nothing moves: lost samples
        tick = max(tick + poll_s, time.monotonic() - poll_s)
        time.sleep(max(0.0, tick - time.monotonic()))
    if done is None:
        done = pub.wait("done", max(10.0, deadline - time.monotonic()))
    after = svc.stats()
    t = np.array([p[0] for p in polls])
    a = np.array([p[1] for p in polls], dtype=np.float64)
    complete = after.samples_applied >= target
    first_sent = float(done["first"])
    if complete:
        t_all = float(t[a >= samples][0]) if (a >= samples).any() else time.monotonic()
        e2e = samples / (t_all - first_sent)
    else:  # what was applied by the deadline
        t_all = float("nan")
        e2e = float(a[-1]) / (float(t[-1]) - first_sent)
    steady = _steady_rate(t, a, samples) if slope else None
    return Ingest(
        n=samples, rate=steady if steady is not None else e2e,
        method="slope" if steady is not None else "end-to-end", e2e=e2e,
        pub_rate=float(done["rate"]), complete=complete,
        dropped=after.queue_dropped - before.queue_dropped,
        rejected=after.samples_rejected - before.samples_rejected,
        duplicates=after.duplicates - before.duplicates, gaps=after.gaps - before.gaps,
        max_depth=max_depth, drain_s=t_all - float(done["last"]),
        params=after.params_published - before.params_published,
    )


def raw_run(pub: Child, sub: Child, job: dict[str, Any], messages: int) -> dict[str, Any]:
    """One raw pub->sub run of a publisher job of `messages` messages: the subscriber's
    arrival rate (messages/s between its first and last arrival), how many arrived, the
    publisher's own rate, and the end-to-end rate (arrived / (last arrival - first put); the
    stamps are time.monotonic, system-wide on Linux)."""
    sub.send(cmd="expect", n=messages, timeout=120.0)
    sub.wait("armed", 10.0)
    pub.send(**job)
    pub.wait("prepared", 300.0)
    pub.send(cmd="go")
    done = pub.wait("done", 150.0)
    result = sub.wait("result", 150.0)
    span = float(result["last"]) - float(done["first"])
    return {"rate": float(result["rate"]), "count": int(result["count"]),
            "pub_rate": float(done["rate"]),
            "e2e": int(result["count"]) / span if span > 0 else float("nan")}


def raw_baseline(pub: Child, sub: Child, n: int, seq: np.ndarray) -> dict[str, Any]:
    """One raw pub->sub run of n single messages round-robin over the plants of `seq`, n //
    plants each (seq as in the service runs)."""
    P = seq.shape[0]
    return raw_run(pub, sub, {"cmd": "single", "lo": 0, "seq": seq.tolist(),
                              "per_plant": n // P}, n)


@dataclass
class Latency:
    asked: float
    sent_rate: float
    seconds: float
    backlog: int
    summary: dict[str, Any]
    published: int
    dropped: int
    rejected: int
    gaps: int
    settled: bool
    cpu: dict[str, ThreadCPU] = field(default_factory=dict)  # per process, during the phase


@dataclass(frozen=True)
class ThreadCPU:
    """CPU a process used over a span, in cores (CPU seconds per second): its Python threads
    (the interpreter's and numba's: Linux names them after the program) and its other threads
    (Zenoh's runtime: ``rx-0``, ``tx-0``, …)."""

    python: float
    other: float

    @property
    def total(self) -> float:
        return self.python + self.other


def _cpu_ticks(pid: int) -> tuple[int, int] | None:
    """(Python threads', other threads') user + system clock ticks of process `pid` so far,
    from /proc (None where there is none, or once it has exited). The process's own total
    counts the threads that have ended too; the other threads are its live ones with names of
    their own, so an ended one of those counts as a Python thread."""
    def ticks(stat: str) -> int:
        fields = stat[stat.rindex(")") + 2:].split()
        return int(fields[11]) + int(fields[12])  # utime, stime (fields 14 and 15 of stat)

    try:
        total = ticks(Path(f"/proc/{pid}/stat").read_text())
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    other = 0
    for task in tasks:
        try:
            stat = Path(f"/proc/{pid}/task/{task}/stat").read_text()
        except OSError:  # a thread that ended meanwhile
            continue
        if not stat[stat.index("(") + 1:stat.rindex(")")].startswith("python"):
            other += ticks(stat)
    return total - other, other


class CPUWatch:
    """What each of some processes used between `start` and `stop` (`ThreadCPU` by name)."""

    def __init__(self, pids: dict[str, int]) -> None:
        self._pids = pids
        self._tick = float(os.sysconf("SC_CLK_TCK")) if hasattr(os, "sysconf") else 100.0
        self._start: dict[str, tuple[int, int] | None] = {}
        self._began = 0.0

    def start(self) -> None:
        self._start = {name: _cpu_ticks(pid) for name, pid in self._pids.items()}
        self._began = time.monotonic()

    def stop(self) -> dict[str, ThreadCPU]:
        span = max(time.monotonic() - self._began, 1e-9) * self._tick
        used: dict[str, ThreadCPU] = {}
        for name, pid in self._pids.items():
            before, after = self._start.get(name), _cpu_ticks(pid)
            if before is not None and after is not None:
                used[name] = ThreadCPU(python=(after[0] - before[0]) / span,
                                       other=(after[1] - before[1]) / span)
        return used


def cpu_figures(cpu: dict[str, ThreadCPU], threads: bool = False) -> str:
    """Cores per process (`threads`: with its Python threads' and others' shares), and all
    of them together out of the machine's."""
    if threads:
        parts = [f"{name} {use.total:.2f} (Python threads {use.python:.2f}, others "
                 f"{use.other:.2f})" for name, use in cpu.items()]
    else:
        parts = [f"{name} {use.total:.2f}" for name, use in cpu.items()]
    total = sum(use.total for use in cpu.values())
    return f"{('; ' if threads else ', ').join(parts)}; together {total:.2f} of {os.cpu_count()}"


def describe_cpu(cpu: dict[str, ThreadCPU]) -> str:
    """The CPU line of a latency phase (nothing when it was not measured)."""
    return f"\n  CPU during the phase, cores: {cpu_figures(cpu, threads=True)}" if cpu else ""


def stagger(svc: ServiceProcess, pub: Child, seq: np.ndarray, timeout: float) -> bool:
    """Give plant i of plants 0 .. len(seq)-1 i % every untimed extra samples (every: the
    default publish schedule), advancing `seq` in place; True if they all settled.

    Without it every plant has had the same number of samples, so all would reach their
    10th sample in the same round, and a fleet whose devices started at different times does
    not look like that: the stagger spreads the ParamUpdates evenly over a latency phase."""
    every = PlantSpec(n_states=N_STATES, n_params=N_PARAMS, dt=DT).publish.every
    P = seq.shape[0]
    run = ingest(svc, pub, {"cmd": "single", "lo": 0, "seq": seq.tolist(), "per_plant": 0,
                            "stagger": every}, sum(i % every for i in range(P)), timeout, 0.1)
    seq += np.arange(P) % every
    return run.complete and svc.settle(timeout)


def paced_phase(pub: Child, params: Child, seq: np.ndarray, rate: float, seconds: float,
                applied: Callable[[int], object] | None = None,
                watch: CPUWatch | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Single Samples at `rate`/s for `seconds` (at least 1,000) round-robin over plants
    0 .. len(seq)-1 with ``t = time.time()`` at send, and what the ParamUpdate subscriber
    `params` measured (receipt - update.t): (the publisher's report, the subscriber's).
    `applied(sent)` waits until the receiver has taken all of them (else a fixed 1 s).
    Advances `seq` in place. `watch` is started at the publisher's go and stopped when it is
    done; what it measured is the report's ``cpu``."""
    P = seq.shape[0]
    total = max(1_000, int(rate * seconds))
    seconds = total / rate
    params.send(cmd="clear")
    params.wait("cleared", 10.0)
    pub.send(cmd="paced", lo=0, seq=seq.tolist(), rate=rate, total=total,
             limit_s=2 * seconds + 10)
    pub.wait("prepared", 30.0)
    since = time.time()
    if watch is not None:
        watch.start()
    pub.send(cmd="go")
    paced = pub.wait("done", 2 * seconds + 40)
    if watch is not None:
        paced["cpu"] = watch.stop()
    sent = int(paced["n"])
    seq += sent // P
    seq[: sent % P] += 1
    if applied is None:
        time.sleep(1.0)
    else:
        applied(sent)
        time.sleep(0.5)  # the last ParamUpdates in flight
    params.send(cmd="report", since=since)
    return paced, params.wait("report", 120.0)


def latency_run(svc: ServiceProcess, pub: Child, params: Child, seq: np.ndarray, rate: float,
                seconds: float, timeout: float) -> Latency:
    """One paced latency phase through the service (`paced_phase`, at least 1,000 plants)."""
    before = svc.stats()
    settled = False

    def applied(sent: int) -> None:
        nonlocal settled
        svc.wait_applied(before.samples_applied + sent, timeout)
        settled = svc.settle(timeout)

    watch = CPUWatch({"service": svc.proc.pid, "devices": pub.proc.pid,
                      "ParamUpdate subscriber": params.proc.pid})
    paced, summary = paced_phase(pub, params, seq, rate, seconds, applied, watch)
    after = svc.stats()
    return _latency(rate, paced, summary,
                    published=after.params_published - before.params_published,
                    dropped=after.queue_dropped - before.queue_dropped,
                    rejected=after.samples_rejected - before.samples_rejected,
                    gaps=after.gaps - before.gaps, settled=settled)


def relay_run(relay: Child, pub: Child, params: Child, seq: np.ndarray, rate: float,
              seconds: float) -> Latency:
    """The same paced phase through the raw relay (`_service_roles.raw_relay`, the process
    `relay`): the floor of the service's latency on this machine at this rate."""
    watch = CPUWatch({"relay": relay.proc.pid, "devices": pub.proc.pid,
                      "ParamUpdate subscriber": params.proc.pid})
    paced, summary = paced_phase(pub, params, seq, rate, seconds, watch=watch)
    return _latency(rate, paced, summary, published=int(summary["count"]), dropped=0,
                    rejected=0, gaps=0, settled=True)


def _latency(rate: float, paced: dict[str, Any], summary: dict[str, Any], *, published: int,
             dropped: int, rejected: int, gaps: int, settled: bool) -> Latency:
    """A phase's Latency from what `paced_phase` returned and the receiver's counts."""
    return Latency(asked=rate, sent_rate=float(paced["rate"]),
                   seconds=float(paced["last"]) - float(paced["first"]),
                   backlog=int(paced["max_backlog"]), summary=summary, published=published,
                   dropped=dropped, rejected=rejected, gaps=gaps, settled=settled,
                   cpu=paced.get("cpu", {}))


def describe_latency(label: str, lat: Latency) -> str:
    """The progress line of a latency phase (and the worst latency per 0.5 s)."""
    s = lat.summary
    figures = (f"p50 {s['p50']:.2f} ms, p90 {s['p90']:.2f} ms, p99 {s['p99']:.2f} ms, "
               f"p99.9 {s['p99.9']:.2f} ms, max {s['max']:.1f} ms; ") if "p99" in s else ""
    line = (f"latency, {label}: {figures}paced {fmt_k(lat.sent_rate)}/s for "
            f"{lat.seconds:.1f} s (asked {fmt_k(lat.asked)}/s, max publisher backlog "
            f"{lat.backlog}), {s['used']:,} ParamUpdates of this phase received "
            f"(+{s['earlier']} older) of {lat.published:,} published; dropped {lat.dropped}, "
            f"rejected {lat.rejected}, gaps {lat.gaps}"
            f"{'' if lat.settled else ', the service did not settle'}")
    if "worst_by_half_s" in s:
        line += f"\n  worst latency per 0.5 s of the phase, ms: {s['worst_by_half_s']}"
    return line + describe_cpu(lat.cpu)


def log_findings(path: Path) -> list[str]:
    """Warning/error lines and tracebacks of the service log, shortened."""
    return [line[:220] for line in path.read_text(errors="replace").splitlines()
            if any(w in line for w in (" WARNING ", " ERROR ", " CRITICAL ", "Traceback"))]


# --- report ---------------------------------------------------------------------------------


def fmt_k(x: float) -> str:
    """A count or rate with thousands separators ("n/a" for NaN)."""
    return "n/a" if x != x else f"{x:,.0f}"


def spread(values: Sequence[float], unit: str = "/s") -> str:
    """Median (min-max) of runs; the single value of a single run."""
    if len(values) == 1:
        return f"{fmt_k(values[0])}{unit}"
    return (f"{fmt_k(statistics.median(values))}{unit} ({fmt_k(min(values))}-"
            f"{fmt_k(max(values))})")


@dataclass
class _RowJSON:
    """How a table row appears in the JSON results, where that differs from the table."""

    figure: str | None = None  # None: the metric, without its indent
    wynda: str | None = None  # None: the measured text
    peers: dict[str, str] = field(default_factory=dict)
    ratio: str = ""
    value: float | None = None
    limit: float | None = None  # the target in the units of value
    sense: str = "max"  # "max": value <= limit is met; "min": value >= limit
    include: bool = True


@dataclass
class Report:
    """The terminal table (metric, measured, target, verdict; ``[title]`` rows start a section)
    and what its JSON form (`results`) needs besides: per row its number, a peer figure and
    ratio, and for the document the how-it-was-measured text and the plots saved."""

    rows: list[tuple[str, str, str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    json_rows: list[_RowJSON] = field(default_factory=list)
    how: str = ""
    plots: list[str] = field(default_factory=list)

    def row(self, metric: str, measured: str, target: str = "", ok: bool | None = None, *,
            value: float | None = None, limit: float | None = None, sense: str = "max",
            peers: dict[str, str] | None = None, ratio: str = "", wynda: str | None = None,
            figure: str | None = None, json: bool = True) -> None:
        """A table row. The keywords only shape its JSON row: `value` the figure in SI units,
        `limit`/`sense` the target in those units (a maximum or a minimum), `peers`/`ratio` a
        baseline measured side by side, `wynda`/`figure` other texts than the table's;
        ``json=False`` leaves it out (its figure is another row's peer)."""
        verdict = "" if ok is None else ("pass" if ok else "FAIL")
        self.rows.append((metric, measured, target, verdict))
        self.json_rows.append(_RowJSON(figure, wynda, dict(peers or {}), ratio, value, limit,
                                       sense, json))

    def section(self, title: str) -> None:
        self.rows.append((f"[{title}]", "", "", ""))
        self.json_rows.append(_RowJSON())

    def print(self) -> None:
        if not self.rows:
            print("no results")
            return
        header = ("metric", "measured", "target", "")
        widths = [max(len(r[i]) for r in [header, *self.rows]) for i in range(4)]
        print()
        print("  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)).rstrip())
        print("  ".join("-" * w for w in widths))
        for r in self.rows:
            print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
        for note in self.notes:
            print(f"note: {note}")

    def results(self, bench: str, title: str, elapsed_s: float) -> _results.Results:
        """The table as a `_results.Results`: each ``[title]`` row a Section, each row a Row."""
        doc = _results.Results(bench=bench, title=title, command=_results.command_line(),
                               how=self.how, elapsed_s=round(elapsed_s, 1),
                               plots=list(self.plots), notes=list(self.notes))
        section: _results.Section | None = None
        for (metric, measured, target, verdict), extra in zip(self.rows, self.json_rows,
                                                              strict=True):
            if metric.startswith("[") and metric.endswith("]") and not measured:
                section = doc.section(metric[1:-1])
                continue
            if not extra.include:
                continue
            if section is None:
                section = doc.section(title)
            section.row(extra.figure or metric.strip(),
                        measured if extra.wynda is None else extra.wynda, peers=extra.peers,
                        ratio=extra.ratio, target=target,
                        ok=None if not verdict else verdict == "pass", value=extra.value,
                        limit=extra.limit, sense=extra.sense)
        return doc


class Measurement(Protocol):
    """What `run_reported` runs: measures into a Report, stops its processes, shows logs."""

    def measure(self, report: Report) -> None: ...

    def stop_all(self) -> None: ...

    def log_tails(self) -> list[str]: ...


def run_reported(label: str, prefix: str, keep: bool, make: Callable[[Path], Measurement], *,
                 bench: str, title: str, json_path: Path | None = None) -> int:
    """Run a measurement in a temporary work directory and print its report; the exit code:
    0 all targets met, 1 it failed to run (every process stopped by its PID either way; the
    directory kept; no JSON written), 2 a target was missed. With `json_path` the report is
    also written there as a `_results.Results` named `bench`. SIGTERM stops it like Ctrl-C."""

    def on_term(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, on_term)
    report = Report()
    work = Path(tempfile.mkdtemp(prefix=prefix))
    started = time.monotonic()
    status = 0
    runner = make(work)
    try:
        runner.measure(report)
    except (BenchError, zenoh.ZError, KeyboardInterrupt) as exc:
        print(f"{label} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        for tail in runner.log_tails():
            print(f"service log tail: {tail}", file=sys.stderr)
        status = 1
    finally:
        runner.stop_all()
        if keep or status:
            print(f"kept {work}", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)
    report.print()
    elapsed = time.monotonic() - started
    print(f"total {elapsed:.0f} s")
    if status == 0 and any(r[3] == "FAIL" for r in report.rows):
        status = 2
    if json_path is not None and status != 1:
        report.results(bench, title, elapsed).save(json_path)
        print(f"results written to {json_path}")
    return status
