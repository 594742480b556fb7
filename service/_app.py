"""The Zenoh shell around the fleet: `WyndaService` and `serve`.

    devices ─put …/sample/plant/<id>─▶ advanced subscriber ─append─▶ ingest queue (bounded)
                                                                       │
                  worker thread ◀─────────── drains micro-batches ─────┘
                     │  Fleet.ingest under the lock (decode, order, Ψ, bank rounds)
                     ├─▶ put …/params (DROP), …/error (BLOCK), through the outbound session
                     └─▶ every snapshot_interval_s: Fleet.checkpoint ─▶ writer thread ─▶ SQLite
    queryables (register, model, control, stats) answer in Zenoh's threads, under the lock

Threads and why:

* Zenoh's callbacks only enqueue (the sample callback appends the Sample object to a deque: no
  parsing, no Zenoh calls), so the network threads never wait on Python work.
* One worker owns the hot path. Queries take the same lock, so a model reply is always a
  consistent state between two micro-batches; the worker releases the lock between batches.
* The writer serialises checkpoints and writes SQLite off the hot path; the lock is held only
  while the banks are copied (a memcpy).

Samples arrive through a Zenoh *advanced* subscriber: on start it fetches what the devices'
advanced publishers still cache (history, also for publishers that appear later), and it
recovers samples it missed by following the publishers' heartbeats. A replay of what was
applied before a restart is dropped by the seq watermark (duplicates). That is not the whole
story: after a restart a publisher's live sample can overtake its history, and zenoh-ext then
starts that publisher's state at the live sample and discards the older history as stale. So
the fleet holds a plant's samples after a hole in its seq (its reorder buffer, up to
``reorder_window_ms``), and the worker answers a plant that begins to hold with a *repair
fetch*: a plain query of that plant's caches (`_repair`), whose replies join the queue like
any sample. The hole fills and everything is applied in seq order; a hole still open when the
window ends is given up by `Fleet.expire`, which the worker calls whenever a deadline passes,
samples or not: a gap, counted and reported. Zenoh's Miss notifications (cache exceeded) are
only queued by their callback; the worker logs and counts them (per plant, in messages).

Stop: while samples are held, the subscriber stays up for the rest of their window (the hole
may still fill); once it is undeclared and the queue is drained, what is still held is applied
(holes counted as gaps) before the final checkpoint. Held samples are never persisted: a
checkpoint records the last applied seq, and after a crash the caches replay the rest.

Overflow policy of the ingest queue: when it holds `queue_size` messages, or their payloads
add up to `queue_max_bytes`, a newly arriving message is dropped and counted
(``queue_dropped`` in ServiceStats). While it overflows, reordering is off: the holes the drops
leave count as gaps at once, with the plant's next sample (see `_reorder_under_load`). The
queue never blocks Zenoh's threads.
"""

from __future__ import annotations

import collections
import ctypes
import ctypes.util
import functools
import gc
import json
import logging
import math
import queue
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Generator, Iterable, Iterator
from pathlib import Path
from types import FrameType
from typing import Any, Final

import numpy as np
import zenoh
import zenoh.ext as zenoh_ext

from schemas import codec, keys, limits
from schemas.codec import Format
from schemas.errors import InvalidArgumentError, SchemaError
from schemas.keys import PlantTopic
from schemas.messages import ControlReply, ErrorReport, Message, PlantSpec, ServiceStats
from service import _singles as singles
from service._errors import ServiceError, StoreError
from service._fleet import (
    Checkpoint,
    Fleet,
    FleetFullError,
    IngestResult,
    Plant,
    RegistrationRateError,
    SpecConflictError,
    TokenBucket,
    UnknownPlantError,
    report_for,
)
from service._settings import ServiceSettings, zenoh_config
from service._store import EncodedRecords, EncodedRow, PlantRecord, Store
from service.engine import DriftBank, DriftConfig, ObserverBank, SnapshotError, WyNDAObserver
from service.engine._parallel import PARTS

__all__ = ["WyndaService", "serve"]

log = logging.getLogger("wynda.service")

# The keys' fixed heads, for slicing the plant id off a concrete key without parsing it.
_HEADS: Final = {topic: keys.plant_key_head(topic) for topic in PlantTopic}
_SAMPLE_HEAD: Final = _HEADS[PlantTopic.SAMPLE]
_PARAMS_HEAD: Final = _HEADS[PlantTopic.PARAMS]
_ALERT_HEAD: Final = _HEADS[PlantTopic.ALERT]
_STOP: Final = object()
_REPAIRS_IN_FLIGHT: Final = 64  # repair fetches outstanding at once (each replays one cache)
# Repair fetches sent per second (bursts of _REPAIRS_IN_FLIGHT): routing one costs the router
# ≈ 3 ms of CPU with 10⁴ declared device publishers (≈ 0.5 ms with 2,000; zenoh 1.10.2).
_REPAIR_RATE_PER_S: Final = 50.0
_LOST_IDS: Final = 65_536  # distinct plant ids of dropped samples remembered until noted
_WRITE_SLICE: Final = 128  # plants per SQLite transaction of a checkpoint
_WRITE_REST: Final = 4.0  # the writer rests this many times as long as a slice took
_WRITES_AHEAD: Final = 4  # the worker encodes no further while this many jobs wait to be written
# The worker encodes a periodic checkpoint between micro-batches (see `_encode_budget`), in
# steps of _ENCODE_STEP plants, paced to end within _ENCODE_SPREAD of the snapshot interval
# (a 10⁴-plant checkpoint is ≈ 0.17 s of encoding); _ENCODE_COST_S per plant is the first
# guess of that cost, then measured. A step runs only while the worker's encoding credit (what
# the loops' budgets added, less what steps spent, at most _ENCODE_CREDIT_MAX) is positive.
_ENCODE_STEP: Final = 32
_ENCODE_SPREAD: Final = 0.5
_ENCODE_SHARE_MIN: Final = 0.05
_ENCODE_SHARE_MAX: Final = 0.5
_ENCODE_IDLE_S: Final = 0.001
_ENCODE_CREDIT_MAX: Final = 0.001
_ENCODE_COST_S: Final = 25e-6
# `_release_freed_memory` (`_Trim`): every _TRIM_EVERY_S once the queue is empty, but not
# within _TRIM_QUIET_S of the queue holding _TRIM_AFTER_DEPTH messages (each trim: ≤ 9 ms
# measured, with a full 200,000-message queue)
_TRIM_EVERY_S: Final = 10.0
_TRIM_QUIET_S: Final = 5.0
_TRIM_AFTER_DEPTH: Final = 4096
SAVE_SOON_S: Final = 0.25  # a registration or reset reaches SQLite within about this long
_MSGPACK: Final = codec.MSGPACK_ENCODING
_MSGPACK_ZENOH: Final = zenoh.Encoding(_MSGPACK)
# (as zenoh Encodings: a put given a str parses it every time)
_ENCODINGS: Final[dict[Format, zenoh.Encoding]] = {
    fmt: zenoh.Encoding(codec.encoding_for(fmt)) for fmt in ("msgpack", "json")}


def _payload_format(query: zenoh.Query) -> Format:
    """The format of a request's payload (msgpack unless it says JSON)."""
    try:
        return codec.format_of(str(query.encoding)) if query.encoding is not None else "msgpack"
    except SchemaError:
        return "msgpack"


def _reply_format(query: zenoh.Query) -> Format:
    """``?format=json|msgpack`` wins; otherwise the request payload's encoding; msgpack."""
    wanted = query.parameters.get("format")
    if wanted == "json":
        return "json"
    if wanted == "msgpack":
        return "msgpack"
    return _payload_format(query) if query.payload is not None else "msgpack"


def _plant_of(key: str, topic: PlantTopic) -> str:
    """The plant id of a concrete ``wynda/@v1/<topic>/plant/<id>`` key."""
    return key[len(_HEADS[topic]) :]


