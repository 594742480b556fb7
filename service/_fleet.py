"""The fleet: every registered plant, its observer and its bookkeeping, and the ingest pipeline
that turns a micro-batch of raw sample messages into observer steps.

Pure logic: no Zenoh, no threads, no clock (the caller passes ``now``), no files. The Zenoh shell
(`_app.py`) owns one `Fleet`, calls it from one thread at a time (under its lock) and publishes
what it returns. That keeps every rule of the protocol (PROTOCOL.md "Ordering and sequence
numbers", "Errors") testable without a network.

Plants of one shape (n, p) live in one `ObserverBank`. Per-plant numbers the hot path touches
(watermark, publish schedule, counters, last outputs) are numpy arrays indexed by bank slot, so a
micro-batch of thousands of samples is bookkept with a handful of array operations instead of a
Python loop per sample.

Ingest of one micro-batch (`Fleet.ingest`):

1. look up each message's plant (unknown → ``unknown_plant``);
2. decode: single Samples in our canonical byte form are decoded together per layout
   (`schemas.decode_canonical_samples`); anything else goes through the per-message fast path
   (`schemas.decode_samples_fast`), whose verdicts equal the pydantic models';
3. order: per plant, rows keep their arrival order; a row is applied only if its seq exceeds
   every seq before it (the last applied one and those earlier in the batch): smaller or equal
   ones are duplicates, dropped and counted. A plant whose rows jump (or that holds samples
   already) goes through its reorder buffer instead (with ``reorder_window_s`` > 0): a row
   after a hole is held, and applied in seq order once the hole fills; a hole still open
   after the window (`Fleet.expire`, driven by the caller's clock) is counted as a gap, as a
   jump is at once without a window. Only such plants pay for a Python loop;
4. Ψ: built server-side from y and u for plants with a library, one `psi_batch` per
   (library, dt);
5. step: each plant's applied rows in one run, in order, and all runs in one
   `ObserverBank.step_runs_unchecked` call, which steps blocks of plants side by side through
   their runs, so a plant's samples are applied in order;
6. publish: a ParamUpdate for every row that is its plant's k-th, 2k-th, … applied sample,
   describing that very sample (with a rate limit: the plant's last due row, at most every
   1/f s);
7. drift: every applied row goes through the plant's detector (`DriftBank.update`, one
   compiled loop per group); an alarm or its ``cleared`` follow-up becomes a DriftAlert to
   publish and to keep in the plant's recent history, and the plant's action (re-open the
   changed parameters, or lower λθ for a while) is applied to the bank for the next batch.
"""

from __future__ import annotations

import heapq
import itertools
import json
import math
import operator
from collections import OrderedDict, deque
from collections.abc import Callable, Generator, Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, ClassVar, Final, NamedTuple, cast

import msgpack
import numpy as np

from schemas import codec, limits
from schemas.codec import Format, SampleLayout, decode_samples_fast
from schemas.errors import InvalidArgumentError, SchemaError
from schemas.keys import PLANT_ID_PATTERN, validate_plant_id
from schemas.library import CandidateLibrary
from schemas.messages import (
    DriftAlert,
    DriftSettings,
    ErrorCode,
    ErrorReport,
    HealthSummary,
    ModelSnapshot,
    ParamUpdate,
    PlantSpec,
    TermChange,
)
from service._singles import NO_SEQ, REFUSED, decode_samples, step_singles
from service._store import EncodedRecords, EncodedRow, PlantRecord, Store, pack_columns
from service.engine import (
    DriftBank,
    DriftConfig,
    DriftEvent,
    NumericalError,
    ObserverBank,
    SnapshotError,
    StreamStepResult,
    WyNDAObserver,
)
from service.engine._bank import run_bounds
from service.engine._capacity import zeros
from service.engine._kernel import STATUS_OK
from service.engine._observer import status_error
from service.engine._parallel import PARALLEL_MIN_ROWS, PARTS

__all__ = ["Checkpoint", "Fleet", "FleetFullError", "IngestResult", "Outgoing",
           "RegisterOutcome", "RegistrationRateError", "SpecConflictError", "UnknownPlantError",
           "observer_from_spec", "plant_state_bytes"]

_UNKNOWN_LIMITER_SIZE: Final = 4096  # rate-limiter entries kept for unknown plant ids
_NOT_AN_ID: Final = "<not a plant id>"  # the one limiter of every key chunk that is no plant id
_HINT_LIMITS: Final = {"max_array_len": 64, "max_map_len": 64, "max_str_len": 1024,
                       "max_bin_len": 0, "max_ext_len": 4096}  # _seq_hint's msgpack bounds
_SEQ_HINT_BYTES: Final = 4096  # refused payloads up to this size are parsed for their seq
_VECTOR_MIN: Final = 8  # fewer single Samples of one layout are decoded one by one
_ARRIVAL_STRIDE: Final = 2 * limits.MAX_BATCH  # rows of one message sort within its index
ALERT_HISTORY: Final = 16  # DriftAlerts kept per plant (in its ModelSnapshot and the store)
# What a held sample costs besides its float64 values: the _Held record, its small arrays'
# headers, the dict / heap / deque entries (measured ≈ 500 B with u and Ψ; rounded up).
HELD_OVERHEAD_BYTES: Final = 640


def observer_from_spec(spec: PlantSpec, x0: np.ndarray | None = None) -> WyNDAObserver:
    """A fresh observer for `spec`; `x0` stands in for ``spec.x0`` when that is None (the
    service uses the plant's first measurement, as the author's examples do)."""
    n, p = spec.n, spec.p
    if spec.x0 is not None:
        x_start = spec.x0
    elif x0 is not None:
        x_start = x0
    else:
        x_start = np.zeros(n)
    theta0 = spec.theta0 if spec.theta0 is not None else np.zeros(p)
    return WyNDAObserver(
        n, p, spec.lambda_x, spec.lambda_theta, spec.matrix("P_x0"), spec.matrix("P_theta0"),
        spec.matrix("R_x"), spec.matrix("R_theta"), x_start, theta0, variant=spec.variant,
        safeguards=spec.safeguards, P_theta_trace_cap=spec.P_theta_trace_cap,
    )


@lru_cache(maxsize=1024)  # plants with equal settings share one (frozen) DriftConfig
def drift_config(settings: DriftSettings) -> DriftConfig:
    """The engine's detector settings for a spec's DriftSettings (the rest keep the engine's
    calibrated defaults)."""
    return DriftConfig(enabled=settings.enabled, detector=settings.detector,
                       threshold=settings.threshold, warmup=settings.warmup,
                       cooldown=settings.cooldown, action=settings.action)


def error_code(exc: InvalidArgumentError) -> ErrorCode:
    """The protocol's error code for a refused payload or spec (PROTOCOL.md "Error codes")."""
    expected = exc.expected
    if "finite" in expected:
        return "not_finite"
    if "bytes" in expected and "at most" in expected:
        return "over_limit"
    if exc.argument in ("<payload>", "<message>"):
        return "bad_payload"
    if expected.startswith("shape") or "(the plant has" in expected:
        return "bad_shape"
    if any(word in expected for word in ("at most", "limit", "less than or equal")):
        return "over_limit"
    return "bad_payload"


def report_for(exc: InvalidArgumentError, plant_id: str | None, seq: int | None = None,
               code: ErrorCode | None = None) -> ErrorReport:
    """An ErrorReport carrying the error's field, expected and received. The code is `code`,
    else the error's own (the Fleet's refusals carry one, e.g. `RegistrationRateError` →
    ``rate_limited``), else what `error_code` infers."""
    own: ErrorCode | None = getattr(exc, "code", None)
    return ErrorReport(
        code=code or own or error_code(exc), message=str(exc)[:4000], plant_id=plant_id,
        field=exc.argument[:4000], expected=exc.expected[:4000], received=exc.received[:4000],
        seq=seq,
    )


def _seq_hint(payload: bytes, encoding: str) -> int | None:
    """The seq a refused sample claims, for its ErrorReport, if it is cheap to tell: small
    payloads only, plain msgpack / JSON data (nothing is evaluated), None otherwise. msgpack
    allocates a container of the declared length before reading it, so containers are capped
    at 64 entries: 4 kB of nested headers then cost at most ~0.5 MB, not ~30 MB."""
    if len(payload) > _SEQ_HINT_BYTES:
        return None
    try:
        data = json.loads(payload) if encoding.startswith(codec.JSON_ENCODING) else \
            msgpack.unpackb(payload, raw=False, strict_map_key=True, **_HINT_LIMITS)
    except Exception:  # anything undecodable simply has no hint
        return None
    seq = data.get("seq") if isinstance(data, dict) else None
    if isinstance(seq, list) and seq:
        seq = seq[0]
    return seq if type(seq) is int and 0 <= seq < 2**63 else None


class TokenBucket:
    """`rate` events per second with bursts of `burst` (error reports, registrations, the
    service's repair fetches); counts what it refused in `suppressed`."""

    __slots__ = ("stamp", "suppressed", "tokens")

    def __init__(self, burst: float, now: float) -> None:
        self.tokens = burst
        self.stamp = now
        self.suppressed = 0

    def take(self, rate: float, burst: float, now: float) -> bool:
        self.tokens = min(burst, self.tokens + (now - self.stamp) * rate)
        self.stamp = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        self.suppressed += 1
        return False


@dataclass(slots=True)
class _SharedSpec:
    spec: PlantSpec
    key: bytes
    layout: SampleLayout
    kind: tuple[int, int, int, bool, bool]
    users: int = 0


@dataclass(slots=True)
class Plant:
    """One registered plant: what rarely changes lives here, what every sample touches lives
    in its `_Group`'s arrays at index `slot`."""

    plant_id: str
    spec: PlantSpec
    spec_key: bytes  # the spec's canonical JSON: "the same spec" means equal bytes
    layout: SampleLayout
    kind: tuple[int, int, int, bool, bool]  # what the canonical decoder depends on
    group: _Group
    slot: int
    epoch: int = 0
    rejected: int = 0
    limiter: TokenBucket | None = None
    format: Format = "msgpack"  # the encoding it registered with: its params and errors use it
    model_cache: tuple[tuple[object, ...], bytes] | None = None  # see Fleet.model_payload
    alerts: tuple[DriftAlert, ...] = ()  # the last ALERT_HISTORY, oldest first (shared when none)
    alert_count: int = 0  # alerts ever raised or cleared (changes the model's cache key)
    open_alert: str | None = None  # the alert_id of an alarm not yet cleared
    state_bytes: int = 0  # plant_state_bytes(n, p), counted against Fleet.max_state_bytes
    reorder: _Reorder | None = None  # samples held back behind a hole in its seq (rarely any)
    repair_after: float = -math.inf  # no new repair request for this plant before this time


@dataclass(slots=True)
class _Held:
    """One sample held back by a reorder buffer: copies of its row."""

    seq: int
    t: float
    y: np.ndarray
    u: np.ndarray | None
    psi: np.ndarray | None
    arrived: float  # the caller's `now` when it arrived
    nbytes: int  # what it counts against Fleet.reorder_max_bytes


