"""A live `wynda serve` child process shrugs off hostile input.

≈ 100 000 samples (a SampleBatch counts its rows) mixing random bytes, truncated msgpack, wrong
shapes, NaN/inf, absurd declared dimensions, wrong encodings, non-increasing batches, samples
of thousands of unknown plants and of ids that are no plant id, payloads just above the size
limit, replayed and reordered seqs, and a registration flood (distinct new ids past
``--max-plants``, invalid specs, a replace churn through shapes and libraries), interleaved with
10 well-behaved plants streaming benchmark data. Then: the process is alive and answers; every
sample is accounted for exactly in ServiceStats; ErrorReports stayed within the rate limit; RSS
grew within a stated bound; the 10 good plants' θ̂ are bit-identical to offline observers built
as the service builds them. Everything random comes from one seeded generator; the sender goes
in bounded bursts (it waits for the service to count each burst), so nothing is dropped.
"""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from _live import (
    client_config,
    free_port,
    model,
    offline_observer,
    query,
    wait_for_listener,
    wait_until,
)

from client.systems import get_system
from schemas import codec, keys, limits
from schemas.codec import JSON_ENCODING, MSGPACK_ENCODING
from schemas.messages import (
    DriftSettings,
    ErrorReport,
    ModelSnapshot,
    PlantSpec,
    Sample,
    SampleBatch,
    ServiceStats,
)
from service._fleet import observer_from_spec

SEED = 20240611
MAX_PLANTS = 2500  # --max-plants: the registration flood runs into it
GOOD_STEPS = 3000  # rows per good plant, sent as batches of GOOD_BATCH
GOOD_BATCH = 100
BURST = 2000  # messages sent before waiting for the service to count them
ERROR_RATE, ERROR_BURST = 2.0, 5  # the service's defaults (PROTOCOL.md "Errors")
# RSS bound over the baseline (taken once the good plants are registered). Measured growth
# over three runs: +96, +109, +122 MB; about 50 MB of it is the replace churn (200 new shapes
# and (library, dt) pairs: Ψ code built per library, a fresh shape group per shape whose freed
# pages the allocator keeps), the rest the ≈ 2 485 flood plants (their rows, store rows,
# SQLite's cache) and allocator high-water marks (three 8 MiB payloads pass through). 200 MB
# is that maximum with a 1.6× margin for allocator variance; a per-message leak (≈ 62 000
# messages, ≈ 100 000 samples) or keeping the refused payloads would exceed it.
RSS_BOUND_MB = 200.0
STOP_TIMEOUT = 30.0


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")  # pragma: no cover


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], str, Path]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "serve.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("WYNDA_")}
    with log.open("ab") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "wynda", "serve", "--listen", endpoint, "--data-dir",
             str(tmp_path / "data"), "--log-level", "WARNING", "--max-plants", str(MAX_PLANTS),
             # Longer than the whole run: a reordered plant's hole always fills before it is
             # given up, however slow the machine, so the expected counts are exact.
             "--reorder-window-ms", "600000"],
            stdout=out, stderr=subprocess.STDOUT, env=env)
    try:
        yield proc, endpoint, log
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=STOP_TIMEOUT)
            except subprocess.TimeoutExpired:  # pragma: no cover
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=STOP_TIMEOUT)


def _stats(session: zenoh.Session) -> ServiceStats | None:
    replies = query(session, keys.service_wildcard(), timeout=2.0)
    return replies[0].message(ServiceStats) if replies else None


@dataclass
class Expect:
    """What the service must count for what was sent."""

    received: int = 0
    rejected: int = 0
    duplicates: int = 0
    gaps: int = 0
    applied: int = 0
    by_kind: dict[str, int] = field(default_factory=dict)

    def bad(self, kind: str) -> None:
        self.received += 1
        self.rejected += 1
        self.by_kind[kind] = self.by_kind.get(kind, 0) + 1


Msg = tuple[str, bytes, str]  # key, payload, encoding


def _ext(*dims: int) -> bytes:
    body = bytes([len(dims)]) + b"".join(d.to_bytes(4, "little") for d in dims)
    return b"\xc7" + len(body).to_bytes(1, "big") + b"\x01" + body


