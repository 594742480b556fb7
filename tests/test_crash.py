"""Nothing lost, nothing applied twice, across crashes: `wynda serve` (a child process) is
killed with SIGKILL three times while 50 devices stream, and restarted on the same data dir.

The devices and the service both connect to a standalone Zenoh router (tests/_router.py, its
own child process), so the devices' sessions and their advanced publishers' caches survive the
service. After each restart the service's advanced subscriber fetches the caches (history):
what was applied before the last checkpoint is dropped as duplicates, the rest is applied in
order. When a device's live sample overtakes its history (zenoh-ext then discards that
history as stale, in about every other run for some plants), the plant's reorder buffer holds
the sample and a repair fetch of the device's cache fills the hole (tests/test_reorder.py).
At the end every plant's θ̂ must equal an uninterrupted offline run on the same samples, with
no gap and nothing applied twice. Every process is stopped by its PID; traffic stays on
127.0.0.1."""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from _live import ChildProcess as Child
from _live import (
    free_port,
    offline_observer,
    relative_error,
    wait_for_listener,
    wait_until,
)

from client import WyndaClient
from schemas.messages import ModelSnapshot, PlantSpec

PLANTS = 50
SAMPLES = 5000
BATCH = 25  # samples per SampleBatch: 200 messages per plant
ROUNDS = SAMPLES // BATCH
CACHE = 2 * ROUNDS  # messages each device publisher keeps: more than the whole stream
ROUND_S = 0.05  # pacing: the stream lasts ROUNDS × ROUND_S ≈ 10 s
KILLS = 3
SEED = 20240611


@pytest.fixture
def children() -> Iterator[list[Child]]:
    started: list[Child] = []
    yield started
    for child in reversed(started):
        child.kill()


def _plant_data(index: int) -> tuple[np.ndarray, np.ndarray]:
    """(Y, Ψ) of one small plant: x(k+1) = x(k) + Ψ(k) θ with noise, n = p = 2."""
    rng = np.random.default_rng([SEED, index])
    theta = rng.uniform(-1.0, 1.0, 2)
    psi = 0.01 * rng.standard_normal((SAMPLES, 2, 2))
    x = np.zeros((SAMPLES, 2))
    x[0] = rng.standard_normal(2)
    for k in range(1, SAMPLES):
        x[k] = 0.999 * x[k - 1] + psi[k - 1] @ theta + 0.001 * rng.standard_normal(2)
    return x + 0.001 * rng.standard_normal((SAMPLES, 2)), psi


def test_sigkill_three_times_loses_nothing_and_applies_nothing_twice(
        tmp_path: Path, children: list[Child]) -> None:
    began = time.monotonic()
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    data_dir = tmp_path / "data"
    router = Child([sys.executable, str(Path(__file__).with_name("_router.py")), router_ep],
                   tmp_path / "router.log")
    children.append(router)
    wait_for_listener(router_ep)
    serves: list[Child] = []

    def start_service() -> Child:
        child = Child([sys.executable, "-m", "wynda", "serve", "--mode", "client", "--connect",
                       router_ep, "--listen", f"tcp/127.0.0.1:{free_port()}", "--data-dir",
                       str(data_dir), "--snapshot-interval", "0.5", "--stats-interval", "2",
                       "--log-level", "INFO"], tmp_path / f"serve-{len(serves) + 1}.log")
        children.append(child)
        serves.append(child)
        return child

    ids = [f"crash-{i:02d}" for i in range(PLANTS)]
    data = [_plant_data(i) for i in range(PLANTS)]
    spec = PlantSpec(n_states=2, n_params=2, dt=0.01, publish={"every": 1000})
    rng = np.random.default_rng(SEED)
    kill_rounds = sorted(int(r) for r in rng.choice(np.arange(15, ROUNDS - 10), KILLS,
                                                    replace=False))
    start_service()
    with WyndaClient(router_ep, cache_size=CACHE) as client:
        client.wait_for_service(timeout=60.0)
        for plant_id in ids:
            client.register(plant_id, spec)
        killed_at: list[float] = []
        for r in range(ROUNDS):
            if r in kill_rounds:
                # A random moment, but with a service that is up: it must have come back.
                wait_until(lambda: client.stats(), "the restarted service", timeout=60.0)
                time.sleep(float(rng.uniform(0.0, 0.3)))
                assert serves[-1].signal(signal.SIGKILL) == -signal.SIGKILL
                killed_at.append(time.monotonic() - began)
                start_service()
            sl = slice(r * BATCH, (r + 1) * BATCH)
            for plant_id, (Y, Psi) in zip(ids, data, strict=True):
                client.publish_batch(plant_id, Y[sl], psi=Psi[sl])
            time.sleep(ROUND_S)
        streamed = time.monotonic() - began

        def all_applied() -> dict[str, ModelSnapshot] | None:
            models = client.models()
            done = len(models) == PLANTS and all(
                m.last_seq == SAMPLES - 1 for m in models.values())
            return dict(models) if done else None

        models = wait_until(all_applied, "every plant to apply its last sample", timeout=60.0)
        stats = client.stats()
    assert len(stats) == 1
    final = stats[0]
    worst = 0.0
    duplicates = 0
    for plant_id, (Y, Psi) in zip(ids, data, strict=True):
        snapshot = models[plant_id]
        offline = offline_observer(spec, Y[0]).run(Y, Psi)
        error = relative_error(np.asarray(snapshot.theta), offline.theta_hat[-1])
        worst = max(worst, error)
        counters = (snapshot.samples_applied, snapshot.gaps, snapshot.unrecovered,
                    snapshot.rejected, snapshot.duplicates)
        assert error <= 1e-12, (plant_id, error, counters)
        # The restored count plus the replay: nothing applied twice, nothing skipped.
        assert counters[:4] == (SAMPLES, 0, 0, 0), (plant_id, counters)
        duplicates += snapshot.duplicates
    assert (final.unrecovered, final.gaps, final.samples_rejected) == (0, 0, 0)
    assert serves[-1].signal(signal.SIGTERM) == 0
    assert router.signal(signal.SIGTERM) == 0
    logs = [child.text() for child in serves]
    assert all("plants restored" in text for text in logs)
    print(f"\ncrash test: kills at {', '.join(f'{t:.1f}' for t in killed_at)} s "
          f"(rounds {kill_rounds}); streamed in {streamed:.1f} s; {len(serves)} service runs; "
          f"duplicates dropped (persisted per plant) {duplicates}; last run: "
          f"{final.samples_received} received, {final.samples_applied} applied, "
          f"{final.duplicates} duplicates; max relative θ̂ difference {worst:.2e}; "
          f"total {time.monotonic() - began:.1f} s")
