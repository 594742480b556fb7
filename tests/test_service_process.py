"""`wynda serve` as an operator runs it: a child process, stopped with SIGTERM and restarted on
the same SQLite file; and refusing a database that is not its own. Every process started here
is stopped by its PID."""

from __future__ import annotations

import signal
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from _live import (
    ChildProcess,
    client_config,
    free_port,
    model,
    offline_observer,
    query,
    register,
    wait_for_listener,
    wait_for_seq,
    wait_until,
)

from client.systems import get_system
from schemas import codec, keys
from schemas.messages import ModelSnapshot, PlantSpec, Sample, SampleBatch, ServiceStats


class ServeProcess(ChildProcess):
    """``python -m wynda serve`` on a loopback endpoint and a data directory."""

    def __init__(self, endpoint: str, data_dir: Path, log: Path) -> None:
        super().__init__([sys.executable, "-m", "wynda", "serve", "--listen", endpoint,
                          "--data-dir", str(data_dir), "--log-level", "INFO"], log)

    def terminate(self) -> int:
        return self.signal(signal.SIGTERM)


@pytest.fixture
def processes() -> Iterator[list[ServeProcess]]:
    started: list[ServeProcess] = []
    yield started
    for process in started:
        process.kill()


def _ready(session: zenoh.Session) -> ServiceStats:
    def answered() -> ServiceStats | None:
        replies = query(session, keys.service_wildcard(), timeout=1.0)
        return replies[0].message(ServiceStats) if replies else None

    return wait_until(answered, "the service to answer", timeout=60.0)


def test_sigterm_then_restart_restores_every_plant_and_streaming_continues(
        tmp_path: Path, processes: list[ServeProcess]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    data_dir = tmp_path / "data"
    plants = {
        "restart-msd": get_system("msd").simulate(n_steps=400, seed=3),
        "restart-lorenz": get_system("lorenz").simulate(n_steps=400, seed=4),
    }
    specs = {pid: PlantSpec(library=traj.library, dt=traj.dt) for pid, traj in plants.items()}

    def stream(session: zenoh.Session, rows: range) -> None:
        for plant_id, traj in plants.items():
            pub = session.declare_publisher(keys.plant_key(plant_id, "sample"),
                                            encoding=codec.MSGPACK_ENCODING,
                                            congestion_control=zenoh.CongestionControl.BLOCK)
            if plant_id.endswith("msd"):
                for k in rows:
                    pub.put(codec.encode(Sample(seq=k, t=float(traj.t[k]), y=traj.y[k])))
            else:
                sl = slice(rows.start, rows.stop)
                pub.put(codec.encode(SampleBatch(seq=list(rows), t=traj.t[sl], y=traj.y[sl])))
            pub.undeclare()

    first = ServeProcess(endpoint, data_dir, tmp_path / "serve-1.log")
    processes.append(first)
    wait_for_listener(endpoint)
    with zenoh.open(client_config(endpoint)) as session:
        _ready(session)
        for plant_id, spec in specs.items():
            register(session, plant_id, spec).message(ModelSnapshot)
        stream(session, range(0, 200))
        before = {pid: wait_for_seq(session, pid, 199) for pid in plants}
    assert first.terminate() == 0
    log = first.text()
    assert f"listening on {endpoint}" in log
    assert str(data_dir) in log
    assert all(f"registered {pid}" in log for pid in plants)
    assert "SIGTERM received" in log
    assert "stopped: 2 plants saved" in log

    second = ServeProcess(endpoint, data_dir, tmp_path / "serve-2.log")
    processes.append(second)
    wait_for_listener(endpoint)
    with zenoh.open(client_config(endpoint)) as session:
        assert _ready(session).plants == 2
        for plant_id in plants:
            restored = model(session, plant_id)
            assert restored.last_seq == 199
            np.testing.assert_array_equal(restored.theta, before[plant_id].theta)
            assert restored.samples_applied == 200
        # A device that lost its counter re-registers (a no-op) and continues at last_seq + 1.
        again = register(session, "restart-msd", specs["restart-msd"]).message(ModelSnapshot)
        assert again.last_seq == 199
        stream(session, range(200, 400))
        for plant_id, traj in plants.items():
            final = wait_for_seq(session, plant_id, 399)
            lib = traj.library
            offline = offline_observer(specs[plant_id], traj.y[0])
            history = offline.run(traj.y, lib.psi_batch(traj.y, dt=traj.dt))
            np.testing.assert_array_equal(final.theta, history.theta_hat[-1])
    assert second.terminate() == 0
    assert "2 plants restored" in second.text()


def test_a_foreign_database_is_refused_and_left_untouched(
        tmp_path: Path, processes: list[ServeProcess]) -> None:
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    path = data_dir / "wynda.sqlite3"
    garbage = np.random.default_rng(0).bytes(4096)
    path.write_bytes(garbage)
    process = ServeProcess(f"tcp/127.0.0.1:{free_port()}", data_dir, tmp_path / "serve.log")
    processes.append(process)
    assert process.wait() == 1
    assert "not a SQLite database" in process.text()
    assert path.read_bytes() == garbage
