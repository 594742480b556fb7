"""Helpers for tests against a live service: free loopback ports, client sessions, raw Zenoh
requests and polling, all bounded in time. Traffic stays on 127.0.0.1; scouting is off."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import zenoh

from schemas import codec, keys
from schemas.messages import ErrorReport, Message, ModelSnapshot, PlantSpec
from service.engine import WyNDAObserver

T = TypeVar("T")
M = TypeVar("M", bound=Message)

TIMEOUT = 20.0  # seconds any single wait may take before the test fails
STOP_TIMEOUT = 30.0  # seconds a child process may take to stop before it is killed


class ChildProcess:
    """A child process with its output appended to a log file, stopped by its PID: a wait
    or a signal gives it STOP_TIMEOUT, then SIGKILL. WYNDA_* variables of the developer's
    shell are not passed on."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.log = log
        self._log_file = log.open("ab")
        env = {k: v for k, v in os.environ.items() if not k.startswith("WYNDA_")}
        self.proc = subprocess.Popen(args, stdout=self._log_file, stderr=subprocess.STDOUT,
                                     env=env)

    def signal(self, sig: int) -> int:
        """Send `sig` (if it still runs) and wait for the exit status."""
        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)
        return self.wait()

    def wait(self) -> int:
        try:
            return self.proc.wait(timeout=STOP_TIMEOUT)
        finally:
            self.kill()

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=STOP_TIMEOUT)
        if not self._log_file.closed:
            self._log_file.close()

    def text(self) -> str:
        return self.log.read_text(errors="replace")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_for_listener(endpoint: str, timeout: float = 60.0) -> None:
    """Block until something accepts TCP connections at ``tcp/127.0.0.1:PORT``."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)

    def accepting() -> bool:
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return True
        except OSError:
            return False

    wait_until(accepting, f"a listener on {endpoint}", timeout)


def client_config(endpoint: str) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def wait_until(predicate: Callable[[], T], what: str, timeout: float = TIMEOUT) -> T:
    """Poll `predicate` until it returns something truthy; fail after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


class Reply:
    """One reply of a get: the decoded message or the ErrorReport of a reply_err."""

    def __init__(self, key: str, payload: bytes, encoding: str, ok: bool) -> None:
        self.key, self.payload, self.encoding, self.ok = key, payload, encoding, ok

    def message(self, type_: type[M]) -> M:
        assert self.ok, f"expected a reply, got an error: {self.payload[:200]!r}"
        return codec.decode(self.payload, self.encoding, type_)

    def error(self) -> ErrorReport:
        assert not self.ok, "expected a reply_err"
        return codec.decode(self.payload, self.encoding, ErrorReport)


def query(session: zenoh.Session, selector: str, payload: bytes | None = None,
          encoding: str = codec.MSGPACK_ENCODING, timeout: float = 10.0) -> list[Reply]:
    replies = []
    kwargs: dict[str, Any] = {"timeout": timeout}
    if payload is not None:
        kwargs.update(payload=payload, encoding=encoding)
    for reply in session.get(selector, **kwargs):
        if reply.ok is not None:
            sample = reply.ok
            replies.append(Reply(str(sample.key_expr), sample.payload.to_bytes(),
                                 str(sample.encoding), True))
        else:
            err = reply.err
            assert err is not None
            replies.append(Reply("", err.payload.to_bytes(), str(err.encoding), False))
    return replies


def register(session: zenoh.Session, plant_id: str, spec: PlantSpec,
             params: str = "") -> Reply:
    replies = query(session, keys.plant_key(plant_id, "register") + params, codec.encode(spec))
    assert len(replies) == 1, f"expected one reply to register, got {len(replies)}"
    return replies[0]


def model(session: zenoh.Session, plant_id: str) -> ModelSnapshot:
    replies = query(session, keys.plant_key(plant_id, "model"))
    assert len(replies) == 1, f"expected one model reply, got {len(replies)}"
    return replies[0].message(ModelSnapshot)


def wait_for_seq(session: zenoh.Session, plant_id: str, seq: int) -> ModelSnapshot:
    """The plant's model once its last applied seq reaches `seq`."""
    def reached() -> ModelSnapshot | None:
        snapshot = model(session, plant_id)
        return snapshot if snapshot.last_seq is not None and snapshot.last_seq >= seq else None

    return wait_until(reached, f"{plant_id} to apply seq {seq}")


def offline_observer(spec: PlantSpec, first_y: np.ndarray) -> WyNDAObserver:
    """The observer a user would build by hand from a spec (x0 = first measurement)."""
    n, p = spec.n, spec.p
    return WyNDAObserver(
        n, p, spec.lambda_x, spec.lambda_theta, spec.matrix("P_x0"), spec.matrix("P_theta0"),
        spec.matrix("R_x"), spec.matrix("R_theta"),
        first_y if spec.x0 is None else spec.x0,
        np.zeros(p) if spec.theta0 is None else spec.theta0,
        variant=spec.variant, safeguards=spec.safeguards,
        P_theta_trace_cap=spec.P_theta_trace_cap,
    )


def relative_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))