class Hostile:
    """The bad messages, for a device-Ψ plant of shape (2, 3) and a Lorenz library plant."""

    MARK = 1.2345678901234567

    def __init__(self, rng: np.random.Generator, victim: str, victim_lib: str) -> None:
        self.rng = rng
        self.victim, self.victim_lib = victim, victim_lib

    def _sample(self, seq: int, y_len: int = 2, psi: tuple[int, int] | None = (2, 3)) -> bytes:
        rng = self.rng
        return codec.encode(Sample(seq=seq, t=0.001 * seq, y=rng.normal(size=y_len),
                                   psi=None if psi is None else rng.normal(size=psi)))

    def make(self, kind: str, i: int) -> Msg:
        rng, key = self.rng, keys.plant_key(self.victim, "sample")
        if kind == "random":
            return key, rng.bytes(int(rng.integers(1, 300))), MSGPACK_ENCODING
        if kind == "truncated":
            whole = self._sample(i)
            return key, whole[: int(rng.integers(1, len(whole)))], MSGPACK_ENCODING
        if kind == "wrong_shape":
            shape = [(3, (3, 3)), (2, (2, 4)), (1, (1, 3)), (2, None)][i % 4]
            return key, self._sample(i, shape[0], shape[1]), MSGPACK_ENCODING
        if kind == "not_finite":
            bad = [float("nan"), float("inf"), -float("inf")][i % 3]
            y = self.rng.normal(size=2)
            y[i % 2] = self.MARK
            payload = codec.encode(Sample(seq=i, t=0.0, y=y, psi=rng.normal(size=(2, 3))))
            payload = payload.replace(struct.pack("<d", self.MARK), struct.pack("<d", bad))
            target = keys.plant_key(self.victim_lib if i % 2 else self.victim, "sample")
            if i % 2:  # the library plant: no Ψ
                payload = codec.encode(Sample(seq=i, t=0.0, y=np.array([self.MARK, 1.0, 2.0])))
                payload = payload.replace(struct.pack("<d", self.MARK), struct.pack("<d", bad))
            return target, payload, MSGPACK_ENCODING
        if kind == "absurd_dims":  # an ext claiming 2^31 (or 4096³) elements, 8 bytes sent
            dims = [(2**31,), (4096, 4096, 4096), (2**32 - 1, 2), (2, 3)][i % 4]
            head = b"\x84\xa3seq" + b"\xcd" + (i % 65536).to_bytes(2, "big") + b"\xa1t\xcb" + \
                b"\x00" * 8
            if len(dims) == 2 and dims[1] == 3:  # a psi ext whose data is 8 bytes short
                payload = head + b"\xa1y" + _ext(2) + b"\x00" * 16 + b"\xa3psi" + _ext(2, 3) + \
                    b"\x00" * 40
            else:
                payload = head + b"\xa1y" + _ext(*dims) + b"\x00" * 8 + b"\xa3psi\xc0"
            return key, payload, MSGPACK_ENCODING
        if kind == "huge_array":  # a msgpack array header declaring 2^32 - 1 seqs
            return key, b"\x83\xa3seq\xdd\xff\xff\xff\xff" + rng.bytes(32), MSGPACK_ENCODING
        if kind == "bad_batch":  # seq not strictly increasing
            batch = SampleBatch(seq=[1, 2, 3], t=np.zeros(3), y=rng.normal(size=(3, 2)),
                                psi=rng.normal(size=(3, 2, 3)))
            valid = b"\xa3seq\x93\x01\x02\x03"
            payload = codec.encode(batch)
            assert payload.count(valid) == 1
            return key, payload.replace(valid, b"\xa3seq\x93" + (
                b"\x05\x05\x06" if i % 2 else b"\x09\x08\x0a")), MSGPACK_ENCODING
        if kind == "json_garbage":
            options = [b'{"seq": 5, "t": ', b'{"seq": 1, "t": 0, "y": [1, NaN], "psi": null}',
                       b'[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[1]]]',
                       b'{"seq": 1e400, "t": 0, "y": [1, 2]}', b'\xff\xfe{}']
            return key, options[i % len(options)], JSON_ENCODING
        if kind == "wrong_encoding":
            return key, self._sample(i), ["text/plain", "application/xml", "image/png"][i % 3]
        if kind == "oversized":  # one byte above the limit, a plausible msgpack prefix
            return key, b"\x81\xa3seq" + b"\x00" * (limits.MAX_PAYLOAD_BYTES - 4), \
                MSGPACK_ENCODING
        if kind == "unknown":  # 8 000 distinct ids (the service remembers 4 096)
            ghost = f"ghost-{int(rng.integers(0, 8000))}"
            return keys.plant_key(ghost, "sample"), self._sample(i), MSGPACK_ENCODING
        if kind == "not_an_id":  # key chunks no plant id can be (too long)
            chunk = "z" * (5000 + i)
            return keys.plant_key_head("sample") + chunk, self._sample(i), MSGPACK_ENCODING
        raise AssertionError(kind)  # pragma: no cover