class _Reorder:
    """A plant's reorder buffer: the samples that arrived after a hole in its seq, waiting for
    the hole to fill. Held samples are always above the watermark and leave in seq order
    (the lowest first), so a min-heap of their seqs is all the ordering needed; `arrivals`
    gives the oldest one still held (entries that left are skipped lazily, and the deque is
    rebuilt when they outnumber the held ones, so it stays within twice the held count).

    A buffer that empties stays the plant's while its entry in `Fleet._due` is pending (a new
    hole reuses that entry), so the heap holds at most one current entry per plant."""

    __slots__ = ("arrivals", "heap", "pushed", "rows")

    def __init__(self) -> None:
        self.rows: dict[int, _Held] = {}
        self.heap: list[int] = []
        self.arrivals: deque[_Held] = deque()
        self.pushed: float | None = None  # the deadline of this plant's entry in Fleet._due

    def add(self, held: _Held) -> None:
        self.rows[held.seq] = held
        heapq.heappush(self.heap, held.seq)
        self.arrivals.append(held)

    def lowest(self) -> int:
        return self.heap[0]

    def pop_lowest(self) -> _Held:
        held = self.rows.pop(heapq.heappop(self.heap))
        if len(self.arrivals) > 2 * len(self.rows) + 8:
            self.arrivals = deque(self.rows.values())  # (insertion order is arrival order)
        return held

    def oldest_arrival(self) -> float:
        arrivals, rows = self.arrivals, self.rows
        while rows.get(arrivals[0].seq) is not arrivals[0]:
            arrivals.popleft()
        return arrivals[0].arrived


@dataclass(order=True, slots=True)
class _Due:
    """An entry of Fleet's deadline heap: current while it is its buffer's `pushed`."""

    deadline: float
    tie: int
    plant: Plant = field(compare=False)
    buf: _Reorder = field(compare=False)


class _Group:
    """The plants of one shape (n, p): a bank and per-slot arrays."""

    def __init__(self, n: int, p: int) -> None:
        self.n, self.p = n, p
        self.bank = ObserverBank(n, p, capacity=64)
        self.plants: dict[int, Plant] = {}
        cap = self.bank.capacity
        self.drift = DriftBank(n, p, cap)
        self.last_seq = np.full(cap, NO_SEQ, dtype=np.int64)
        self.applied = zeros(cap, dtype=np.int64)
        self.duplicates = zeros(cap, dtype=np.int64)
        self.gaps = zeros(cap, dtype=np.int64)
        self.last_publish = np.full(cap, -math.inf)
        self.every = np.ones(cap, dtype=np.int64)
        self.min_interval = zeros(cap)
        self.awaiting_x0 = zeros(cap, dtype=bool)
        self.psi_group = np.full(cap, -1, dtype=np.int64)  # -1: the device sends Ψ
        self.t = zeros(cap)
        self.x_hat = zeros((cap, n))
        self.theta = zeros((cap, p))
        self.theta_std = zeros((cap, p))
        self.innovation = zeros((cap, n))
        self.nis = zeros(cap)
        self.dirty = zeros(cap, dtype=bool)  # stepped since the last checkpoint
        self.posterior = zeros(cap, dtype=bool)  # x_hat holds x̂(k|k) of a step this run
        self.holds = zeros(cap, dtype=bool)  # the plant's reorder buffer holds samples
        self.holding = 0  # how many plants of the group hold some (0: the fast path only)
        # The service dropped some of the plant's samples (`Fleet.mark_lost`): its next jump
        # in seq is a gap at once, not held back for samples that will never come.
        self.lost = zeros(cap, dtype=bool)

    _ARRAYS: Final = ("last_seq", "applied", "duplicates", "gaps",
                      "last_publish", "every", "min_interval", "awaiting_x0", "psi_group", "t",
                      "x_hat", "theta", "theta_std", "innovation", "nis", "dirty", "posterior",
                      "holds", "lost")

    def _fit(self) -> None:
        """Grow the per-slot arrays to the bank's capacity (the bank doubles when full)."""
        cap = self.bank.capacity
        if self.last_seq.shape[0] >= cap:
            return
        self.drift.fit(cap)
        for name in self._ARRAYS:
            old = getattr(self, name)
            new = zeros((cap, *old.shape[1:]), dtype=old.dtype)  # (spare rows: no memory)
            new[: old.shape[0]] = old
            setattr(self, name, new)

    def add(self, observer: WyNDAObserver) -> int:
        slot = self.bank.add(observer)
        self._fit()
        return slot

    def clear_slot(self, slot: int) -> None:
        self.last_seq[slot] = NO_SEQ
        for name in ("applied", "duplicates", "gaps", "t", "x_hat",
                     "theta", "theta_std", "innovation", "nis"):
            getattr(self, name)[slot] = 0
        self.last_publish[slot] = -math.inf
        self.awaiting_x0[slot] = False
        self.posterior[slot] = False
        self.holds[slot] = False  # (the Fleet has discarded the slot's held samples)
        self.lost[slot] = False
        self.psi_group[slot] = -1
        self.drift.clear(slot)


@dataclass(slots=True)
class Outgoing:
    """What one ingest round asks the shell to publish: ParamUpdates and DriftAlerts as
    (plant id, format, payload) and ErrorReports as (plant id, format, report), in the
    plant's format."""

    params: list[tuple[str, Format, bytes]] = field(default_factory=list)
    errors: list[tuple[str, Format, ErrorReport]] = field(default_factory=list)
    alerts: list[tuple[str, Format, bytes]] = field(default_factory=list)


@dataclass(slots=True)
class IngestResult:
    """The counts of one micro-batch and what to publish. Counts are samples (a SampleBatch
    of K counts K; an undecodable message counts 1)."""

    received: int = 0
    applied: int = 0
    rejected: int = 0
    duplicates: int = 0
    gaps: int = 0
    reordered: int = 0  # samples that were held back behind a hole, then applied in order
    holes: list[str] = field(default_factory=list)  # plants that began to hold: worth a repair
    out: Outgoing = field(default_factory=Outgoing)


@dataclass(frozen=True, slots=True)
class RegisterOutcome:
    plant: Plant
    created: bool  # False: the same spec was registered already (nothing changed)
    replaced: bool  # True: a different spec replaced the plant's (new epoch)


class SpecConflictError(InvalidArgumentError):
    """A register with a spec different from the registered one, without replace."""

    code: ClassVar[ErrorCode] = "spec_conflict"


class FleetFullError(InvalidArgumentError):
    """The service already holds its maximum number of plants, or of observer-state bytes."""

    code: ClassVar[ErrorCode] = "over_limit"


class RegistrationRateError(InvalidArgumentError):
    """Plants are being created faster than ``register_rate_per_s`` (after the burst)."""

    code: ClassVar[ErrorCode] = "rate_limited"


class UnknownPlantError(InvalidArgumentError):
    """No plant of that id is registered."""

    code: ClassVar[ErrorCode] = "unknown_plant"


@lru_cache(maxsize=256)
def plant_state_bytes(n: int, p: int) -> int:
    """Bytes one (n, p) plant holds in its shape group: its bank row (state, config), its
    drift-detector row and the group's per-slot bookkeeping (what `max_state_bytes` counts;
    a bank's capacity doubling may hold up to twice as much)."""
    bank = ObserverBank(n, p, capacity=1).bytes_per_plant
    drift = 8 * DriftBank(n, p, 1).state_floats
    per_slot = 8 * (4 * n + 2 * p + 12) + 3  # x_hat, innovation, θ, σθ, scalars, flags
    return bank + drift + per_slot


@dataclass(slots=True)
class _Rows:
    """Decoded rows of one shape group, in arrival order."""

    slots: list[int] = field(default_factory=list)
    seq: list[np.ndarray] = field(default_factory=list)
    t: list[np.ndarray] = field(default_factory=list)
    y: list[np.ndarray] = field(default_factory=list)
    u: list[np.ndarray | None] = field(default_factory=list)
    psi: list[np.ndarray | None] = field(default_factory=list)
    counts: list[int] = field(default_factory=list)
    arrival: list[int] = field(default_factory=list)  # each message's index in the batch

    def add_part(self, plants: list[Plant], arrivals: list[int], K: int, seq: np.ndarray,
                 t: np.ndarray, y: np.ndarray, u: np.ndarray | None, psi: np.ndarray | None
                 ) -> None:
        """Messages of `plants` (their indices in the micro-batch: `arrivals`) decoded
        together, K rows each: one part whose columns hold their rows one message after the
        other."""
        self.slots.extend(map(_SLOT, plants))
        self.counts.extend([K] * len(plants))
        self.arrival.extend(arrivals)
        self.seq.append(seq)
        self.t.append(t)
        self.y.append(y)
        self.u.append(u)
        self.psi.append(psi)


_KIND: Final = operator.attrgetter("kind")
_SLOT: Final = operator.attrgetter("slot")


class _Pending(NamedTuple):
    """msgpack messages of plants of one kind, waiting to be decoded together: message i is
    `payloads[i]` of `plants[i]`, the micro-batch's message `arrivals[i]`."""

    plants: list[Plant]
    payloads: list[bytes]
    arrivals: list[int]

    def pick(self, index: np.ndarray) -> tuple[list[Plant], list[int]]:
        """The plants and arrivals of messages `index`."""
        chosen = index.tolist()
        return [self.plants[i] for i in chosen], [self.arrivals[i] for i in chosen]


@dataclass(frozen=True, slots=True)
class _GroupCopy:
    """A shape group's bank and per-slot counters copied at one instant (memcpy only): every
    slot, or the chosen slots only (slot i of the copy is ``slots[i]``)."""

    bank: ObserverBank
    drift: DriftBank
    last_seq: np.ndarray
    applied: np.ndarray
    duplicates: np.ndarray
    gaps: np.ndarray
    awaiting_x0: np.ndarray

    @classmethod
    def of(cls, group: _Group, slots: Sequence[int] | None = None) -> _GroupCopy:
        if slots is None:  # slots up to the highest occupied one (capacity doubles)
            upto = max(group.plants, default=0) + 1
            return cls(group.bank.copy(upto), group.drift.copy(upto),
                       group.last_seq[:upto].copy(), group.applied[:upto].copy(),
                       group.duplicates[:upto].copy(), group.gaps[:upto].copy(),
                       group.awaiting_x0[:upto].copy())
        rows = np.asarray(slots, dtype=np.int64)  # (indexing with an array copies)
        return cls(group.bank.take(rows), group.drift.take(rows), group.last_seq[rows],
                   group.applied[rows], group.duplicates[rows], group.gaps[rows],
                   group.awaiting_x0[rows])


class _Entry(NamedTuple):  # a tuple: thousands are made under the service's lock
    plant_id: str
    spec: PlantSpec
    spec_key: bytes
    epoch: int
    rejected: int
    format: Format
    copy: _GroupCopy
    slot: int
    alerts: tuple[DriftAlert, ...]

    def record(self) -> PlantRecord:
        """The plant's PlantRecord."""
        c, slot = self.copy, self.slot
        last_seq = int(c.last_seq[slot])
        counters = {name: values[0] for name, values in _counter_columns(
            c, np.array([slot]), [self.rejected]).items()}
        drift_data = {
            "detector": c.drift.snapshot(slot),
            "alerts": [json.loads(codec.encode(alert, "json")) for alert in self.alerts]}
        return PlantRecord(self.plant_id, self.spec, self.epoch,
                           None if last_seq == NO_SEQ else last_seq, counters,
                           c.bank.snapshot(slot), self.format, drift_data)


