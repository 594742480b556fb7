"""The ingest queue's two bounds (messages and payload bytes), on the service's own enqueue and
drain (no Zenoh session: the callback is driven with stand-in samples, which is exactly what
Zenoh hands it). The live overload behaviour is exercised by tests/test_hostile.py and
bench/soak.py; this pins the byte budget, which a flood of large messages would need minutes
of real traffic to reach. Also here, with the same stand-ins: what the queue's drops tell the
fleet, and the pacing of repair fetches (a stand-in outbound session, a controlled clock)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from schemas import keys, limits
from schemas.messages import PlantSpec
from service import ServiceSettings, WyndaService, _app
from service._store import Store


@dataclass
class _Payload:
    data: bytes
    sized: int = 0  # how often its size was read from Zenoh's buffer (`len`)

    def __len__(self) -> int:
        self.sized += 1
        return len(self.data)

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class _Sample:
    key_expr: str
    payload: _Payload
    encoding: str = "application/msgpack"
    source_info: None = None


def _sample(plant: str, size: int) -> _Sample:
    return _Sample(f"wynda/@v1/sample/plant/{plant}", _Payload(b"x" * size))


def _service(tmp_path: Path, **settings: int) -> WyndaService:
    return WyndaService(ServiceSettings(data_dir=tmp_path, **settings))


def test_byte_budget_drops_and_counts_what_does_not_fit(tmp_path: Path) -> None:
    svc = _service(tmp_path, queue_size=1000, queue_max_bytes=limits.MAX_PAYLOAD_BYTES)
    big = limits.MAX_PAYLOAD_BYTES // 4
    for i in range(10):
        svc._on_sample(_sample(f"p{i}", big))  # type: ignore[arg-type]
    assert len(svc._queue) == 4  # 4 × ¼ of the budget fit, the other 6 are dropped
    assert svc._dropped == 6
    assert svc._queued_bytes == 4 * big
    drained = svc._drain(2, 2**40)
    assert [plant for plant, _, _ in drained] == ["p0", "p1"]
    assert svc._queued_bytes == 2 * big  # the drain gives the bytes back
    svc._on_sample(_sample("late", big))  # type: ignore[arg-type]
    assert len(svc._queue) == 3
    assert svc._dropped == 6


def test_message_bound_still_applies_to_small_messages(tmp_path: Path) -> None:
    svc = _service(tmp_path, queue_size=5)
    for i in range(8):
        svc._on_sample(_sample(f"p{i}", 10))  # type: ignore[arg-type]
    assert (len(svc._queue), svc._dropped, svc._queued_bytes) == (5, 3, 50)


def test_dropped_samples_name_their_plants_for_the_fleet(tmp_path: Path) -> None:
    """What the queue drops is remembered by plant id and handed to the fleet
    (`Fleet.mark_lost`), so that the holes it leaves count as gaps at once."""
    svc = _service(tmp_path, queue_size=2)
    for plant in ("p0", "p1", "p2", "p3", "p2", "x" * (limits.MAX_PLANT_ID_LENGTH + 1)):
        svc._on_sample(_sample(plant, 10))  # type: ignore[arg-type]
    assert svc._dropped == 4
    assert svc._lost == {"p2", "p3"}  # (a key chunk no plant id can be is not kept)
    marked: list[object] = []
    svc.fleet.mark_lost = marked.append  # type: ignore[method-assign]
    svc._note_lost()
    assert marked == [{"p2", "p3"}]
    assert svc._lost == set()


class _Outbound:
    """Stands in for the outbound session: records each repair fetch, answers none yet."""

    def __init__(self) -> None:
        self.fetched: list[tuple[str, Any]] = []

    def get(self, selector: str, handler: Any, **_: object) -> None:
        self.fetched.append((selector, handler))


def test_repair_fetches_go_out_in_bursts_then_at_the_rate(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Holes waiting for a repair fetch: one burst of at most _REPAIRS_IN_FLIGHT goes out
    through the outbound session, then no more than _REPAIR_RATE_PER_S a second (each fetch
    costs the router milliseconds at 10⁴ devices), and only as fetches end; a hole whose
    window has passed is dropped unsent."""
    clock = [1000.0]
    monkeypatch.setattr(_app.time, "monotonic", lambda: clock[0])
    svc = _service(tmp_path, reorder_window_ms=2000.0)
    outbound = _Outbound()
    svc._outbound = outbound  # type: ignore[assignment]
    for i in range(200):
        svc._repair_queue[f"p{i}"] = clock[0] + 2.0
    svc._repair()
    burst = _app._REPAIRS_IN_FLIGHT
    assert len(outbound.fetched) == burst
    assert outbound.fetched[0][0] == keys.plant_key("p0", "sample") + "/@adv/**"
    for _, handler in outbound.fetched:  # every fetch ends: its slot is free again
        handler.drop()
    clock[0] += 0.5
    svc._repair()
    assert len(outbound.fetched) == burst + int(0.5 * _app._REPAIR_RATE_PER_S)
    clock[0] += 2.0  # the remaining holes' windows are over
    svc._repair()
    assert len(outbound.fetched) == burst + int(0.5 * _app._REPAIR_RATE_PER_S)
    assert not svc._repair_queue
    assert svc.counters.repairs_skipped == 200 - len(outbound.fetched)