HOSTILE_COUNTS = {
    "random": 10_000, "truncated": 10_000, "wrong_shape": 8_000, "not_finite": 8_000,
    "absurd_dims": 4_000, "huge_array": 1_000, "bad_batch": 1_000, "json_garbage": 2_000,
    "wrong_encoding": 1_000, "oversized": 3, "unknown": 15_000, "not_an_id": 10,
}


def _seq_stream(rng: np.random.Generator, plant_id: str, traj: Any, n_ops: int
                ) -> tuple[list[Msg], int, int, int, int]:
    """Valid samples of one plant with replays and reordering; returns the messages and the
    rows, duplicates, gaps and applied rows the service must count. The rule (PROTOCOL.md
    "Ordering and sequence numbers", the service's reorder window being longer than the
    test): the plant's first row sets the watermark; then a row at or below it, or already
    held, is a duplicate; the next one is applied, with any held rows it makes consecutive;
    one after a hole is held until the hole fills. Every hole here fills (a reorder sends the
    skipped rows right after the later ones), so nothing is a gap."""
    key = keys.plant_key(plant_id, "sample")
    messages: list[Msg] = []
    next_seq = 0
    high = -1
    held: set[int] = set()
    rows = dup = gaps = applied = 0
    limit = traj.y.shape[0]

    def emit(seqs: list[int]) -> None:
        nonlocal high, rows, dup, applied
        if len(seqs) == 1:
            s = seqs[0]
            payload = codec.encode(Sample(seq=s, t=float(traj.t[s]), y=traj.y[s]))
        else:
            payload = codec.encode(SampleBatch(seq=seqs, t=traj.t[seqs], y=traj.y[seqs]))
        messages.append((key, payload, MSGPACK_ENCODING))
        for s in seqs:
            rows += 1
            if high >= 0 and (s <= high or s in held):
                dup += 1
            elif high < 0 or s == high + 1:
                high = s
                applied += 1
                while high + 1 in held:
                    held.remove(high + 1)
                    high += 1
                    applied += 1
            else:
                held.add(s)

    for _ in range(n_ops):
        op = rng.choice(["next", "next", "single", "replay", "reorder"])
        if next_seq + 40 >= limit:
            break
        if op == "next":
            k = int(rng.integers(2, 30))
            emit(list(range(next_seq, next_seq + k)))
            next_seq += k
        elif op == "single":
            emit([next_seq])
            next_seq += 1
        elif op == "replay" and next_seq > 0:
            a = int(rng.integers(0, next_seq))
            emit(list(range(a, min(next_seq, a + int(rng.integers(1, 25))))))
        elif op == "reorder":  # later rows first, then the skipped ones (which fill the hole)
            skip = int(rng.integers(1, 6))
            emit(list(range(next_seq + skip, next_seq + skip + 5)))
            emit(list(range(next_seq, next_seq + skip)))
            next_seq += skip + 5
    assert not held, "the plan leaves a hole open"
    return messages, rows, dup, gaps, applied


