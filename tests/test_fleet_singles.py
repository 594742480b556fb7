"""The compiled path of micro-batches of single samples (`service._singles`, taken by
`Fleet._apply_singles`) against the general path of `Fleet._apply`: the same streams through
two fleets, one of which never takes the compiled path, give the same results micro-batch by
micro-batch (counts, ParamUpdates, ErrorReports, DriftAlerts, bytes and order) and the same
plants (observers and detectors bit for bit, models), and a micro-batch the compiled path
refuses changes nothing before the general path applies it."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import pytest
from test_fleet import Msg, Stream, device_stream, psi_spec, raw, snap

from client.simulate import simulated_fleet
from schemas.codec import MSGPACK_ENCODING, encode
from schemas.messages import PlantSpec, Sample
from service import _fleet
from service._fleet import Fleet, IngestResult
from service._singles import REFUSED


def _refusals(monkeypatch: pytest.MonkeyPatch) -> list[bool]:
    """For each call of the compiled path, whether it refused the micro-batch."""
    refused: list[bool] = []
    compiled = _fleet.step_singles

    def spy(*args: Any) -> tuple[int, int, int]:
        outcome: tuple[int, int, int] = compiled(*args)
        refused.append(outcome == REFUSED)
        return outcome

    monkeypatch.setattr(_fleet, "step_singles", spy)
    return refused


def _pair(plants: Sequence[tuple[str, PlantSpec]]) -> tuple[Fleet, Fleet]:
    compiled, general = Fleet(), Fleet()
    general._apply_singles = lambda *_args: False  # type: ignore[method-assign]
    for fleet in (compiled, general):
        for plant_id, spec in plants:
            assert fleet.register(plant_id, spec).created
    return compiled, general


def _outcome(result: IngestResult) -> tuple[Any, ...]:
    out = result.out
    return (result.received, result.applied, result.duplicates, result.gaps, result.rejected,
            out.params, [(pid, fmt, encode(report, "msgpack")) for pid, fmt, report
                         in out.errors], out.alerts)


def _same_plants(compiled: Fleet, general: Fleet, plant_ids: Sequence[str]) -> None:
    for plant_id in plant_ids:
        assert snap(compiled.observer(plant_id)) == snap(general.observer(plant_id)), plant_id
        assert encode(compiled.model(plant_id), "msgpack") == encode(
            general.model(plant_id), "msgpack"), plant_id
        detectors = []
        for fleet in (compiled, general):
            plant = fleet.get(plant_id)
            detectors.append({key: raw(value) for key, value
                              in plant.group.drift.snapshot(plant.slot).items()})
        assert detectors[0] == detectors[1], plant_id


def _replay(compiled: Fleet, general: Fleet, batches: Iterator[tuple[list[Msg], float]]
            ) -> list[tuple[Any, ...]]:
    outcomes = []
    for messages, now in batches:
        got = _outcome(compiled.ingest(messages, now))
        assert got == _outcome(general.ingest(messages, now))
        outcomes.append(got)
    return outcomes


def test_device_samples_rate_limits_and_refused_micro_batches(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """40 device-Ψ plants, half of them rate-limited, in micro-batches of 13 single samples;
    some micro-batches carry what only the general path handles (a duplicate, a gap, a plant
    twice), one a Ψ the kernel refuses."""
    refused = _refusals(monkeypatch)
    streams = [device_stream(f"d{i:02d}", seed=700 + i, n_samples=40) for i in range(40)]
    specs = [psi_spec(every=2 + i % 3, rate=30.0 if i % 2 else None) for i in range(40)]
    compiled, general = _pair([(s.plant_id, spec) for s, spec in zip(streams, specs,
                                                                     strict=True)])
    huge = streams[5].Psi
    assert huge is not None
    huge[20] = 1e300  # applied, it ruins d05: the kernel refuses each later sample of it
    order = [s.sample(k) for k in range(40) for i, s in enumerate(streams)
             if (i, k) not in {(1, 10), (7, 30)}]  # two gaps

    def batches() -> Iterator[tuple[list[Msg], float]]:
        for b, start in enumerate(range(0, len(order), 13)):
            messages = order[start:start + 13]
            if b % 17 == 5:
                messages.append(streams[0].sample(0))  # a duplicate (or a plant twice)
            yield messages, 100.0 + 0.013 * b

    outcomes = _replay(compiled, general, batches())
    applied = {s.plant_id: compiled.model(s.plant_id).samples_applied for s in streams}
    assert sum(o[1] for o in outcomes) == sum(applied.values())
    assert {pid for pid, count in applied.items() if count != 40} == {"d01", "d05", "d07"}
    assert applied["d05"] == 21  # its samples 0 … 20
    assert sum(o[2] for o in outcomes) == 7  # the duplicates
    assert sum(o[4] for o in outcomes) == 19  # d05's samples 21 … 39, refused
    assert {pid for o in outcomes for pid, _, _ in o[6]} == {"d01", "d05", "d07"}
    assert any(o[5] for o in outcomes)
    assert 9 <= refused.count(True) <= 40
    assert refused.count(False) >= 80
    _same_plants(compiled, general, [s.plant_id for s in streams])


def test_library_plants_with_inputs_drift_alarm_and_first_measurement(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Drifting mass–spring–dampers (server-side Ψ from the library with inputs; x0 the first
    measurement, which the compiled path leaves to the general one), one sample of each per
    micro-batch: the alarm, its action on the observer and its cleared follow-up come the
    same way."""
    refused = _refusals(monkeypatch)
    plants = simulated_fleet("drifting_msd", 4, seed=3, noise_std=0.05, duration_s=4.0)
    assert all(plant.t_change is not None for plant in plants)
    compiled, general = _pair([(plant.plant_id, plant.spec()) for plant in plants])
    chunks = [next(plant.chunks(plant.n_samples)) for plant in plants]

    def message(i: int, k: int) -> Msg:
        c = chunks[i]
        sample = Sample(seq=int(c.seq[k]), t=float(c.t[k]), y=c.y[k],
                        u=None if c.u is None else c.u[k])
        return plants[i].plant_id, encode(sample, "msgpack"), MSGPACK_ENCODING

    outcomes = _replay(compiled, general, (
        ([message(i, k) for i in range(len(plants))], 1000.0 + 0.001 * k)
        for k in range(plants[0].n_samples)))
    alerts = [alert for o in outcomes for alert in o[7]]
    assert len(alerts) >= 2 * len(plants)  # each plant's alarm and its clearing
    assert refused[0]  # the first samples: x0 from them, the general path
    assert refused.count(True) == 1
    assert len(refused) == plants[0].n_samples
    _same_plants(compiled, general, [plant.plant_id for plant in plants])