def _counter_columns(copy: _GroupCopy, slots: np.ndarray, rejected: list[int]
                     ) -> dict[str, list[int]]:
    """The stored counters of the plants in `slots` of `copy`, as columns (one definition of
    their names and order, for `_Entry.record` and `Checkpoint.encoded`)."""
    return {"samples_applied": copy.applied[slots].tolist(),
            "duplicates": copy.duplicates[slots].tolist(),
            "gaps": copy.gaps[slots].tolist(),
            "rejected": rejected,
            "awaiting_x0": copy.awaiting_x0[slots].astype(np.int64).tolist()}


@dataclass(frozen=True, slots=True)
class Checkpoint:
    """Copies of plants' states taken at one instant (see `Fleet.checkpoint`)."""

    entries: list[_Entry]

    def __len__(self) -> int:
        return len(self.entries)

    def slice(self, start: int, stop: int) -> Checkpoint:
        return Checkpoint(self.entries[start:stop])

    def records(self) -> list[PlantRecord]:
        """The PlantRecords to store (serialises each observer: call outside any lock)."""
        return [entry.record() for entry in self.entries]

    def encoded(self) -> EncodedRecords:
        """What the store writes for these plants: ``Store.encode(self.records())``, row for
        row and byte for byte (but the time saved), at a fraction of the cost.

        Plants copied together (one shape, one variant, one detector configuration, no
        alert kept) are packed together, column by column (`pack_columns`: ≈ 25 µs a plant
        packed one by one, and the snapshot dictionaries built first cost as much again),
        and their rows are made from columns (`Store.encode_columns`, without a PlantRecord
        a plant). A plant with alerts kept goes through its PlantRecord, as `records`."""
        parts = self.encoded_in_parts()
        while True:
            try:
                next(parts)
            except StopIteration as done:
                encoded: EncodedRecords = done.value
                return encoded

    def encoded_in_parts(self) -> Generator[None, None, EncodedRecords]:
        """`encoded`, a part at a time: each ``next`` does one part (the observers' blobs,
        the detectors', the rows), and the generator returns what `encoded` returns.

        Why: the service's worker encodes a checkpoint between micro-batches, and a sample
        that arrives during a part waits for it. In parts of a step of 32 plants (≈ 0.1 ms
        each in process) the worker can go back to its samples sooner than after the whole
        step (≈ 0.5 ms; twice that in the running service)."""
        entries = self.entries
        first = entries[0].copy if entries else None
        if all(entry.copy is first and not entry.alerts for entry in entries):
            return (yield from _encode_together(entries))  # (a step: one copy, no alerts)
        rows: list[EncodedRow | None] = [None] * len(entries)
        by_copy: dict[int, list[int]] = {}
        for i, entry in enumerate(entries):
            if entry.alerts:
                rows[i] = Store.encode([entry.record()]).rows[0]
            else:
                by_copy.setdefault(id(entry.copy), []).append(i)
        for members in by_copy.values():
            made = yield from _encode_together([entries[i] for i in members])
            for i, row in zip(members, made.rows, strict=True):
                rows[i] = row
        return EncodedRecords([row for row in rows if row is not None])


def _encode_together(chosen: list[_Entry]) -> Generator[None, None, EncodedRecords]:
    """`Checkpoint.encoded_in_parts` of entries of one copy, none with alerts kept."""
    if not chosen:
        return EncodedRecords([])
    copy = chosen[0].copy
    slots = np.asarray([entry.slot for entry in chosen], dtype=np.int64)
    observers = _packed(copy.bank.snapshot_columns(slots), len(chosen))
    yield
    drifts = _packed([(where, {"detector": columns, "alerts": []})
                      for where, columns in copy.drift.snapshot_columns(slots)], len(chosen))
    yield
    last_seqs = [None if seq == NO_SEQ else seq for seq in copy.last_seq[slots].tolist()]
    return Store.encode_columns(
        [entry.plant_id for entry in chosen], [entry.spec_key.decode() for entry in chosen],
        [entry.epoch for entry in chosen], last_seqs,
        _counter_columns(copy, slots, [entry.rejected for entry in chosen]),
        observers, [entry.format for entry in chosen], drifts)


def _packed(sets: list[tuple[np.ndarray, dict[str, Any]]], count: int) -> list[bytes]:
    """The blobs of `count` plants whose snapshot columns come in `sets` (positions, columns):
    as `pack_columns` made them when one set holds them all, in order (the usual case)."""
    if len(sets) == 1 and sets[0][0].shape[0] == count:
        return pack_columns(sets[0][1], count)
    blobs = [b""] * count
    for where, columns in sets:
        for at, blob in zip(where.tolist(), pack_columns(columns, where.shape[0]), strict=True):
            blobs[at] = blob
    return blobs


def _plain(array: np.ndarray) -> np.ndarray:
    """`array` if it is C-contiguous and writeable, else a copy that is: the compiled path
    takes one array type (a read-only array, say a message decoded alone, is another type to
    numba: another compilation, seconds long, in the middle of ingest)."""
    flags = array.flags
    return array if flags.c_contiguous and flags.writeable else np.array(array)


def _last_of_each(rows: np.ndarray, row_slots: np.ndarray, one_each: bool) -> np.ndarray:
    """The last of `rows` of each plant (`row_slots[i]` is row i's plant, each plant's rows in
    order), in increasing slot order; `one_each`: no plant has two rows, and they are in
    increasing slot order already."""
    if one_each:
        return rows
    return rows[::-1][np.unique(row_slots[::-1], return_index=True)[1]]


