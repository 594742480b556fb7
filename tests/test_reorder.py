"""The reorder buffer: a plant's samples after a hole in its seq wait (bounded, for at most the
reorder window) for the missing ones, and are then applied in seq order.

Fleet-level tests (pure logic, `now` given) compare every θ̂ bit for bit with an offline
observer stepped over exactly the samples the rules say are applied, in seq order (the
helpers of test_fleet.py). Two live tests check the service's side: the repair fetch that fills
a hole the advanced subscriber cannot (after a restart), and a stop with samples held.
Rules: docs/PROTOCOL.md "Ordering and sequence numbers".
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from _live import (
    client_config,
    free_port,
    offline_observer,
    register,
    wait_for_listener,
    wait_until,
)
from test_fleet import (
    Stream,
    _clean,
    assert_matches,
    device_stream,
    psi_spec,
    raw,
    reports,
    snap,
)

from client import WyndaClient
from client.systems import get_system
from schemas import codec, keys
from schemas.errors import InvalidArgumentError
from schemas.messages import ErrorReport, PlantSpec, Sample, SampleBatch
from service import ServiceSettings, WyndaService
from service._fleet import HELD_OVERHEAD_BYTES, Fleet, IngestResult

WINDOW = 2.0  # s: the reorder window of these fleets


def reorder_fleet(streams: list[Stream], spec: PlantSpec | None = None, **kw: Any) -> Fleet:
    fleet = Fleet(reorder_window_s=kw.pop("reorder_window_s", WINDOW), **kw)
    for s in streams:
        assert fleet.register(s.plant_id, spec or psi_spec()).created
    return fleet


def counts(result: IngestResult) -> tuple[int, int, int, int, int]:
    return (result.received, result.applied, result.duplicates, result.gaps, result.reordered)


def nothing_held(fleet: Fleet) -> bool:
    return (fleet.held_samples, fleet.held_bytes, fleet.holding) == (0, 0, 0) and all(
        group.holding == 0 and not group.holds.any() for group in fleet.groups.values())


# --------------------------------------------------------------------------- in order


def test_in_order_samples_never_touch_the_buffer(monkeypatch: pytest.MonkeyPatch) -> None:
    """In-order streams (singles through the vectorised decoder, singles one by one, batches,
    replays of applied samples) give bit-identical states and counts with and without a
    reorder window, and never reach the reorder code."""
    spec = psi_spec()
    streams = [device_stream(f"in{i}", seed=100 + i, n_samples=40) for i in range(10)]
    plain = reorder_fleet(streams, reorder_window_s=0.0)
    reordering = reorder_fleet(streams)

    def never(*_: object) -> None:
        raise AssertionError("the reorder path was taken")

    monkeypatch.setattr(Fleet, "_reorder", never)
    calls = [
        [s.sample(k) for k in range(10) for s in streams],  # ≥ 8 singles: canonical decoder
        [streams[0].sample(k) for k in range(10, 13)],  # a few: one by one
        [s.batch(10 if s is not streams[0] else 13, 25) for s in streams],
        [s.batch(0, 30) for s in streams],  # a replay overlapping the watermark
        [s.sample(k, "json") for k in range(30, 40) for s in streams],
    ]
    for now, messages in enumerate(calls):
        a, b = plain.ingest(messages, float(now)), reordering.ingest(messages, float(now))
        assert counts(a) == counts(b)
        assert b.reordered == 0
        assert b.holes == []
        assert [p for p, _, _ in a.out.params] == [p for p, _, _ in b.out.params]
    assert nothing_held(reordering)
    assert reordering.next_deadline == float("inf")
    for s in streams:
        assert snap(plain.observer(s.plant_id)) == snap(reordering.observer(s.plant_id))
        assert codec.encode(plain.model(s.plant_id)) == codec.encode(reordering.model(s.plant_id))
        assert_matches(reordering, s.plant_id, _clean(spec, s, range(40)))


# --------------------------------------------------------------------------- holes that fill


def test_hole_filled_within_the_window_is_no_gap() -> None:
    """5, 6 missing: 7 and 8 are held (nothing applied, no report, a repair asked for); when 5
    and 6 arrive, all four are applied in seq order. No gap, θ̂ of the clean run."""
    spec = psi_spec()
    s = device_stream("fill", seed=11, n_samples=10)
    fleet = reorder_fleet([s], spec)
    fleet.ingest([s.sample(k) for k in range(5)], now=0.0)
    held = fleet.ingest([s.sample(7), s.sample(8)], now=1.0)
    assert counts(held) == (2, 0, 0, 0, 0)
    assert held.holes == ["fill"]
    assert not reports(held)
    assert (fleet.held("fill"), fleet.held_samples, fleet.holding) == (2, 2, 1)
    assert fleet.model("fill").last_seq == 4
    assert fleet.next_deadline == 1.0 + WINDOW
    filled = fleet.ingest([s.sample(5), s.sample(6)], now=1.5)
    assert counts(filled) == (2, 4, 0, 0, 2)
    assert not reports(filled)
    model = fleet.model("fill")
    assert (model.last_seq, model.samples_applied, model.gaps, model.unrecovered,
            model.duplicates) == (8, 9, 0, 0, 0)
    assert nothing_held(fleet)
    assert_matches(fleet, "fill", _clean(spec, s, range(9)))
    # The deadline that was pending finds nothing to do.
    assert counts(fleet.expire(1.0 + WINDOW)) == (0, 0, 0, 0, 0)
    assert fleet.next_deadline == float("inf")


def test_older_after_newer_in_one_ingest_is_put_in_order() -> None:
    """[0, 1, 2, 5, 3, 4, 6] in one call: without a window 3 and 4 are duplicates and 5 a gap;
    with one, 5 waits for 3 and 4 and everything is applied in order."""
    spec = psi_spec()
    streams = [device_stream(f"o{i}", seed=30 + i, n_samples=7) for i in range(9)]
    fleet = reorder_fleet(streams, spec)
    result = fleet.ingest([s.sample(k) for k in (0, 1, 2, 5, 3, 4, 6) for s in streams], 0.0)
    assert counts(result) == (63, 63, 0, 0, 9)
    assert not reports(result)
    assert result.holes == []
    assert nothing_held(fleet)
    for s in streams:
        assert fleet.model(s.plant_id).last_seq == 6
        assert_matches(fleet, s.plant_id, _clean(spec, s, range(7)))


def test_a_later_sample_after_a_held_one_waits_too() -> None:
    """With 7 held, 8 and 9 (in order after 7, still after the hole) are held as well; the
    hole filling releases 5 … 9 at once."""
    spec = psi_spec()
    s = device_stream("chain", seed=12, n_samples=10)
    fleet = reorder_fleet([s], spec)
    fleet.ingest([s.sample(k) for k in range(5)], now=0.0)
    fleet.ingest([s.sample(7)], now=0.1)
    again = fleet.ingest([s.sample(8), s.sample(9)], now=0.2)
    assert counts(again) == (2, 0, 0, 0, 0)
    assert again.holes == []
    assert fleet.held("chain") == 3
    done = fleet.ingest([s.batch(5, 7)], now=0.3)
    assert counts(done) == (2, 5, 0, 0, 3)
    assert_matches(fleet, "chain", _clean(spec, s, range(10)))


# --------------------------------------------------------------------------- holes that do not


def test_hole_never_filled_becomes_a_gap_after_the_window() -> None:
    """Nothing arrives for 5, 6: at the deadline (not before) `expire` applies 7 and 8 and
    counts 2 gaps with one "gap" ErrorReport at seq 7, as without the buffer; a late 6 is a
    duplicate then."""
    spec = psi_spec()
    s = device_stream("lost", seed=13, n_samples=10)
    fleet = reorder_fleet([s], spec)
    fleet.ingest([s.sample(k) for k in range(5)], now=0.0)
    fleet.ingest([s.sample(7), s.sample(8)], now=10.0)
    assert fleet.next_deadline == 10.0 + WINDOW
    early = fleet.expire(10.0 + WINDOW - 1e-6)
    assert counts(early) == (0, 0, 0, 0, 0)
    assert fleet.held("lost") == 2
    late = fleet.expire(10.0 + WINDOW)
    assert counts(late) == (0, 2, 0, 2, 2)
    [report] = reports(late, "lost")
    assert (report.code, report.seq, report.field) == ("gap", 7, "seq")
    assert report.message.startswith("2 sample(s) missing before seq 7")
    model = fleet.model("lost")
    assert (model.last_seq, model.gaps, model.unrecovered, model.rejected) == (8, 2, 2, 0)
    assert nothing_held(fleet)
    assert fleet.next_deadline == float("inf")
    assert_matches(fleet, "lost", _clean(spec, s, [0, 1, 2, 3, 4, 7, 8]))
    after = fleet.ingest([s.sample(6), s.sample(9)], now=20.0)
    assert counts(after) == (2, 1, 1, 0, 0)
    assert_matches(fleet, "lost", _clean(spec, s, [0, 1, 2, 3, 4, 7, 8, 9]))


def test_a_plant_marked_lost_counts_its_next_hole_as_a_gap_at_once() -> None:
    """mark_lost (the service's queue dropped samples of the plant): its next jump is a gap at
    once, with its report, nothing held and no repair asked for, as without reordering; the
    flag goes with that sample, so a later hole is held again. Other plants keep reordering;
    mark_lost(None) marks every plant, and unknown ids are ignored."""
    spec = psi_spec()
    a = device_stream("a", seed=21, n_samples=20)
    b = device_stream("b", seed=22, n_samples=20)
    fleet = reorder_fleet([a, b], spec)
    fleet.ingest([a.sample(k) for k in range(3)] + [b.sample(k) for k in range(3)], now=0.0)
    fleet.mark_lost(["a", "nobody"])
    result = fleet.ingest([a.sample(5), b.sample(5)], now=1.0)
    assert counts(result) == (2, 1, 0, 2, 0)  # a: applied, 2 gaps; b: held
    assert result.holes == ["b"]
    [report] = reports(result, "a")
    assert (report.code, report.seq) == ("gap", 5)
    assert fleet.held("a") == 0
    assert fleet.held("b") == 1
    assert fleet.model("a").last_seq == 5
    later = fleet.ingest([a.sample(8)], now=2.0)
    assert counts(later) == (1, 0, 0, 0, 0)  # the flag went with seq 5: held again
    assert fleet.held("a") == 1
    fleet.expire(10.0, everything=True)
    fleet.mark_lost(None)
    both = fleet.ingest([a.sample(12), b.sample(12)], now=11.0)
    assert counts(both) == (2, 2, 0, 3 + 6, 0)  # a: 9-11, b: 6-11
    assert nothing_held(fleet)
    assert_matches(fleet, "a", _clean(spec, a, [0, 1, 2, 5, 8, 12]))


def test_holes_expire_one_by_one_each_after_its_own_wait() -> None:
    """Two holes (5 and 8 missing), the second seen 1.5 s after the first: the first is given
    up at its deadline (7 applied), the second only at its own (9 applied), unless it fills
    in between. A sample arriving after a deadline gives the hole up in ingest as well."""
    spec = psi_spec()
    s = device_stream("two", seed=14, n_samples=12)
    fleet = reorder_fleet([s], spec)
    fleet.ingest([s.sample(k) for k in range(5)], now=0.0)
    fleet.ingest([s.sample(6), s.sample(7)], now=1.0)  # 5 missing
    fleet.ingest([s.sample(9)], now=2.5)  # 8 missing
    first = fleet.expire(1.0 + WINDOW)
    assert counts(first) == (0, 2, 0, 1, 2)  # 6, 7 after a gap of 1
    assert [r.seq for r in reports(first)] == [6]
    assert fleet.held("two") == 1
    assert fleet.model("two").last_seq == 7
    assert counts(fleet.expire(2.5 + WINDOW - 0.1)) == (0, 0, 0, 0, 0)
    # 10 arrives after the second deadline: that ingest gives the hole up itself.
    second = fleet.ingest([s.sample(10)], now=2.5 + WINDOW + 0.1)
    assert counts(second) == (1, 2, 0, 1, 2)  # (10 is held first, then released)
    assert [r.seq for r in reports(second)] == [9]
    model = fleet.model("two")
    assert (model.last_seq, model.gaps) == (10, 2)
    assert_matches(fleet, "two", _clean(spec, s, [0, 1, 2, 3, 4, 6, 7, 9, 10]))
    assert nothing_held(fleet)


def test_expire_everything_gives_up_every_hole() -> None:
    """`expire(now, everything=True)` (the service's shutdown) applies all that is held, each
    hole counted, whatever the deadlines."""
    spec = psi_spec()
    a, b = device_stream("ea", seed=15, n_samples=9), device_stream("eb", seed=16, n_samples=9)
    fleet = reorder_fleet([a, b], spec)
    fleet.ingest([s.sample(k) for k in range(3) for s in (a, b)], now=0.0)
    fleet.ingest([a.sample(5), a.sample(8), b.sample(4)], now=0.5)
    result = fleet.expire(0.6, everything=True)
    assert counts(result) == (0, 3, 0, 2 + 2 + 1, 3)
    assert sorted((r.plant_id, r.seq) for r in reports(result)) == [
        ("ea", 5), ("ea", 8), ("eb", 4)]
    assert nothing_held(fleet)
    assert fleet.next_deadline == float("inf")
    assert_matches(fleet, "ea", _clean(spec, a, [0, 1, 2, 5, 8]))
    assert_matches(fleet, "eb", _clean(spec, b, [0, 1, 2, 4]))


# --------------------------------------------------------------------------- bounds


def test_per_plant_bound_gives_up_the_lowest_hole() -> None:
    """reorder_max_samples = 3: 7, 8, 9 are held; 10 finds no room, so the hole before 7 is
    given up (gap 2, 7 … 9 applied) and 10 follows in order. Then a new hole starts over."""
    spec = psi_spec()
    s = device_stream("cap", seed=17, n_samples=16)
    fleet = reorder_fleet([s], spec, reorder_max_samples=3)
    fleet.ingest([s.sample(k) for k in range(5)], now=0.0)
    assert counts(fleet.ingest([s.sample(k) for k in (7, 8, 9)], now=0.1)) == (3, 0, 0, 0, 0)
    full = fleet.ingest([s.sample(10)], now=0.2)
    assert counts(full) == (1, 4, 0, 2, 3)
    assert [r.seq for r in reports(full)] == [7]
    assert nothing_held(fleet)
    # A batch larger than the bound behind a new hole: it is applied as far as room allows.
    big = fleet.ingest([s.batch(12, 16)], now=0.3)  # 11 missing, four rows, room for three
    assert counts(big) == (4, 4, 0, 1, 3)
    assert_matches(fleet, "cap", _clean(spec, s, [0, 1, 2, 3, 4, 7, 8, 9, 10, 12, 13, 14, 15]))
    assert nothing_held(fleet)


def test_fleet_wide_byte_bound() -> None:
    """Room for two held samples in all: plant A holds two; plant B's hole then finds no room
    and B holds nothing, so B's sample is applied at once with its gap (today's behaviour);
    A is untouched and fills later. The byte count follows what is held."""
    spec = psi_spec()
    a, b = device_stream("ba", seed=18, n_samples=8), device_stream("bb", seed=19, n_samples=8)
    per_sample = 8 * (1 + 2 + 2 * 6) + HELD_OVERHEAD_BYTES
    fleet = reorder_fleet([a, b], spec, reorder_max_bytes=2 * per_sample)
    fleet.ingest([s.sample(k) for k in range(3) for s in (a, b)], now=0.0)
    fleet.ingest([a.sample(4), a.sample(5)], now=0.1)
    assert (fleet.held_samples, fleet.held_bytes) == (2, 2 * per_sample)
    result = fleet.ingest([b.sample(5)], now=0.2)
    assert counts(result) == (1, 1, 0, 2, 0)
    assert [(r.plant_id, r.seq) for r in reports(result)] == [("bb", 5)]
    assert fleet.held("ba") == 2
    assert fleet.held("bb") == 0
    filled = fleet.ingest([a.sample(3)], now=0.3)
    assert counts(filled) == (1, 3, 0, 0, 2)
    assert nothing_held(fleet)
    assert_matches(fleet, "ba", _clean(spec, a, range(6)))
    assert_matches(fleet, "bb", _clean(spec, b, [0, 1, 2, 5]))


def test_bookkeeping_stays_bounded_under_churn() -> None:
    """Hostile-looking orders keep the buffer's side structures small: a long-held sample with
    thousands of small holes opening and filling below it (pairs k+1, k), and thousands of
    hold / fill episodes, leave at most one deadline entry for the plant and an arrival deque
    within twice what is held."""
    spec = psi_spec()
    s = device_stream("churn", seed=23, n_samples=2200)
    fleet = reorder_fleet([s], spec)
    fleet.ingest([s.sample(0), s.sample(2100)], now=0.0)  # 2100 stays held throughout
    for k in range(1, 2001, 2):
        fleet.ingest([s.sample(k + 1), s.sample(k)], now=0.001 * k)
        buf = fleet.plants["churn"].reorder
        assert buf is not None
        assert len(buf.arrivals) <= 2 * len(buf.rows) + 8
        assert len(fleet._due) <= 1
    assert fleet.held("churn") == 1
    assert fleet.model("churn").last_seq == 2000
    result = fleet.ingest([s.batch(2001, 2100)], now=1.5)
    assert counts(result) == (99, 100, 0, 0, 1)
    assert_matches(fleet, "churn", _clean(spec, s, range(2101)))
    assert nothing_held(fleet)
    assert counts(fleet.expire(10.0)) == (0, 0, 0, 0, 0)
    assert fleet.plants["churn"].reorder is None  # freed once its deadline came up
    assert fleet.next_deadline == float("inf")
    t = 20.0
    for k in range(2101, 2199, 2):  # episodes: a hole opens in one call, fills in the next
        t += 0.001
        assert fleet.ingest([s.sample(k + 1)], now=t).gaps == 0
        assert fleet.ingest([s.sample(k)], now=t).applied == 2
        assert len(fleet._due) <= 1
    assert fleet.model("churn").last_seq == 2198
    assert fleet.model("churn").gaps == 0


# --------------------------------------------------------------------------- duplicates, batches


def test_duplicates_inside_the_buffer() -> None:
    """A held sample arriving again is a duplicate (counted, never applied twice); so is one
    at or below the watermark while something is held."""
    spec = psi_spec()
    s = device_stream("dupbuf", seed=20, n_samples=10)
    fleet = reorder_fleet([s], spec)
    fleet.ingest([s.sample(k) for k in range(5)], now=0.0)
    fleet.ingest([s.sample(7)], now=0.1)
    again = fleet.ingest([s.sample(7), s.sample(3), s.sample(7)], now=0.2)
    assert counts(again) == (3, 0, 3, 0, 0)
    assert fleet.held("dupbuf") == 1
    done = fleet.ingest([s.sample(5), s.sample(7), s.sample(6), s.sample(6)], now=0.3)
    assert counts(done) == (4, 3, 2, 0, 1)
    model = fleet.model("dupbuf")
    assert (model.samples_applied, model.duplicates, model.last_seq) == (8, 5, 7)
    assert_matches(fleet, "dupbuf", _clean(spec, s, range(8)))


def test_batches_overlapping_a_hole() -> None:
    """Batch [7 … 12] behind a hole (5, 6 missing) is held row by row; batch [3 … 9] then
    brings 5, 6 (3, 4 and 7 … 9 are duplicates), and 5 … 12 are applied in order. A batch
    that starts in order and jumps inside applies its first rows and holds the rest."""
    spec = psi_spec()
    s = device_stream("bat", seed=21, n_samples=24)
    fleet = reorder_fleet([s], spec)
    fleet.ingest([s.batch(0, 5)], now=0.0)
    held = fleet.ingest([s.batch(7, 13)], now=0.1)
    assert counts(held) == (6, 0, 0, 0, 0)
    assert fleet.held("bat") == 6
    filled = fleet.ingest([s.batch(3, 10)], now=0.2)
    assert counts(filled) == (7, 8, 5, 0, 6)
    assert fleet.model("bat").last_seq == 12
    assert_matches(fleet, "bat", _clean(spec, s, range(13)))
    # One message whose rows are 13, 14, then 17 … 19: a SampleBatch must be strictly
    # increasing, not consecutive.
    ks = [13, 14, 17, 18, 19]
    assert s.Psi is not None
    jumpy = SampleBatch(seq=ks, t=s.t[ks], y=s.Y[ks], psi=s.Psi[ks])
    result = fleet.ingest([("bat", codec.encode(jumpy), codec.MSGPACK_ENCODING)], now=0.3)
    assert counts(result) == (5, 2, 0, 0, 0)
    assert fleet.held("bat") == 3
    rest = fleet.ingest([s.batch(15, 24)], now=0.4)
    assert counts(rest) == (9, 9, 3, 0, 3)
    assert_matches(fleet, "bat", _clean(spec, s, range(24)))
    assert nothing_held(fleet)


def test_library_plant_psi_built_for_released_samples() -> None:
    """A library plant with inputs (dc_motor: Ψ built by the service from y and u): held
    samples keep their y and u, some carry their own Ψ; Ψ is built when they are applied,
    and θ̂ is bit-identical to the in-order run."""
    traj = get_system("dc_motor").simulate(n_steps=60, seed=5)
    spec = PlantSpec(library=traj.library, dt=traj.dt)
    own = traj.library.psi_batch(traj.y, traj.u, dt=traj.dt) * 1.25
    s = Stream("lib", traj.y, own, traj.u)
    order = [*range(10), 12, 13, 10, 11, *range(14, 30), 33, 31, 32, 30, *range(34, 60)]
    shuffled, straight = Fleet(reorder_window_s=WINDOW), Fleet()
    for fleet in (shuffled, straight):
        fleet.register("lib", spec)
    for i in range(0, 60, 7):
        got = shuffled.ingest([s.sample(k, psi=k % 3 == 0) for k in order[i:i + 7]],
                              now=0.01 * i)
        straight.ingest([s.sample(k, psi=k % 3 == 0) for k in range(i, min(i + 7, 60))],
                        now=0.01 * i)
        assert (got.rejected, got.gaps, got.duplicates) == (0, 0, 0)
    assert shuffled.model("lib").last_seq == 59
    assert nothing_held(shuffled)
    assert snap(shuffled.observer("lib")) == snap(straight.observer("lib"))


# --------------------------------------------------------------------------- other plants, registry


def test_other_plants_are_untouched() -> None:
    """One plant holds while nine others stream in order in the same micro-batches (through
    the vectorised decoder): they are applied at once, bit-identical to clean runs, and only
    the holding plant is in the buffer."""
    spec = psi_spec()
    streams = [device_stream(f"u{i}", seed=40 + i, n_samples=12) for i in range(10)]
    victim = streams[4]
    fleet = reorder_fleet(streams, spec)
    first = [s.sample(k) for k in range(6) for s in streams if s is not victim or k != 3]
    result = fleet.ingest(first, now=0.0)
    assert counts(result) == (59, 57, 0, 0, 0)  # the victim's 4 and 5 wait for its 3
    assert fleet.holding == 1
    assert fleet.held(victim.plant_id) == 2
    second = fleet.ingest([s.sample(k) for k in range(6, 12) for s in streams], now=0.5)
    assert counts(second) == (60, 54, 0, 0, 0)
    for s in streams:
        if s is not victim:
            assert fleet.held(s.plant_id) == 0
            assert_matches(fleet, s.plant_id, _clean(spec, s, range(12)))
    late = fleet.ingest([victim.sample(3)], now=0.7)
    assert counts(late) == (1, 9, 0, 0, 8)
    assert_matches(fleet, victim.plant_id, _clean(spec, victim, range(12)))
    assert nothing_held(fleet)


def test_registry_changes_and_held_samples() -> None:
    """A reset keeps what is held (the plant's next samples, for the new epoch); a replace or
    an unregister discards it, and the counts of held samples and bytes go back to zero."""
    spec = psi_spec()
    s = device_stream("reg", seed=22, n_samples=10)
    fleet = reorder_fleet([s], spec)
    fleet.ingest([s.sample(k) for k in range(4)], now=0.0)
    fleet.ingest([s.sample(5), s.sample(6)], now=0.1)
    fleet.reset("reg")
    assert fleet.held("reg") == 2
    result = fleet.ingest([s.sample(4)], now=0.2)
    assert counts(result) == (1, 3, 0, 0, 2)
    fresh = offline_observer(spec, s.Y[4])  # the new epoch starts from its first sample
    assert s.Psi is not None
    for k in (4, 5, 6):
        fresh.step(s.Y[k], s.Psi[k])
    assert raw(fleet.model("reg").theta) == raw(fresh.theta_hat)
    fleet.ingest([s.sample(8)], now=0.3)
    assert fleet.held_samples == 1
    other = psi_spec(every=5)
    fleet.register("reg", other, replace=True)
    assert nothing_held(fleet)
    assert fleet.model("reg").last_seq == 6
    fleet.ingest([s.sample(9)], now=0.4)
    assert fleet.held("reg") == 1
    fleet.unregister("reg")
    assert nothing_held(fleet)
    assert counts(fleet.expire(100.0)) == (0, 0, 0, 0, 0)  # its stale deadline is skipped


def test_reorder_settings_are_checked() -> None:
    for kw in ({"reorder_window_s": -1.0}, {"reorder_window_s": float("inf")},
               {"reorder_max_samples": 0}, {"reorder_max_bytes": 0}):
        with pytest.raises(InvalidArgumentError):
            Fleet(**kw)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- live


class _Router:
    """tests/_router.py as a child process, stopped by its PID."""

    def __init__(self, log: Path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self._log = log.open("wb")
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).with_name("_router.py")), self.endpoint],
            stdout=self._log, stderr=subprocess.STDOUT)
        wait_for_listener(self.endpoint)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:  # pragma: no cover
                self.proc.kill()
                self.proc.wait(timeout=20)
        self._log.close()


@pytest.fixture
def router(tmp_path: Path) -> Iterator[_Router]:
    r = _Router(tmp_path / "router.log")
    try:
        yield r
    finally:
        r.stop()


def _service(router: _Router, data_dir: Path, **kw: Any) -> WyndaService:
    settings = ServiceSettings(zenoh_mode="client", connect=[router.endpoint], listen=[],
                               data_dir=data_dir, snapshot_interval_s=0.2, **kw)
    service = WyndaService(settings)
    service.start()
    return service


def test_repair_fetch_fills_a_hole_the_subscriber_cannot(router: _Router,
                                                         tmp_path: Path) -> None:
    """A service stops; the device goes on publishing into its advanced publisher's cache.
    The next service fetches only the newest cached message as history
    (``history_max_samples=1``), so the first sample it sees jumps over everything sent while
    it was down, and Zenoh's per-publisher state has moved past the rest. The jump makes the
    plant hold that sample and fetch the device's cache directly: the hole fills, nothing is a
    gap, and θ̂ equals the uninterrupted run."""
    spec = PlantSpec(n_states=2, n_params=2, dt=0.01, publish={"every": 10_000})
    rng = np.random.default_rng(7)
    K, batch = 300, 20
    Y = rng.standard_normal((K, 2))
    Psi = 0.01 * rng.standard_normal((K, 2, 2))
    data_dir = tmp_path / "data"
    first = _service(router, data_dir)
    with WyndaClient(router.endpoint, cache_size=100) as client:
        client.wait_for_service(timeout=30.0)
        client.register("rep", spec)
        for a in range(0, 100, batch):
            client.publish_batch("rep", Y[a:a + batch], psi=Psi[a:a + batch])
        wait_until(lambda: first.fleet.last_seq(first.fleet.get("rep")) == 99, "seq 99")
        first.stop()
        for a in range(100, K, batch):  # nobody subscribes: only the cache keeps these
            client.publish_batch("rep", Y[a:a + batch], psi=Psi[a:a + batch])
        second = _service(router, data_dir, history_max_samples=1, reorder_window_ms=10_000)
        try:
            def done() -> bool:
                with second._lock:
                    return second.fleet.last_seq(second.fleet.get("rep")) == K - 1
            wait_until(done, f"seq {K - 1} after the restart", timeout=30.0)
            with second._lock:
                snapshot = second.fleet.model("rep")
            assert (snapshot.samples_applied, snapshot.gaps, snapshot.unrecovered,
                    snapshot.rejected) == (K, 0, 0, 0)
            assert second.counters.repairs >= 1
            assert second.counters.reordered >= batch
        finally:
            second.stop()
    reference = offline_observer(spec, Y[0])
    for k in range(K):
        reference.step(Y[k], Psi[k])
    np.testing.assert_allclose(snapshot.theta, reference.theta_hat, rtol=1e-12, atol=0)


def test_the_worker_expires_holes_and_a_stop_waits_out_the_window(tmp_path: Path) -> None:
    """A live service (window 1 s). 0, 1, 2, 5, 6 arrive and nothing after: the worker gives
    the hole up when the window ends although no sample arrives (gap 2, one report, 5 and 6
    applied). Then 9 arrives (7, 8 missing) and the service is stopped at once: the stop
    keeps the subscriber up for the rest of the window, then applies 9 with its gap before
    the final checkpoint, as a restart shows."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ServiceSettings(listen=[endpoint], data_dir=tmp_path / "data",
                               reorder_window_ms=1000.0)
    spec = PlantSpec(n_states=2, n_params=2, dt=0.01)
    rng = np.random.default_rng(8)
    Y, Psi = rng.standard_normal((10, 2)), 0.01 * rng.standard_normal((10, 2, 2))
    service = WyndaService(settings)
    service.start()
    try:
        with zenoh.open(client_config(endpoint)) as session:
            assert register(session, "stop", spec).ok
            errors: list[ErrorReport] = []
            sub = session.declare_subscriber(
                keys.plant_key("stop", "error"),
                lambda s: errors.append(codec.decode(s.payload.to_bytes(),
                                                     str(s.encoding), ErrorReport)))
            time.sleep(0.3)  # the subscription reaches the service before the report

            def put(k: int) -> None:
                session.put(keys.plant_key("stop", "sample"),
                            codec.encode(Sample(seq=k, t=0.01 * k, y=Y[k], psi=Psi[k])),
                            encoding=codec.MSGPACK_ENCODING)

            for k in (0, 1, 2, 5, 6):
                put(k)
            wait_until(lambda: service.fleet.held_samples == 2, "two samples held")
            held_at = time.monotonic()
            wait_until(lambda: service.fleet.held_samples == 0, "the window to end")
            assert time.monotonic() - held_at > 0.5  # (not before the window: ~1 s)
            with service._lock:
                model = service.fleet.model("stop")
            assert (model.last_seq, model.samples_applied, model.gaps) == (6, 5, 2)
            wait_until(lambda: len(errors) == 1, "the gap report")
            put(9)
            wait_until(lambda: service.fleet.held_samples == 1, "9 held")
            began = time.monotonic()
            service.stop()
            took = time.monotonic() - began
            # 9's gap was reported while the service still published (the worker expires it
            # at the end of its window, which the stop waits for).
            wait_until(lambda: len(errors) == 2, "the second gap report", timeout=5.0)
            sub.undeclare()
    finally:
        service.stop()
    assert 0.3 < took < 1.0 + 5.0  # the rest of the window (+ an allowance for a busy machine)
    assert [(r.code, r.seq) for r in errors] == [("gap", 5), ("gap", 9)]
    again = WyndaService(settings)
    again.start()
    try:
        model = again.fleet.model("stop")
    finally:
        again.stop()
    assert (model.last_seq, model.samples_applied, model.gaps) == (9, 6, 4)


def test_overload_switches_reordering_off_and_calm_switches_it_back(tmp_path: Path) -> None:
    """While the ingest queue drops messages the service applies holes as gaps at once (the
    held samples are flushed), and reorders again once it has not dropped for a window."""
    spec = psi_spec()
    s = device_stream("load", seed=21, n_samples=12)
    svc = WyndaService(ServiceSettings(data_dir=tmp_path, reorder_window_ms=WINDOW * 1000))
    fleet = svc.fleet
    assert fleet.register("load", spec).created
    fleet.ingest([s.sample(k) for k in range(5)], now=0.0)
    fleet.ingest([s.sample(7)], now=0.5)  # 5 and 6 missing: 7 is held
    assert fleet.held("load") == 1
    svc._reorder_under_load(WINDOW, now=1.0)  # nothing dropped: no change
    assert (fleet.reorder_window, fleet.held("load")) == (WINDOW, 1)

    svc._dropped += 3  # the queue overflowed
    svc._reorder_under_load(WINDOW, now=1.1)
    assert fleet.reorder_window == 0.0
    assert nothing_held(fleet)  # 7 applied, 5 and 6 counted as a gap
    model = fleet.model("load")
    assert (model.last_seq, model.gaps) == (7, 2)
    assert svc.counters.gaps == 2
    jumped = fleet.ingest([s.sample(10)], now=1.2)  # a new hole: applied at once
    assert (jumped.applied, jumped.gaps) == (1, 2)

    svc._reorder_under_load(WINDOW, now=1.1 + WINDOW / 2)  # calm, but not for a window yet
    assert fleet.reorder_window == 0.0
    svc._queue.append(("p", b"", "application/msgpack"))  # calm for a window, not drained
    svc._reorder_under_load(WINDOW, now=1.1 + WINDOW)
    assert fleet.reorder_window == 0.0
    svc._queue.clear()
    svc._reorder_under_load(WINDOW, now=1.1 + WINDOW)
    assert fleet.reorder_window == WINDOW
    fleet.ingest([s.sample(11)], now=4.0)
    assert fleet.model("load").last_seq == 11