def test_refused_micro_batch_leaves_every_array_untouched() -> None:
    """The checks come before any write: a micro-batch with a duplicate, a jump, a plant
    twice or a plant awaiting x0 leaves the group's, bank's and detectors' arrays as they
    were (the general path then applies it from there)."""
    streams: list[Stream] = [device_stream(f"r{i}", seed=800 + i, n_samples=6)
                             for i in range(5)]
    fleet = Fleet()
    for s in streams:
        fleet.register(s.plant_id, psi_spec(every=1))
    fleet.ingest([s.sample(k) for k in range(3) for s in streams[:4]], 1.0)
    group = fleet.get(streams[0].plant_id).group

    def arrays() -> list[bytes]:
        return [np.ascontiguousarray(a).tobytes() for a in (
            *(getattr(group, name) for name in group._ARRAYS),
            *group.bank.kernel_arrays()[1:3], *group.drift.kernel_arrays())]

    cases: list[Callable[[], list[Msg]]] = [
        lambda: [streams[0].sample(3), streams[1].sample(2)],   # a duplicate
        lambda: [streams[0].sample(3), streams[1].sample(5)],   # a jump
        lambda: [streams[2].sample(3), streams[2].sample(4)],   # a plant twice
        lambda: [streams[3].sample(3), streams[4].sample(0)],   # x0 from its first sample
    ]
    for case in cases:
        before = arrays()
        rows = _fleet._Rows()
        by_group: dict[int, Any] = {}
        for plant_id, payload, encoding in case():
            fleet._decode_one(fleet.get(plant_id), payload, encoding, 0, by_group,
                              IngestResult(), 1.0)
        ((_, rows),) = by_group.values()
        assert not fleet._apply_singles(group, rows, IngestResult(), 1.0)
        assert arrays() == before