def _interleave(rng: np.random.Generator, streams: list[list[Any]]) -> list[Any]:
    """All items, shuffled across streams, each stream's own order kept."""
    labels = np.concatenate([np.full(len(s), i) for i, s in enumerate(streams)])
    rng.shuffle(labels)
    positions = [0] * len(streams)
    out = []
    for label in labels.tolist():
        out.append(streams[label][positions[label]])
        positions[label] += 1
    return out


def _invalid_specs(rng: np.random.Generator, count: int) -> list[tuple[bytes, str]]:
    good = codec.encode(PlantSpec(n_states=2, n_params=3, dt=0.01), "json")
    options: list[tuple[bytes, str]] = [
        (b'{"n_states": 0, "n_params": 3, "dt": 0.01}', JSON_ENCODING),
        (b'{"n_states": 33, "n_params": 3, "dt": 0.01}', JSON_ENCODING),
        (b'{"n_states": 2, "n_params": 100000, "dt": 0.01}', JSON_ENCODING),
        (b'{"n_states": 2, "n_params": 3, "dt": NaN}', JSON_ENCODING),
        (b'{"n_states": 2, "n_params": 3, "dt": -1}', JSON_ENCODING),
        (good[:-3], JSON_ENCODING),
        (good, "text/plain"),
    ]
    out = []
    for i in range(count):
        if i % 8 == 7:
            out.append((rng.bytes(int(rng.integers(1, 200))), MSGPACK_ENCODING))
        else:
            out.append(options[i % len(options)])
    return out