class _Counters:
    """Service-wide counters (read by the stats query and the throughput log)."""

    def __init__(self) -> None:
        self.received = self.applied = self.rejected = self.duplicates = self.gaps = 0
        self.params = self.alerts = self.errors = 0
        self.missed = 0  # messages Zenoh declared unrecoverable (Miss notifications)
        self.reordered = 0  # samples held back behind a hole, then applied in order
        self.repairs = 0  # repair fetches sent (a plant's reorder buffer began to hold)
        self.repairs_skipped = 0  # not sent: still waiting for a free slot when the window ended

    def add(self, result: IngestResult) -> None:
        self.received += result.received
        self.applied += result.applied
        self.rejected += result.rejected
        self.duplicates += result.duplicates
        self.gaps += result.gaps
        self.reordered += result.reordered


class WyndaService:
    """One wynda service instance: a Zenoh session, a fleet of observers and its store.

    ``start()`` opens the store (restoring every plant), the Zenoh session, the subscriber,
    the queryables and the liveliness token, and starts the worker and writer threads.
    ``stop()`` stops ingest, applies what is queued, writes a final checkpoint, undeclares
    everything and closes the session and the store. Also a context manager.

    Raises:
        StoreError: from ``start()``, when the data directory holds a corrupt or foreign
            database (it is left untouched).
    """

    def __init__(self, settings: ServiceSettings | None = None) -> None:
        self.settings = settings or ServiceSettings()
        s = self.settings
        self.fleet = Fleet(max_plants=s.max_plants, error_reports_per_s=s.error_reports_per_s,
                           error_burst=s.error_burst, register_rate_per_s=s.register_rate_per_s,
                           register_burst=s.register_burst,
                           reorder_window_s=s.reorder_window_ms / 1000.0,
                           reorder_max_samples=s.reorder_max_samples,
                           reorder_max_bytes=s.reorder_max_bytes)
        # Repair fetches: free slots (released when a fetch ends), and the plants waiting for
        # one, oldest first, with the time after which a fetch is pointless (the hole is
        # given up by then). Both only touched by the worker, but the release.
        self._repairs = threading.Semaphore(_REPAIRS_IN_FLIGHT)
        self._repair_queue: collections.OrderedDict[str, float] = collections.OrderedDict()
        self._repair_rate = TokenBucket(float(_REPAIRS_IN_FLIGHT), time.monotonic())
        self.counters = _Counters()
        self._lock = threading.Lock()
        self._queue: collections.deque[tuple[str, bytes, str]] = collections.deque()
        # Miss notifications of the advanced subscriber: (source id, messages), appended by
        # Zenoh's thread, handled by the worker. While some are unattributed the worker notes
        # which publisher (source id) each sample comes from, to name the plant.
        self._misses: collections.deque[tuple[str, int]] = collections.deque()
        self._unattributed: dict[str, int] = {}
        self._sources: dict[str, str] = {}  # source id -> plant id (filled only when needed)
        self.missed_by_plant: dict[str, int] = {}
        self._capacity = s.queue_size
        self._inbox_size = s.inbox_size
        # The byte budget bounds memory whatever the messages' sizes (queue_size × the 8 MiB
        # payload limit would be terabytes); the lock keeps the two counters exact when Zenoh
        # calls back from several threads (~0.1 µs a message).
        self._byte_capacity = s.queue_max_bytes
        self._queued_bytes = 0
        self._lost: set[str] = set()  # plant ids (from the keys) of samples the queue dropped
        self._lost_many = False  # more than _LOST_IDS of them: every plant counts as lost
        self._queue_lock = threading.Lock()
        self._dropped = 0
        self._dropped_seen = 0  # the worker's last look at _dropped (see _reorder_under_load)
        self._calm_since = 0.0
        # Zenoh's receive threads put samples into `_inbox` (a bounded Rust channel: no GIL,
        # no Python per message); the worker moves them into `_queue` in bulk. A Python
        # callback instead (zenoh-python runs it on a thread of its own) takes the GIL for
        # every message, and the hand-offs between that thread and the worker cost more
        # than the sample itself: measured 14–17 µs of CPU per single sample (2,000 plants),
        # where the worker's own share is ≈ 2 µs.
        self._inbox: zenoh.handlers.Handler[zenoh.Sample] | None = None
        self._pull_lock = threading.Lock()  # the worker's bulk pull or the doorbell's recv
        # The worker sleeps: the doorbell may ring, and a repair reply wakes it.
        self._worker_idle = threading.Event()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._writes: queue.Queue[Any] = queue.Queue()
        self._full_checkpoint = False  # set by the writer when a save failed
        # Set when a plant is registered or reset: the worker then saves the changed plants
        # within SAVE_SOON_S, one transaction for a whole burst of registrations rather than
        # one per plant.
        self._save_soon = False
        self._writer_busy = False  # the writer is on a job (a checkpoint's slice, a deletion)
        # The plants of the periodic checkpoint the worker is saving, and the index of the
        # next one to copy and encode; encoded rows wait in `_encoded` until a transaction's
        # worth is ready.
        self._saving: tuple[list[str], int] | None = None
        self._saving_until = 0.0  # when the checkpoint being encoded should be done
        self._encode_cost = _ENCODE_COST_S  # encoding seconds per plant, measured
        self._encode_credit = 0.0  # encoding seconds the worker may still spend (`_encode_some`)
        self._encoded: list[EncodedRow] = []
        # The piece being encoded, a part at a time (`Checkpoint.encoded_in_parts`), and the
        # seconds its parts took so far.
        self._piece: Generator[None, None, EncodedRecords] | None = None
        self._piece_spent = 0.0
        # Whose rows `_encoded` and the piece hold: each plant id's Plant when it was copied
        # (with the epoch in its row, what `_hand_over` checks is still current).
        self._encoded_owners: dict[str, Plant] = {}
        self._session: zenoh.Session | None = None
        # What the service publishes (params, errors) goes out through `_outbound`. In router
        # mode that is a client session connected to our own listener: a router session's put
        # on a key nobody declared computes its route against every declaration it holds
        # (measured ≈ 3 ms per put with 10⁴ device publishers connected), a client session's
        # costs ≈ 5 µs — and declaring a key expression per plant instead costs ≈ 2 kB each.
        self._outbound: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._store: Store | None = None
        self._started = 0.0
        self._zid = ""

    # --- lifecycle --------------------------------------------------------------------------

    @property
    def zid(self) -> str:
        """The Zenoh id of the service's session (hex), once started."""
        return self._zid

    def __enter__(self) -> WyndaService:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def start(self) -> None:
        s = self.settings
        _warm_up()
        self._store = Store.open(Path(s.data_dir))
        try:
            restored = self._restore(self._store.load())
            config = zenoh_config(s)
            self._session = session = zenoh.open(config)
        except BaseException:
            self._store.close()
            raise
        try:
            self._zid = str(session.info.zid())
            self._started = time.monotonic()
            subscriber = _advanced_subscriber(
                session, s, zenoh.handlers.FifoChannel(s.inbox_size))
            self._inbox = subscriber.handler
            self._declared = [
                subscriber,
                subscriber.sample_miss_listener(self._on_miss),
                session.declare_queryable(keys.plant_wildcard(PlantTopic.REGISTER),
                                          self._on_register),
                session.declare_queryable(keys.plant_wildcard(PlantTopic.MODEL),
                                          self._on_model),
                session.declare_queryable(keys.control_wildcard(),
                                          self._on_control),
                session.declare_queryable(keys.stats_key(self._zid), self._on_stats),
            ]
            outbound = _outbound_config(config, s.zenoh_mode)
            self._outbound = session if outbound is None else zenoh.open(outbound)
            # Announced last: once the token is visible, the service answers and publishes.
            self._declared.append(
                session.liveliness().declare_token(keys.liveliness_key(self._zid)))
        except BaseException:
            session.close()  # type: ignore[no-untyped-call]
            self._session = None
            self._store.close()
            raise
        self._threads = [
            threading.Thread(target=self._work, name="wynda-worker", daemon=True),
            threading.Thread(target=self._write, name="wynda-writer", daemon=True),
            threading.Thread(target=self._doorbell, name="wynda-doorbell", daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        log.info("wynda service %s: zenoh %s, listening on %s, connecting to %s; data %s; "
                 "%d plants restored", self._zid, s.zenoh_mode, ", ".join(s.listen) or "-",
                 ", ".join(s.connect) or "-", self._store.path, restored)

    @property
    def running(self) -> bool:
        """Whether the service is started and its worker and writer threads are alive."""
        return self._session is not None and all(t.is_alive() for t in self._threads)

    def _restore(self, records: list[PlantRecord]) -> int:
        for record in records:
            try:
                self.fleet.restore(record)
            except (InvalidArgumentError, SnapshotError) as exc:
                assert self._store is not None
                raise StoreError(self._store.path,
                                 f"plant {record.plant_id!r} cannot be restored: {exc}") from exc
        return len(records)

    def stop(self) -> None:
        """Stop cleanly: no new samples, drain the queue, final checkpoint, close."""
        if self._session is None:
            return
        # Samples held behind a hole get the rest of their reorder window, while the
        # subscriber still delivers (the worker gives up each hole when its window ends).
        until = time.monotonic() + self.fleet.reorder_window
        while self.fleet.holding and time.monotonic() < until and self.running:
            time.sleep(0.01)
        session, self._session = self._session, None
        for entity in self._declared[1::-1]:  # the subscriber first: nothing new comes in
            entity.undeclare()
        self._stopping.set()
        self._wake.set()
        self._worker_idle.set()  # (the doorbell sees the stop)
        worker, writer, doorbell = self._threads
        worker.join()
        doorbell.join(timeout=5.0)  # (its receive ends when the undeclared channel is empty)
        with self._lock:
            final = self.fleet.checkpoint()
        self._writes.put(final)
        self._writes.put(_STOP)
        writer.join()
        if not self._writes.empty():  # the writer died: save here rather than lose state
            assert self._store is not None
            self._store.save_encoded(final.encoded())
        for entity in self._declared[2:]:
            entity.undeclare()
        self._declared = []
        if self._outbound is not session and self._outbound is not None:
            self._outbound.close()  # type: ignore[no-untyped-call]
        self._outbound = None
        session.close()  # type: ignore[no-untyped-call]
        assert self._store is not None
        self._store.close()
        log.info("wynda service %s stopped: %d plants saved, %d samples applied",
                 self._zid, len(final), self.counters.applied)

    # --- ingest -----------------------------------------------------------------------------

    def _admit(self, samples: Iterable[zenoh.Sample]) -> None:
        """Into the ingest queue as (plant id, payload, encoding), each sample, or dropped and
        counted when either bound is reached. One lock acquisition for all of `samples`: the
        worker admits a whole pull at once, and the per-sample cost is then Zenoh's own
        accessors (≈ 2 µs in process: the sample, its key, its encoding, its bytes).

        A payload's size is read from its copy, not from Zenoh's buffer beforehand (which cost
        0.06–0.2 µs a sample more in process), unless the room left in the byte budget is less
        than `limits.MAX_PAYLOAD_BYTES`: the same messages are admitted and dropped either
        way, and a dropped one is copied only if it is larger than that limit (a message the
        codec would refuse anyway)."""
        head = len(_SAMPLE_HEAD)
        queue = self._queue
        entries: list[tuple[str, bytes, str]] = []
        append = entries.append
        with self._queue_lock:
            room = self._capacity - len(queue)
            budget = self._byte_capacity - self._queued_bytes
            dropped = 0
            for sample in samples:
                data: bytes | None = None
                if room > 0:
                    payload = sample.payload
                    if budget >= limits.MAX_PAYLOAD_BYTES or len(payload) <= budget:
                        data = payload.to_bytes()
                        if len(data) > budget:
                            data = None
                if data is None:
                    dropped += 1
                    # Its plant, for the fleet (`_note_lost`): ids no plant can have are
                    # not kept, and past _LOST_IDS of them every plant counts as lost.
                    lost = str(sample.key_expr)[head:]
                    if len(lost) <= limits.MAX_PLANT_ID_LENGTH:
                        if len(self._lost) < _LOST_IDS:
                            self._lost.add(lost)
                        else:
                            self._lost_many = True
                    continue
                room -= 1
                budget -= len(data)
                plant_id = str(sample.key_expr)[head:]
                if self._unattributed:  # which publisher speaks for which plant, to name a miss
                    info = sample.source_info
                    if info is not None and info.source_id is not None:
                        self._sources[str(info.source_id)] = plant_id
                encoding = sample.encoding  # (== is ≈ 0.2 µs cheaper than str(); measured)
                append((plant_id, data,
                        _MSGPACK if encoding == _MSGPACK_ZENOH else str(encoding)))
            queue.extend(entries)
            self._queued_bytes = self._byte_capacity - budget
            self._dropped += dropped

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread (a repair fetch's reply): enqueue and wake the worker."""
        self._admit((sample,))
        if self._worker_idle.is_set():
            self._wake.set()

    def _received(self) -> Iterator[zenoh.Sample]:
        """What the inbox holds now (at most `inbox_size`: the loop is bounded), without
        waiting."""
        assert self._inbox is not None
        try_recv = self._inbox.try_recv
        for _ in range(self._inbox_size):
            try:
                sample = try_recv()
            except zenoh.ZError:  # undeclared (stopping) and empty
                return
            if sample is None:
                return
            yield sample

    def _pull(self, *, wait: float = 0.0) -> None:
        """Worker: move everything the inbox holds into the ingest queue.

        ≈ 1.5 µs a message and no GIL hand-off, so the inbox is emptied faster than Zenoh
        fills it, and the queue's drop policy is what an overload meets. When the doorbell is
        inside its blocking receive (the worker was idle), this returns at once: the doorbell
        enqueues what it receives first, which keeps arrival order."""
        lock = self._pull_lock
        if not (lock.acquire(timeout=wait) if wait else lock.acquire(blocking=False)):
            return
        try:
            self._admit(self._received())
        finally:
            lock.release()

    def _doorbell(self) -> None:
        """Doorbell thread: while the worker sleeps, block on the inbox and wake the worker
        with the first sample that arrives. One GIL hand-off per idle-to-busy transition
        instead of one per message; under load the worker never sleeps and this never runs."""
        inbox = self._inbox
        assert inbox is not None
        while not self._stopping.is_set():
            self._worker_idle.wait()
            if self._stopping.is_set():
                return
            with self._pull_lock:
                try:
                    sample = inbox.recv()
                except zenoh.ZError:  # the subscriber is undeclared: the service stops
                    return
                self._admit((sample,))
            self._worker_idle.clear()
            self._wake.set()

    def _on_miss(self, miss: zenoh_ext.Miss) -> None:
        """Zenoh's thread: a publisher's samples are lost for good (its cache no longer holds
        them). Enqueue only; the worker attributes and logs it."""
        self._misses.append((str(miss.source), int(miss.nb)))
        self._wake.set()

    def _drain(self, limit: int, byte_limit: int) -> list[tuple[str, bytes, str]]:
        """Take queued messages, oldest first: up to `limit` of them, and no more once their
        payloads reach `byte_limit` (at least one message).

        The byte bound keeps a micro-batch's arrays small: a (2, 6) sample with Ψ is ≈ 125 B
        on the wire and ≈ 0.5 kB of temporaries in the worker (columns, Ψ gathered, the bank's
        stream outputs), so 8,192 SampleBatches of 100 would need ≈ 400 MB of them. Measured
        in process (1,000 plants, batches of 100, when the bank still wrote out all its
        outputs): 2.6 µs a sample with 8,192-message micro-batches, 1.2–1.4 µs with 0.5–4 MiB
        ones (page faults and cache). Not smaller by default: under overload, short
        micro-batches make the worker pull (and drop) more often, which un-throttles the
        devices and leaves it less CPU (soak phase 2: 1 MiB 96–152k samples/s applied, 4 MiB
        174k, unbounded 211k)."""
        queue = self._queue
        with self._queue_lock:  # the usual micro-batch: all of it, no loop a message
            if len(queue) <= limit and self._queued_bytes < byte_limit:
                messages = list(queue)
                queue.clear()
                self._queued_bytes = 0
                return messages
        popleft = queue.popleft
        messages = []
        append = messages.append
        drained = 0
        for _ in range(min(limit, len(queue))):
            message = popleft()
            append(message)
            drained += len(message[1])
            if drained >= byte_limit:
                break
        with self._queue_lock:
            self._queued_bytes -= drained
        return messages

    def _note_lost(self) -> None:
        """Worker: tell the fleet which plants lost samples to the queue's overflow (see
        `Fleet.mark_lost`): without it, such a plant's next sample — maybe seconds later,
        with reordering back on — would open a hole to wait for and fetch from its device,
        one router-wide query per plant for samples that were received and thrown away."""
        with self._queue_lock:
            lost, self._lost = self._lost, set()
            many, self._lost_many = self._lost_many, False
        with self._lock:
            self.fleet.mark_lost(None if many else lost)

    def _note_misses(self) -> None:
        """Count the queued Miss notifications per plant (once their publisher is known).

        The lost samples need no further accounting here: the plant's next applied sample
        jumps its seq, which the fleet counts in `gaps` / `unrecovered` and reports once on
        …/error with code ``gap``."""
        while self._misses:
            source, nb = self._misses.popleft()
            self.counters.missed += nb
            self._unattributed[source] = self._unattributed.get(source, 0) + nb
        for source in list(self._unattributed):
            plant_id = self._sources.get(source)
            if plant_id is None:
                continue
            nb = self._unattributed.pop(source)
            self.missed_by_plant[plant_id] = self.missed_by_plant.get(plant_id, 0) + nb
            log.warning("%d message(s) of %s (publisher %s) missed: no longer in the device's "
                        "cache, not recoverable", nb, plant_id, source)
        if not self._unattributed:
            self._sources.clear()

    def _reorder_under_load(self, window: float, now: float) -> None:
        """Switch reordering off while the ingest queue overflows, and back on once it has
        not for a whole window and has drained.

        Overload makes holes of its own (the dropped messages), and holding every plant's
        later samples for them is the costly path of the fleet (a Python loop per holding
        plant), so it would deepen the overload it came from: measured, 10,000 plants of
        10-sample batches at twice the capacity applied 48k samples/s with reordering, ~100k
        without. The repair fetches that could fill such holes are held back under
        congestion anyway, so what overload drops is counted as gaps at once."""
        fleet = self.fleet
        if self._dropped != self._dropped_seen:
            self._dropped_seen = self._dropped
            self._calm_since = now
            if fleet.reorder_window > 0.0:
                log.warning("ingest queue overflowing: reordering off (holes count as gaps at "
                            "once) until the queue has drained and not overflowed for %.1f s",
                            window)
                if fleet.holding:
                    self._run_fleet(functools.partial(fleet.expire, now, everything=True),
                                    "the overload reorder flush", 0)
                fleet.reorder_window = 0.0
        elif fleet.reorder_window == 0.0 and not self._queue and \
                now - self._calm_since >= window:
            # Only once the queue has drained: every message of the overload has then been
            # applied or counted, none waits in a reorder buffer for a hole the drops made.
            fleet.reorder_window = window
            log.info("ingest queue drained and calm for %.1f s: reordering back on", window)

    def _work(self) -> None:
        s = self.settings
        wait = s.batch_wait_ms / 1000.0
        linger = s.batch_linger_ms / 1000.0
        next_start = began = 0.0
        window = s.reorder_window_ms / 1000.0
        checkpoint_due = time.monotonic() + s.snapshot_interval_s
        save_soon_due = 0.0
        log_due = time.monotonic() + s.stats_interval_s
        last_log = (time.monotonic(), 0, 0)
        trim = _Trim()
        while True:
            self._pull()
            if trim.due(len(self._queue), self._dropped, time.monotonic()):
                _release_freed_memory()
            rest = next_start - time.perf_counter()
            if rest > 0.0 and not self._stopping.is_set():
                # A micro-batch costs 0.3–0.9 ms before its first sample (numpy calls
                # on small arrays); started back to back at a moderate load, each would carry
                # only a few samples, and that fixed cost would keep the worker busy at any
                # rate (measured at 20,000 samples/s: 84 % of a core, 70 % with a 1 ms linger).
                # Under a heavy load a micro-batch outlasts the linger and the next starts at
                # once. Slept before the idle check, even with nothing queued: the next
                # micro-batch could not start sooner, and going idle here would only have the
                # doorbell wake us for the next sample to sleep the rest of the linger.
                time.sleep(rest)
                self._pull()
            if not self._queue:
                if self._stopping.is_set():
                    self._pull(wait=1.0)  # what the inbox still holds (the doorbell quits)
                    if not self._queue:
                        break
                else:
                    self._worker_idle.set()
                    self._pull()  # (what arrived before the doorbell could listen)
                    if not self._queue and not self._may_encode():
                        self._wake.wait(wait)
                    self._wake.clear()
                    self._worker_idle.clear()
                    self._pull()
            loop_start = time.perf_counter()
            began, period = loop_start, loop_start - began
            next_start = began + linger
            messages = self._drain(s.batch_max, s.batch_max_bytes)
            if self._misses or self._unattributed:
                self._note_misses()
            if self._lost or self._lost_many:
                self._note_lost()
            now = time.monotonic()
            if window > 0.0:
                self._reorder_under_load(window, now)
            if messages:
                self._run_fleet(functools.partial(self.fleet.ingest, messages, now),
                                f"ingest of {len(messages)} messages", len(messages))
            if self.fleet.next_deadline <= now:  # (also when no sample arrives)
                self._run_fleet(functools.partial(self.fleet.expire, now), "reorder expiry", 0)
            if self._repair_queue:
                self._repair()
            if self._save_soon and now >= save_soon_due:
                save_soon_due = now + SAVE_SOON_S
                with self._lock:  # only the plants whose registry entry changed
                    self._save_soon = False
                    changed = [pid for pid in self.fleet.dirty if pid in self.fleet]
                    self._writes.put(self.fleet.checkpoint(plant_ids=changed))
            if now >= checkpoint_due and self._saving is None and not self._writer_busy:
                # (while the previous one is still being encoded or written, plants stay
                # dirty: the next checkpoint takes them, so checkpoints never pile up)
                checkpoint_due = now + s.snapshot_interval_s
                full, self._full_checkpoint = self._full_checkpoint, False
                with self._lock:
                    due = self.fleet.take_dirty(every=full)
                if due:
                    self._saving = (due, 0)
                    self._saving_until = now + _ENCODE_SPREAD * s.snapshot_interval_s
            if self._saving is not None:
                self._encode_some(self._encode_budget(period, now, busy=bool(messages),
                                                      behind=bool(self._queue)))
            if now >= log_due:
                log_due = now + s.stats_interval_s
                t0, received0, applied0 = last_log
                span = max(now - t0, 1e-9)
                c = self.counters
                log.info("throughput: %.0f samples/s received, %.0f applied; %d plants; "
                         "queue %d/%d, %d dropped; %d rejected, %d duplicates, %d gaps "
                         "(unrecovered); %d messages missed by zenoh; reordering: %d held "
                         "now, %d applied after a hole filled, %d repair fetches (%d not sent)",
                         (c.received - received0) / span, (c.applied - applied0) / span,
                         len(self.fleet), len(self._queue), self._capacity, self._dropped,
                         c.rejected, c.duplicates, c.gaps, c.missed, self.fleet.held_samples,
                         c.reordered, c.repairs, c.repairs_skipped)
                last_log = (now, c.received, c.applied)
        # Nothing more can arrive: what is still held is applied, its holes counted as gaps.
        if self.fleet.holding:
            self._run_fleet(functools.partial(self.fleet.expire, time.monotonic(),
                                              everything=True),
                            "the final reorder flush", 0)

    def _run_fleet(self, call: Callable[[], IngestResult], what: str, messages: int) -> None:
        """One Fleet call of the worker (an ingest, an expiry) under the lock; its counts,
        what it publishes and the repair fetches it asks for."""
        with self._lock:
            try:
                result = call()
            except Exception:  # a bug must not kill the service's only worker
                log.exception("%s failed", what)
                result = IngestResult(received=messages, rejected=messages)  # messages, not rows
            self.counters.add(result)
        try:
            self._publish(result)
        except zenoh.ZError as exc:  # e.g. the session closing under us
            log.error("publishing %d updates failed: %s", len(result.out.params), exc)
        if result.holes:
            now = time.monotonic()
            for plant_id in result.holes:
                self._repair_queue.setdefault(plant_id, now + self.fleet.reorder_window)
            self._repair()

    def _repair(self) -> None:
        """Send the waiting repair fetches: ask the devices' sample caches directly for what
        they hold of the plants whose reorder buffers began to hold samples behind a hole.

        The advanced subscriber cannot always fill such a hole itself: after a restart, a
        publisher's live sample that reaches it before that publisher's history makes its
        per-publisher state start there, and the older history is then discarded as stale.
        A plain query of the caches (`<key>/@adv/**`, the queryables of the devices'
        advanced publishers) bypasses that state; its replies join the ingest queue like
        any sample, the reorder buffer puts them in order, and what was applied already is
        dropped as duplicates. The Fleet asks at most once per reorder window per plant; at
        most `_REPAIRS_IN_FLIGHT` are outstanding and `_REPAIR_RATE_PER_S` are sent a second
        (in bursts of `_REPAIRS_IN_FLIGHT`), the others wait in `_repair_queue` (the worker
        sends them as slots free up, until their hole's window is over). None is sent while
        the ingest queue is more than half full: a fetch replays a whole cache, which would
        only deepen an overload (those holes then become gaps, as before).

        Why the rate and the session: a query on a key nobody declared costs the router time
        in proportion to the keys declared beside it (≈ 3 ms of CPU per fetch with 10⁴ device
        publishers). Sent from the router session, `get` waited for that routing: thousands
        of holes at once (an overload's drops, before `Fleet.mark_lost`) stalled the worker
        for tens of seconds. From the outbound client session `get` returns in microseconds
        and the routing runs on the router's receive thread, bounded by the rate (as is the
        Python thread zenoh starts per fetch for its reply callback, which only enqueues)."""
        session = self._outbound
        queue = self._repair_queue
        if session is None:
            queue.clear()
            return
        timeout = max(self.fleet.reorder_window, 0.1)
        now = time.monotonic()
        congested = len(self._queue) > self._capacity // 2
        while queue:
            plant_id, until = next(iter(queue.items()))
            if until <= now:
                del queue[plant_id]
                self.counters.repairs_skipped += 1
                continue
            if congested or not self._repairs.acquire(blocking=False):
                return
            if not self._repair_rate.take(_REPAIR_RATE_PER_S, _REPAIRS_IN_FLIGHT, now):
                self._repairs.release()  # (no fetch this time: the slot stays free)
                return
            del queue[plant_id]
            done = _Once(self._repairs.release)
            try:
                session.get(f"{keys.plant_key(plant_id, PlantTopic.SAMPLE)}/@adv/**",
                            zenoh.handlers.Callback(self._on_repair_reply, done),
                            target=zenoh.QueryTarget.ALL,
                            consolidation=zenoh.ConsolidationMode.NONE,
                            accept_replies=zenoh.ReplyKeyExpr.ANY, timeout=timeout)
            except (zenoh.ZError, InvalidArgumentError) as exc:
                done()
                log.warning("repair fetch for %s failed: %s", plant_id, exc)
                continue
            self.counters.repairs += 1
            log.debug("%s: a hole in its seq; fetching the device's cached samples", plant_id)

    def _on_repair_reply(self, reply: zenoh.Reply) -> None:
        """Zenoh's thread: a cached sample from a repair fetch joins the ingest queue."""
        sample = reply.ok
        if sample is not None:
            self._on_sample(sample)

    def _publish(self, result: IngestResult) -> None:
        session = self._outbound
        if session is None:
            return
        out = result.out
        drop = zenoh.CongestionControl.DROP
        for plant_id, fmt, payload in out.params:
            session.put(_PARAMS_HEAD + plant_id, payload, encoding=_ENCODINGS[fmt],
                        congestion_control=drop)
        for plant_id, fmt, report in out.errors:
            self._put_error(plant_id, report, fmt)
        for plant_id, fmt, payload in out.alerts:  # rare and important: never dropped
            session.put(_ALERT_HEAD + plant_id, payload, encoding=_ENCODINGS[fmt],
                        congestion_control=zenoh.CongestionControl.BLOCK)
            log.info("drift alert for %s", plant_id)
        self.counters.params += len(out.params)
        self.counters.alerts += len(out.alerts)

    def _put_error(self, plant_id: str, report: ErrorReport, fmt: Format) -> None:
        session = self._outbound
        if session is None:
            return
        try:
            key = keys.plant_key(plant_id, PlantTopic.ERROR)
        except InvalidArgumentError:
            return  # an id that is no key chunk cannot be answered on a key
        session.put(key, codec.encode(report, fmt), encoding=codec.encoding_for(fmt),
                    congestion_control=zenoh.CongestionControl.BLOCK)
        self.counters.errors += 1

    # --- persistence ------------------------------------------------------------------------

    def _may_encode(self) -> bool:
        """A periodic checkpoint is being saved and the writer is not behind with it."""
        return self._saving is not None and self._writes.qsize() < _WRITES_AHEAD

    def _encode_budget(self, period_s: float, now: float, *, busy: bool,
                       behind: bool = False) -> float:
        """How long this loop of the worker may encode the checkpoint: the share of its period
        `period_s` (since the previous loop began) that the rest of the checkpoint needs to be
        done by `_saving_until` at the measured cost per plant (between `_ENCODE_SHARE_MIN` and
        `_ENCODE_SHARE_MAX`); while the worker is `behind` (messages still queued after this
        loop's micro-batch), `_ENCODE_SHARE_MIN` only; after a loop without samples,
        `_ENCODE_IDLE_S`.

        Why yield to a backlog: the deadline is soft (the next checkpoint starts only once
        this one is done), the samples are not. At full load the checkpoint's share came out
        of the ingest rate: 10⁴ plants, single samples as fast as the devices send, the
        checkpoint that followed the first 20 samples of each plant took 14 % of the worker
        (py-spy) in the middle of the run.

        Why paced: a fixed quarter of each micro-batch, at least 1 ms, finished a 10⁴-plant
        checkpoint in about 1.5 s at 70k single samples/s, and for that time saturated a worker
        ≈ 85 % busy already: the ParamUpdate latency p99 of 8 s phases was 24–149 ms (12–13 ms
        in phases without a checkpoint); paced, 6–19 ms (docs/ARCHITECTURE.md). The share is
        of the loop's whole period, not of its micro-batch's time: at a moderate load most of
        a period is the linger, and a share of the micro-batch alone fell behind its deadline
        and then crowded the end of the spread."""
        if not busy:
            return _ENCODE_IDLE_S
        if behind:
            return _ENCODE_SHARE_MIN * period_s
        assert self._saving is not None
        due, start = self._saving
        rest_s = (len(due) - start) * self._encode_cost
        share = rest_s / max(self._saving_until - now, 1e-3)
        return min(max(share, _ENCODE_SHARE_MIN), _ENCODE_SHARE_MAX) * period_s

    def _encode_some(self, budget_s: float) -> None:
        """Worker: add `budget_s` to the encoding credit, and while it is positive copy and
        encode the next plants of the periodic checkpoint, a piece of `_ENCODE_STEP` plants
        at a time and a part of a piece at a time (its copy, then each part of
        `Checkpoint.encoded_in_parts`), each part's time taken off the credit; hand the
        writer a transaction's worth (`_WRITE_SLICE` plants) at a time.

        Why a credit: a piece (≈ 0.5 ms in process) is longer than most loops' budget
        (≈ 0.06 ms at 42k samples/s), and a piece in every loop would run the checkpoint at
        the pace of the loop, not of its budget: the worker then spent half its time encoding
        for half a second, the latency tail of every checkpoint. With the credit, a part
        runs every loop or few, as the budget pays for it. It is capped
        (`_ENCODE_CREDIT_MAX`) so that an idle stretch never pays for a burst of parts.

        Why parts: a sample that arrives while the worker encodes waits for it, and a piece
        took ≈ 1.1 ms in the running service (10⁴ plants at 56k samples/s); its parts are
        about a quarter of that each, and the piece carries over to the next loop.

        A few plants at a time, each piece copied under the lock just before it is encoded:
        a checkpoint then never holds more than a few transactions' worth of copies and
        encoded rows (a copy of every dirty row up front was ≈ 2 kB a plant, 20 MB of RSS at
        10⁴ plants for the second it took). Each plant is saved as it was at its piece's
        copy; one changed after that is flagged again (`Fleet.take_dirty`), one unregistered
        or reset after that is not written (`_hand_over`).

        Encoding is Python work under the GIL (≈ 16 µs a plant in pieces of 32, measured in
        process; rows made from columns, `Checkpoint.encoded`). On the writer thread it
        competed with the worker for the GIL: every time the worker released it (a compiled
        kernel, a Zenoh put) it waited up to a switch interval to get it back, so a
        checkpoint slowed the worker several-fold for a second and put its stall in the
        latency tail. Done here in short parts there is no contention; the writer is left
        with SQLite itself, which runs without the GIL."""
        assert self._store is not None
        if self._saving is None or not self._may_encode():
            return
        due, start = self._saving
        began = time.perf_counter()
        self._encode_credit = credit = min(self._encode_credit + budget_s, _ENCODE_CREDIT_MAX)
        try:
            while credit > 0.0 and (self._piece is not None or start < len(due)):
                part_began = time.perf_counter()
                finished: EncodedRecords | None = None
                if self._piece is None:
                    stop = min(start + _ENCODE_STEP, len(due))
                    with self._lock:  # (plants unregistered since `take_dirty` are skipped)
                        chosen = [pid for pid in due[start:stop] if pid in self.fleet]
                        piece = self.fleet.checkpoint(plant_ids=chosen)
                        for pid in chosen:
                            self._encoded_owners[pid] = self.fleet.plants[pid]
                    self._piece, self._piece_spent = piece.encoded_in_parts(), 0.0
                    start = stop
                else:
                    try:
                        next(self._piece)
                    except StopIteration as end:
                        finished = end.value
                part_end = time.perf_counter()
                self._piece_spent += part_end - part_began
                if finished is not None:
                    self._encoded += finished.rows
                    self._piece = None
                    # (a moving mean: the cost per plant changes with the fleet)
                    spent = self._piece_spent / max(len(finished), 1)
                    self._encode_cost = 0.8 * self._encode_cost + 0.2 * spent
                credit = self._encode_credit - (part_end - began)
        except Exception:  # a bug must not stop the worker; the next checkpoint is full
            log.exception("encoding a checkpoint failed: the next checkpoint saves every "
                          "plant")
            self._full_checkpoint = True
            self._saving, self._encoded, self._encode_credit = None, [], 0.0
            self._piece, self._encoded_owners = None, {}
            return
        done = start >= len(due) and self._piece is None
        self._encode_credit = 0.0 if done else credit
        self._saving = None if done else (due, start)
        if (done and self._encoded) or len(self._encoded) >= _WRITE_SLICE:
            self._hand_over()

    def _hand_over(self) -> None:
        """Worker: give the writer the encoded rows of the checkpoint, but those of plants
        unregistered or reset since their piece was copied.

        Why: such a row is stale, and what replaces it (the deletion, the reset plant's save)
        was queued for the writer when it happened; written after it, the row would bring
        an unregistered plant back at the next start, or its old epoch back over the reset.
        Under the lock, so that nothing can be queued between the check and the hand-over."""
        owners, plants = self._encoded_owners, self.fleet.plants
        with self._lock:  # (row: plant id, spec, epoch, …)
            rows = [row for row in self._encoded
                    if plants.get(row[0]) is owners[row[0]] and owners[row[0]].epoch == row[2]]
            if rows:
                self._writes.put(EncodedRecords(rows))
        for row in self._encoded:
            del owners[row[0]]
        self._encoded = []

    def _write(self) -> None:
        """Writer thread: write checkpoints and deletions into SQLite, in order."""
        store = self._store
        assert store is not None
        while True:
            job = self._writes.get()
            if job is _STOP:
                return
            self._writer_busy = True
            try:
                if isinstance(job, EncodedRecords):  # a periodic checkpoint's slice
                    store.save_encoded(job)
                elif isinstance(job, Checkpoint):
                    # (registrations, and the final checkpoint.) In slices, resting 4× as
                    # long as each slice took: serialising 10⁴ observers holds the GIL for
                    # ~0.5 s, and the worker must not be starved of it. The final checkpoint
                    # at shutdown runs flat out.
                    for start in range(0, len(job), _WRITE_SLICE):
                        began = time.perf_counter()
                        store.save_encoded(job.slice(start, start + _WRITE_SLICE).encoded())
                        if not self._stopping.is_set():
                            time.sleep(max(0.001, _WRITE_REST * (time.perf_counter() - began)))
                elif isinstance(job, str):
                    store.delete(job)
            except Exception:  # the writer must outlive a bad write; the next one retries
                log.exception("store write failed: the next checkpoint saves every plant")
                self._full_checkpoint = True
            finally:
                # Drop the job before blocking on the next: a checkpoint holds a copy of every
                # bank, which would otherwise stay alive for a whole snapshot interval.
                job = None
                self._writer_busy = False

    # --- queries ----------------------------------------------------------------------------

    def _answer(self, query: zenoh.Query, key: str, message: Message, fmt: Format) -> None:
        query.reply(key, codec.encode(message, fmt), encoding=codec.encoding_for(fmt))

    def _refuse(self, query: zenoh.Query, report: ErrorReport, fmt: Format) -> None:
        query.reply_err(codec.encode(report, fmt), encoding=codec.encoding_for(fmt))

    def _guarded(self, name: str, handler: Callable[[zenoh.Query, Format], None],
                 query: zenoh.Query) -> None:
        """Run a query handler; anything unexpected becomes an ``internal`` ErrorReport."""
        with query:
            fmt = _reply_format(query)
            try:
                handler(query, fmt)
            except Exception as exc:  # the service must answer and keep running
                log.exception("%s query on %s failed", name, query.key_expr)
                self._refuse(query, ErrorReport(code="internal", message=str(exc)[:4000]), fmt)

    def _on_register(self, query: zenoh.Query) -> None:
        self._guarded("register", self._register, query)

    def _register(self, query: zenoh.Query, fmt: Format) -> None:
        key = str(query.key_expr)
        plant_id = _plant_of(key, PlantTopic.REGISTER)
        try:
            keys.validate_plant_id(plant_id)
        except InvalidArgumentError as exc:
            self._refuse(query, report_for(exc, None, code="bad_payload"), fmt)
            return
        payload = query.payload
        encoding = str(query.encoding) if query.encoding is not None else ""
        try:
            if payload is None:
                raise SchemaError("<payload>", "a PlantSpec", "no payload")
            spec = codec.decode(payload.to_bytes(), encoding or codec.MSGPACK_ENCODING,
                                PlantSpec)
        except SchemaError as exc:
            self._refuse(query, report_for(exc, plant_id), fmt)
            return
        replace = (query.parameters.get("replace") or "").lower() in ("true", "1", "yes")
        refusal: ErrorReport | None = None
        with self._lock:
            try:
                outcome = self.fleet.register(plant_id, spec, replace=replace,
                                              format=_payload_format(query),
                                              now=time.monotonic())
            except SpecConflictError as exc:
                refusal = report_for(exc, plant_id, code="spec_conflict")
            except FleetFullError as exc:
                refusal = report_for(exc, plant_id, code="over_limit")
            except RegistrationRateError as exc:
                refusal = report_for(exc, plant_id)  # rate_limited
            else:
                snapshot = self.fleet.model(plant_id)
                if outcome.created:
                    self._save_soon = True
        if refusal is not None:
            self._refuse(query, refusal, fmt)
            return
        if outcome.created:
            log.info("registered %s: n=%d p=%d m=%d dt=%g%s%s", plant_id, spec.n, spec.p, spec.m,
                     spec.dt, " (library)" if spec.library is not None else "",
                     f" replacing the previous spec, epoch {snapshot.epoch}"
                     if outcome.replaced else "")
        self._answer(query, key, snapshot, fmt)

    def _on_model(self, query: zenoh.Query) -> None:
        self._guarded("model", self._model, query)

    def _model(self, query: zenoh.Query, fmt: Format) -> None:
        key = str(query.key_expr)
        plant_id = _plant_of(key, PlantTopic.MODEL)
        if keys.PLANT_ID_PATTERN.fullmatch(plant_id) is not None:
            with self._lock:
                try:
                    payload = self.fleet.model_payload(plant_id, fmt)
                except UnknownPlantError as exc:
                    payload = None
                    report = report_for(exc, plant_id, code="unknown_plant")
            if payload is None:
                self._refuse(query, report, fmt)
            else:
                query.reply(key, payload, encoding=_ENCODINGS[fmt])
            return
        # A wildcard: one reply per registered plant whose model key matches.
        wanted = query.key_expr
        everyone = key == keys.plant_wildcard(PlantTopic.MODEL)
        with self._lock:
            ids = [pid for pid in sorted(self.fleet.plants)
                   if everyone or wanted.intersects(
                       zenoh.KeyExpr(keys.plant_key(pid, PlantTopic.MODEL)))]
            snapshots = [self.fleet.model(pid) for pid in ids]
        for snapshot in snapshots:
            self._answer(query, keys.plant_key(snapshot.plant_id, PlantTopic.MODEL), snapshot,
                         fmt)

    def _on_control(self, query: zenoh.Query) -> None:
        self._guarded("control", self._control, query)

    def _control(self, query: zenoh.Query, fmt: Format) -> None:
        key = str(query.key_expr)
        try:
            parsed = keys.parse_key(key)
            if parsed.kind is not keys.KeyKind.CONTROL or parsed.plant_id is None:
                raise InvalidArgumentError("key", "a control key of one plant", key[:120])
        except InvalidArgumentError as exc:
            self._refuse(query, report_for(exc, None, code="bad_payload"), fmt)
            return
        plant_id, verb = parsed.plant_id, parsed.verb
        with self._lock:
            try:
                if verb == "reset":
                    plant = self.fleet.reset(plant_id)
                    epoch = plant.epoch
                    self._save_soon = True
                else:
                    epoch = self.fleet.unregister(plant_id).epoch
                    self._writes.put(plant_id)
            except UnknownPlantError as exc:
                self._refuse(query, report_for(exc, plant_id, code="unknown_plant"), fmt)
                return
        log.info("%s %s (epoch %d)", "reset" if verb == "reset" else "unregistered", plant_id,
                 epoch)
        self._answer(query, key, ControlReply(plant_id=plant_id, verb=verb, epoch=epoch), fmt)

    def _on_stats(self, query: zenoh.Query) -> None:
        self._guarded("stats", self._stats, query)

    def stats(self) -> ServiceStats:
        """The service's counters now."""
        c = self.counters
        with self._lock:
            plants, held = len(self.fleet), self.fleet.held_samples
        return ServiceStats(
            zid=self._zid or "0", uptime_s=max(0.0, time.monotonic() - self._started),
            plants=plants, samples_received=c.received + self._dropped,
            samples_applied=c.applied, samples_rejected=c.rejected, duplicates=c.duplicates,
            gaps=c.gaps, unrecovered=c.gaps, queue_depth=len(self._queue),
            queue_capacity=self._capacity, queue_dropped=self._dropped,
            params_published=c.params, alerts_published=c.alerts,
            errors_published=c.errors, samples_held=held,
        )

    def _stats(self, query: zenoh.Query, fmt: Format) -> None:
        self._answer(query, keys.stats_key(self._zid), self.stats(), fmt)


class _Once:
    """Calls `action` the first time it is called (a query's end, or its failure)."""

    def __init__(self, action: Callable[[], object]) -> None:
        self._action: Callable[[], object] | None = action
        self._lock = threading.Lock()

    def __call__(self) -> None:
        with self._lock:
            action, self._action = self._action, None
        if action is not None:
            action()


def _advanced_subscriber(session: zenoh.Session, settings: ServiceSettings,
                         inbox: zenoh.handlers.FifoChannel[zenoh.Sample]
                         ) -> zenoh_ext.AdvancedSubscriber[zenoh.handlers.Handler[zenoh.Sample]]:
    """The sample subscriber: history on start and for late publishers (from the devices'
    caches), recovery of missed samples through the publishers' heartbeats."""
    history = zenoh_ext.HistoryConfig(
        detect_late_publishers=True,
        max_samples=settings.history_max_samples or None,
        max_age=settings.history_max_age_s,
    )
    return zenoh_ext.declare_advanced_subscriber(
        session, keys.plant_wildcard(PlantTopic.SAMPLE), inbox, history=history,
        recovery=zenoh_ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
        subscriber_detection=False,
    )


def _outbound_config(config: zenoh.Config, mode: str) -> zenoh.Config | None:
    """The config of the client session the service publishes through when its own session
    (configured by `config`) is a router with a TCP listener; None when the service's own
    session should publish (see `WyndaService`)."""
    if mode != "router":
        return None
    try:
        endpoints = json.loads(config.get_json("listen/endpoints"))
    except (zenoh.ZError, ValueError):
        return None
    if isinstance(endpoints, dict):  # per-mode form: {"router": [...], ...}
        endpoints = endpoints.get("router", [])
    for endpoint in endpoints if isinstance(endpoints, list) else []:
        match = re.fullmatch(r"tcp/(.+):(\d+)", str(endpoint))
        if match is None or match.group(2) == "0":
            continue
        host = match.group(1)
        if host in ("0.0.0.0", "[::]", "::"):
            host = "127.0.0.1" if host == "0.0.0.0" else "[::1]"
        client = zenoh.Config()
        client.insert_json5("mode", '"client"')
        client.insert_json5("connect/endpoints", json.dumps([f"tcp/{host}:{match.group(2)}"]))
        client.insert_json5("scouting/multicast/enabled", "false")
        # Its link to the listener is the first hop of every ParamUpdate (sent with DROP): it
        # queues as the listener's links do (LINK_DATA_QUEUE_BATCHES, or the user's file).
        for key in ("transport/link/tx/batch_size", "transport/link/tx/queue/size/data"):
            client.insert_json5(key, config.get_json(key))
        # A router that requires passwords refuses a client without one: the outbound
        # session logs in with the router's own credentials when its config has them.
        for name in ("user", "password"):
            try:
                value = json.loads(config.get_json(f"transport/auth/usrpwd/{name}"))
            except (zenoh.ZError, ValueError):
                value = None
            if isinstance(value, str) and value:
                client.insert_json5(f"transport/auth/usrpwd/{name}", json.dumps(value))
        return client
    return None


def _warm_up() -> None:
    """Load the compiled kernels now (from numba's cache; compiling on a first run), so that
    the first sample is not delayed by it and memory figures start from a loaded process.

    Two rows, then one: numba compiles one version per array layout, and a step's outputs
    are column slices of one array, contiguous only when it has a single row. Warmed up with
    one row, the first real micro-batch compiled the detector loop again, for half a minute
    on a fresh machine, with the fleet's lock held; warmed up with two, the first micro-batch
    of a single sample did (both are common: a burst, then a lone sample)."""
    bank = ObserverBank(1, 1, capacity=2)
    slots = [bank.add(WyNDAObserver(1, 1, 1.0, 1.0, np.eye(1), np.eye(1), np.eye(1), np.eye(1),
                                    np.zeros(1), np.zeros(1))) for _ in range(2)]
    rows = np.array(slots, dtype=np.int64)
    Y, Psi, runs = np.zeros((2, 1)), np.zeros((2, 1, 1)), np.array([0, 1, 2], dtype=np.int64)
    step = bank.step_runs_unchecked(rows, Y, Psi, runs)
    drift = DriftBank(1, 1, 2)  # the detectors' compiled loop too
    for slot in slots:
        drift.configure(slot, DriftConfig())
    drift.update(bank, step.slots, step, np.zeros(2, dtype=np.int64), np.zeros(2), Y)
    one = bank.step_runs_unchecked(rows[:1], Y[:1], Psi[:1], runs[:2])
    drift.update_unchecked(bank, one.slots, one, np.zeros(1), np.zeros(1), Y[:1])
    bank.step(slots, Y, Psi)
    bank.get(slots[0]).step(np.zeros(1), np.zeros((1, 1)))
    singles.warm_up(bank, drift, slots[0])  # the micro-batches of single samples
    if PARTS > 1:  # the kernels that split large micro-batches over the cores
        one_part = np.array([0, 2], dtype=np.int64)
        step = bank.step_runs_unchecked(rows, Y, Psi, runs, one_part)
        drift.update_unchecked(bank, step.slots, step, np.zeros(2), np.zeros(2), Y,
                               runs[one_part])


def _load_malloc_trim() -> Callable[[int], int] | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim: Callable[[int], int] = libc.malloc_trim
    except (OSError, AttributeError):  # not glibc: nothing to do
        return None
    return trim


_MALLOC_TRIM = _load_malloc_trim() if sys.platform.startswith("linux") else None


class _Trim:
    """When to hand freed memory back (`_release_freed_memory`).

    Once the queue is empty: as soon as it has not held `_TRIM_AFTER_DEPTH` messages for
    `_TRIM_QUIET_S` if it did since the last trim (a burst, or a run of bursts, is over), else
    every `_TRIM_EVERY_S` but never within `_TRIM_QUIET_S` of a deep queue. Never while
    messages wait, but for an overload: every `_TRIM_EVERY_S` while the queue drops messages
    (throughput is lost then anyway, and RSS must not ratchet up).

    Why wait for a quiet spell: the pages a burst used are the ones the next burst uses
    again, and handed back in between, each burst faults them in anew in the worker (the
    payloads' copies out of Zenoh, `_admit`). Measured, 1,000 plants, three bursts of 20
    SampleBatches of 100 each 2–4 s apart (the worker: ≈ 2 s a burst): trimmed once each
    burst's queue was empty (the rule before), ≈ 55,000 page faults in each burst after the
    first and 0.98 s in those copies over the three; kept between bursts, 0–3,000 faults
    after the first and 0.51 s, most of it the first burst's (its pages are new either way).
    RSS stays at the bursts' level for `_TRIM_QUIET_S` after the last one."""

    def __init__(self) -> None:
        self._trimmed, self._dropped = -math.inf, 0
        self._deep_at = -math.inf  # when the queue last held _TRIM_AFTER_DEPTH messages

    def due(self, queued: int, dropped: int, now: float) -> bool:
        """`queued`: messages waiting; `dropped`: the queue's drop counter so far."""
        if queued >= _TRIM_AFTER_DEPTH:
            self._deep_at = now
        since = now - self._trimmed
        if queued:
            due = dropped > self._dropped and since >= _TRIM_EVERY_S
        else:  # (a burst since the last trim, or the now-and-then interval, once it is quiet)
            due = now - self._deep_at >= _TRIM_QUIET_S and (
                self._deep_at > self._trimmed or since >= _TRIM_EVERY_S)
        if due:
            self._trimmed, self._dropped = now, dropped
        return due


def _release_freed_memory() -> None:
    """Give the heap pages a burst left free back to the system (glibc's malloc_trim).

    A burst that fills the queue and the inbox (thousands of payloads, Zenoh's receive
    buffers, a large micro-batch's arrays) is freed once applied, but glibc keeps most of
    the freed memory in the arenas of the threads that allocated it, so RSS ratchets up with
    every new peak (seen in the soak: +10–20 % over a minute at a load the service sustains).
    Trimming brings it back to what is live; it costs a few ms (see `_TRIM_EVERY_S`).

    Not while messages wait, unless the queue overflows, nor between bursts that follow each
    other (`_Trim`): the pages given back are the ones the rest of a burst, or the next one,
    would use again, and on a VM touching a page the host took back can cost ≈ 15 µs
    (measured here). Trimmed every 2 s in the middle of a burst of
    2·10⁶ samples in SampleBatches of 100 (an older rule, before trims waited for an empty
    queue),
    the worker met ≈ 45,000 such faults (2.8 per 12.5 kB message) at 1.6–1.75 µs of service
    CPU a sample; untrimmed, none, at 1.1–1.4 µs."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


def _freeze_long_lived(frozen: int, plants: int) -> int:
    """Move what the fleet holds out of the garbage collector's sight once it has grown.

    A full (generation 2) collection walks every tracked object: ≈ 37 ms for a fleet of 10⁴
    plants (measured), and the allocations of ordinary ingest trigger one every few seconds:
    a stall of the worker that lands in the latency tail. (In `bench/service.py` on two
    cores shared with the devices, the tail is dominated by CPU contention, and the effect
    could not be told apart from run-to-run noise.) After a
    collection, `gc.freeze` parks the survivors in the permanent generation, which
    collections skip; a plant removed later is still freed by reference counting (a plant
    and its registry hold no cycle once it is unregistered). Returns the plant count frozen
    at; freezes again when the fleet has grown by 5 % (at least 100 plants) since.
    """
    if frozen >= 0 and plants < frozen + max(100, frozen // 20):
        return frozen
    gc.collect()
    gc.freeze()
    return plants


def serve(settings: ServiceSettings) -> int:
    """Run a service until SIGINT or SIGTERM; 0 on a clean stop, 1 if it cannot start or a
    thread of it died."""
    # A shorter GIL switch interval (default 5 ms): the worker hands the GIL over at every
    # kernel call (they run without it) and should get it back within a millisecond.
    sys.setswitchinterval(0.001)
    service = WyndaService(settings)
    try:
        service.start()
    except (ServiceError, zenoh.ZError) as exc:
        log.error("cannot start: %s", exc)
        return 1
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("%s received: stopping", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    frozen = _freeze_long_lived(-1, len(service.fleet))
    try:
        while not stop.wait(0.5):
            if not service.running:
                log.error("a service thread died: stopping")
                code = 1
                break
            frozen = _freeze_long_lived(frozen, len(service.fleet))
    finally:
        service.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return code
