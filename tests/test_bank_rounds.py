"""`ObserverBank.step_rounds`: several rounds in one call, equal to `step` round by round.

The oracle is a twin bank (built from the same observers) stepped with one `step` call per
round. Equality is bit for bit: every state array of every plant (`get(slot).snapshot()`) and
every returned output are compared as raw bytes. Validation failures must raise
`InvalidArgumentError` naming the offending argument and leave the bank bit-identical.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

from schemas.errors import InvalidArgumentError
from service.engine import BankStepResult, ObserverBank, StreamStepResult, WyNDAObserver
from service.engine._layout import STREAM_FIELDS

N, P = 2, 6
OUTPUTS = ("theta_hat", "x_hat", "theta_std", "innovation", "nis", "ok")

# --------------------------------------------------------------------------- helpers


def observer(seed: int, *, safeguards: bool = True) -> WyNDAObserver:
    """The brief's (2, 6) observer, with a seeded x0 so that plants differ."""
    x0 = 0.1 * np.random.default_rng(1000 + seed).normal(size=N)
    return WyNDAObserver(N, P, 0.995, 0.999, 0.1 * np.eye(N), 1000.0 * np.eye(P), np.eye(N),
                         np.eye(N), x0, np.zeros(P), safeguards=safeguards)


def twin_banks(count: int, plain: Sequence[int] = ()) -> tuple[ObserverBank, ObserverBank,
                                                                list[int]]:
    """Two banks holding the same `count` plants (those in `plain` with safeguards off)."""
    a, b = ObserverBank(N, P), ObserverBank(N, P)
    slots = []
    for i in range(count):
        obs = observer(i, safeguards=i not in plain)
        slot = a.add(obs)
        assert b.add(obs) == slot
        slots.append(slot)
    return a, b, slots


def rounds_data(slots: Sequence[int], sizes: Sequence[int], seed: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rounds of the given sizes, each a random subset of distinct `slots`; y ~ N(0, 1),
    Ψ ~ 0.01·N(0, 1)."""
    rng = np.random.default_rng(seed)
    chosen = [rng.permutation(np.asarray(slots))[:size] for size in sizes]
    slot_rows = np.concatenate(chosen).astype(np.int64)
    bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    m = slot_rows.shape[0]
    return slot_rows, rng.normal(size=(m, N)), 0.01 * rng.normal(size=(m, N, P)), bounds


def state_bytes(bank: ObserverBank) -> dict[int, dict[str, Any]]:
    """Every plant's snapshot, arrays as (dtype, shape, raw bytes): equal means bit-identical."""
    out: dict[int, dict[str, Any]] = {}
    for slot in bank:
        snap = bank.get(slot).snapshot()
        out[slot] = {
            key: (v.dtype.str, v.shape, v.tobytes()) if isinstance(v, np.ndarray) else v
            for key, v in snap.items()
        }
        theta = bank.get(slot).theta_hat
        out[slot]["theta_hat()"] = theta.tobytes()
    return out


def raw(a: np.ndarray) -> tuple[str, tuple[int, ...], bytes]:
    return a.dtype.str, a.shape, np.ascontiguousarray(a).tobytes()


def step_by_round(bank: ObserverBank, slots: np.ndarray, Y: np.ndarray, Psi: np.ndarray,
                  bounds: np.ndarray) -> list[BankStepResult]:
    """The oracle: one `step` per round, in order."""
    return [bank.step(slots[a:b], Y[a:b], Psi[a:b])
            for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True)]


def assert_same_outputs(got: BankStepResult, rounds: list[BankStepResult],
                        bounds: np.ndarray) -> None:
    """`got` (one step_rounds call) equals the per-round results, outputs and errors."""
    for name in OUTPUTS:
        want = np.concatenate([getattr(r, name) for r in rounds])
        assert raw(getattr(got, name)) == raw(want), name
    assert got.slots.tolist() == np.concatenate([r.slots for r in rounds]).tolist()
    want_rows: dict[int, type] = {}
    want_slots: dict[int, type] = {}
    for a, r in zip(bounds[:-1].tolist(), rounds, strict=True):
        for row, err in r.row_errors.items():
            want_rows[a + row] = type(err)
        for slot, err in r.errors.items():
            want_slots.setdefault(slot, type(err))
    assert {k: type(v) for k, v in got.row_errors.items()} == want_rows
    assert {k: type(v) for k, v in got.errors.items()} == want_slots