def test_micro_batch_stops_once_its_payloads_reach_the_byte_limit(tmp_path: Path) -> None:
    svc = _service(tmp_path)
    for i in range(6):
        svc._on_sample(_sample(f"p{i}", 10))  # type: ignore[arg-type]
    assert [plant for plant, _, _ in svc._drain(100, 25)] == ["p0", "p1", "p2"]  # 30 >= 25
    assert [plant for plant, _, _ in svc._drain(100, 1)] == ["p3"]  # at least one message
    assert [plant for plant, _, _ in svc._drain(1, 2**40)] == ["p4"]  # the count limit too
    assert (len(svc._queue), svc._queued_bytes) == (1, 10)
    svc._on_sample(_sample("p6", 10))  # type: ignore[arg-type]
    assert [plant for plant, _, _ in svc._drain(2, 21)] == ["p5", "p6"]  # all of it fits
    assert (len(svc._queue), svc._queued_bytes) == (0, 0)


def test_a_payload_is_sized_from_its_copy_while_the_budget_has_room_for_any(
        tmp_path: Path) -> None:
    """With at least one largest message of room, a payload's size is that of its copy
    (reading it from Zenoh's buffer first costs time); closer to the bound it is read before
    copying. Either way the same messages fit: one larger than the room left is dropped."""
    svc = _service(tmp_path, queue_max_bytes=limits.MAX_PAYLOAD_BYTES + 100)
    first = _sample("p0", 150)
    svc._on_sample(first)  # type: ignore[arg-type]
    assert first.payload.sized == 0
    near = _sample("p1", 10)  # the room left is now below one largest message
    svc._on_sample(near)  # type: ignore[arg-type]
    assert near.payload.sized == 1
    svc._drain(10, 2**40)
    too_big = _sample("p2", limits.MAX_PAYLOAD_BYTES + 101)  # more than the whole budget
    svc._on_sample(too_big)  # type: ignore[arg-type]
    assert (len(svc._queue), svc._queued_bytes, svc._dropped) == (0, 0, 1)
    assert svc._lost == {"p2"}


def test_byte_budget_below_one_largest_message_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="queue_max_bytes"):
        ServiceSettings(data_dir=tmp_path, queue_max_bytes=limits.MAX_PAYLOAD_BYTES - 1)


def test_checkpoint_encoding_is_paced_to_its_deadline(tmp_path: Path) -> None:
    """Between busy micro-batches the worker encodes the share of its loop's period that the
    rest of the checkpoint needs by its deadline (at the measured cost per plant), within
    [_ENCODE_SHARE_MIN, _ENCODE_SHARE_MAX], and only the minimum while messages are still
    queued; after an idle loop, a fixed _ENCODE_IDLE_S."""
    svc = _service(tmp_path)
    svc._saving = ([f"p{i}" for i in range(10_000)], 2_000)  # 8,000 plants to go
    svc._encode_cost = 1e-4  # 0.8 s of encoding left
    svc._saving_until = 104.0
    # 4 s left: a fifth of each loop's period
    assert svc._encode_budget(0.002, 100.0, busy=True) == pytest.approx(0.2 * 0.002)
    # plenty of time: no less than the minimum share
    svc._saving_until = 1000.0
    assert svc._encode_budget(0.002, 100.0, busy=True) == pytest.approx(
        _app._ENCODE_SHARE_MIN * 0.002)
    # past the deadline: at most the maximum share
    assert svc._encode_budget(0.002, 2000.0, busy=True) == pytest.approx(
        _app._ENCODE_SHARE_MAX * 0.002)
    assert svc._encode_budget(0.002, 100.0, busy=False) == _app._ENCODE_IDLE_S
    # messages still queued after the micro-batch: the minimum share, whatever the deadline
    assert svc._encode_budget(0.002, 2000.0, busy=True, behind=True) == pytest.approx(
        _app._ENCODE_SHARE_MIN * 0.002)