def _runs(slots: np.ndarray, one_each: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Each plant's run of rows, given rows grouped by plant (`slots`, each plant's rows
    together; `one_each`: every row a plant of its own): (run bounds, part bounds or None).

    Run i is rows runs[i]:runs[i+1]. A micro-batch of at least `PARALLEL_MIN_ROWS` rows on a
    machine with several cores is also split into `PARTS` consecutive groups of runs with
    about as many rows each, ``runs[parts[q]:parts[q+1]]`` being group q: no plant is in two
    groups, so the kernels step the groups concurrently (`engine/_parallel.py`)."""
    m = slots.shape[0]
    runs = np.arange(m + 1, dtype=np.int64) if one_each else run_bounds(slots)
    if PARTS == 1 or m < PARALLEL_MIN_ROWS:
        return runs, None
    cuts = np.searchsorted(runs, np.arange(1, PARTS) * (m / PARTS))
    return runs, np.concatenate(([0], cuts, [runs.shape[0] - 1])).astype(np.int64)


class Fleet:
    """All plants of one service instance. Not thread-safe: one caller at a time.

    Limits (each refusal changes nothing and says which limit, what it allows and what came):

    * ``max_plants`` registered plants, and ``max_state_bytes`` bytes of observer state in
      all (`plant_state_bytes` per plant: a (3, 30) plant is ≈ 12 kB, a (32, 1024) one
      ≈ 8.7 MB) → `FleetFullError` (``over_limit``);
    * ``register_rate_per_s`` plant creations per second with bursts of
      ``register_burst`` (a token bucket; a replacing registration creates an observer and
      counts, an idempotent re-registration is free; applied when `register` is given `now`)
      → `RegistrationRateError` (``rate_limited``);
    * ErrorReports: ``error_reports_per_s`` per plant with bursts of ``error_burst``; for
      samples of unknown plants the same per id (the last 4096 ids remembered), and at most
      ``unknown_reports_per_s`` (bursts of ``unknown_burst``) for all unknown ids together, so
      that a stream of ever new ids cannot turn every message into a published report;
      and at most ``reports_per_s`` (bursts of ``reports_burst``) for all registered plants
      together. Per plant alone, 10⁴ plants could ask for 2·10⁴ reports a second — exactly
      when the service is overloaded and dropping, every plant's next sample has a gap —
      and building, encoding and putting them (≈ 25 µs each) took a fifth of the worker in
      `bench/soak.py`'s overloaded phase. Every refused sample is counted whether reported
      or not.

    Reordering (``reorder_window_s`` > 0; 0, the default here, applies a jump at once): a
    sample whose seq is more than one above its plant's watermark is not applied but held in
    the plant's reorder buffer, for the missing ones to arrive (a history fetch after a
    restart, a repair query). Held samples are applied in seq order as soon as the hole before
    them fills; one that arrives twice, or that the plant moved past, is a duplicate. When the
    oldest held sample has waited ``reorder_window_s`` (see `expire`), the lowest hole is given
    up: it is counted as a gap and reported exactly as without the buffer, and the samples
    after it are applied. A plant holds at most ``reorder_max_samples`` samples and all plants
    together at most ``reorder_max_bytes`` (`HELD_OVERHEAD_BYTES` plus the values per sample);
    a sample that finds no room gives up its plant's lowest hole instead (or, if the plant
    holds nothing, is applied at once with its gap). In-order samples never touch the buffer:
    a group with no plant holding anything takes the vectorised path unchanged.
    """

    def __init__(self, *, max_plants: int = 100_000, error_reports_per_s: float = 2.0,
                 error_burst: int = 5, register_rate_per_s: float = 1000.0,
                 register_burst: int = 10_000, max_state_bytes: int = 4 * 1024**3,
                 unknown_reports_per_s: float = 20.0, unknown_burst: int = 100,
                 reports_per_s: float = 1000.0, reports_burst: int = 2000,
                 reorder_window_s: float = 0.0, reorder_max_samples: int = 4096,
                 reorder_max_bytes: int = 64 * 1024**2) -> None:
        for name, value in (("max_plants", max_plants), ("error_reports_per_s",
                            error_reports_per_s), ("error_burst", error_burst),
                            ("register_rate_per_s", register_rate_per_s),
                            ("register_burst", register_burst),
                            ("max_state_bytes", max_state_bytes),
                            ("unknown_reports_per_s", unknown_reports_per_s),
                            ("unknown_burst", unknown_burst),
                            ("reports_per_s", reports_per_s), ("reports_burst", reports_burst),
                            ("reorder_max_samples", reorder_max_samples),
                            ("reorder_max_bytes", reorder_max_bytes)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise InvalidArgumentError(name, "a finite number > 0", repr(value)[:40])
        if not (isinstance(reorder_window_s, int | float) and math.isfinite(reorder_window_s)
                and reorder_window_s >= 0):
            raise InvalidArgumentError("reorder_window_s", "a finite number >= 0",
                                       repr(reorder_window_s)[:40])
        self.max_plants = max_plants
        self.error_rate = error_reports_per_s
        self.error_burst = float(error_burst)
        self.register_rate = register_rate_per_s
        self.register_burst = float(register_burst)
        self.max_state_bytes = max_state_bytes
        self.state_bytes = 0  # what the registered plants hold (plant_state_bytes each)
        self.unknown_rate = unknown_reports_per_s
        self.unknown_burst = float(unknown_burst)
        self._register_bucket: TokenBucket | None = None  # made at the first timed register
        self.reports_rate = reports_per_s
        self.reports_burst = float(reports_burst)
        # The report budgets shared by every unknown id and by every registered plant: full
        # at their first use (a stamp of -inf refills any bucket to its burst).
        self._unknown_bucket = TokenBucket(self.unknown_burst, -math.inf)
        self._reports_bucket = TokenBucket(self.reports_burst, -math.inf)
        self.plants: dict[str, Plant] = {}
        self.groups: dict[tuple[int, int], _Group] = {}  # a group goes with its last plant
        # Ψ groups (library, dt) by key, with how many plants use each: freed with the last.
        self._psi_groups: dict[tuple[bytes, float], int] = {}
        self._psi_libs: dict[int, tuple[CandidateLibrary, float]] = {}
        self._psi_users: dict[int, tuple[tuple[bytes, float], int]] = {}
        self._psi_next = 0
        self._unknown: OrderedDict[str, TokenBucket] = OrderedDict()
        self._specs: dict[bytes, _SharedSpec] = {}
        self.dirty: set[str] = set()  # registry changes since the last `take_dirty`
        self.reorder_window = float(reorder_window_s)
        self.reorder_max_samples = int(reorder_max_samples)
        self.reorder_max_bytes = int(reorder_max_bytes)
        self.held_samples = 0  # samples held in all reorder buffers
        self.held_bytes = 0  # what they count against reorder_max_bytes
        self.holding = 0  # plants whose reorder buffer holds samples
        # When each holding plant's oldest held sample expires (a heap); an entry is current
        # while its deadline is its buffer's `pushed`, else skipped when it comes up.
        self._due: list[_Due] = []
        self._tie = itertools.count()

    # --- registry ---------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.plants)

    def __contains__(self, plant_id: object) -> bool:
        return plant_id in self.plants

    def get(self, plant_id: str) -> Plant:
        plant = self.plants.get(plant_id)
        if plant is None:
            raise UnknownPlantError("plant_id", "a registered plant", repr(plant_id)[:140])
        return plant

    def register(self, plant_id: str, spec: PlantSpec, *, replace: bool = False,
                 format: Format = "msgpack", now: float | None = None) -> RegisterOutcome:
        """Create a plant, or keep it (same spec), or replace it (``replace=True``).

        `now` (the caller's monotonic clock, s) applies the registration rate limit to
        creations and replacements; None applies none.

        Raises:
            InvalidArgumentError: a bad plant id. SpecConflictError: a different spec without
            `replace`. FleetFullError: `max_plants` or `max_state_bytes` reached.
            RegistrationRateError: the registration rate is spent. Nothing changes on any of
            them.
        """
        validate_plant_id(plant_id)
        spec_key = codec.encode(spec, "json")
        existing = self.plants.get(plant_id)
        if existing is not None:
            if existing.spec_key == spec_key:
                existing.format = format
                return RegisterOutcome(existing, created=False, replaced=False)
            if not replace:
                raise SpecConflictError(
                    "spec", "the registered spec (or register with replace=true)",
                    "a different spec",
                )
            self._check_state_bytes(spec, existing.state_bytes)
            self._take_registration(now)
            old_group, old_slot = existing.group, existing.slot
            kept = {name: int(getattr(old_group, name)[old_slot])
                    for name in ("last_seq", "applied", "duplicates", "gaps")}
            rejected = existing.rejected
            self._remove(existing)
            plant = self._create(plant_id, spec, spec_key, existing.epoch + 1, format)
            # Epochs do not restart seq (rule 5), nor the plant's counters.
            for name, value in kept.items():
                getattr(plant.group, name)[plant.slot] = value
            plant.rejected = rejected
            return RegisterOutcome(plant, created=True, replaced=True)
        if len(self.plants) >= self.max_plants:
            raise FleetFullError("plants", f"at most {self.max_plants} registered plants",
                                 f"{len(self.plants)} registered")
        self._check_state_bytes(spec, 0)
        self._take_registration(now)
        return RegisterOutcome(self._create(plant_id, spec, spec_key, 0, format), created=True,
                               replaced=False)

    def _check_state_bytes(self, spec: PlantSpec, freed: int) -> None:
        """FleetFullError if a plant of `spec` (replacing one that holds `freed`) would take
        the observer state beyond `max_state_bytes`."""
        need = plant_state_bytes(spec.n, spec.p)
        if self.state_bytes - freed + need > self.max_state_bytes:
            raise FleetFullError(
                "plants", f"at most {self.max_state_bytes} bytes of observer state in all",
                f"{self.state_bytes - freed} bytes held, {need} more for an "
                f"(n, p) = ({spec.n}, {spec.p}) plant")

    def _take_registration(self, now: float | None) -> None:
        """Spend one token of the registration bucket, or RegistrationRateError."""
        if now is None:
            return
        bucket = self._register_bucket
        if bucket is None:
            bucket = self._register_bucket = TokenBucket(self.register_burst, now)
        if not bucket.take(self.register_rate, self.register_burst, max(now, bucket.stamp)):
            wait = (1.0 - bucket.tokens) / self.register_rate
            raise RegistrationRateError(
                "<payload>", f"at most {self.register_rate:g} new plants/s (bursts of "
                f"{self.register_burst:g}); retry in {wait:.3g} s",
                "a new plant while that budget is spent")

    def _create(self, plant_id: str, spec: PlantSpec, spec_key: bytes, epoch: int,
                format: Format) -> Plant:
        group = self.groups.get((spec.n, spec.p))
        if group is None:
            group = self.groups[(spec.n, spec.p)] = _Group(spec.n, spec.p)
        slot = group.add(observer_from_spec(spec))
        # Plants registered with equal specs share one spec, key and layout: a fleet of
        # identical devices then costs its bank row and bookkeeping, not 10⁴ spec copies.
        shared = self._specs.get(spec_key)
        if shared is None:
            layout = SampleLayout.of(spec)
            shared = _SharedSpec(spec, spec_key, layout, (layout.n, layout.m, layout.p,
                                                          layout.library, layout.inputs_required))
            self._specs[spec_key] = shared
        shared.users += 1
        plant = Plant(plant_id, shared.spec, shared.key, shared.layout, shared.kind, group,
                      slot, epoch, format=format,
                      state_bytes=plant_state_bytes(spec.n, spec.p))
        self._configure_slot(plant)
        group.plants[slot] = plant
        self.plants[plant_id] = plant
        self.state_bytes += plant.state_bytes
        self.dirty.add(plant_id)
        return plant

    def _configure_slot(self, plant: Plant) -> None:
        group, slot, spec = plant.group, plant.slot, plant.spec
        group.clear_slot(slot)
        group.drift.configure(slot, drift_config(spec.drift))
        group.every[slot] = spec.publish.every
        rate = spec.publish.max_rate_hz
        group.min_interval[slot] = 0.0 if rate is None else 1.0 / rate
        group.awaiting_x0[slot] = spec.x0 is None
        if spec.library is not None:
            key = (spec.library.model_dump_json().encode(), spec.dt)
            gid = self._psi_groups.get(key)
            if gid is None:
                gid = self._psi_groups[key] = self._psi_next
                self._psi_next += 1
                self._psi_libs[gid] = (spec.library, spec.dt)
                self._psi_users[gid] = (key, 0)
            self._psi_users[gid] = (key, self._psi_users[gid][1] + 1)
            group.psi_group[slot] = gid

    def _remove(self, plant: Plant) -> None:
        shared = self._specs[plant.spec_key]
        shared.users -= 1
        if shared.users == 0:
            del self._specs[plant.spec_key]
        group = plant.group
        gid = int(group.psi_group[plant.slot])
        if gid >= 0:  # the last user of a (library, dt) frees it
            key, users = self._psi_users[gid]
            if users > 1:
                self._psi_users[gid] = (key, users - 1)
            else:
                del self._psi_users[gid], self._psi_libs[gid], self._psi_groups[key]
        self._discard_held(plant)
        group.bank.remove(plant.slot)
        group.clear_slot(plant.slot)
        del group.plants[plant.slot]
        del self.plants[plant.plant_id]
        self.state_bytes -= plant.state_bytes
        if not group.plants:  # an empty group goes: shapes come and go, memory must not stay
            del self.groups[(group.n, group.p)]

    def unregister(self, plant_id: str) -> Plant:
        """Forget a plant (UnknownPlantError if it is not registered)."""
        plant = self.get(plant_id)
        self._remove(plant)
        self.dirty.discard(plant_id)
        return plant

    def reset(self, plant_id: str) -> Plant:
        """Start the plant's observer afresh in a new epoch; the seq watermark, the counters
        and any samples held for reordering stay (PROTOCOL.md rule 5: they are the plant's
        next samples, applied to the new epoch once their hole fills or expires)."""
        plant = self.get(plant_id)
        group, slot = plant.group, plant.slot
        group.bank.set(slot, observer_from_spec(plant.spec))
        group.drift.clear(slot)  # its learned scale and any open alarm belong to the old epoch
        group.awaiting_x0[slot] = plant.spec.x0 is None
        group.posterior[slot] = False
        plant.open_alert = None
        plant.epoch += 1
        self.dirty.add(plant_id)
        return plant

    def observer(self, plant_id: str) -> WyNDAObserver:
        """A copy of the plant's observer."""
        plant = self.get(plant_id)
        return plant.group.bank.get(plant.slot)

    def last_seq(self, plant: Plant) -> int | None:
        seq = int(plant.group.last_seq[plant.slot])
        return None if seq == NO_SEQ else seq

    def model(self, plant_id: str) -> ModelSnapshot:
        """Everything known about one plant, as the ModelSnapshot message."""
        plant = self.get(plant_id)
        group, slot, spec = plant.group, plant.slot, plant.spec
        observer = group.bank.get(slot)
        theta = observer.theta_hat
        health = observer.health()
        lib = spec.library
        names = list(lib.qualified_names) if lib is not None else [
            f"theta[{i}]" for i in range(spec.p)
        ]
        equations = list(lib.equations_text(theta)) if lib is not None else []
        x_hat = group.x_hat[slot].copy() if group.posterior[slot] else observer.x_pred
        return ModelSnapshot(
            plant_id=plant.plant_id, epoch=plant.epoch, spec=spec, theta=theta,
            theta_std=observer.theta_std, x_hat=x_hat, term_names=names, equations=equations,
            last_seq=self.last_seq(plant), samples_applied=int(group.applied[slot]),
            duplicates=int(group.duplicates[slot]), gaps=int(group.gaps[slot]),
            unrecovered=int(group.gaps[slot]), rejected=plant.rejected,
            health=HealthSummary(ok=health.ok, problems=list(health.problems)[:64]),
            alerts=list(plant.alerts),
        )

    def model_payload(self, plant_id: str, fmt: Format) -> bytes:
        """`model(plant_id)` encoded in `fmt`, cached until the plant changes: a dashboard
        polling an idle plant costs a dictionary look-up, not a health check and an encode.
        The cache key is everything a ModelSnapshot reports that can change."""
        plant = self.get(plant_id)
        group, slot = plant.group, plant.slot
        key = (fmt, plant.epoch, int(group.applied[slot]), int(group.duplicates[slot]),
               int(group.gaps[slot]), plant.rejected, int(group.last_seq[slot]),
               plant.alert_count)
        cached = plant.model_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        payload = codec.encode(self.model(plant_id), fmt)
        plant.model_cache = (key, payload)
        return payload

    # --- persistence ------------------------------------------------------------------------

    def mark_lost(self, plant_ids: Iterable[str] | None = None) -> None:
        """The service dropped samples of these plants (of every plant: None) before they
        reached the fleet — its ingest queue overflowed. Each one's next jump in seq is then
        a gap at once, as the overload policy says, and not held in its reorder buffer for a
        reorder window (with a repair fetch) waiting for samples that were received and
        thrown away. Unknown ids are ignored."""
        if plant_ids is None:
            for group in self.groups.values():
                group.lost[list(group.plants)] = True
            return
        plants = self.plants
        for plant_id in plant_ids:
            plant = plants.get(plant_id)
            if plant is not None:
                plant.group.lost[plant.slot] = True

    def take_dirty(self, *, every: bool = False) -> list[str]:
        """The plants changed since they were last checkpointed (stepped, registered, reset,
        rejected a sample), or `every` plant; their flags are cleared, so the caller must save
        them — with `checkpoint(plant_ids=…)`, in pieces if it likes: a plant that changes
        before its piece is copied is copied as it is then, and one that changes after is
        flagged again for the next checkpoint."""
        for plant_id in self.dirty:  # registry changes join the stepped plants' flags
            plant = self.plants.get(plant_id)
            if plant is not None:
                plant.group.dirty[plant.slot] = True
        self.dirty.clear()
        chosen: list[str] = []
        for group in self.groups.values():
            plants = group.plants
            slots = list(plants) if every else np.flatnonzero(group.dirty).tolist()
            group.dirty[:] = False
            chosen += [plants[slot].plant_id for slot in slots if slot in plants]
        return chosen

    def checkpoint(self, *, dirty_only: bool = False, plant_ids: Sequence[str] | None = None
                   ) -> Checkpoint:
        """A consistent copy of every plant (or of those changed since the last checkpoint,
        or of `plant_ids` only, whose flags it clears), cheap enough to take under the
        service's lock: bank rows are copied as arrays, and the PlantRecords are built later,
        outside the lock, by `Checkpoint.records`.

        Raises:
            UnknownPlantError: a plant id that is not registered.
        """
        if dirty_only:
            plant_ids = self.take_dirty()
        entries: list[_Entry] = []
        if plant_ids is None:
            for group in self.groups.values():
                group.dirty[:] = False
                copy = _GroupCopy.of(group)
                entries += [self._entry(plant, copy, slot)
                            for slot, plant in group.plants.items()]
            self.dirty.clear()
            return Checkpoint(entries)
        by_group: dict[tuple[int, int], list[Plant]] = {}
        for plant_id in plant_ids:
            plant = self.get(plant_id)
            self.dirty.discard(plant_id)
            plant.group.dirty[plant.slot] = False
            by_group.setdefault((plant.spec.n, plant.spec.p), []).append(plant)
        for chosen in by_group.values():
            copy = _GroupCopy.of(chosen[0].group, [plant.slot for plant in chosen])
            entries += [self._entry(plant, copy, i) for i, plant in enumerate(chosen)]
        return Checkpoint(entries)

    @staticmethod
    def _entry(plant: Plant, copy: _GroupCopy, slot: int) -> _Entry:
        return _Entry(plant.plant_id, plant.spec, plant.spec_key, plant.epoch, plant.rejected,
                      plant.format, copy, slot, plant.alerts)

    def restore(self, record: PlantRecord) -> Plant:
        """Re-create a plant from its stored record (at startup)."""
        spec_key = codec.encode(record.spec, "json")
        plant = self._create(record.plant_id, record.spec, spec_key, record.epoch,
                             record.format)
        group, slot = plant.group, plant.slot
        try:
            group.bank.set(slot, WyNDAObserver.from_snapshot(record.observer))
            if record.drift is not None:
                self._restore_drift(plant, record.drift)
        except (SnapshotError, InvalidArgumentError):
            self._remove(plant)
            raise
        counters = record.counters
        group.last_seq[slot] = NO_SEQ if record.last_seq is None else record.last_seq
        group.applied[slot] = counters.get("samples_applied", 0)
        group.duplicates[slot] = counters.get("duplicates", 0)
        group.gaps[slot] = counters.get("gaps", 0)
        group.awaiting_x0[slot] = bool(counters.get("awaiting_x0", 0))
        plant.rejected = counters.get("rejected", 0)
        self.dirty.discard(record.plant_id)
        return plant

    @staticmethod
    def _restore_drift(plant: Plant, data: object) -> None:
        if not isinstance(data, dict) or set(data) != {"detector", "alerts"} or not isinstance(
                data["alerts"], list):
            raise SnapshotError("drift", "expected {'detector': …, 'alerts': [...]}")
        plant.group.drift.restore(plant.slot, data["detector"])
        try:
            alerts = [DriftAlert.model_validate(item) for item in data["alerts"]]
        except ValueError as exc:
            raise SnapshotError("drift.alerts", str(exc)[:200]) from None
        plant.alerts = tuple(alerts[-ALERT_HISTORY:])
        plant.alert_count = len(plant.alerts)
        last = alerts[-1] if alerts else None
        # An alarm of an earlier epoch was abandoned by a reset: it is never cleared.
        plant.open_alert = (last.alert_id if last is not None and not last.cleared
                            and last.epoch == plant.epoch else None)

    # --- errors -----------------------------------------------------------------------------

    def _reject(self, plant: Plant | None, plant_id: str,
                report: ErrorReport | Callable[[], ErrorReport], now: float,
                out: Outgoing) -> None:
        """Count a rejected message and queue its report unless the plant's rate or the
        budget it shares is spent (`report` may be a function that builds it: then it is
        only built when it goes out)."""
        if plant is not None:
            plant.rejected += 1
            self.dirty.add(plant.plant_id)
            if plant.limiter is None:
                plant.limiter = TokenBucket(self.error_burst, now)
            limiter = plant.limiter
        else:
            # Keyed by the id only when it is one (a key chunk may be any length), LRU.
            name = plant_id if len(plant_id) <= limits.MAX_PLANT_ID_LENGTH and \
                PLANT_ID_PATTERN.fullmatch(plant_id) is not None else _NOT_AN_ID
            found = self._unknown.get(name)
            if found is None:
                if len(self._unknown) >= _UNKNOWN_LIMITER_SIZE:
                    self._unknown.popitem(last=False)
                found = self._unknown[name] = TokenBucket(self.error_burst, now)
            else:
                self._unknown.move_to_end(name)
            limiter = found
        before = limiter.suppressed
        fmt: Format = plant.format if plant is not None else "msgpack"
        if limiter.take(self.error_rate, self.error_burst, now):
            limiter.suppressed = 0
        elif before == 0:
            report = ErrorReport(
                code="rate_limited", plant_id=plant_id if plant is not None else None,
                message=f"more than {self.error_rate:g} error reports/s for this plant: "
                        "further reports are suppressed for a while (every rejected sample "
                        "is still counted in the model's 'rejected')",
            )
        else:
            return
        if plant is None:
            if not self._unknown_budget(plant_id, now):
                return
        elif not self._shared_budget(now):
            return
        out.errors.append((plant_id, fmt, report if isinstance(report, ErrorReport)
                           else report()))

    def _shared_budget(self, now: float) -> bool:
        """Whether the budget of reports that all registered plants share allows one more
        (past it nothing is published, not even a rate_limited notice)."""
        shared = self._reports_bucket
        return shared.take(self.reports_rate, self.reports_burst, max(now, shared.stamp))

    def _unknown_budget(self, plant_id: str, now: float) -> bool:
        """Whether a report for an unknown plant may go out: its id is a plant id (else it
        has no key to be published on) and the budget all unknown ids share is not spent.
        Past that budget nothing is published for them, not even a rate_limited notice; a
        stream of ever new ids thus costs at most `unknown_reports_per_s` reports."""
        if plant_id not in self._unknown:  # only ids that are plant ids have a limiter
            return False
        shared = self._unknown_bucket
        return shared.take(self.unknown_rate, self.unknown_burst, max(now, shared.stamp))

    # --- ingest -----------------------------------------------------------------------------

    def ingest(self, messages: Sequence[tuple[str, bytes, str]], now: float) -> IngestResult:
        """Apply a micro-batch of ``(plant_id, payload, encoding)`` sample messages."""
        result = IngestResult()
        by_group: dict[int, tuple[_Group, _Rows]] = {}
        # msgpack messages by the kind of their plant, as (plants, payloads, arrivals).
        canonical: dict[tuple[int, int, int, bool, bool], _Pending] = {}
        if messages:
            # The usual micro-batch — registered plants of one kind, all msgpack — sorted in
            # C loops (transposed, looked up, compared) instead of one Python step a message
            # (≈ 1 µs of a single Sample's ≈ 3 µs at the sustained rate).
            ids, payloads, encodings = zip(*messages, strict=True)
            try:
                plants = list(map(self.plants.__getitem__, ids))
            except KeyError:  # an unknown plant: the loop below reports it
                pass
            else:
                kinds = set(map(_KIND, plants))
                if len(kinds) == 1 and encodings.count(codec.MSGPACK_ENCODING) == len(ids):
                    canonical[kinds.pop()] = _Pending(plants, list(payloads),
                                                      list(range(len(plants))))
                    messages = ()
        for arrival, (plant_id, payload, encoding) in enumerate(messages):
            plant = self.plants.get(plant_id)
            if plant is None:
                result.received += 1
                result.rejected += 1
                self._reject(None, plant_id, ErrorReport(
                    code="unknown_plant", plant_id=None, field="plant_id",
                    expected="a registered plant (register first on …/register)",
                    received=plant_id[:140],  # an id is any key chunk here: keep it short
                    message=f"plant {plant_id[:140]!r} is not registered",
                ), now, result.out)
                continue
            if encoding == codec.MSGPACK_ENCODING:
                pending = canonical.get(plant.kind)
                if pending is None:
                    pending = canonical[plant.kind] = _Pending([], [], [])
                pending.plants.append(plant)
                pending.payloads.append(payload)
                pending.arrivals.append(arrival)
                continue
            self._decode_one(plant, payload, encoding, arrival, by_group, result, now)
        for pending in canonical.values():
            self._decode_canonical(pending, by_group, result, now)
        for group, rows in by_group.values():
            self._apply(group, rows, result, now)
        return result

    def _rows_for(self, plant: Plant, by_group: dict[int, tuple[_Group, _Rows]]) -> _Rows:
        entry = by_group.get(id(plant.group))
        if entry is None:
            entry = by_group[id(plant.group)] = (plant.group, _Rows())
        return entry[1]

    def _decode_one(self, plant: Plant, payload: bytes, encoding: str, arrival: int,
                    by_group: dict[int, tuple[_Group, _Rows]], result: IngestResult,
                    now: float) -> None:
        try:
            batch = decode_samples_fast(payload, encoding, plant.layout)
        except SchemaError as exc:
            result.received += 1
            result.rejected += 1
            self._reject(plant, plant.plant_id,
                         report_for(exc, plant.plant_id, _seq_hint(payload, encoding)), now,
                         result.out)
            return
        K = batch.K
        result.received += K
        rows = self._rows_for(plant, by_group)
        rows.slots.append(plant.slot)
        rows.counts.append(K)
        rows.arrival.append(arrival)
        rows.seq.append(batch.seq)
        rows.t.append(batch.t)
        rows.y.append(batch.y)
        rows.u.append(batch.u)
        rows.psi.append(batch.psi)

    def _decode_canonical(self, pending: _Pending, by_group: dict[int, tuple[_Group, _Rows]],
                          result: IngestResult, now: float) -> None:
        """msgpack messages for plants of one layout: single Samples and then SampleBatches
        decoded together where they are in our encoder's exact layout (one vectorised pass
        instead of ≈ 2 µs a Sample, ≈ 26 µs a 100-sample batch), the rest one by one."""
        plants, payloads, arrivals = pending
        if len(plants) < _VECTOR_MIN:
            for plant, payload, arrival in zip(plants, payloads, arrivals, strict=True):
                self._decode_one(plant, payload, codec.MSGPACK_ENCODING, arrival, by_group,
                                 result, now)
            return
        decoded = decode_samples(payloads, plants[0].layout)
        ok = decoded.ok
        rows = self._rows_for(plants[0], by_group)
        index = np.flatnonzero(ok)
        result.received += int(index.size)
        if index.size == len(plants):  # (the usual case: every message a canonical Sample)
            rows.add_part(plants, arrivals, 1, decoded.seq, decoded.t, decoded.y, decoded.u,
                          decoded.psi)
            return
        if index.size:
            rows.add_part(*pending.pick(index), 1, decoded.seq[index], decoded.t[index],
                          decoded.y[index], None if decoded.u is None else decoded.u[index],
                          None if decoded.psi is None else decoded.psi[index])
        rest = np.flatnonzero(~ok)
        if rest.shape[0] >= _VECTOR_MIN:  # SampleBatches, most likely: decoded block by block
            batches = codec.decode_canonical_batches([payloads[i] for i in rest.tolist()],
                                                     plants[0].layout)
            for block in batches.blocks:
                G, K = block.seq.shape
                result.received += G * K
                rows.add_part(*pending.pick(rest[block.rows]), K,
                              block.seq.reshape(-1), block.t.reshape(-1),
                              block.y.reshape(G * K, block.y.shape[2]),
                              None if block.u is None
                              else block.u.reshape(G * K, block.u.shape[2]),
                              None if block.psi is None
                              else block.psi.reshape(G * K, *block.psi.shape[2:]))
            rest = rest[~batches.ok]
        for i in rest.tolist():
            self._decode_one(plants[i], payloads[i], codec.MSGPACK_ENCODING, arrivals[i],
                             by_group, result, now)

    def _apply(self, group: _Group, rows: _Rows, result: IngestResult, now: float,
               expiring: Sequence[int] = (), everything: bool = False) -> None:
        """Order, deduplicate, build Ψ, step and schedule publishing for one group.

        `expiring`: slots whose reorder deadline has passed (`expire`), to be given up even
        if none of their samples is in `rows`; `everything`: give up every hole they hold."""
        if not rows.slots and not expiring:
            return
        if not expiring and self._apply_singles(group, rows, result, now):
            return
        n = group.n
        counts = np.asarray(rows.counts, dtype=np.int64)
        message_slots = np.asarray(rows.slots, dtype=np.int64)  # each message's plant
        slots = np.repeat(message_slots, counts)
        seq = np.concatenate(rows.seq) if rows.seq else np.empty(0, dtype=np.int64)
        total = seq.shape[0]

        # One row per plant (the usual micro-batch of single Samples spread over a fleet):
        # sorted by plant, each row's only predecessor is its plant's watermark, and the
        # general bookkeeping below (≈ 25 numpy calls, a fifth of a small micro-batch's fixed
        # cost) has nothing to find.
        one_each = False
        if total == len(rows.counts):
            order = np.argsort(slots, kind="stable")
            by_slot = slots[order]
            one_each = not bool((by_slot[1:] == by_slot[:-1]).any())
        if one_each:
            slots, seq = by_slot, seq[order]
            prev_applied = group.last_seq[slots]
            applied = seq > prev_applied
        else:
            # Each plant's rows in arrival order (messages decoded by different paths are
            # collected out of order; the arrival key, message index · stride + row, restores
            # it).
            if bool((message_slots[1:] > message_slots[:-1]).all()):
                # One message a plant, in slot order (a micro-batch of SampleBatches, as the
                # devices sent them): sorted already (a lexsort of 33,300 rows is ≈ 2 ms).
                order = np.arange(total)
            else:
                within = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
                arrival = np.repeat(np.asarray(rows.arrival, dtype=np.int64) * _ARRIVAL_STRIDE,
                                    counts) + within
                order = np.lexsort((arrival, slots))
            slots, seq = slots[order], seq[order]
            starts = np.ones(total, dtype=bool)
            starts[1:] = slots[1:] != slots[:-1]
            previous = np.empty(total, dtype=np.int64)
            previous[starts] = group.last_seq[slots[starts]]
            previous[~starts] = seq[:-1][~starts[1:]]
            if bool((seq[~starts] > previous[~starts]).all()):
                # Rows at or below the watermark form a prefix of each plant's run.
                applied = seq > group.last_seq[slots]
            else:
                applied = self._sequential_mask(slots, seq, group.last_seq)
            # Gaps, against the previous applied row of the same plant (or the watermark).
            prev_applied = self._previous_applied(slots, seq, applied, group.last_seq)
        jump = np.where(applied & (prev_applied != NO_SEQ), seq - prev_applied - 1, 0)
        # Plants with a jump, or with samples held, go through their reorder buffer (one
        # Python loop per such plant); all the others keep the vectorised rule above.
        slow: np.ndarray | None = None
        if self.reorder_window > 0.0 and (group.holding or expiring or jump.any()):
            picked = (jump > 0) & ~group.lost[slots]
            if group.holding:
                picked |= group.holds[slots]
            slow = np.unique(np.concatenate([slots[picked],
                                             np.asarray(expiring, dtype=np.int64)]))
            if slow.size:
                in_slow = np.isin(slots, slow)
                applied &= ~in_slow
                jump[in_slow] = 0
                dup = ~applied & ~in_slow
            else:
                slow = None
        if slow is None:
            dup = ~applied
        n_dup = int(dup.sum())
        if n_dup:
            np.add.at(group.duplicates, slots[dup], 1)
            result.duplicates += n_dup
            group.dirty[slots[dup]] = True  # the counters changed: the store must learn it
        if jump.any():
            np.add.at(group.gaps, slots, jump)
            result.gaps += int(jump.sum())
            for row in np.flatnonzero(jump > 0).tolist():
                self._reject_gap(group.plants[int(slots[row])], int(seq[row]), int(jump[row]),
                                 now, result.out)
            group.dirty[slots[jump > 0]] = True

        keep = np.flatnonzero(applied)
        group.lost[slots[keep]] = False  # (their jump, if any, was counted just above)
        # (Samples released from reorder buffers are appended to `rows` as new columns.)
        more = None if slow is None else self._reorder(group, rows, slow, slots, seq, order,
                                                       now, everything, result)
        # What to step, each plant's rows together and in order: `source` is each row's
        # index in the concatenated columns.
        slots, source, seq = slots[keep], order[keep], seq[keep]
        if more is not None:
            slots, source, seq = (np.concatenate([slots, more[0]]),
                                  np.concatenate([source, more[1]]),
                                  np.concatenate([seq, more[2]]))
            one_each = False
        if slots.size == 0:
            return
        # Each plant's rows in one run, all runs in one bank call; every column is gathered
        # once, through `source`. When each message is a whole run of a plant of its own
        # (the usual micro-batch of SampleBatches: all rows applied, one message a plant),
        # the messages concatenated in slot order are that gather, in one copy instead of
        # two (≈ 40 ns a (2, 6) row with Ψ); when they were decoded as one block already in
        # that order, the block is the gather, without a copy.
        runs, parts = _runs(slots, one_each)
        in_order = more is None and slots.shape[0] == total and bool(
            (source[1:] > source[:-1]).all())  # every row, none moved: `source` is 0, 1, …
        message_order: list[int] | None = None
        if (more is None and slots.shape[0] == total
                and len(rows.seq) == len(rows.counts) == runs.shape[0] - 1):
            message_order = np.argsort(message_slots).tolist()

        def gather(columns: list[np.ndarray]) -> np.ndarray:
            if len(columns) == 1:  # (one block of decoded messages: no concatenation)
                only = columns[0]
                # Only an array of ours as it is: a message decoded alone is read-only (its
                # bytes'), and a read-only array is another type to the compiled kernels —
                # one more compilation, seconds long, in the middle of ingest.
                return only if in_order and only.flags.writeable else only[source]
            if message_order is not None:
                return np.concatenate([columns[i] for i in message_order])
            return np.concatenate(columns)[source]

        t = gather(rows.t)
        Y = gather(rows.y).reshape(-1, n)
        Psi = self._psi(group, rows, slots, Y, source.shape[0], gather)
        self._first_measurements(group, slots, Y)
        # (every array built here, in the checked forms: the bank's checks are skipped)
        step = group.bank.step_runs_unchecked(slots, Y, Psi, runs, parts)
        for row, error in step.row_errors.items():
            self._refused_step(group.plants[int(slots[row])], error, int(seq[row]), result,
                               now)
        ok_rows = np.flatnonzero(step.ok)
        done = slots[ok_rows]
        # The last applied row of each plant carries what to publish and remember.
        last = _last_of_each(ok_rows, done, one_each)
        s_last = slots[last]
        group.x_hat[s_last] = step.x_hat[last]
        group.posterior[s_last] = True
        group.theta[s_last] = step.theta_hat[last]
        group.theta_std[s_last] = step.theta_std[last]
        group.innovation[s_last] = step.innovation[last]
        group.nis[s_last] = step.nis[last]
        group.t[s_last] = t[last]
        group.last_seq[s_last] = seq[last]
        self._schedule(group, slots, seq, t, ok_rows, step, now, result.out, one_each)
        np.add.at(group.applied, done, 1)
        group.dirty[done] = True
        result.applied += int(done.shape[0])
        # Last, once the samples are fully booked: detection only adds to what is published.
        for event in group.drift.update_unchecked(
                group.bank, slots, step, seq.astype(np.float64), t, Y,
                None if parts is None else runs[parts]):
            self._alert(group.plants[event.slot], event, result.out)

    def _refused_step(self, plant: Plant, error: InvalidArgumentError | NumericalError,
                      seq: int, result: IngestResult, now: float) -> None:
        """A sample the kernel refused (its plant unchanged): counted and reported."""
        result.rejected += 1
        code: ErrorCode = "numerical" if isinstance(error, NumericalError) else "not_finite"
        self._reject(plant, plant.plant_id, ErrorReport(
            code=code, plant_id=plant.plant_id, message=str(error)[:4000], seq=seq,
            field=getattr(error, "argument", None), expected=getattr(error, "expected", None),
            received=(getattr(error, "received", None) or "")[:4000] or None,
        ), now, result.out)

    def _apply_singles(self, group: _Group, rows: _Rows, result: IngestResult,
                       now: float) -> bool:
        """`_apply` of a micro-batch of single samples, at most one per plant, each its
        plant's next seq, in one compiled call (`service._singles`: the same rules, one call
        instead of ≈ 100 small numpy ones). False, with nothing changed, for any other
        micro-batch: the general path of `_apply` is then the one to take."""
        K = len(rows.slots)
        if K >= PARALLEL_MIN_ROWS or group.holding or sum(
                part.shape[0] for part in rows.seq) != K:
            return False
        n, p = group.n, group.p

        def whole(columns: list[np.ndarray]) -> np.ndarray:  # each row is a message
            return _plain(columns[0] if len(columns) == 1 else np.concatenate(columns))

        slots = np.asarray(rows.slots, dtype=np.int64)
        seq, t, Y = whole(rows.seq), whole(rows.t), whole(rows.y).reshape(K, n)
        Psi = _plain(self._psi(group, rows, slots, Y, K, whole))
        bank, drift = group.bank, group.drift
        arrays = bank.kernel_arrays()
        drift_states, drift_configs = drift.kernel_arrays()
        order = np.empty(K, dtype=np.int64)
        outs = np.empty((K, arrays.stream_columns.shape[0]))
        status = np.empty(K, dtype=np.int64)
        publish = np.empty(K, dtype=np.int64)
        events = np.empty(K, dtype=np.int64)
        stats = np.empty(K)
        scores = np.empty((K, p))
        outcome = step_singles(
            n, p, slots, seq, t, Y, Psi, group.last_seq, group.awaiting_x0, group.lost,
            group.applied, group.every, group.min_interval, group.last_publish, group.x_hat,
            group.posterior, group.theta, group.theta_std, group.innovation, group.nis,
            group.t, group.dirty, arrays.offsets, arrays.states, arrays.configs,
            arrays.stream_columns, arrays.scratch, arrays.stream_starts, drift_states,
            drift_configs, float(now), order, outs, status, publish, events, stats, scores)
        if outcome == REFUSED:
            return False
        count, any_event, refused = outcome
        row_slots, seq, t = slots[order], seq[order], t[order]
        result.applied += K - refused
        ok = status == STATUS_OK
        if refused:
            for i in np.flatnonzero(~ok).tolist():
                r = int(order[i])
                error = status_error(int(status[i]), Y[r], Psi[r], f"Y[{i}]", f"Psi[{i}]")
                self._refused_step(group.plants[int(row_slots[i])], error, int(seq[i]),
                                   result, now)
        if count:
            due = publish[:count]
            self._emit_updates(group, row_slots[due], seq[due], t[due],
                               bank.stream_views(outs[due]), result.out)
        if any_event:
            step = bank.stream_views(outs)
            for event in drift.report(bank, row_slots, events, scores, ok, step["theta_hat"],
                                      step["x_hat"], seq.astype(np.float64), t, Y[order]):
                self._alert(group.plants[event.slot], event, result.out)
        return True

    def _alert(self, plant: Plant, event: DriftEvent, out: Outgoing) -> None:
        """A detector event as the DriftAlert to publish and keep (PROTOCOL.md DriftAlert)."""
        lib = plant.spec.library
        names = lib.qualified_names if lib is not None else tuple(
            f"theta[{i}]" for i in range(plant.spec.p))
        changed = set(event.changed.tolist())
        big = np.finfo(np.float64).max
        changes = [TermChange(term=names[j], index=j, before=float(event.theta_before[j]),
                              now=float(event.theta_now[j]),
                              delta_sigma=float(np.clip(event.delta_sigma[j], -big, big)))
                   for j in event.order.tolist() if j in changed]
        if event.kind == "alarm" or plant.open_alert is None:
            plant.open_alert = f"{plant.plant_id}/{plant.epoch}/{event.seq}"
        alert = DriftAlert(
            alert_id=plant.open_alert, plant_id=plant.plant_id, epoch=plant.epoch,
            seq=event.seq, t=event.t, change_seq=max(event.change_seq, 0),
            change_t=event.change_t, detector=event.detector, statistic=event.statistic,
            threshold=event.threshold, theta_before=event.theta_before,
            theta_now=event.theta_now, changes=changes, action=event.action,
            cleared=event.kind == "cleared")
        if alert.cleared:
            plant.open_alert = None
        plant.alerts = (*plant.alerts[-(ALERT_HISTORY - 1):], alert)
        plant.alert_count += 1
        self.dirty.add(plant.plant_id)
        out.alerts.append((plant.plant_id, plant.format, codec.encode(alert, plant.format)))

    def _psi(self, group: _Group, rows: _Rows, slots: np.ndarray, Y: np.ndarray, m: int,
             gather: Callable[[list[np.ndarray]], np.ndarray]) -> np.ndarray:
        """Ψ of the m rows `gather` picks from the columns' parts: the device's where it sent
        one, the plant's library's (`_library_psi`) for the others. When every device sent Ψ
        (the usual micro-batch) that is all: no library pass, no inputs gathered."""
        n, p = group.n, group.p
        if all(part is not None for part in rows.psi):
            return gather(cast("list[np.ndarray]", rows.psi)).reshape(m, n, p)
        if all(part is None for part in rows.psi):
            Psi, known = np.empty((m, n, p)), np.zeros(m, dtype=bool)
        else:
            sizes = [int(seq.shape[0]) for seq in rows.seq]
            Psi = gather([part if part is not None else np.zeros((k, n, p))
                          for part, k in zip(rows.psi, sizes, strict=True)]).reshape(m, n, p)
            known = gather([np.full(k, part is not None)
                            for part, k in zip(rows.psi, sizes, strict=True)])
        self._library_psi(group, slots, Y, self._inputs(rows, gather), Psi, known)
        return Psi

    @staticmethod
    def _inputs(rows: _Rows, gather: Callable[[list[np.ndarray]], np.ndarray]
                ) -> np.ndarray | None:
        """u of the rows `gather` picks, zeros where a device sent none; None if none did."""
        if all(part is None for part in rows.u):
            return None
        width = next(part.shape[1] for part in rows.u if part is not None)
        return gather([
            part if part is not None else np.zeros((int(seq.shape[0]), width))
            for part, seq in zip(rows.u, rows.seq, strict=True)
        ])

    # --- reordering -------------------------------------------------------------------------

    @property
    def next_deadline(self) -> float:
        """When `expire` has something to do at the earliest (inf: nothing is held). May be
        early, never late."""
        return self._due[0].deadline if self._due else math.inf

    def held(self, plant_id: str) -> int:
        """How many samples of the plant its reorder buffer holds."""
        buf = self.get(plant_id).reorder
        return 0 if buf is None else len(buf.rows)

    def expire(self, now: float, *, everything: bool = False) -> IngestResult:
        """Give up the holes that have been waited for long enough: for each plant whose
        oldest held sample arrived ``reorder_window_s`` or more before `now`, its lowest hole
        is counted as a gap (and reported), the samples after it are applied, and so on
        while the next hole's wait is over too. The caller runs it whenever `now` reaches
        `next_deadline`, whether samples arrive or not. `everything`: give up every hole of
        every plant now (when no more samples can arrive, e.g. at shutdown)."""
        result = IngestResult()
        chosen: list[Plant] = []
        if everything:
            self._due.clear()
            for plant in self.plants.values():
                if plant.reorder is not None:
                    plant.reorder.pushed = None
                    if plant.reorder.rows:
                        chosen.append(plant)
                    else:
                        plant.reorder = None
        else:
            due = self._due
            while due and due[0].deadline <= now:
                entry = heapq.heappop(due)
                plant, buf = entry.plant, entry.buf
                if plant.reorder is not buf or buf.pushed != entry.deadline:
                    continue  # stale: the plant was removed, or this entry was replaced
                buf.pushed = None
                if not buf.rows:  # the hole filled in time: the buffer goes
                    plant.reorder = None
                    continue
                actual = buf.oldest_arrival() + self.reorder_window
                if actual <= now:
                    chosen.append(plant)
                else:  # the samples that set this deadline have left: wait for the rest
                    self._push_due(plant, buf, actual)
        by_group: dict[int, tuple[_Group, list[int]]] = {}
        for plant in chosen:
            by_group.setdefault(id(plant.group), (plant.group, []))[1].append(plant.slot)
        for group, slots in by_group.values():
            self._apply(group, _Rows(), result, now, expiring=slots, everything=everything)
        return result

    def _push_due(self, plant: Plant, buf: _Reorder, deadline: float) -> None:
        buf.pushed = deadline
        heapq.heappush(self._due, _Due(deadline, next(self._tie), plant, buf))

    def _discard_held(self, plant: Plant) -> None:
        """Forget what the plant holds (it is being removed or replaced)."""
        buf = plant.reorder
        if buf is None:
            return
        plant.reorder = None
        self.held_samples -= len(buf.rows)
        self.held_bytes -= sum(held.nbytes for held in buf.rows.values())
        if buf.rows:
            plant.group.holds[plant.slot] = False
            plant.group.holding -= 1
            self.holding -= 1

    def _reorder(self, group: _Group, rows: _Rows, slow: np.ndarray, slots: np.ndarray,
                 seq: np.ndarray, order: np.ndarray, now: float, everything: bool,
                 result: IngestResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The plants `slow` through their reorder buffers. `slots` and `seq` are this
        batch's rows sorted by plant and arrival, `order` their columns. Returns what to step
        as (slots, columns, seq), each plant's rows together and in seq order; the samples
        released from buffers are appended to `rows` as new columns."""
        bounds = np.cumsum([0, *(int(part.shape[0]) for part in rows.seq)])
        released: list[_Held] = []
        out_slots: list[int] = []
        out_cols: list[int] = []
        out_seq: list[int] = []
        lo = np.searchsorted(slots, slow, "left").tolist()
        hi = np.searchsorted(slots, slow, "right").tolist()
        for slot, a, b in zip(slow.tolist(), lo, hi, strict=True):
            plant = group.plants[slot]
            for s, item in self._plan(plant, seq[a:b].tolist(), order[a:b].tolist(), rows,
                                      bounds, now, everything, result):
                out_slots.append(slot)
                out_seq.append(s)
                if isinstance(item, _Held):
                    out_cols.append(-1 - len(released))  # a placeholder, resolved below
                    released.append(item)
                else:
                    out_cols.append(item)
        cols = np.asarray(out_cols, dtype=np.int64)
        if released:
            placeholders = cols < 0
            where = self._append_held(rows, released)
            cols[placeholders] = int(bounds[-1]) + where[-1 - cols[placeholders]]
        return np.asarray(out_slots, dtype=np.int64), cols, np.asarray(out_seq, dtype=np.int64)

    def _plan(self, plant: Plant, seqs: list[int], cols: list[int], rows: _Rows,
              bounds: np.ndarray, now: float, everything: bool, result: IngestResult
              ) -> list[tuple[int, int | _Held]]:
        """One plant's rows of this batch (`seqs` in arrival order, `cols` their columns)
        through its reorder buffer. Returns what to apply, in seq order: (seq, a column of
        this batch or a released `_Held`). Counts duplicates and gaps (and reports each gap)."""
        group, slot = plant.group, plant.slot
        high = int(group.last_seq[slot])  # the watermark once `out` is applied
        buf = plant.reorder if plant.reorder is not None else _Reorder()
        was_holding = bool(buf.rows)
        out: list[tuple[int, int | _Held]] = []
        dups = gaps = reordered = 0

        def release() -> None:  # the held samples that follow `high` without a hole
            nonlocal high, reordered
            heap = buf.heap
            while heap and heap[0] == high + 1:
                held = buf.pop_lowest()
                self.held_samples -= 1
                self.held_bytes -= held.nbytes
                high = held.seq
                out.append((high, held))
                reordered += 1

        def give_up() -> None:  # the hole below the lowest held sample: a gap
            nonlocal high, gaps, reordered
            held = buf.pop_lowest()
            self.held_samples -= 1
            self.held_bytes -= held.nbytes
            missing = held.seq - high - 1
            gaps += missing
            self._reject_gap(plant, held.seq, missing, now, result.out)
            high = held.seq
            out.append((high, held))
            reordered += 1
            release()

        for s, col in zip(seqs, cols, strict=True):
            while True:
                if s <= high or s in buf.rows:
                    dups += 1
                    break
                if high == NO_SEQ or s == high + 1:
                    out.append((s, col))
                    high = s
                    release()
                    break
                held = self._held_row(rows, bounds, group.n, group.p, s, col, now)
                if (len(buf.rows) < self.reorder_max_samples
                        and self.held_bytes + held.nbytes <= self.reorder_max_bytes):
                    buf.add(held)
                    self.held_samples += 1
                    self.held_bytes += held.nbytes
                    break
                if buf.rows:  # no room: give up this plant's lowest hole, then look again
                    give_up()
                    continue
                missing = s - high - 1  # no room even for one: applied at once, as a gap
                gaps += missing
                self._reject_gap(plant, s, missing, now, result.out)
                out.append((s, col))
                high = s
                break
        window = self.reorder_window
        while buf.rows and (everything or buf.oldest_arrival() + window <= now):
            give_up()

        if dups:
            group.duplicates[slot] += dups
            result.duplicates += dups
        if gaps:
            group.gaps[slot] += gaps
            result.gaps += gaps
        if dups or gaps:
            group.dirty[slot] = True
        result.reordered += reordered
        if buf.rows:
            if not was_holding:
                plant.reorder = buf  # (or it was already: an empty one with an entry pending)
                group.holds[slot] = True
                group.holding += 1
                self.holding += 1
                if now >= plant.repair_after:  # worth asking the device's cache directly
                    result.holes.append(plant.plant_id)
                    plant.repair_after = now + window
            if buf.pushed is None:
                self._push_due(plant, buf, buf.oldest_arrival() + window)
        elif was_holding:
            group.holds[slot] = False
            group.holding -= 1
            self.holding -= 1
            if buf.pushed is None:
                plant.reorder = None
            # (else it stays until its pending deadline comes up, for a new hole to reuse)
        return out

    @staticmethod
    def _held_row(rows: _Rows, bounds: np.ndarray, n: int, p: int, seq: int, col: int,
                  now: float) -> _Held:
        """Column `col` of `rows` as a `_Held` (copies: the batch's arrays are not kept)."""
        part = int(np.searchsorted(bounds, col, "right")) - 1
        at = col - int(bounds[part])
        u_part, psi_part = rows.u[part], rows.psi[part]
        y = np.array(rows.y[part].reshape(-1, n)[at])
        u = None if u_part is None else np.array(u_part[at])
        psi = None if psi_part is None else np.array(psi_part.reshape(-1, n, p)[at])
        values = 1 + y.size + (0 if u is None else u.size) + (0 if psi is None else psi.size)
        return _Held(seq, float(rows.t[part][at]), y, u, psi, now,
                     8 * values + HELD_OVERHEAD_BYTES)

    @staticmethod
    def _append_held(rows: _Rows, released: list[_Held]) -> np.ndarray:
        """Append released samples to `rows` as columns, one part per kind (with or without
        u, Ψ); returns each one's column, counted from the first appended."""
        kinds: dict[tuple[bool, bool], list[int]] = {}
        for i, held in enumerate(released):
            kinds.setdefault((held.u is not None, held.psi is not None), []).append(i)
        where = np.empty(len(released), dtype=np.int64)
        offset = 0
        for (has_u, has_psi), members in kinds.items():
            part = [released[i] for i in members]
            rows.seq.append(np.array([held.seq for held in part], dtype=np.int64))
            rows.t.append(np.array([held.t for held in part]))
            rows.y.append(np.stack([held.y for held in part]))
            rows.u.append(np.stack([cast("np.ndarray", held.u) for held in part])
                          if has_u else None)
            rows.psi.append(np.stack([cast("np.ndarray", held.psi) for held in part])
                            if has_psi else None)
            where[members] = offset + np.arange(len(members))
            offset += len(members)
        return where

    @staticmethod
    def _sequential_mask(slots: np.ndarray, seq: np.ndarray, watermark: np.ndarray
                         ) -> np.ndarray:
        """Rows applied under the sequential rule, for runs that are not increasing."""
        applied = np.zeros(seq.shape[0], dtype=bool)
        high: dict[int, int] = {}
        for i, (slot, s) in enumerate(zip(slots.tolist(), seq.tolist(), strict=True)):
            top = high.get(slot, int(watermark[slot]))
            if s > top:
                applied[i] = True
                high[slot] = s
        return applied

    @staticmethod
    def _previous_applied(slots: np.ndarray, seq: np.ndarray, applied: np.ndarray,
                          watermark: np.ndarray) -> np.ndarray:
        """For each row, the seq of the previous applied row of its plant (or the watermark)."""
        prev: np.ndarray = watermark[slots].copy()
        idx = np.flatnonzero(applied)
        if idx.size > 1:
            same = slots[idx[1:]] == slots[idx[:-1]]
            prev[idx[1:][same]] = seq[idx[:-1][same]]
        return prev

    def _reject_gap(self, plant: Plant, first: int, missing: int, now: float,
                    out: Outgoing) -> None:
        # (built only if it goes out: under overload nearly every applied sample has a gap)
        self._reject(plant, plant.plant_id, lambda: ErrorReport(
            code="gap", plant_id=plant.plant_id, seq=first, field="seq",
            message=f"{missing} sample(s) missing before seq {first}; applied from there",
            expected="consecutive sequence numbers", received=f"seq {first}",
        ), now, out)
        plant.rejected -= 1  # a gap is reported, not a rejected sample

    def _library_psi(self, group: _Group, slots: np.ndarray, Y: np.ndarray,
                     U: np.ndarray | None, Psi: np.ndarray, psi_known: np.ndarray) -> None:
        gids = group.psi_group[slots]
        need = (gids >= 0) & ~psi_known
        if not need.any():
            return
        for gid in np.unique(gids[need]).tolist():
            rows = np.flatnonzero(need & (gids == gid))
            library, dt = self._psi_libs[gid]
            U_rows = None if U is None or library.n_inputs == 0 else U[rows]
            Psi[rows] = library.psi_batch(Y[rows], U_rows, dt=dt)

    def _first_measurements(self, group: _Group, slots: np.ndarray, Y: np.ndarray) -> None:
        """x0 = the first measurement for plants whose spec leaves x0 open."""
        waiting = group.awaiting_x0[slots]
        if not waiting.any():
            return
        rows = np.flatnonzero(waiting)
        rows = rows[np.isfinite(Y[rows]).all(axis=1)]  # a bad row is refused by the step
        # The first row of each plant (each plant's rows are in order).
        first_slots, first = np.unique(slots[rows], return_index=True)
        group.bank.start_from(first_slots, Y[rows[first]])
        group.awaiting_x0[first_slots] = False

    def _schedule(self, group: _Group, slots: np.ndarray, seq: np.ndarray, t: np.ndarray,
                  ok_rows: np.ndarray, step: StreamStepResult, now: float, out: Outgoing,
                  one_each: bool = False) -> None:
        """ParamUpdates for this micro-batch's applied rows (`ok_rows`; each plant's in order;
        `one_each`: at most one row per plant, in increasing slot order).

        A row is due when it is its plant's k-th, 2k-th, … applied sample (k =
        ``publish.every``); the update describes exactly that sample. With a rate limit
        (``max_rate_hz``) a plant publishes at most one update per micro-batch — its last due
        row — and only if 1/max_rate_hz has passed since its previous one; a held-back update
        is not sent later (the next due one supersedes it).
        """
        if ok_rows.size == 0:
            return
        row_slots = slots[ok_rows]
        if one_each:  # each row is its plant's only one: the next applied sample
            due = (group.applied[row_slots] + 1) % group.every[row_slots] == 0
            if not due.any():
                return
            rows = ok_rows[due]
        else:
            # Each plant's rows in seq order, plants in slot order: as `_apply` sorts them,
            # unless released reorder-buffer rows follow (rows of other plants, at the end).
            by_plant: np.ndarray | None = None
            sorted_slots = row_slots
            if bool((row_slots[1:] < row_slots[:-1]).any()):
                by_plant = np.argsort(row_slots, kind="stable")
                sorted_slots = row_slots[by_plant]
            first = np.ones(sorted_slots.shape[0], dtype=bool)
            first[1:] = sorted_slots[1:] != sorted_slots[:-1]
            position = np.arange(sorted_slots.shape[0])
            rank = position - np.maximum.accumulate(np.where(first, position, 0))
            count = group.applied[sorted_slots] + rank + 1
            due = count % group.every[sorted_slots] == 0
            if not due.any():
                return
            rows = ok_rows[due] if by_plant is None else ok_rows[by_plant[due]]
        limited = group.min_interval[slots[rows]] > 0.0
        if limited.any():
            keep = ~limited
            lim_rows = rows[limited]
            lim_slots = slots[lim_rows]
            # The last due row of each rate-limited plant, if its interval has passed.
            last = _last_of_each(lim_rows, lim_slots, one_each)
            last = last[now - group.last_publish[slots[last]] >= group.min_interval[slots[last]]]
            rows = np.concatenate([rows[keep], last])
        if rows.size == 0:
            return
        group.last_publish[slots[rows]] = now
        self._emit_updates(group, slots[rows], seq[rows], t[rows], {
            name: getattr(step, name)[rows]
            for name in ("theta_hat", "theta_std", "x_hat", "innovation", "nis")}, out)

    @staticmethod
    def _emit_updates(group: _Group, slots: np.ndarray, seq: np.ndarray, t: np.ndarray,
                      step: dict[str, np.ndarray], out: Outgoing) -> None:
        """The ParamUpdates of these rows (plant `slots[i]`, sample `seq[i]` at `t[i]`, the
        step's outputs `step[name][i]`), each in its plant's format, into `out`."""
        plants = [group.plants[slot] for slot in slots.tolist()]
        ids = [plant.plant_id for plant in plants]
        epochs = [plant.epoch for plant in plants]
        payloads = codec.encode_param_updates(
            ids, epochs, seq, t, step["theta_hat"], step["theta_std"], step["x_hat"],
            step["innovation"], step["nis"])
        for plant, payload in zip(plants, payloads, strict=True):
            if plant.format == "msgpack":
                out.params.append((plant.plant_id, "msgpack", payload))
            else:  # rare: a JSON device's update is re-encoded through the model
                update = codec.decode(payload, codec.MSGPACK_ENCODING, ParamUpdate)
                out.params.append((plant.plant_id, plant.format,
                                   codec.encode(update, plant.format)))
