"""`service._fleet.Fleet`: the protocol's ordering, error and publishing rules, without Zenoh.

The reference for every θ̂ is an offline `WyNDAObserver` built by hand from the spec (x0 = the
first applied measurement when ``spec.x0`` is None, θ0 = 0) and stepped over exactly the samples
the rules say are applied; the fleet must match it bit for bit (full snapshots compared as raw
bytes). Rules: docs/PROTOCOL.md "Ordering and sequence numbers" and "Errors".
"""

from __future__ import annotations

import itertools
import json
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from client.systems import get_system
from schemas.codec import (
    JSON_ENCODING,
    MSGPACK_ENCODING,
    CanonicalBatches,
    Format,
    decode,
    encode,
)
from schemas.errors import InvalidArgumentError
from schemas.messages import (
    DriftAlert,
    DriftSettings,
    ErrorReport,
    ParamUpdate,
    PlantSpec,
    PublishSettings,
    Sample,
    SampleBatch,
)
from service import _fleet
from service._fleet import (
    Fleet,
    FleetFullError,
    IngestResult,
    SpecConflictError,
    UnknownPlantError,
)
from service._store import PlantRecord, Store
from service.engine import ObserverState, WyNDAObserver

Msg = tuple[str, bytes, str]
N_STATES, N_PARAMS, DT = 2, 6, 0.01
NAN_MARK = 1.2345678901234567  # a y/Ψ value whose raw bytes are patched into NaN


def psi_spec(every: int = 1_000_000, rate: float | None = None, **kw: Any) -> PlantSpec:
    """A device-Ψ plant (2, 6); by default it never publishes."""
    return PlantSpec(n_states=N_STATES, n_params=N_PARAMS, dt=DT,
                     publish=PublishSettings(every=every, max_rate_hz=rate), **kw)


@dataclass
class Stream:
    """One plant's data: row k is the sample with seq ``seq0 + k``."""

    plant_id: str
    Y: np.ndarray
    Psi: np.ndarray | None
    U: np.ndarray | None = None
    seq0: int = 0

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.Y.shape[0]) * DT + 0.5

    def seq(self, k: int) -> int:
        return self.seq0 + k

    def sample(self, k: int, fmt: Format = "msgpack", *, psi: bool = True) -> Msg:
        msg = Sample(seq=self.seq(k), t=float(self.t[k]), y=self.Y[k],
                     u=None if self.U is None else self.U[k],
                     psi=None if self.Psi is None or not psi else self.Psi[k])
        return self.plant_id, encode(msg, fmt), _encoding(fmt)

    def batch(self, a: int, b: int, fmt: Format = "msgpack") -> Msg:
        msg = SampleBatch(seq=[self.seq(k) for k in range(a, b)], t=self.t[a:b], y=self.Y[a:b],
                          u=None if self.U is None else self.U[a:b],
                          psi=None if self.Psi is None else self.Psi[a:b])
        return self.plant_id, encode(msg, fmt), _encoding(fmt)


def _encoding(fmt: Format) -> str:
    return MSGPACK_ENCODING if fmt == "msgpack" else JSON_ENCODING


def device_stream(plant_id: str, seed: int, n_samples: int = 30, seq0: int = 0) -> Stream:
    """y ~ N(0, 1), Ψ ~ 0.01·N(0, 1), seeded."""
    rng = np.random.default_rng(seed)
    return Stream(plant_id, rng.normal(size=(n_samples, N_STATES)),
                  0.01 * rng.normal(size=(n_samples, N_STATES, N_PARAMS)), seq0=seq0)


def offline(spec: PlantSpec, Y: np.ndarray, Psi: np.ndarray) -> tuple[WyNDAObserver,
                                                                       list[ObserverState]]:
    """The hand-built reference observer stepped over rows (Y, Psi), and its states."""
    x0 = spec.x0 if spec.x0 is not None else Y[0]
    obs = WyNDAObserver(spec.n, spec.p, spec.lambda_x, spec.lambda_theta, spec.matrix("P_x0"),
                        spec.matrix("P_theta0"), spec.matrix("R_x"), spec.matrix("R_theta"),
                        x0, np.zeros(spec.p))
    return obs, [obs.step(Y[k], Psi[k]) for k in range(Y.shape[0])]


def raw(a: Any) -> Any:
    if isinstance(a, np.ndarray):
        return a.dtype.str, a.shape, np.ascontiguousarray(a).tobytes()
    return a


def snap(obs: WyNDAObserver) -> dict[str, Any]:
    """An observer's full state, arrays as raw bytes: equal means bit-identical."""
    return {key: raw(value) for key, value in obs.snapshot().items()}


def assert_matches(fleet: Fleet, plant_id: str, reference: WyNDAObserver) -> None:
    """The fleet's plant is bit-identical to `reference` (state and the model's θ̂)."""
    assert snap(fleet.observer(plant_id)) == snap(reference)
    assert raw(fleet.model(plant_id).theta) == raw(reference.theta_hat)


def reports(result: IngestResult, plant_id: str | None = None) -> list[ErrorReport]:
    """The ErrorReports queued by one ingest (optionally for one plant)."""
    return [item[-1] for item in result.out.errors if plant_id is None or item[0] == plant_id]


def updates(result: IngestResult, plant_id: str | None = None) -> list[ParamUpdate]:
    """The ParamUpdates queued by one ingest, decoded (optionally for one plant)."""
    return [decode(item[-1], MSGPACK_ENCODING, ParamUpdate) for item in result.out.params
            if plant_id is None or item[0] == plant_id]


def interleave(streams: Sequence[Stream], ks: Iterable[int], fmt: Format = "msgpack"
               ) -> list[Msg]:
    """Samples k of every stream, round-robin (each plant's samples in order)."""
    return [s.sample(k, fmt) for k in ks for s in streams]


def nan_sample(stream: Stream, k: int, where: str) -> Msg:
    """Sample k of `stream` with a NaN in y or Ψ (encoded, then the raw float patched)."""
    Y = stream.Y.copy()
    Psi = None if stream.Psi is None else stream.Psi.copy()
    if where == "y":
        Y[k, 1] = NAN_MARK
    else:
        assert Psi is not None
        Psi[k, 1, 2] = NAN_MARK
    _, payload, encoding = Stream(stream.plant_id, Y, Psi, stream.U, stream.seq0).sample(k)
    mark = struct.pack("<d", NAN_MARK)
    assert payload.count(mark) == 1
    return stream.plant_id, payload.replace(mark, struct.pack("<d", float("nan"))), encoding


def fleet_with(streams: Sequence[Stream], spec: PlantSpec, **kw: Any) -> Fleet:
    fleet = Fleet(**kw)
    for s in streams:
        assert fleet.register(s.plant_id, spec).created
    return fleet


# --------------------------------------------------------------------------- applying


def test_many_plants_one_ingest_match_offline() -> None:
    """Many plants interleaved in one micro-batch: each matches its offline observer."""
    spec = psi_spec()
    streams = [device_stream(f"dev-{i}", seed=i, seq0=10 * i) for i in range(12)]
    fleet = fleet_with(streams, spec)
    result = fleet.ingest(interleave(streams, range(30)), now=0.0)
    assert (result.received, result.applied, result.rejected, result.duplicates,
            result.gaps) == (360, 360, 0, 0, 0)
    for s in streams:
        assert s.Psi is not None
        reference, _ = offline(spec, s.Y, s.Psi)
        assert_matches(fleet, s.plant_id, reference)
        model = fleet.model(s.plant_id)
        assert (model.last_seq, model.samples_applied) == (s.seq(29), 30)