def test_checkpoint_steps_run_as_the_credit_pays_for_them(tmp_path: Path) -> None:
    """A part of the checkpoint (a piece's copy, then each part of its encoding) runs only
    while the encoding credit is positive: budgets far below a part's cost add up over loops
    until one pays for a part (never a part a loop), a piece carries over from loop to loop
    until its parts are done, the credit is capped (an idle stretch pays for no burst), and
    once every plant is encoded the rows go to the writer and the credit starts from zero."""
    svc = _service(tmp_path)
    svc._store = Store.open(tmp_path)
    try:
        spec = PlantSpec(n_states=2, n_params=6, dt=0.01)
        ids = [f"p{i:03d}" for i in range(3 * _app._ENCODE_STEP)]
        for plant_id in ids:
            svc.fleet.register(plant_id, spec)
        svc._saving = (svc.fleet.take_dirty(every=True), 0)
        svc._encode_some(0.0)  # nothing paid: no step
        assert svc._saving == (ids, 0)
        assert svc._encode_credit == 0.0
        small = _app._ENCODE_CREDIT_MAX / 50
        svc._encode_some(small)  # in credit: one part (the copy), which costs more than paid
        assert svc._saving == (ids, _app._ENCODE_STEP)
        assert svc._piece is not None
        assert svc._encoded == []
        assert svc._encode_credit < 0.0
        loops = 0
        while not svc._encoded and loops < 10_000:  # until the first piece's last part
            svc._encode_some(small)
            loops += 1
        assert loops > 2  # its parts' debts were paid off over several loops
        assert [row[0] for row in svc._encoded] == ids[: _app._ENCODE_STEP]
        assert svc._piece is None
        assert svc._saving == (ids, _app._ENCODE_STEP)
        while svc._saving == (ids, _app._ENCODE_STEP) and loops < 20_000:
            svc._encode_some(small)
            loops += 1
        assert svc._saving == (ids, 2 * _app._ENCODE_STEP)
        for _ in range(100_000):
            if svc._saving is None:
                break
            svc._encode_some(1.0)  # capped: at most a step or two per call
            assert svc._encode_credit <= _app._ENCODE_CREDIT_MAX
        assert svc._saving is None
        assert svc._encode_credit == 0.0
        (job,) = [svc._writes.get_nowait() for _ in range(svc._writes.qsize())]
        assert [row[0] for row in job.rows] == ids
    finally:
        svc._store.close()


def test_rows_of_plants_unregistered_or_reset_since_their_copy_are_not_written(
        tmp_path: Path) -> None:
    """A checkpoint's rows wait in the worker (a piece in parts, then a transaction's worth);
    a plant unregistered or reset meanwhile has its deletion or its new epoch queued for the
    writer already, so its stale row is not handed over after it (it would bring the plant
    back at the next start, or its old epoch back over the reset). The others are."""
    svc = _service(tmp_path)
    svc._store = Store.open(tmp_path)
    try:
        spec = PlantSpec(n_states=2, n_params=6, dt=0.01)
        ids = [f"p{i:03d}" for i in range(_app._ENCODE_STEP + 4)]
        for plant_id in ids:
            svc.fleet.register(plant_id, spec)
        svc._saving = (svc.fleet.take_dirty(every=True), 0)
        svc._encode_some(_app._ENCODE_CREDIT_MAX / 1000)  # the first piece's copy only
        assert svc._piece is not None
        with svc._lock:  # as the control queryable does
            svc.fleet.unregister("p001")
            svc._writes.put("p001")
            svc.fleet.reset("p002")
        for _ in range(100_000):
            if svc._saving is None:
                break
            svc._encode_some(1.0)
        assert svc._saving is None
        jobs = [svc._writes.get_nowait() for _ in range(svc._writes.qsize())]
        assert jobs[0] == "p001"
        written = [row[0] for job in jobs[1:] for row in job.rows]
        assert written == [pid for pid in ids if pid not in ("p001", "p002")]
        assert svc._encoded_owners == {}
        assert "p002" in svc.fleet.dirty  # (saved by the next checkpoint, in its new epoch)
    finally:
        svc._store.close()