# --------------------------------------------------------------------------- equality


SCENARIOS = {
    # plants in several rounds, rounds of different sizes, empty rounds
    "mixed-sizes": (10, (), (10, 3, 0, 7, 10, 0, 0, 1, 5)),
    # more than 64 plants per round: several kernel blocks, partial last blocks
    "wide": (150, (), (150, 130, 65, 64, 63, 1, 0, 129)),
    # safeguards=False plants mixed in: the whole call goes through the reference path
    "plain-mixed": (20, (0, 3, 7, 11, 19), (20, 4, 0, 13, 20, 1)),
    "plain-wide": (90, tuple(range(0, 90, 9)), (90, 70, 65, 2)),
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_step_rounds_equals_step_per_round(name: str) -> None:
    """step_rounds ≡ step called once per round, bit for bit (states and outputs)."""
    count, plain, sizes = SCENARIOS[name]
    bank, oracle, slots = twin_banks(count, plain)
    S, Y, Psi, bounds = rounds_data(slots, sizes, seed=len(name))
    for call in range(3):  # several calls in a row: later calls start from stepped states
        got = bank.step_rounds(S, Y, Psi, bounds)
        want = step_by_round(oracle, S, Y, Psi, bounds)
        assert got.ok.all()
        assert_same_outputs(got, want, bounds)
        assert state_bytes(bank) == state_bytes(oracle)
        S, Y, Psi, bounds = rounds_data(slots, sizes, seed=100 * len(name) + call + 1)


def test_step_rounds_equals_single_observers() -> None:
    """A plant's rows across rounds are applied in round order, as WyNDAObserver.step would."""
    bank, _, slots = twin_banks(12, plain=(5,))
    S, Y, Psi, bounds = rounds_data(slots, (12, 6, 0, 12, 3), seed=7)
    singles = {slot: observer(i, safeguards=i != 5) for i, slot in enumerate(slots)}
    got = bank.step_rounds(S, Y, Psi, bounds)
    for row, slot in enumerate(S.tolist()):
        state = singles[slot].step(Y[row], Psi[row])
        assert raw(got.theta_hat[row]) == raw(state.theta_hat)
        assert raw(got.x_hat[row]) == raw(state.x_hat)
    for slot, single in singles.items():
        assert raw(bank.get(slot).theta_hat) == raw(single.theta_hat)
        assert raw(bank.get(slot).snapshot()["P_theta"]) == raw(single.snapshot()["P_theta"])


def test_stepped_state_changes() -> None:
    """Guard for the equality tests: a round does move θ̂ (they do not compare no-ops)."""
    bank, _, slots = twin_banks(3)
    before = state_bytes(bank)
    S, Y, Psi, bounds = rounds_data(slots, (3, 3), seed=1)
    bank.step_rounds(S, Y, Psi, bounds)
    after = state_bytes(bank)
    assert all(after[s]["theta_hat"] != before[s]["theta_hat"] for s in slots)


@pytest.mark.parametrize("plain", [(), (2, 4)], ids=["guarded", "plain-mixed"])
@pytest.mark.parametrize("where", ["y", "Psi"])
def test_bad_row_rejected_alone(plain: tuple[int, ...], where: str) -> None:
    """A NaN row is rejected alone: its plant keeps its state for that row, `row_errors` is
    keyed by global row, `errors` by slot, and the plant's later rounds still step."""
    bank, oracle, slots = twin_banks(70, plain)
    sizes = (70, 70, 70)
    S, Y, Psi, bounds = rounds_data(slots, sizes, seed=11)
    victims = [slots[2], slots[4], slots[40]]  # plain (in the second case) and guarded
    bad_rows = []
    for r, victim in zip((0, 1, 1), victims, strict=True):
        row = int(bounds[r]) + int(np.flatnonzero(S[bounds[r]:bounds[r + 1]] == victim)[0])
        if where == "y":
            Y[row, 1] = np.nan
        else:
            Psi[row, 0, 3] = np.nan
        bad_rows.append(row)
    singles = {slot: observer(i, safeguards=i not in plain) for i, slot in enumerate(slots)}

    got = bank.step_rounds(S, Y, Psi, bounds)
    assert_same_outputs(got, step_by_round(oracle, S, Y, Psi, bounds), bounds)
    assert state_bytes(bank) == state_bytes(oracle)

    assert sorted(got.row_errors) == sorted(bad_rows)
    assert sorted(got.errors) == sorted(victims)
    assert np.flatnonzero(~got.ok).tolist() == sorted(bad_rows)
    assert np.isnan(got.theta_hat[bad_rows]).all()
    for row, slot in enumerate(S.tolist()):  # the oracle skips exactly the bad rows
        if row not in bad_rows:
            state = singles[slot].step(Y[row], Psi[row])
            assert raw(got.theta_hat[row]) == raw(state.theta_hat)
    for slot in slots:
        assert raw(bank.get(slot).theta_hat) == raw(singles[slot].theta_hat)


def test_empty_call_is_a_no_op() -> None:
    """No rows (bounds [0] or [0, 0, 0]) steps nothing and returns empty outputs."""
    bank, _, _ = twin_banks(3)
    before = state_bytes(bank)
    for bounds in ([0], [0, 0, 0]):
        got = bank.step_rounds(np.zeros(0, dtype=np.int64), np.zeros((0, N)),
                               np.zeros((0, N, P)), bounds)
        assert got.theta_hat.shape == (0, P)
        assert not got.errors
    assert state_bytes(bank) == before


# --------------------------------------------------------------------------- validation


def _case(kind: str, slots: list[int]) -> tuple[Any, Any, Any, Any, str]:
    """A refused call: (slots, Y, Psi, bounds, the argument the error must name)."""
    a, b, c = slots[:3]
    good_s = [a, b, c, a, b]
    Y = np.ones((5, N))
    Psi = 0.01 * np.ones((5, N, P))
    bounds: Any = [0, 3, 5]
    s: Any = good_s
    name = "bounds"
    if kind == "repeat-in-round":
        s, name = [a, b, a, c, b], "slots"
    elif kind == "repeat-in-late-round":
        s, bounds, name = [a, b, c, a, a], [0, 3, 5], "slots"
    elif kind == "bounds-not-from-0":
        bounds = [1, 3, 5]
    elif kind == "bounds-not-to-end":
        bounds = [0, 3, 4]
    elif kind == "bounds-past-end":
        bounds = [0, 3, 6]
    elif kind == "bounds-decreasing":
        bounds = [0, 4, 3, 5]
    elif kind == "bounds-float":
        bounds = [0.0, 3.0, 5.0]
    elif kind == "bounds-fractional":
        bounds = [0, 2.5, 5]
    elif kind == "bounds-empty":
        bounds = []
    elif kind == "bounds-2d":
        bounds = [[0, 3, 5]]
    elif kind == "unknown-slot":
        s, name = [a, b, c, a, 999], "slots"
    elif kind == "negative-slot":
        s, name = [a, b, c, -1, b], "slots"
    elif kind == "float-slots":
        s, name = [float(v) for v in good_s], "slots"
    elif kind == "Y-rows":
        Y, name = np.ones((4, N)), "Y"
    elif kind == "Y-width":
        Y, name = np.ones((5, N + 1)), "Y"
    elif kind == "Psi-rows":
        Psi, name = np.ones((6, N, P)), "Psi"
    elif kind == "Psi-shape":
        Psi, name = np.ones((5, N, P - 1)), "Psi"
    else:  # pragma: no cover - a typo in the parameter list
        raise AssertionError(kind)
    return s, Y, Psi, bounds, name


VALIDATION = [
    "repeat-in-round", "repeat-in-late-round", "bounds-not-from-0", "bounds-not-to-end",
    "bounds-past-end", "bounds-decreasing", "bounds-float", "bounds-fractional",
    "bounds-empty", "bounds-2d", "unknown-slot", "negative-slot", "float-slots", "Y-rows",
    "Y-width", "Psi-rows", "Psi-shape",
]


@pytest.mark.parametrize("kind", VALIDATION)
def test_refused_call_names_argument_and_changes_nothing(kind: str) -> None:
    """Each malformed call raises InvalidArgumentError naming the argument; bank unchanged."""
    bank, _, slots = twin_banks(4)
    warm_S, warm_Y, warm_Psi, warm_b = rounds_data(slots, (4, 2), seed=3)
    bank.step_rounds(warm_S, warm_Y, warm_Psi, warm_b)
    before = state_bytes(bank)
    s, Y, Psi, bounds, name = _case(kind, slots)
    with pytest.raises(InvalidArgumentError) as info:
        bank.step_rounds(s, Y, Psi, bounds)
    assert name in info.value.argument
    assert state_bytes(bank) == before


def test_repeat_across_rounds_is_allowed() -> None:
    """The same slot in different rounds is the normal case, not an error (control case)."""
    bank, _, slots = twin_banks(3)
    s, Y, Psi, _, _ = _case("repeat-in-round", slots)
    got = bank.step_rounds(s, Y, Psi, [0, 2, 4, 5])  # [a, b] [a, c] [b]
    assert got.ok.all()


# --------------------------------------------------------------------------- copy


def test_copy_is_equal_and_independent() -> None:
    """copy() equals the bank at copy time; stepping either one leaves the other unchanged,
    and both evolve identically under the same data."""
    bank, _, slots = twin_banks(5, plain=(1,))
    S, Y, Psi, bounds = rounds_data(slots, (5, 3), seed=21)
    bank.step_rounds(S, Y, Psi, bounds)
    twin = bank.copy()
    at_copy = state_bytes(bank)
    assert state_bytes(twin) == at_copy
    assert list(twin) == list(bank)

    S2, Y2, Psi2, b2 = rounds_data(slots, (5, 5, 2), seed=22)
    twin.step_rounds(S2, Y2, Psi2, b2)
    assert state_bytes(bank) == at_copy
    assert state_bytes(twin) != at_copy

    bank.step_rounds(S2, Y2, Psi2, b2)
    assert state_bytes(bank) == state_bytes(twin)

    S3, Y3, Psi3, b3 = rounds_data(slots, (4,), seed=23)
    bank.step_rounds(S3, Y3, Psi3, b3)
    assert state_bytes(twin) != state_bytes(bank)

    extra = twin.add(observer(99))
    assert extra not in bank
    bank.remove(slots[0])
    assert slots[0] in twin


def test_copy_of_the_first_rows_holds_those_plants_only() -> None:
    """copy(rows) (what a checkpoint takes: up to the highest occupied slot) has capacity
    `rows` and the plants below it, bit-identical; the copy steps like the bank."""
    bank, _, slots = twin_banks(6)
    S, Y, Psi, bounds = rounds_data(slots, (6, 2), seed=31)
    bank.step_rounds(S, Y, Psi, bounds)
    bank.remove(slots[2])
    twin = bank.copy(4)
    assert twin.capacity == 4
    assert bank.capacity > 4
    assert list(twin) == [slot for slot in bank if slot < 4]
    at_copy = state_bytes(bank)
    assert state_bytes(twin) == {slot: at_copy[slot] for slot in twin}
    kept = [slot for slot in twin]
    S2, Y2, Psi2, b2 = rounds_data(kept, (len(kept),), seed=32)
    assert twin.step_rounds(S2, Y2, Psi2, b2).ok.all()
    bank.step_rounds(S2, Y2, Psi2, b2)
    assert state_bytes(twin) == {slot: state_bytes(bank)[slot] for slot in twin}


def test_take_holds_the_chosen_plants_in_that_order() -> None:
    """take(slots) (what a checkpoint of a few plants copies): slot i holds the plant of
    slots[i], bit-identical, and steps like it; the bank is untouched; a free slot is
    refused."""
    bank, _, slots = twin_banks(6)
    S, Y, Psi, bounds = rounds_data(slots, (6, 2), seed=41)
    bank.step_rounds(S, Y, Psi, bounds)
    bank.remove(slots[2])
    chosen = [slots[4], slots[0], slots[5]]
    twin = bank.take(chosen)
    assert twin.capacity == 3
    assert list(twin) == [0, 1, 2]
    at_copy = state_bytes(bank)
    assert state_bytes(twin) == {i: at_copy[slot] for i, slot in enumerate(chosen)}
    S2, Y2, Psi2, b2 = rounds_data([0, 1, 2], (3,), seed=42)
    assert twin.step_rounds(S2, Y2, Psi2, b2).ok.all()
    assert state_bytes(bank) == at_copy
    bank.step_rounds(np.asarray(chosen)[S2], Y2, Psi2, b2)
    assert state_bytes(twin) == {i: state_bytes(bank)[slot] for i, slot in enumerate(chosen)}
    with pytest.raises(InvalidArgumentError, match="slots\\[1\\]"):
        bank.take([slots[0], slots[2]])


def test_snapshot_of_a_slot_equals_the_observers_snapshot() -> None:
    """`bank.snapshot(slot)` is `bank.get(slot).snapshot()`: same keys, types and bits, and
    it restores to an observer that steps bit-identically."""
    bank, _, slots = twin_banks(5, plain=(2,))
    rows, Y, Psi, bounds = rounds_data(slots, [5], seed=11)
    bank.step_rounds(rows, Y, Psi, bounds)
    for slot in slots:
        direct, via = bank.snapshot(slot), bank.get(slot).snapshot()
        assert direct.keys() == via.keys()
        for key, value in via.items():
            if isinstance(value, np.ndarray):
                assert raw(direct[key]) == raw(value), key
            else:
                assert type(direct[key]) is type(value)
                assert direct[key] == value, key
        restored = WyNDAObserver.from_snapshot(direct)
        original = bank.get(slot)
        y, psi = Y[0], Psi[0]
        np.testing.assert_array_equal(restored.step(y, psi).theta_hat,
                                      original.step(y, psi).theta_hat)
    with pytest.raises(InvalidArgumentError):
        bank.snapshot(10_000)


# --------------------------------------------------------------------------- start_from


def test_start_from_equals_adding_observers_built_with_that_x0() -> None:
    rng = np.random.default_rng(7)
    X0 = rng.normal(size=(3, N))
    zero = WyNDAObserver(N, P, 0.995, 0.999, 0.1 * np.eye(N), 1000.0 * np.eye(P), np.eye(N),
                         np.eye(N), np.zeros(N), np.zeros(P))
    ours, oracle = ObserverBank(N, P), ObserverBank(N, P)
    slots = [ours.add(zero) for _ in range(3)]
    for i in range(3):
        oracle.add(WyNDAObserver(N, P, 0.995, 0.999, 0.1 * np.eye(N), 1000.0 * np.eye(P),
                                 np.eye(N), np.eye(N), X0[i], np.zeros(P)))
    ours.start_from(np.array(slots), X0)
    Y, Psi = rng.normal(size=(3, N)), rng.normal(size=(3, N, P))
    for bank in (ours, oracle):
        bank.step(slots, Y, Psi)
    for slot in slots:
        a, b = ours.get(slot).snapshot(), oracle.get(slot).snapshot()
        assert a.keys() == b.keys()
        for name in a:
            assert np.asarray(a[name]).tobytes() == np.asarray(b[name]).tobytes(), name


@pytest.mark.parametrize(("slots", "X0", "field"), [
    ([0, 9], np.zeros((2, N)), "slots[1]"),
    ([0, 1], np.zeros((3, N)), "X0"),
    ([0, 1], np.array([[0.0, np.nan], [0.0, 0.0]]), "X0"),
])
def test_start_from_refuses_bad_input_and_changes_nothing(slots: list[int], X0: np.ndarray,
                                                          field: str) -> None:
    bank, _, _ = twin_banks(2)
    before = [bank.get(s).snapshot() for s in (0, 1)]
    with pytest.raises(InvalidArgumentError) as info:
        bank.start_from(slots, X0)
    assert info.value.argument == field
    after = [bank.get(s).snapshot() for s in (0, 1)]
    for a, b in zip(before, after, strict=True):
        for name in a:
            assert np.asarray(a[name]).tobytes() == np.asarray(b[name]).tobytes()


# --------------------------------------------------------------------------- runs


def runs_data(slots: Sequence[int], lengths: Sequence[int], seed: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows grouped by plant: plant slots[i] gets lengths[i] rows (0: not in the call), the
    plants in a shuffled order; (slots per row, Y, Psi, run bounds)."""
    rng = np.random.default_rng(seed)
    pick = [i for i in rng.permutation(len(slots)).tolist() if lengths[i] > 0]
    slot_rows = np.repeat(np.asarray(slots, dtype=np.int64)[pick],
                          np.asarray(lengths)[pick]).astype(np.int64)
    runs = np.concatenate([[0], np.cumsum(np.asarray(lengths)[pick])]).astype(np.int64)
    m = slot_rows.shape[0]
    return slot_rows, rng.normal(size=(m, N)), 0.01 * rng.normal(size=(m, N, P)), runs


def as_rounds(slots: np.ndarray, runs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same rows for `step_rounds`: (row permutation into round order, round bounds)."""
    rank = np.arange(slots.shape[0]) - np.repeat(runs[:-1], np.diff(runs))
    order = np.argsort(rank, kind="stable")
    bounds = np.searchsorted(rank[order], np.arange(int(rank.max(initial=-1)) + 2))
    return order, bounds.astype(np.int64)


def merged(rounds: list[BankStepResult]) -> dict[str, np.ndarray]:
    """The per-round results' OUTPUTS, concatenated in round order."""
    return {name: np.concatenate([getattr(r, name) for r in rounds])
            for name in (*OUTPUTS, *STREAM_FIELDS)}


RUN_SCENARIOS = {
    # runs of very different lengths: a block's lanes finish at different rows
    "uneven": (10, (), [1, 7, 0, 3, 12, 1, 1, 5, 9, 2]),
    # more than 64 plants: several blocks, the last one partial
    "wide": (150, (), [(i * 37) % 11 + 1 for i in range(150)]),
    # one row each (singles), and one long run among them
    "singles": (80, (), [1] * 79 + [40]),
    # safeguards=False plants mixed in: the reference path, round by round
    "plain-mixed": (20, (0, 3, 7), [(i % 4) + 1 for i in range(20)]),
}


@pytest.mark.parametrize("split", [None, 1, 2, 3], ids=["serial", "1-part", "2-parts",
                                                        "3-parts"])
@pytest.mark.parametrize("name", list(RUN_SCENARIOS))
def test_step_runs_equals_step_rounds(name: str, split: int | None) -> None:
    """step_runs_unchecked ≡ `step` called once per round on the same rows (round r: each
    plant's r-th row), bit for bit, with the runs in one loop or split into parts; several
    calls in a row. (Not step_rounds as the oracle: it now takes the runs path itself.)"""
    count, plain, lengths = RUN_SCENARIOS[name]
    bank, oracle, slots = twin_banks(count, plain)
    for call in range(3):
        S, Y, Psi, runs = runs_data(slots, lengths, seed=17 * call + len(name))
        parts = None if split is None else np.unique(np.linspace(
            0, runs.shape[0] - 1, split + 1).astype(np.int64))
        got = bank.step_runs_unchecked(S, Y, Psi, runs, parts)
        order, bounds = as_rounds(S, runs)
        want = merged(step_by_round(oracle, S[order], Y[order], Psi[order], bounds))
        assert got.ok.all()
        assert got.slots.tolist() == S.tolist()
        for field in (*STREAM_FIELDS, "ok"):
            assert raw(getattr(got, field)[order]) == raw(want[field]), field
        assert state_bytes(bank) == state_bytes(oracle)


def test_stream_result_holds_exactly_the_stream_fields() -> None:
    """The stream result's arrays are the layout's STREAM_FIELDS, no more (what the kernel
    writes out) and no fewer (what the Fleet and the detector read)."""
    arrays = [f for f in StreamStepResult.__dataclass_fields__ if f not in (
        "slots", "ok", "errors", "row_errors")]
    assert arrays == list(STREAM_FIELDS)
    bank, _, slots = twin_banks(3)
    S, Y, Psi, runs = runs_data(slots, [2, 1, 3], seed=5)
    got = bank.step_runs_unchecked(S, Y, Psi, runs)
    assert isinstance(got, StreamStepResult)
    shapes = {name: getattr(got, name).shape for name in STREAM_FIELDS}
    assert shapes == {"x_hat": (6, N), "theta_hat": (6, P), "theta_std": (6, P),
                      "innovation": (6, N), "nis": (6,), "Gamma_prior": (6, N, P)}


def test_step_runs_bad_row_mid_run() -> None:
    """A NaN row inside a run is refused alone: the plant's next rows step from the state
    before it, its lane-mates are unaffected, exactly as through `step` round by round."""
    bank, oracle, slots = twin_banks(70)
    S, Y, Psi, runs = runs_data(slots, [5] * 70, seed=3)
    bad = [int(runs[2]) + 2, int(runs[40]) + 0, int(runs[69]) + 4]
    Y[bad[0], 0] = np.nan
    Psi[bad[1], 1, 2] = np.inf
    Y[bad[2], 1] = np.nan
    got = bank.step_runs_unchecked(S, Y, Psi, runs)
    order, bounds = as_rounds(S, runs)
    want = merged(step_by_round(oracle, S[order], Y[order], Psi[order], bounds))
    assert np.flatnonzero(~got.ok).tolist() == sorted(bad)
    assert sorted(got.row_errors) == sorted(bad)
    assert sorted(got.errors) == sorted(int(S[row]) for row in bad)
    for field in (*STREAM_FIELDS, "ok"):
        assert raw(getattr(got, field)[order]) == raw(want[field]), field
    assert state_bytes(bank) == state_bytes(oracle)