@pytest.mark.parametrize("parts", [2, 3])
def test_large_micro_batch_split_over_cores_is_bit_identical(
        parts: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """A micro-batch of at least PARALLEL_MIN_ROWS rows is stepped (and watched for drift)
    in groups of plants run concurrently: every plant, every ParamUpdate and every detector
    equal the serial run and the offline observer, bit for bit."""
    spec = psi_spec(every=7)
    streams = [device_stream(f"big-{i}", seed=300 + i, n_samples=40 + i % 5) for i in range(61)]
    messages = [s.batch(a, min(a + 20, s.Y.shape[0])) for a in range(0, 45, 20)
                for s in streams if a < s.Y.shape[0]]
    assert sum(s.Y.shape[0] for s in streams) >= _fleet.PARALLEL_MIN_ROWS
    runs = {}
    for label, count in (("serial", 1), ("parts", parts)):
        monkeypatch.setattr(_fleet, "PARTS", count)
        fleet = fleet_with(streams, spec)
        result = fleet.ingest(messages, now=0.0)
        assert result.applied == sum(s.Y.shape[0] for s in streams)
        runs[label] = (fleet, sorted((u.plant_id, u.seq, raw(u.theta), raw(u.x_hat))
                                     for u in updates(result)))
    (serial, serial_updates), (split, split_updates) = runs["serial"], runs["parts"]
    assert split_updates
    assert split_updates == serial_updates
    for s in streams:
        assert s.Psi is not None
        reference, _ = offline(spec, s.Y, s.Psi)
        assert_matches(split, s.plant_id, reference)

    def detectors(fleet: Fleet) -> list[Any]:
        return [(r.plant_id, {k: raw(v) for k, v in r.drift["detector"].items()})
                for r in fleet.checkpoint().records()]
    assert detectors(split) == detectors(serial)


@pytest.mark.parametrize("rate", [None, 10.0])
def test_one_row_per_plant_matches_the_general_bookkeeping(
        rate: float | None, monkeypatch: pytest.MonkeyPatch) -> None:
    """A micro-batch with at most one row per plant (the usual one of single Samples) takes a
    shorter bookkeeping path; one more row for one plant sends the same rows through the
    general path. Next samples, a duplicate, a gap and a NaN, side by side: every plant's
    state, counters, ParamUpdates and reports are the same either way."""
    spec = psi_spec(every=3, rate=rate)
    streams = [device_stream(f"u{i}", seed=300 + i, n_samples=12) for i in range(15)]
    fast, general = fleet_with(streams, spec), fleet_with(streams, spec)
    for fleet in (fast, general):
        fleet.ingest(interleave(streams, range(5)), now=10.0)
    # per plant, by i % 5: its next sample, an old duplicate, a gap of 3, a NaN in y, the
    # last applied one again
    under_test = [[s.sample(5), s.sample(2), s.sample(8), nan_sample(s, 5, "y"), s.sample(4)]
                  [i % 5] for i, s in enumerate(streams)]
    extra = streams[0].sample(6)
    calls: list[int] = []
    general_rule = Fleet._previous_applied
    monkeypatch.setattr(Fleet, "_previous_applied", staticmethod(
        lambda *a: calls.append(1) or general_rule(*a)))
    results = [fast.ingest(under_test, now=20.0)]
    assert not calls  # one row per plant: the short path
    results.append(fast.ingest([extra], now=20.0))
    both = general.ingest([*under_test, extra], now=20.0)
    assert calls  # plant u0 twice: the general path

    def published(items: list[IngestResult]) -> list[tuple[str, bytes]]:
        return sorted((pid, payload) for r in items for pid, _, payload in r.out.params)

    def reported(items: list[IngestResult]) -> list[tuple[str, str, int | None]]:
        return sorted((pid, rep.code, rep.seq) for r in items for pid, _, rep in r.out.errors)

    assert published(results) == published([both])
    assert published([both])  # something was due
    assert reported(results) == reported([both])
    assert {code for _, code, _ in reported([both])} >= {"gap", "not_finite"}
    for field in ("applied", "duplicates", "gaps", "rejected", "received"):
        assert sum(getattr(r, field) for r in results) == getattr(both, field), field
    for s in streams:
        assert snap(fast.observer(s.plant_id)) == snap(general.observer(s.plant_id))
        assert encode(fast.model(s.plant_id), "msgpack") == encode(general.model(s.plant_id),
                                                                  "msgpack")


def test_one_batch_per_plant_matches_the_general_gather(monkeypatch: pytest.MonkeyPatch
                                                        ) -> None:
    """A micro-batch in which every message is a whole SampleBatch of a plant of its own
    (arrival order shuffled), decoded message by message, has its columns gathered message
    by message; one more message, an old batch of one of the plants (all duplicates), sends
    the same rows through the general gather. States, ParamUpdates and counters are the same
    either way, and equal to the samples ingested one message at a time."""
    spec = psi_spec(every=4)
    streams = [device_stream(f"b{i}", seed=400 + i, n_samples=30) for i in range(12)]
    whole, general, single = (fleet_with(streams, spec) for _ in range(3))
    for fleet in (whole, general, single):
        fleet.ingest([s.batch(0, 5) for s in streams], now=1.0)
    shuffled = [streams[i].batch(5, 5 + 3 + i % 7) for i in (7, 2, 11, 0, 5, 9, 1, 4, 10, 3,
                                                               8, 6)]
    gathers: list[bool] = []
    concatenate = np.concatenate

    def spy(parts: Any, *args: Any, **kw: Any) -> np.ndarray:
        gathers.append(isinstance(parts, list) and len(parts) == len(shuffled))
        return concatenate(parts, *args, **kw)

    # (batches of equal size would be decoded as a block: here each is decoded on its own)
    monkeypatch.setattr(_fleet.codec, "decode_canonical_batches", lambda payloads, _: (
        CanonicalBatches(np.zeros(len(payloads), dtype=bool), [])))
    monkeypatch.setattr(np, "concatenate", spy)
    fast = whole.ingest(shuffled, now=2.0)
    assert any(gathers)  # the message-by-message gather ran
    monkeypatch.undo()
    slow = general.ingest([*shuffled, streams[3].batch(1, 4)], now=2.0)
    assert slow.duplicates == 3
    one_by_one = [single.ingest([m], now=2.0) for m in shuffled]
    for field in ("applied", "gaps", "rejected"):
        assert getattr(fast, field) == getattr(slow, field) == sum(
            getattr(r, field) for r in one_by_one), field
    assert fast.received == slow.received - 3 == sum(r.received for r in one_by_one)
    assert sorted(fast.out.params) == sorted(slow.out.params) == sorted(
        item for r in one_by_one for item in r.out.params)
    assert fast.out.params
    for s in streams:
        assert snap(whole.observer(s.plant_id)) == snap(general.observer(s.plant_id)) == snap(
            single.observer(s.plant_id))


@pytest.mark.parametrize("arrival", ["slot order", "shuffled", "with a duplicate batch"])
def test_batches_decoded_as_a_block_match_one_message_at_a_time(
        arrival: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Equal-sized SampleBatches of our encoder's layout, one a plant, are decoded as one
    block (`decode_canonical_batches`); with the plants in slot order the block itself is
    what is stepped, without a sort or a gather. A malformed batch of the same size among
    them (NaN in y) is refused alone, as one by one. Whatever the arrival order, states,
    ParamUpdates, ErrorReports and counters equal those of the messages ingested one at a
    time."""
    spec = psi_spec(every=4)
    streams = [device_stream(f"k{i:02d}", seed=500 + i, n_samples=40) for i in range(12)]
    block, single = fleet_with(streams, spec), fleet_with(streams, spec)
    for fleet in (block, single):
        fleet.ingest([s.batch(0, 10) for s in streams], now=1.0)
    messages = [s.batch(10, 30) for s in streams]
    plant_id, payload, encoding = messages[4]
    value = struct.pack("<d", streams[4].Y[12, 1])
    assert payload.count(value) == 1
    messages[4] = (plant_id, payload.replace(value, struct.pack("<d", np.nan)), encoding)
    if arrival == "shuffled":
        messages = [messages[i] for i in (7, 2, 11, 0, 5, 9, 1, 4, 10, 3, 8, 6)]
    elif arrival == "with a duplicate batch":
        messages.append(streams[3].batch(0, 20))  # all applied before or just now: duplicates
    decoded: list[int] = []
    real = _fleet.codec.decode_canonical_batches

    def spy(payloads: Sequence[bytes], layout: Any) -> CanonicalBatches:
        found = real(payloads, layout)
        decoded.append(int(found.ok.sum()))
        return found

    sorts: list[int] = []
    lexsort = np.lexsort

    def counted(keys: Any, *args: Any, **kw: Any) -> np.ndarray:
        sorts.append(1)
        return lexsort(keys, *args, **kw)

    monkeypatch.setattr(_fleet.codec, "decode_canonical_batches", spy)
    monkeypatch.setattr(np, "lexsort", counted)
    together = block.ingest(messages, now=2.0)
    monkeypatch.undo()
    assert decoded == [11 if arrival != "with a duplicate batch" else 12]  # all but the NaN
    assert bool(sorts) == (arrival != "slot order")
    one_by_one = [single.ingest([m], now=2.0) for m in messages]
    for field in ("applied", "duplicates", "gaps", "rejected", "received"):
        assert getattr(together, field) == sum(getattr(r, field) for r in one_by_one), field
    assert together.rejected == 1
    assert sorted(together.out.params) == sorted(
        item for r in one_by_one for item in r.out.params)
    assert together.out.params
    assert sorted((pid, rep.code, rep.seq) for pid, _, rep in together.out.errors) == sorted(
        (pid, rep.code, rep.seq) for r in one_by_one for pid, _, rep in r.out.errors)
    for s in streams:
        assert snap(block.observer(s.plant_id)) == snap(single.observer(s.plant_id))
        assert encode(block.model(s.plant_id), "msgpack") == encode(
            single.model(s.plant_id), "msgpack")

def _deliver(form: str, streams: Sequence[Stream]) -> Fleet:
    """The same 24 samples per plant, delivered in one of several forms."""
    fleet = fleet_with(streams, psi_spec())
    if form == "one-ingest":
        fleet.ingest(interleave(streams, range(24)), now=0.0)
    elif form == "small-ingests":  # at most 3 messages per call: the per-message decoder
        messages = interleave(streams, range(24))
        for start in range(0, len(messages), 3):
            fleet.ingest(messages[start : start + 3], now=0.0)
    elif form in ("batches", "json-batches"):
        fmt: Format = "msgpack" if form == "batches" else "json"
        cuts = [0, 5, 12, 13, 24]
        fleet.ingest([s.batch(a, b, fmt) for s in streams
                      for a, b in itertools.pairwise(cuts)], now=0.0)
    elif form == "json":
        fleet.ingest(interleave(streams, range(10), "json"), now=0.0)
        fleet.ingest(interleave(streams, range(10, 24), "json"), now=0.0)
    elif form == "batches-then-samples":  # separate calls: no mixing within one call
        fleet.ingest([s.batch(0, 9) for s in streams], now=0.0)
        fleet.ingest(interleave(streams, range(9, 24)), now=0.0)
    else:  # pragma: no cover - a typo in the parameter list
        raise AssertionError(form)
    return fleet


FORMS = ["one-ingest", "small-ingests", "batches", "json-batches", "json",
         "batches-then-samples"]


def test_delivery_forms_are_bit_identical() -> None:
    """One big ingest, many small ones, SampleBatches, JSON: bit-identical to each other and
    to the offline observers."""
    streams = [device_stream(f"p{i}", seed=100 + i, n_samples=24) for i in range(9)]
    states = {}
    for form in FORMS:
        fleet = _deliver(form, streams)
        states[form] = {s.plant_id: snap(fleet.observer(s.plant_id)) for s in streams}
        for s in streams:
            assert s.Psi is not None
            reference, _ = offline(psi_spec(), s.Y, s.Psi)
            assert_matches(fleet, s.plant_id, reference)
            assert fleet.model(s.plant_id).samples_applied == 24
    first = states[FORMS[0]]
    assert all(states[form] == first for form in FORMS)


@pytest.mark.parametrize("case", ["msgpack-json-alternating", "batch-then-8-samples",
                                  "json-then-msgpack"])
def test_mixed_messages_in_one_ingest_keep_arrival_order(case: str) -> None:
    """Rows keep arrival order per plant whatever mix of encodings and Sample/SampleBatch
    one micro-batch holds ("batches and single samples may be mixed freely", rule 4)."""
    s = device_stream("mix", seed=5, n_samples=13)
    fleet = fleet_with([s], psi_spec())
    if case == "msgpack-json-alternating":
        messages = [s.sample(k, "msgpack" if k % 2 == 0 else "json") for k in range(13)]
    elif case == "batch-then-8-samples":
        messages = [s.batch(0, 5)] + [s.sample(k) for k in range(5, 13)]
    else:
        messages = [s.sample(0, "json")] + [s.sample(k) for k in range(1, 13)]
    result = fleet.ingest(messages, now=0.0)
    assert (result.applied, result.duplicates) == (13, 0)
    assert s.Psi is not None
    reference, _ = offline(psi_spec(), s.Y, s.Psi)
    assert_matches(fleet, "mix", reference)


def test_samples_of_one_plant_in_one_batch_apply_in_arrival_order() -> None:
    """K samples of a plant in one micro-batch are K rounds, in arrival order; plants with
    different K share the rounds. Control: another order gives a different θ̂."""
    spec = psi_spec()
    streams = [device_stream(f"r{i}", seed=30 + i, n_samples=1 + 3 * i) for i in range(10)]
    fleet = fleet_with(streams, spec)
    messages = [s.sample(k) for k in range(28) for s in streams if k < s.Y.shape[0]]
    assert fleet.ingest(messages, now=0.0).applied == sum(s.Y.shape[0] for s in streams)
    for s in streams:
        assert s.Psi is not None
        reference, _ = offline(spec, s.Y, s.Psi)
        assert_matches(fleet, s.plant_id, reference)
    last = streams[-1]
    assert last.Psi is not None
    swapped, _ = offline(spec, last.Y[[0, 2, 1, *range(3, 28)]],
                         last.Psi[[0, 2, 1, *range(3, 28)]])
    assert raw(swapped.theta_hat) != raw(fleet.model(last.plant_id).theta)


# --------------------------------------------------------------------------- duplicates, gaps


def _clean(spec: PlantSpec, s: Stream, ks: Sequence[int]) -> WyNDAObserver:
    assert s.Psi is not None
    return offline(spec, s.Y[list(ks)], s.Psi[list(ks)])[0]


def test_replayed_samples_are_duplicates() -> None:
    """seq ≤ last applied (a replay in a later call) is dropped and counted; θ̂ is the clean
    run's."""
    spec = psi_spec()
    s = device_stream("dup", seed=1, n_samples=15)
    fleet = fleet_with([s], spec)
    fleet.ingest([s.sample(k) for k in range(10)], now=0.0)
    result = fleet.ingest([s.sample(k) for k in range(5, 15)], now=1.0)
    assert (result.received, result.applied, result.duplicates, result.gaps) == (10, 5, 5, 0)
    model = fleet.model("dup")
    assert (model.duplicates, model.samples_applied, model.last_seq, model.gaps) == (5, 15, 14, 0)
    assert_matches(fleet, "dup", _clean(spec, s, range(15)))
    assert not reports(result)


@pytest.mark.parametrize(("order", "applied", "dups", "gaps"), [
    pytest.param([0, 1, 2, 5, 3, 4, 6], [0, 1, 2, 5, 6], 2, 2, id="older-after-newer"),
    pytest.param([0, 1, 1, 2, 2, 2, 3], [0, 1, 2, 3], 3, 0, id="exact-repeats"),
    # the first arrival sets the bar (no prior watermark)
    pytest.param([3, 0, 1, 2, 4], [3, 4], 3, 0, id="first-arrival-sets-bar"),
])
def test_duplicates_within_one_ingest(order: list[int], applied: list[int], dups: int,
                                      gaps: int) -> None:
    """Within one call a row applies only if its seq exceeds every earlier one of its plant;
    the others are dropped and counted, θ̂ is the clean run's. Also with 9 plants (batch
    decoder) side by side."""
    spec = psi_spec()
    streams = [device_stream(f"d{i}", seed=60 + i, n_samples=7) for i in range(9)]
    fleet = fleet_with(streams, spec)
    result = fleet.ingest([s.sample(k) for k in order for s in streams], now=0.0)
    assert (result.applied, result.duplicates, result.gaps) == (
        9 * len(applied), 9 * dups, 9 * gaps)
    for s in streams:
        model = fleet.model(s.plant_id)
        assert (model.duplicates, model.gaps, model.last_seq) == (dups, gaps, max(order))
        assert_matches(fleet, s.plant_id, _clean(spec, s, applied))


def test_gap_is_counted_reported_once_and_applied() -> None:
    """5 → 9 adds 3 to gaps, one ErrorReport code "gap" with seq 9; the sample is applied and
    not counted as rejected. Starting at any seq is not a gap."""
    spec = psi_spec()
    s = device_stream("gap", seed=2, n_samples=12, seq0=100)
    fleet = fleet_with([s], spec)
    first = fleet.ingest([s.sample(k) for k in range(6)], now=0.0)  # seq 100..105
    assert first.gaps == 0
    assert not reports(first)
    result = fleet.ingest([s.sample(9), s.sample(10)], now=0.0)  # 105 → 109
    assert (result.applied, result.gaps, result.rejected) == (2, 3, 0)
    got = reports(result)
    assert [(r.code, r.seq, r.plant_id) for r in got] == [("gap", 109, "gap")]
    model = fleet.model("gap")
    assert (model.gaps, model.last_seq, model.rejected, model.duplicates) == (3, 110, 0, 0)
    assert_matches(fleet, "gap", _clean(spec, s, [0, 1, 2, 3, 4, 5, 9, 10]))
    late = fleet.ingest([s.sample(7)], now=0.0)  # a missing one arriving late: a duplicate
    assert (late.duplicates, late.applied, fleet.model("gap").gaps) == (1, 0, 3)


def test_each_gap_in_one_ingest_is_reported() -> None:
    """Two jumps in one micro-batch (1 → 5, 6 → 10): gaps 3 + 3, one "gap" report per jump,
    with seq 5 and seq 10 (PROTOCOL "gap … once per gap")."""
    spec = psi_spec()
    s = device_stream("gaps", seed=3, n_samples=11)
    fleet = fleet_with([s], spec)
    result = fleet.ingest([s.sample(k) for k in (0, 1, 5, 6, 10)], now=0.0)
    assert (result.applied, result.gaps) == (5, 6)
    assert_matches(fleet, "gaps", _clean(spec, s, [0, 1, 5, 6, 10]))
    assert [(r.code, r.seq) for r in reports(result)] == [("gap", 5), ("gap", 10)]


def test_batch_overlapping_applied_seqs() -> None:
    """A SampleBatch whose first rows are ≤ the watermark: those rows are duplicates, the rest
    applied in order."""
    spec = psi_spec()
    s = device_stream("ovl", seed=4, n_samples=16)
    fleet = fleet_with([s], spec)
    fleet.ingest([s.batch(0, 10)], now=0.0)
    result = fleet.ingest([s.batch(6, 16)], now=0.0)
    assert (result.received, result.applied, result.duplicates, result.gaps) == (10, 6, 4, 0)
    assert fleet.model("ovl").last_seq == 15
    assert_matches(fleet, "ovl", _clean(spec, s, range(16)))
    again = fleet.ingest([s.batch(0, 16)], now=0.0)  # a full replay
    assert (again.applied, again.duplicates) == (0, 16)
    assert_matches(fleet, "ovl", _clean(spec, s, range(16)))


# --------------------------------------------------------------------------- rejected samples


def _bad(kind: str, s: Stream, k: int) -> Msg:
    if kind == "y-length":
        sample = Sample(seq=s.seq(k), t=0.0, y=np.ones(3), psi=np.ones((3, N_PARAMS)))
        return s.plant_id, encode(sample), MSGPACK_ENCODING
    if kind == "psi-shape":
        sample = Sample(seq=s.seq(k), t=0.0, y=s.Y[k], psi=np.ones((N_STATES, N_PARAMS - 1)))
        return s.plant_id, encode(sample), MSGPACK_ENCODING
    if kind == "no-psi":
        return s.sample(k, psi=False)
    if kind == "garbage":
        return s.plant_id, b"\xc1not msgpack", MSGPACK_ENCODING
    if kind == "garbage-json":
        return s.plant_id, b'{"seq": 5, "t": ', JSON_ENCODING
    if kind in ("nan-y", "nan-psi"):
        return nan_sample(s, k, kind[4:])
    if kind == "unknown-plant":
        return "nobody", s.sample(k)[1], MSGPACK_ENCODING
    raise AssertionError(kind)  # pragma: no cover


REJECTS = {
    "y-length": ("bad_shape", "y", "shape (2,)", "shape (3,)"),
    "psi-shape": ("bad_shape", "psi", "shape (2, 6)", "shape (2, 5)"),
    "no-psi": ("bad_shape", "psi", None, "no psi"),
    "garbage": ("bad_payload", None, None, None),
    "garbage-json": ("bad_payload", None, None, None),
    "nan-y": ("not_finite", "y", None, None),
    "nan-psi": ("not_finite", "psi", None, None),
    "unknown-plant": ("unknown_plant", "plant_id", None, "nobody"),
}


@pytest.mark.parametrize("kind", list(REJECTS))
def test_rejected_sample_changes_nothing_and_seq_is_reusable(kind: str) -> None:
    """A refused sample gets an ErrorReport (code, field, expected, received), is counted in
    `rejected`, leaves θ̂ and last_seq bit-identical, and its seq may be reused (rule 6)."""
    code, field, expected, received = REJECTS[kind]
    spec = psi_spec()
    s = device_stream("dev", seed=8, n_samples=8)
    fleet = fleet_with([s], spec)
    fleet.ingest([s.sample(k) for k in range(5)], now=0.0)
    before, model_before = snap(fleet.observer("dev")), fleet.model("dev")

    result = fleet.ingest([_bad(kind, s, 5)], now=0.0)
    assert (result.received, result.rejected, result.applied) == (1, 1, 0)
    target = "nobody" if kind == "unknown-plant" else "dev"
    [report] = reports(result, target)
    assert report.code == code
    if field is not None:
        assert report.field == field
    if expected is not None:
        assert str(report.expected).startswith(expected)
    if received is not None:
        assert report.received == received
    assert report.message
    model = fleet.model("dev")
    assert snap(fleet.observer("dev")) == before
    assert raw(model.theta) == raw(model_before.theta)
    assert (model.last_seq, model.samples_applied) == (4, 5)
    assert model.rejected == (0 if kind == "unknown-plant" else 1)

    fixed = fleet.ingest([s.sample(5)], now=0.0)
    assert (fixed.applied, fixed.duplicates, fixed.gaps) == (1, 0, 0)
    assert_matches(fleet, "dev", _clean(spec, s, range(6)))


def test_bad_sample_among_good_ones_is_rejected_alone() -> None:
    """One bad message in a 10-plant micro-batch: only that sample is refused; its plant's
    later samples in the same call and all other plants are applied."""
    spec = psi_spec()
    streams = [device_stream(f"m{i}", seed=70 + i, n_samples=6) for i in range(10)]
    fleet = fleet_with(streams, spec)
    messages = interleave(streams, range(6))
    victim = streams[3]
    messages[2 * 10 + 3] = nan_sample(victim, 2, "psi")  # victim's seq 2
    result = fleet.ingest(messages, now=0.0)
    assert (result.applied, result.rejected) == (59, 1)
    # the refused seq 2 is then missing: 1 → 3 is a gap (rules 3 and 6)
    assert [r.code for r in reports(result)] == ["not_finite", "gap"]
    for s in streams:
        ks = [0, 1, 3, 4, 5] if s is victim else range(6)
        assert_matches(fleet, s.plant_id, _clean(spec, s, ks))
    assert fleet.model(victim.plant_id).gaps == 1  # 1 → 3: seq 2 never applied


def test_error_reports_are_rate_limited_per_plant() -> None:
    """100 bad samples at one `now`: `error_burst` reports then one "rate_limited", all 100
    counted; time refills the bucket at `error_reports_per_s`, up to the burst; another
    plant has its own bucket."""
    s = device_stream("noisy", seed=9, n_samples=2)
    quiet = device_stream("quiet", seed=10, n_samples=2)
    fleet = fleet_with([s, quiet], psi_spec(), error_reports_per_s=2.0, error_burst=3)
    garbage = (s.plant_id, b"\xc1", MSGPACK_ENCODING)
    result = fleet.ingest([garbage] * 100, now=10.0)
    assert result.rejected == 100
    assert [r.code for r in reports(result)] == ["bad_payload"] * 3 + ["rate_limited"]
    assert fleet.model("noisy").rejected == 100

    assert not reports(fleet.ingest([garbage] * 5, now=10.0))  # still suppressed, counted
    assert fleet.model("noisy").rejected == 105

    other = fleet.ingest([(quiet.plant_id, b"\xc1", MSGPACK_ENCODING)] * 4, now=10.0)
    assert [r.code for r in reports(other)] == ["bad_payload"] * 3 + ["rate_limited"]

    refill = fleet.ingest([garbage] * 10, now=11.0)  # 1 s at 2/s: two tokens
    assert [r.code for r in reports(refill)] == ["bad_payload"] * 2 + ["rate_limited"]
    full = fleet.ingest([garbage] * 10, now=1000.0)  # refilled to the burst, not beyond
    assert [r.code for r in reports(full)] == ["bad_payload"] * 3 + ["rate_limited"]
    assert fleet.model("noisy").rejected == 125


def test_all_plants_share_one_budget_of_error_reports() -> None:
    """Each plant's own rate aside, all registered plants together get at most
    `reports_per_s` reports a second (bursts of `reports_burst`): 50 plants whose next sample
    has a gap (an overloaded service drops messages of every plant) get 20 reports at once,
    10 more a second later; every gap is counted either way."""
    spec = psi_spec()
    streams = [device_stream(f"g{i}", seed=400 + i, n_samples=12) for i in range(50)]
    fleet = fleet_with(streams, spec, reports_per_s=10.0, reports_burst=20)
    fleet.ingest(interleave(streams, range(2)), now=0.0)
    first = fleet.ingest([s.sample(5) for s in streams], now=0.0)  # 3 missing each
    assert (first.applied, first.gaps) == (50, 150)
    assert [r.code for r in reports(first)] == ["gap"] * 20
    second = fleet.ingest([s.sample(9) for s in streams], now=1.0)
    assert (second.applied, second.gaps) == (50, 150)
    assert [r.code for r in reports(second)] == ["gap"] * 10
    for s in streams:
        model = fleet.model(s.plant_id)
        assert (model.gaps, model.rejected, model.samples_applied) == (6, 0, 4)
    # unknown ids have their own budget: not spent by the registered plants
    unknown = fleet.ingest([("nobody", streams[0].sample(10)[1], MSGPACK_ENCODING)], now=1.0)
    assert [r.code for r in reports(unknown)] == ["unknown_plant"]


# --------------------------------------------------------------------------- publishing


def test_publish_every_k_applied_samples() -> None:
    """every=k, no rate limit: exactly one ParamUpdate after each k-th applied sample
    (duplicates do not count), describing the offline observer after that sample."""
    spec = psi_spec(every=4)
    s = device_stream("pub", seed=11, n_samples=23, seq0=50)
    assert s.Psi is not None
    fleet = fleet_with([s], spec)
    _, states = offline(spec, s.Y, s.Psi)
    got: list[ParamUpdate] = []
    cuts = [0, 1, 6, 9, 19, 23]
    for a, b in itertools.pairwise(cuts):
        replay = [s.sample(a - 1)] if a else []  # one duplicate per call
        result = fleet.ingest(replay + [s.sample(k) for k in range(a, b)], now=float(a))
        new = updates(result, "pub")
        assert [u.seq for u in new] == [s.seq(k) for k in range(a, b) if (k + 1) % 4 == 0]
        got.extend(new)
    assert [u.seq for u in got] == [s.seq(k) for k in (3, 7, 11, 15, 19)]
    for update in got:
        k = update.seq - s.seq0
        state = states[k]
        assert (update.plant_id, update.epoch, update.t) == ("pub", 0, float(s.t[k]))
        for name in ("theta", "theta_std", "x_hat", "innovation"):
            want = getattr(state, "theta_hat" if name == "theta" else name)
            assert raw(getattr(update, name)) == raw(want), name
        assert update.nis == float(state.nis)


def test_publish_every_k_many_plants() -> None:
    """The schedule is per plant, also when 9 plants are stepped side by side."""
    spec = psi_spec(every=3)
    streams = [device_stream(f"q{i}", seed=200 + i, n_samples=3 + i) for i in range(9)]
    fleet = fleet_with(streams, spec)
    result = fleet.ingest([s.sample(k) for k in range(12) for s in streams
                           if k < s.Y.shape[0]], now=0.0)
    for s in streams:
        assert s.Psi is not None
        _, states = offline(spec, s.Y, s.Psi)
        got = updates(result, s.plant_id)
        due = [k for k in range(s.Y.shape[0]) if (k + 1) % 3 == 0]
        assert [u.seq for u in got] == due
        for update, k in zip(got, due, strict=True):
            assert raw(update.theta) == raw(states[k].theta_hat)


def test_publish_rate_limit() -> None:
    """max_rate_hz=f: at most one update per plant per ingest (its last due row), none if
    less than 1/f has passed since its previous one; a held-back update is not sent later."""
    spec = psi_spec(every=3, rate=10.0)
    a, b = device_stream("fast", seed=12, n_samples=20), device_stream("b", seed=13)
    fleet = fleet_with([a, b], spec)
    assert a.Psi is not None
    _, states = offline(spec, a.Y, a.Psi)

    first = fleet.ingest([a.sample(k) for k in range(10)] + [b.sample(k) for k in range(7)],
                         now=100.0)
    [update] = updates(first, "fast")  # due after samples 3, 6, 9: only the last one
    assert update.seq == 8
    assert raw(update.theta) == raw(states[8].theta_hat)
    assert [u.seq for u in updates(first, "b")] == [5]

    assert not updates(fleet.ingest([a.sample(k) for k in range(10, 13)], now=100.05))
    assert not updates(fleet.ingest([a.sample(13)], now=100.08))  # 14 applied: not due
    later = fleet.ingest([a.sample(k) for k in range(14, 18)], now=100.2)
    [update] = updates(later)  # due: 15 (seq 14) and 18 (seq 17)
    assert update.seq == 17
    assert raw(update.theta) == raw(states[17].theta_hat)


# --------------------------------------------------------------------------- registry


def test_register_same_spec_is_a_no_op() -> None:
    """Registering the same spec again: created False, state and watermark kept."""
    spec = psi_spec()
    s = device_stream("same", seed=14, n_samples=5)
    fleet = fleet_with([s], spec)
    fleet.ingest([s.sample(k) for k in range(5)], now=0.0)
    before = snap(fleet.observer("same"))
    outcome = fleet.register("same", psi_spec())
    assert (outcome.created, outcome.replaced) == (False, False)
    assert snap(fleet.observer("same")) == before
    model = fleet.model("same")
    assert (model.epoch, model.last_seq, model.samples_applied) == (0, 4, 5)


def test_register_different_spec_conflicts() -> None:
    """A different spec without replace: SpecConflictError, the plant unchanged."""
    spec = psi_spec()
    s = device_stream("conf", seed=15, n_samples=5)
    fleet = fleet_with([s], spec)
    fleet.ingest([s.sample(k) for k in range(5)], now=0.0)
    before = snap(fleet.observer("conf"))
    with pytest.raises(SpecConflictError):
        fleet.register("conf", psi_spec(lambda_theta=0.99))
    assert snap(fleet.observer("conf")) == before
    model = fleet.model("conf")
    assert (model.spec, model.epoch, model.last_seq) == (spec, 0, 4)


def test_register_replace() -> None:
    """replace=True: a new epoch, θ̂ back to θ0, the seq watermark kept (rule 5); the next
    sample starts the new observer (x0 = its y)."""
    s = device_stream("rep", seed=16, n_samples=8)
    fleet = fleet_with([s], psi_spec())
    fleet.ingest([s.sample(k) for k in range(5)], now=0.0)
    theta0 = np.arange(1.0, 7.0)
    new_spec = psi_spec(theta0=theta0, lambda_theta=0.99)
    outcome = fleet.register("rep", new_spec, replace=True)
    assert (outcome.created, outcome.replaced) == (True, True)
    model = fleet.model("rep")
    assert (model.epoch, model.last_seq, model.spec) == (1, 4, new_spec)
    assert raw(model.theta) == raw(theta0)
    assert fleet.ingest([s.sample(3)], now=0.0).duplicates == 1
    assert fleet.ingest([s.sample(5)], now=0.0).applied == 1
    assert s.Psi is not None
    reference = WyNDAObserver(2, 6, 0.995, 0.99, new_spec.matrix("P_x0"),
                              new_spec.matrix("P_theta0"), np.eye(2), np.eye(2), s.Y[5], theta0)
    reference.step(s.Y[5], s.Psi[5])
    assert_matches(fleet, "rep", reference)


def test_register_replace_keeps_counters() -> None:
    """ModelSnapshot.samples_applied counts "this epoch and before" (PROTOCOL ModelSnapshot),
    and `duplicates`, `rejected` are per plant: a replace must not zero them."""
    s = device_stream("cnt", seed=17, n_samples=6)
    fleet = fleet_with([s], psi_spec())
    fleet.ingest([s.sample(k) for k in range(5)] + [s.sample(2), (s.plant_id, b"\xc1",
                                                                  MSGPACK_ENCODING)], now=0.0)
    fleet.register("cnt", psi_spec(lambda_theta=0.99), replace=True)
    model = fleet.model("cnt")
    assert (model.samples_applied, model.duplicates, model.rejected) == (5, 1, 1)


def test_register_limits_and_ids() -> None:
    """max_plants is enforced (FleetFullError, nothing added); invalid ids are refused; the
    same spec or a replace at the limit still work; unregistering frees a place."""
    fleet = Fleet(max_plants=2)
    fleet.register("a", psi_spec())
    fleet.register("b", psi_spec())
    with pytest.raises(FleetFullError):
        fleet.register("c", psi_spec())
    assert "c" not in fleet
    assert len(fleet) == 2
    assert not fleet.register("a", psi_spec()).created
    assert fleet.register("b", psi_spec(lambda_x=0.9), replace=True).replaced
    fleet.unregister("a")
    assert fleet.register("c", psi_spec()).created
    for bad in ("", "a/b", "a*", "$x", "x" * 129, "sp ace"):
        with pytest.raises(InvalidArgumentError) as info:
            Fleet().register(bad, psi_spec())
        assert info.value.argument == "plant_id"
    assert sorted(fleet.plants) == ["b", "c"]


def test_reset_keeps_watermark_and_counters() -> None:
    """reset: epoch+1, θ̂ back to θ0, last_seq and counters kept; x0 = the next sample's y."""
    spec = psi_spec()
    s = device_stream("rst", seed=18, n_samples=9)
    fleet = fleet_with([s], spec)
    fleet.ingest([s.sample(k) for k in range(6)] + [s.sample(1)], now=0.0)
    fleet.reset("rst")
    model = fleet.model("rst")
    assert (model.epoch, model.last_seq, model.samples_applied, model.duplicates) == (1, 5, 6, 1)
    assert raw(model.theta) == raw(np.zeros(N_PARAMS))
    assert fleet.ingest([s.sample(4)], now=0.0).duplicates == 1
    assert fleet.ingest([s.sample(6), s.sample(7)], now=0.0).applied == 2
    assert_matches(fleet, "rst", _clean(spec, s, [6, 7]))
    with pytest.raises(UnknownPlantError):
        fleet.reset("nobody")


def test_unregister_then_register_starts_fresh() -> None:
    """unregister → model raises UnknownPlantError and samples are unknown_plant; a new
    register starts from nothing (epoch 0, no watermark: seq 0 is applied)."""
    spec = psi_spec()
    s = device_stream("gone", seed=19, n_samples=6)
    fleet = fleet_with([s], spec)
    fleet.ingest([s.sample(k) for k in range(6)], now=0.0)
    fleet.unregister("gone")
    with pytest.raises(UnknownPlantError):
        fleet.model("gone")
    assert [r.code for r in reports(fleet.ingest([s.sample(0)], now=0.0))] == ["unknown_plant"]
    with pytest.raises(UnknownPlantError):
        fleet.unregister("gone")
    assert fleet.register("gone", spec).created
    model = fleet.model("gone")
    assert (model.epoch, model.last_seq, model.samples_applied, model.rejected) == (
        0, None, 0, 0)
    assert fleet.ingest([s.sample(k) for k in range(3)], now=0.0).applied == 3
    assert_matches(fleet, "gone", _clean(spec, s, range(3)))


def test_x0_first_measurement_or_spec() -> None:
    """spec.x0 None: the first applied sample is the initial state; spec.x0 given: it is used
    (controls: the other choice gives a different θ̂)."""
    s = device_stream("x", seed=20, n_samples=10)
    assert s.Psi is not None
    x0 = np.array([0.3, -0.7])
    for spec, other in ((psi_spec(), psi_spec(x0=np.zeros(2))), (psi_spec(x0=x0), psi_spec())):
        fleet = fleet_with([s], spec)
        fleet.ingest([s.sample(k) for k in range(10)], now=0.0)
        assert_matches(fleet, "x", offline(spec, s.Y, s.Psi)[0])
        assert raw(offline(other, s.Y, s.Psi)[0].theta_hat) != raw(fleet.model("x").theta)


# --------------------------------------------------------------------------- persistence


def _busy_fleet() -> tuple[Fleet, list[Stream], dict[str, PlantSpec]]:
    """Plants in different states: stepped, with dups/gaps/rejects, custom x0, reset, never
    stepped (still awaiting x0), a library plant."""
    traj = get_system("lotka_volterra").simulate(n_steps=40, seed=3)
    lib = Stream("lib", traj.y, None)
    specs = {"a": psi_spec(every=5), "b": psi_spec(every=2, x0=np.array([0.1, 0.2])),
             "c": psi_spec(), "idle": psi_spec(),
             "lib": PlantSpec(library=traj.library, dt=traj.dt,
                              publish=PublishSettings(every=3, max_rate_hz=None))}
    streams = [device_stream(pid, seed=300 + i, n_samples=40) for i, pid in enumerate("abc")]
    streams.append(lib)
    fleet = Fleet()
    for pid, spec in specs.items():
        fleet.register(pid, spec)
    a, b, c = streams[:3]
    fleet.ingest([a.sample(k) for k in (0, 1, 2, 5, 3, 6)] + [b.sample(k) for k in range(7)]
                 + [c.sample(k) for k in range(4)] + [lib.sample(k) for k in range(9)]
                 + [("c", b"\xc1", MSGPACK_ENCODING)], now=0.0)
    fleet.reset("c")
    return fleet, streams, specs


def _model_fields(fleet: Fleet, plant_id: str) -> dict[str, Any]:
    model = fleet.model(plant_id)
    return {name: raw(getattr(model, name)) for name in (
        "epoch", "spec", "theta", "theta_std", "x_hat", "last_seq", "samples_applied",
        "duplicates", "gaps", "rejected")}


def _restored(fleet: Fleet) -> Fleet:
    twin = Fleet()
    for record in fleet.checkpoint().records():
        twin.restore(record)
    return twin


def test_checkpoint_restore_gives_identical_models() -> None:
    """checkpoint → records → Fleet.restore: every plant's observer and ModelSnapshot
    (θ̂, σθ, last_seq, counters, epoch, spec) are identical to the original's; x̂ is the
    observer's prediction x̂(k+1|k) until the next sample (PROTOCOL, ModelSnapshot)."""
    fleet, _, specs = _busy_fleet()
    records = fleet.checkpoint().records()
    assert sorted(r.plant_id for r in records) == sorted(specs)
    twin = _restored(fleet)
    for pid in specs:
        assert snap(twin.observer(pid)) == snap(fleet.observer(pid))
        restored, original = _model_fields(twin, pid), _model_fields(fleet, pid)
        assert restored.pop("x_hat") == raw(fleet.observer(pid).x_pred)
        original.pop("x_hat")
        assert restored == original, pid


def test_checkpoint_restore_then_identical_stepping() -> None:
    """A restored fleet keeps θ̂, last_seq and counters, and steps exactly like the original
    afterwards, bit for bit (ParamUpdates and counters included)."""
    fleet, streams, specs = _busy_fleet()
    twin = _restored(fleet)
    for pid in specs:
        before, after = _model_fields(fleet, pid), _model_fields(twin, pid)
        before.pop("x_hat")  # pinned by the test above
        after.pop("x_hat")
        assert after == before, pid

    a, b, c, lib = streams
    idle = device_stream("idle", seed=400, n_samples=5)
    more = ([a.sample(k) for k in range(7, 20)] + [b.sample(k) for k in range(7, 19)]
            + [c.sample(k) for k in range(4, 12)] + [lib.sample(k) for k in range(9, 30)]
            + [idle.sample(k) for k in range(5)] + [a.sample(4)])
    got, want = twin.ingest(more, now=1.0), fleet.ingest(more, now=1.0)
    assert (got.applied, got.duplicates, got.gaps) == (want.applied, want.duplicates,
                                                       want.gaps) == (59, 1, 0)
    assert got.out.params == want.out.params
    assert len(want.out.params) > 0
    for pid in specs:  # every plant stepped: x̂ is now the last step's in both
        assert snap(twin.observer(pid)) == snap(fleet.observer(pid))
        assert _model_fields(twin, pid) == _model_fields(fleet, pid), pid
    assert idle.Psi is not None
    assert_matches(twin, "idle", offline(specs["idle"], idle.Y, idle.Psi)[0])


def test_checkpoint_dirty_only() -> None:
    """checkpoint(dirty_only=True) holds exactly the plants changed (stepped, registered,
    reset, rejected a sample) since the previous checkpoint."""
    fleet, streams, _ = _busy_fleet()
    a, b, _, lib = streams
    assert len(fleet.checkpoint()) == 5
    assert len(fleet.checkpoint(dirty_only=True)) == 0

    def dirty() -> list[str]:
        return sorted(e.plant_id for e in fleet.checkpoint(dirty_only=True).entries)

    fleet.ingest([a.sample(7), lib.sample(9)], now=0.0)  # consecutive: no gap report
    assert dirty() == ["a", "lib"]
    assert dirty() == []
    fleet.register("new", psi_spec())
    fleet.reset("idle")
    fleet.ingest([("b", b"\xc1", MSGPACK_ENCODING)], now=0.0)
    assert dirty() == ["b", "idle", "new"]
    fleet.unregister("new")
    fleet.ingest([b.sample(7)], now=0.0)
    assert dirty() == ["b"]


def snap_record(record: PlantRecord) -> tuple[Any, ...]:
    """A record as the store would write it, bit for bit (without the time it was saved)."""
    row = Store.encode([record]).rows[0]
    return row[:7] + row[8:]


def test_encoded_checkpoint_is_the_records_byte_for_byte() -> None:
    """`Checkpoint.encoded` (what the service saves) gives the rows `Store.encode` makes of
    `records`, byte for byte: plants of two shapes, of both variants, with and without
    safeguards, stepped or awaiting x0, a detector configuration of their own, a λθ saved by
    the detector's action, an alert kept; the whole fleet and a piece of it."""
    fleet, _, _ = _busy_fleet()
    extra = {"m": psi_spec(variant="matlab"), "plain": psi_spec(safeguards=False),
             "quiet": psi_spec(drift=DriftSettings(enabled=False)),
             "cusum": psi_spec(drift=DriftSettings(detector="cusum", threshold=7.5))}
    for pid, spec in extra.items():
        fleet.register(pid, spec)
        fleet.ingest([device_stream(pid, seed=len(pid), n_samples=6).sample(k)
                      for k in range(6)], now=0.0)
    fleet.register("fresh", psi_spec())  # nothing applied: last_seq NULL
    # (set directly: reaching them needs a detected change, which test_drift covers)
    alert = DriftAlert(alert_id="x", plant_id="a", epoch=0, seq=3, t=0.3, detector="glr",
                       statistic=9.0, threshold=8.0, theta_before=[0.0] * 6,
                       theta_now=[1.0] * 6, action="alert")
    fleet.get("a").alerts = (alert,)
    fleet.get("b").rejected = 3
    held = fleet.get("m")
    held.group.drift._saved_lambda[held.slot] = 0.995
    for checkpoint in (fleet.checkpoint(), fleet.checkpoint(plant_ids=["m", "b", "lib"])):
        reference = [snap_record(r) for r in checkpoint.records()]
        encoded = [row[:7] + row[8:] for row in checkpoint.encoded().rows]
        assert encoded == reference
    assert len(reference) == 3
    rows = {row[0]: row for row in fleet.checkpoint().encoded().rows}
    assert rows["fresh"][3] is None
    assert json.loads(rows["b"][4])["rejected"] == 3


def test_checkpoint_step_leaves_no_cyclic_garbage() -> None:
    """A checkpoint step (copy a few plants, encode them) frees everything it made by
    reference counting alone: the service runs with its long-lived objects frozen and leans
    on that, and a reference cycle per step (a recursive closure did it once) left each
    step's arrays to the cyclic collector, megabytes of RSS in a large fleet."""
    import gc

    fleet, _, _ = _busy_fleet()
    ids = list(fleet.plants)
    for _ in range(2):  # (the second pass uses the layouts the first one kept)
        gc.collect()
        gc.disable()
        try:
            for start in range(0, len(ids), 2):
                fleet.checkpoint(plant_ids=ids[start : start + 2]).encoded()
            fleet.checkpoint().encoded()
            assert gc.collect() == 0
        finally:
            gc.enable()


def test_ingest_leaves_no_cyclic_garbage() -> None:
    """Once warm (the first call of a path may fill caches), micro-batches of samples, of
    SampleBatches, in JSON, with a gap, a duplicate and a malformed message free what they
    made by reference counting alone, like a checkpoint step (above)."""
    import gc

    streams = [device_stream(pid, seed=40 + i, n_samples=60) for i, pid in enumerate("pqr")]
    fleet = fleet_with(streams, psi_spec(every=2))

    def calls(k: int) -> list[list[Msg]]:
        return [interleave(streams, range(k, k + 4)), [s.batch(k + 4, k + 9) for s in streams],
                interleave(streams, [k + 9], "json"),
                [streams[0].sample(k + 11), streams[0].sample(k + 11), ("q", b"\xc1",
                                                                         MSGPACK_ENCODING)]]

    for batch in calls(0):
        fleet.ingest(batch, now=0.0)
    gc.collect()
    gc.disable()
    try:
        for k in (12, 24, 36):
            for batch in calls(k):
                result = fleet.ingest(batch, now=0.0)
                assert result.applied > 0
            assert gc.collect() == 0, k
    finally:
        gc.enable()


def test_checkpoint_in_pieces_after_take_dirty() -> None:
    """take_dirty then checkpoint(plant_ids=…) piece by piece (the service's periodic
    checkpoint): the pieces' records equal one checkpoint's; a plant stepped before its piece
    is copied is saved with that step and not flagged again, one stepped after its piece is
    flagged for the next checkpoint; take_dirty(every=True) names every plant."""
    fleet, streams, specs = _busy_fleet()
    a, b, _, lib = streams
    due = fleet.take_dirty()
    assert sorted(due) == sorted(specs)
    assert fleet.take_dirty() == []
    first = fleet.checkpoint(plant_ids=[pid for pid in due if pid != "a"])
    fleet.ingest([a.sample(7), b.sample(7)], now=0.0)  # a: not yet copied; b: already was
    rest = fleet.checkpoint(plant_ids=["a"])
    pieces = {r.plant_id: r for r in first.records() + rest.records()}
    assert pieces["a"].last_seq == fleet.model("a").last_seq  # with the step of sample 7
    assert pieces["b"].last_seq == fleet.model("b").last_seq - 1
    assert fleet.take_dirty() == ["b"]
    whole = {r.plant_id: r for r in fleet.checkpoint().records()}
    for pid in specs:
        if pid != "b":
            assert snap_record(pieces[pid]) == snap_record(whole[pid]), pid
    assert sorted(fleet.take_dirty(every=True)) == sorted(specs)
    fleet.ingest([lib.sample(9)], now=0.0)
    with pytest.raises(UnknownPlantError):
        fleet.checkpoint(plant_ids=["lib", "nobody"])


def test_checkpoint_dirty_only_after_duplicates() -> None:
    """A micro-batch of duplicates only changes the plant's `duplicates` counter, which the
    record stores: the plant is dirty."""
    fleet, streams, _ = _busy_fleet()
    fleet.checkpoint()
    fleet.ingest([streams[1].sample(0)], now=0.0)
    assert fleet.model("b").duplicates == 1
    assert [e.plant_id for e in fleet.checkpoint(dirty_only=True).entries] == ["b"]


# --------------------------------------------------------------------------- library plants


@pytest.mark.parametrize("system", ["dc_motor", "msd", "lorenz", "lotka_volterra"])
def test_library_plant_builds_psi(system: str) -> None:
    """A library plant sends y (and u): the service's Ψ equals ``library.psi_batch`` and θ̂
    equals the offline observer over it, whether sent as Samples or SampleBatches."""
    traj = get_system(system).simulate(n_steps=60, seed=4)
    spec = PlantSpec(library=traj.library, dt=traj.dt)
    U = traj.u if traj.library.n_inputs else None
    Psi = traj.library.psi_batch(traj.y, U, dt=traj.dt)
    reference, _ = offline(spec, traj.y, Psi)
    s = Stream("lib", traj.y, None, U)
    singles = fleet_with([s], spec)
    result = singles.ingest([s.sample(k) for k in range(60)], now=0.0)
    assert (result.applied, result.rejected) == (60, 0)
    assert_matches(singles, "lib", reference)
    batches = fleet_with([s], spec)
    assert batches.ingest([s.batch(0, 25), s.batch(25, 60)], now=0.0).applied == 60
    assert_matches(batches, "lib", reference)


def test_library_plant_with_inputs_needs_u_and_takes_device_psi() -> None:
    """dc_motor: a sample without u is bad_shape; a sample carrying its own Ψ uses it instead
    of the library's (PROTOCOL Sample.psi)."""
    traj = get_system("dc_motor").simulate(n_steps=12, seed=5)
    spec = PlantSpec(library=traj.library, dt=traj.dt)
    Psi = traj.library.psi_batch(traj.y, traj.u, dt=traj.dt)
    own = Psi.copy()
    own[6:] *= 1.5
    s = Stream("motor", traj.y, own, traj.u)
    fleet = fleet_with([s], spec)
    no_u = Sample(seq=0, t=0.0, y=traj.y[0])
    result = fleet.ingest([("motor", encode(no_u), MSGPACK_ENCODING)], now=0.0)
    assert [r.code for r in reports(result)] == ["bad_shape"]
    assert fleet.model("motor").last_seq is None
    fleet.ingest([s.sample(k, psi=k >= 6) for k in range(12)], now=0.0)
    assert_matches(fleet, "motor", offline(spec, traj.y, own)[0])
    assert raw(offline(spec, traj.y, Psi)[0].theta_hat) != raw(fleet.model("motor").theta)


def test_model_payload_is_the_encoded_model_and_follows_every_change() -> None:
    """The cached model reply equals encode(model) in both formats, before and after a
    sample, a duplicate, a rejected sample and a reset (each must invalidate it)."""
    spec = psi_spec()
    s = device_stream("cache-1", seed=3)
    fleet = fleet_with([s], spec)

    def check() -> bytes:
        for fmt in ("msgpack", "json"):
            payload = fleet.model_payload("cache-1", fmt)  # type: ignore[arg-type]
            assert payload == encode(fleet.model("cache-1"), fmt)  # type: ignore[arg-type]
        return fleet.model_payload("cache-1", "msgpack")

    seen = [check()]
    assert fleet.model_payload("cache-1", "msgpack") is seen[0]  # served from the cache
    fleet.ingest([s.sample(0)], now=0.0)
    seen.append(check())
    fleet.ingest([s.sample(0)], now=0.0)  # a duplicate: the counter changes
    seen.append(check())
    fleet.ingest([("cache-1", b"\xc1", MSGPACK_ENCODING)], now=0.0)  # rejected
    seen.append(check())
    fleet.reset("cache-1")
    seen.append(check())
    assert len(set(seen)) == len(seen)