def test_a_live_service_shrugs_off_hostile_input(
        serve: tuple[subprocess.Popen[bytes], str, Path]) -> None:
    began = time.monotonic()
    proc, endpoint, log = serve
    rng = np.random.default_rng(SEED)
    wait_for_listener(endpoint)
    expect = Expect()
    with zenoh.open(client_config(endpoint)) as session:
        wait_until(lambda: _stats(session), "the service to answer", timeout=60.0)

        # --- the well-behaved plants, the hostile targets and the seq plants -------------------
        systems = ["lorenz", "lotka_volterra", "msd", "lorenz", "lotka_volterra"] * 2
        good: dict[str, Any] = {}
        for i, system in enumerate(systems):
            traj = get_system(system).simulate(n_steps=GOOD_STEPS, seed=SEED + i)
            good[f"good-{system}-{i}"] = traj
        no_drift = DriftSettings(enabled=False)  # θ̂ then is exactly the observer's
        specs = {pid: PlantSpec(library=traj.library, dt=traj.dt, drift=no_drift)
                 for pid, traj in good.items()}
        victim, victim_lib = "victim", "victim-lorenz"
        lorenz = get_system("lorenz").simulate(n_steps=10, seed=1)
        specs[victim] = PlantSpec(n_states=2, n_params=3, dt=0.001)
        specs[victim_lib] = PlantSpec(library=lorenz.library, dt=lorenz.dt)
        seq_traj = {f"seq-{i}": get_system("lotka_volterra").simulate(n_steps=4000, seed=7 + i)
                    for i in range(3)}
        for pid, traj in seq_traj.items():
            specs[pid] = PlantSpec(library=traj.library, dt=traj.dt, drift=no_drift)
        for pid, spec in specs.items():
            replies = query(session, keys.plant_key(pid, "register"), codec.encode(spec))
            replies[0].message(ModelSnapshot)

        reports: list[bytes] = []
        all_errors = [0]
        lock = threading.Lock()

        def on_victim_error(sample: zenoh.Sample) -> None:
            with lock:
                reports.append(sample.payload.to_bytes())

        def on_any_error(_sample: zenoh.Sample) -> None:
            with lock:
                all_errors[0] += 1

        subs = [session.declare_subscriber(keys.plant_key(victim, "error"), on_victim_error),
                session.declare_subscriber(keys.plant_wildcard("error"), on_any_error)]
        time.sleep(0.3)  # the subscriptions reach the router before the first report
        baseline = _stats(session)
        assert baseline is not None
        assert baseline.samples_received == 0
        rss_before = _rss_mb(proc.pid)

        # --- the plan ------------------------------------------------------------------------
        good_streams: list[list[Msg]] = []
        for pid, traj in good.items():
            key = keys.plant_key(pid, "sample")
            stream = []
            for a in range(0, GOOD_STEPS, GOOD_BATCH):
                sl = slice(a, a + GOOD_BATCH)
                stream.append((key, codec.encode(SampleBatch(
                    seq=list(range(a, a + GOOD_BATCH)), t=traj.t[sl], y=traj.y[sl])),
                    MSGPACK_ENCODING))
            good_streams.append(stream)
            expect.received += GOOD_STEPS
            expect.applied += GOOD_STEPS
        seq_streams = []
        for pid, traj in seq_traj.items():
            messages, rows, dup, gaps, applied = _seq_stream(rng, pid, traj, 700)
            seq_streams.append(messages)
            expect.received += rows
            expect.duplicates += dup
            expect.gaps += gaps
            expect.applied += applied
        hostile = Hostile(rng, victim, victim_lib)
        bad_messages = []
        for kind, count in HOSTILE_COUNTS.items():
            for i in range(count):
                bad_messages.append(hostile.make(kind, i))
                expect.bad(kind)
        victim_bad = sum(1 for key, _, _ in bad_messages if key == keys.plant_key(victim,
                                                                                   "sample"))
        rng.shuffle(bad_messages)  # type: ignore[arg-type]
        plan = _interleave(rng, [*good_streams, *seq_streams, bad_messages])

        flood_ids = [f"flood-{i}" for i in range(3000)]
        flood: list[tuple[str, bytes, str, str]] = [  # selector, payload, encoding, kind
            (keys.plant_key(pid, "register"),
             codec.encode(PlantSpec(n_states=1, n_params=1 + i % 4, dt=0.01)),
             MSGPACK_ENCODING, "new") for i, pid in enumerate(flood_ids)]
        flood += [(keys.plant_key(f"flood-bad-{i}", "register"), payload, encoding, "invalid")
                  for i, (payload, encoding) in enumerate(_invalid_specs(rng, 400))]
        libs = [get_system(s).library for s in ("lorenz", "msd", "lotka_volterra")]
        flood += [(keys.plant_key("churn", "register") + "?replace=true",
                   codec.encode(PlantSpec(library=libs[i % 3], dt=0.001 * (1 + i))
                                if i % 2 else PlantSpec(n_states=1 + i % 5, n_params=1 + i,
                                                         dt=0.01)),
                   MSGPACK_ENCODING, "churn") for i in range(200)]
        flood = _interleave(rng, [flood[:3000], flood[3000:3400], flood[3400:]])
        per_burst = -(-len(flood) // (-(-len(plan) // BURST)))

        # --- send, in bounded bursts ---------------------------------------------------------
        sent_at = time.monotonic()
        replies: dict[str, list[str]] = {"new": [], "invalid": [], "churn": []}
        counted = 0
        for b, start in enumerate(range(0, len(plan), BURST)):
            pending = []
            for selector, payload, encoding, kind in flood[b * per_burst:(b + 1) * per_burst]:
                pending.append((kind, session.get(selector, payload=payload, encoding=encoding,
                                                  timeout=20.0)))
            chunk = plan[start : start + BURST]
            for key, payload, encoding in chunk:
                session.put(key, payload, encoding=encoding,
                            congestion_control=zenoh.CongestionControl.BLOCK)
            for kind, handler in pending:
                got = list(handler)
                assert len(got) == 1, f"{kind}: {len(got)} replies"
                reply = got[0]
                if reply.ok is not None:
                    replies[kind].append("ok")
                else:
                    assert reply.err is not None
                    report = codec.decode(reply.err.payload.to_bytes(),
                                          str(reply.err.encoding), ErrorReport)
                    replies[kind].append(report.code)
            counted += sum(_rows(key, payload) for key, payload, _ in chunk)
            wait_until(lambda c=counted: (s := _stats(session)) is not None
                       and s.samples_received >= c, f"the service to count {counted}",
                       timeout=60.0)
        assert counted == expect.received
        duration = time.monotonic() - sent_at

        # --- the service is up and counted everything ----------------------------------------
        assert proc.poll() is None, log.read_text()[-3000:]
        final = wait_until(lambda: (s := _stats(session)) is not None
                           and s.samples_applied + s.samples_rejected + s.duplicates
                           >= expect.received and s, "the last counts")
        rss_after = _rss_mb(proc.pid)
        time.sleep(0.3)  # the last ErrorReports arrive
        for sub in subs:
            sub.undeclare()
        got_counts = (final.samples_received, final.samples_rejected, final.duplicates,
                      final.gaps, final.samples_applied, final.queue_dropped)
        want = (expect.received, expect.rejected, expect.duplicates, expect.gaps,
                expect.applied, 0)
        assert got_counts == want
        victim_model = model(session, victim)
        assert victim_model.rejected == victim_bad
        assert victim_model.samples_applied == 0

        # ErrorReports for the victim: within the token bucket over the run
        decoded = [codec.decode(p, MSGPACK_ENCODING, ErrorReport) for p in reports]
        notices = sum(1 for r in decoded if r.code == "rate_limited")
        allowed = ERROR_BURST + ERROR_RATE * duration + notices
        assert 1 <= len(decoded) <= allowed
        assert all(r.plant_id in (victim, None) for r in decoded)

        # the registration flood: one answer each, refusals with the right codes
        new = replies["new"]
        assert len(new) == 3000
        registered_before = len(specs)
        churned = int("ok" in replies["churn"])  # the first churn registration creates it
        assert new.count("ok") == MAX_PLANTS - registered_before - churned
        assert set(new) == {"ok", "over_limit"}
        assert len(replies["invalid"]) == 400
        assert "ok" not in replies["invalid"]
        assert set(replies["invalid"]) <= {"bad_payload", "bad_shape", "over_limit",
                                           "not_finite"}
        assert len(replies["churn"]) == 200
        assert final.plants == MAX_PLANTS

        # the good plants: θ̂ bit-identical to offline observers
        for pid, traj in good.items():
            snapshot = model(session, pid)
            assert (snapshot.last_seq, snapshot.samples_applied) == (GOOD_STEPS - 1, GOOD_STEPS)
            reference = offline_observer(specs[pid], traj.y[0])
            twin = observer_from_spec(specs[pid], traj.y[0])
            psi = traj.library.psi_batch(traj.y, dt=traj.dt)
            history = reference.run(traj.y, psi)
            twin_history = twin.run(traj.y, psi)
            np.testing.assert_array_equal(twin_history.theta_hat[-1], history.theta_hat[-1])
            assert snapshot.theta.tobytes() == history.theta_hat[-1].tobytes(), pid

    growth = rss_after - rss_before
    elapsed = time.monotonic() - began
    print(f"\nhostile: {len(plan)} messages, {expect.received} samples "
          f"({sum(HOSTILE_COUNTS.values())} bad: {expect.by_kind}); flood {len(flood)} "
          f"registrations: new {_tally(replies['new'])}, invalid "
          f"{_tally(replies['invalid'])}, churn {_tally(replies['churn'])}; counters "
          f"received {final.samples_received} applied {final.samples_applied} rejected "
          f"{final.samples_rejected} duplicates {final.duplicates} gaps {final.gaps} dropped "
          f"{final.queue_dropped}; victim reports {len(decoded)} ({notices} rate_limited) "
          f"≤ {allowed:.1f} over {duration:.1f} s; all error reports {all_errors[0]}; "
          f"RSS {rss_before:.1f} → {rss_after:.1f} MB (+{growth:.1f}); {elapsed:.1f} s")
    assert growth < RSS_BOUND_MB
    assert proc.poll() is None


def _tally(codes: list[str]) -> dict[str, int]:
    return {code: codes.count(code) for code in sorted(set(codes))}


def _rows(key: str, payload: bytes) -> int:
    """What the service counts as received for one message: the rows of a good or seq
    plant's Sample / SampleBatch, 1 for anything else (every other message is refused)."""
    if "/good-" not in key and "/seq-" not in key:
        return 1
    seq = msgpack.unpackb(payload, raw=False)["seq"]
    return len(seq) if isinstance(seq, list) else 1
