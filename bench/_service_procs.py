"""Process handling for ``bench/service.py``: free ports, role children, the service process.

Every process is started with ``subprocess.Popen`` (no shell, so its PID is the process) and
stopped by that PID: role children get ``quit`` on stdin, then SIGTERM, then SIGKILL; the
service gets SIGINT (its clean stop writes a final checkpoint), then SIGKILL after a grace
period. Children also exit when their stdin closes, i.e. when the orchestrator dies.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any, Final

import zenoh
from _service_common import ENCODING, client_config

from schemas import codec, keys
from schemas.messages import ServiceStats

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
    """One role process of ``_service_roles.py``: JSON commands in, JSON events out."""

    def __init__(self, name: str, args: Sequence[str], logs: Path) -> None:
        self.name = name
        self.log_path = logs / f"{name}.log"
        self._log: IO[str] = self.log_path.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, str(ROLES), *args], cwd=ROOT, stdin=subprocess.PIPE,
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
        """Wait until the ingest queue is empty and samples_applied stands still."""
        deadline = time.monotonic() + timeout
        previous = -1
        while time.monotonic() < deadline:
            st = self.stats()
            if st.queue_depth == 0 and st.samples_applied == previous:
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
