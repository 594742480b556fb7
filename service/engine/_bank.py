"""`ObserverBank`: many plants of one shape (n, p), stored as rows of 2-D arrays and stepped
together in one compiled loop.

Each plant is one row of ``states`` (x̂⁻, θ̂, Px, Pθ, Γ, forgetting credit) and one row of
``configs`` (λx, λθ, trace cap, variant, safeguards, Rx, Rθ) — the layout of `_layout.py`. The
per-row arithmetic is the very function `WyNDAObserver.step` calls, so a bank step equals the
single-plant step bit for bit, safeguards and validation included.

Bad rows: a step over m slots validates the *batch* first (slot ids, array shapes, dtypes) and
refuses the whole call on any error there, changing nothing. A *row* whose values are bad
(non-finite y or Ψ) or whose update would not be finite is rejected alone: its plant is left
untouched, its outputs are NaN, its error is in `BankStepResult.errors` under its slot, and the
other rows still step. A fleet service must not let one broken device stall its neighbours.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from schemas.checks import as_array, check_count
from schemas.errors import InvalidArgumentError
from service.engine import _kernel
from service.engine._capacity import zeros
from service.engine._errors import NumericalError
from service.engine._layout import (
    CFG_LAMBDA_THETA,
    CFG_SAFEGUARDS,
    CFG_TRACE_CAP,
    CFG_VARIANT,
    Layout,
    layout,
)
from service.engine._observer import (
    WyNDAObserver,
    snapshot_columns,
    snapshot_of_rows,
    status_error,
)
from service.engine._reference import step_plain

__all__ = ["BankStepResult", "KernelArrays", "ObserverBank", "StreamStepResult", "run_bounds"]


def run_bounds(slots: np.ndarray) -> np.ndarray:
    """Where each plant's run starts in rows grouped by plant (`slots`, each plant's rows
    together), and len(slots) last: run i is rows ``[bounds[i], bounds[i+1])``."""
    new_plant = np.ones(slots.shape[0], dtype=bool)
    new_plant[1:] = slots[1:] != slots[:-1]
    return np.append(np.flatnonzero(new_plant), slots.shape[0])


_Blocks = tuple[tuple[str, int, int, tuple[int, ...]], ...]


def _blocks(fields: tuple[tuple[str, int, tuple[int, ...]], ...]) -> _Blocks:
    """(name, start, stop, shape) of each output column block, computed once per bank:
    building them per call was most of a small bank's step time (~13 np.prod calls)."""
    return tuple((name, start, start + math.prod(shape), shape) for name, start, shape in fields)


def _views(outs: np.ndarray, blocks: _Blocks) -> dict[str, np.ndarray]:
    m = outs.shape[0]
    return {name: outs[:, start:stop].reshape((m, *shape)) for name, start, stop, shape in blocks}


class KernelArrays(NamedTuple):
    """What `ObserverBank.kernel_arrays` returns: the per-shape offsets into a state row, the
    (capacity, ·) states and configs, the stream output columns, the kernel's scratch size,
    and where each `_layout.STREAM_FIELDS` block starts in a stream output row."""

    offsets: np.ndarray
    states: np.ndarray
    configs: np.ndarray
    stream_columns: np.ndarray
    scratch: int
    stream_starts: np.ndarray


@dataclass(slots=True)
class BankStepResult:
    """Outputs of one bank step, row r for ``slots[r]``; arrays are fresh (never bank state).

    Fields are those of `ObserverState` with a leading axis of length m, and `Gamma_prior`,
    the Γ each row's step started from (the state's Γ before it; `Gamma` is the next one),
    which `DriftBank.update` reads. Rows whose plant was rejected hold NaN; `ok` tells them
    apart and `errors` says why, keyed by slot.
    """

    slots: np.ndarray
    ok: np.ndarray
    x_hat: np.ndarray
    theta_hat: np.ndarray
    x_pred: np.ndarray
    theta_pred: np.ndarray
    P_x: np.ndarray
    P_theta: np.ndarray
    Gamma: np.ndarray
    K_x: np.ndarray
    K_theta: np.ndarray
    innovation: np.ndarray
    theta_std: np.ndarray
    nis: np.ndarray
    forgetting: np.ndarray
    Gamma_prior: np.ndarray
    errors: dict[int, InvalidArgumentError | NumericalError] = field(default_factory=dict)
    row_errors: dict[int, InvalidArgumentError | NumericalError] = field(default_factory=dict)

    def raise_for_errors(self) -> None:
        """Raise the first row's error, if any row was rejected."""
        for error in self.errors.values():
            raise error


@dataclass(slots=True)
class StreamStepResult:
    """What `ObserverBank.step_runs_unchecked` returns: the `BankStepResult` fields a streaming
    caller reads from each row (`_layout.STREAM_FIELDS`), with the same values; the
    covariances, the gains, the next Γ and the predictions are not written out."""

    slots: np.ndarray
    ok: np.ndarray
    x_hat: np.ndarray
    theta_hat: np.ndarray
    theta_std: np.ndarray
    innovation: np.ndarray
    nis: np.ndarray
    Gamma_prior: np.ndarray
    errors: dict[int, InvalidArgumentError | NumericalError] = field(default_factory=dict)
    row_errors: dict[int, InvalidArgumentError | NumericalError] = field(default_factory=dict)


class ObserverBank:
    """B observers of one shape in arrays (B, ·); see the module docstring.

    Args:
        n_states, n_params: the shape every plant in this bank has.
        capacity: rows allocated up front; the bank doubles when full.
    """

    def __init__(self, n_states: int, n_params: int, *, capacity: int = 16) -> None:
        n = check_count(n_states, "n_states")
        p = check_count(n_params, "n_params")
        capacity = check_count(capacity, "capacity")
        self._layout: Layout = layout(n, p)
        self._offsets = self._layout.offsets()
        # (name, start, stop, shape) of each output column block, computed once: building them
        # per call was most of a small bank's step time (~13 np.prod calls).
        self._output_blocks = _blocks(self._layout.bank_fields())
        self._stream_blocks = _blocks(self._layout.stream_fields())
        self._all_columns = np.arange(self._layout.output_size, dtype=np.int64)
        self._stream_columns = self._layout.stream_columns()
        self._stream_starts = np.array([start for _, start, _, _ in self._stream_blocks],
                                       dtype=np.int64)
        self._scratch = _kernel.scratch_rows(n, p)
        self._states = zeros((capacity, self._layout.state_size))
        self._configs = zeros((capacity, self._layout.config_size))
        self._occupied = zeros(capacity, dtype=bool)
        # Slots freed by `remove`, reused first (the last freed first); then the slots from
        # `_unused` up, which no plant has used yet. (A list of every spare slot would cost a
        # Python int each: ≈ 36 B per spare row of a bank that doubled.)
        self._free: list[int] = []
        self._unused = 0

    @property
    def n_states(self) -> int:
        return self._layout.n

    @property
    def n_params(self) -> int:
        return self._layout.p

    @property
    def capacity(self) -> int:
        return int(self._occupied.shape[0])

    @property
    def bytes_per_plant(self) -> int:
        """Bytes the bank stores per plant (state row, config row and occupancy flag)."""
        return int(
            self._states.itemsize * (self._layout.state_size + self._layout.config_size) + 1
        )

    def __len__(self) -> int:
        return int(self._occupied.sum())

    def __contains__(self, slot: object) -> bool:
        if isinstance(slot, bool | np.bool_) or not isinstance(slot, int | np.integer):
            return False
        return 0 <= int(slot) < self.capacity and bool(self._occupied[int(slot)])

    def __iter__(self) -> Iterator[int]:
        return iter(int(s) for s in np.flatnonzero(self._occupied))

    def _grow(self) -> None:
        old = self.capacity
        new = 2 * old
        # Copy into `zeros` arrays rather than concatenate: the new half's pages are mapped
        # lazily and cost no memory until plants are added there (`_capacity.py`).
        for name in ("_states", "_configs", "_occupied"):
            current = getattr(self, name)
            grown = zeros((new, *current.shape[1:]), dtype=current.dtype)
            grown[:old] = current
            setattr(self, name, grown)

    def _check_observer(self, observer: object) -> WyNDAObserver:
        if not isinstance(observer, WyNDAObserver):
            raise InvalidArgumentError("observer", "a WyNDAObserver", type(observer).__name__)
        shape = (observer.n_states, observer.n_params)
        if shape != (self.n_states, self.n_params):
            raise InvalidArgumentError(
                "observer", f"(n_states, n_params) = {(self.n_states, self.n_params)}",
                f"{shape}",
            )
        return observer

    def add(self, observer: WyNDAObserver) -> int:
        """Copy `observer` into the bank; returns its slot (stable until removed)."""
        observer = self._check_observer(observer)
        if self._free:
            slot = self._free.pop()
        else:
            if self._unused == self.capacity:
                self._grow()
            slot = self._unused
            self._unused += 1
        self._states[slot] = observer._state
        self._configs[slot] = observer._cfg
        self._occupied[slot] = True
        return slot

    def _check_slot(self, slot: Any, name: str = "slot") -> int:
        if slot not in self:
            raise InvalidArgumentError(name, "an occupied slot of this bank", repr(slot))
        return int(slot)

    def _occupied_rows(self, slots: Sequence[int] | np.ndarray) -> np.ndarray:
        """`slots` as int64 rows, each an occupied slot (else InvalidArgumentError naming the
        first that is not): an integer array checked as a whole, anything else slot by slot
        (`_check_slot`: a bool, say, is no slot). Why: a checkpoint copies and snapshots a
        few plants at a time, and a check a slot (≈ 1 µs) twice a plant was a tenth of it."""
        if isinstance(slots, np.ndarray) and slots.ndim == 1 and slots.dtype.kind in "iu":
            rows = slots.astype(np.int64, copy=False)
            if not rows.size or (int(rows.min()) >= 0 and int(rows.max()) < self.capacity
                                 and bool(self._occupied[rows].all())):
                return rows
        for i, slot in enumerate(slots.tolist() if isinstance(slots, np.ndarray) else slots):
            self._check_slot(slot, f"slots[{i}]")  # (numbers, not numpy scalars, in the error)
        return np.asarray(slots, dtype=np.int64)

    def remove(self, slot: int) -> None:
        """Free a slot; its number may be reused by a later `add`."""
        slot = self._check_slot(slot)
        self._occupied[slot] = False
        self._states[slot] = 0.0
        self._configs[slot] = 0.0
        self._free.append(slot)

    def get(self, slot: int) -> WyNDAObserver:
        """An independent WyNDAObserver copy of the plant in `slot`."""
        slot = self._check_slot(slot)
        return WyNDAObserver._from_rows(self._layout, self._states[slot], self._configs[slot])

    def snapshot(self, slot: int) -> dict[str, Any]:
        """``get(slot).snapshot()``, without building the observer (5× cheaper: the service
        serialises every plant at each checkpoint)."""
        slot = self._check_slot(slot)
        return snapshot_of_rows(self._layout, self._states[slot], self._configs[slot])

    def snapshot_columns(self, slots: np.ndarray) -> list[tuple[np.ndarray, dict[str, Any]]]:
        """`snapshot` of many slots as columns (`_observer.snapshot_columns`), one set per
        variant: (positions in `slots`, columns of those slots)."""
        rows = self._occupied_rows(slots)
        variants = self._configs[rows, CFG_VARIANT]
        if not rows.size:
            return []
        if (variants == variants[0]).all():  # (the usual case: one variant)
            return [(np.arange(rows.shape[0]), snapshot_columns(
                self._layout, self._states[rows], self._configs[rows]))]
        out = []
        for variant in np.unique(variants).tolist():
            where = np.flatnonzero(variants == variant)
            chosen = rows[where]
            out.append((where, snapshot_columns(self._layout, self._states[chosen],
                                                self._configs[chosen])))
        return out

    def set(self, slot: int, observer: WyNDAObserver) -> None:
        """Overwrite the plant in `slot` with a copy of `observer` (same shape)."""
        slot = self._check_slot(slot)
        observer = self._check_observer(observer)
        self._states[slot] = observer._state
        self._configs[slot] = observer._cfg

    def start_from(self, slots: Sequence[int] | np.ndarray, X0: np.ndarray) -> None:
        """Give plants that have not been stepped yet the start state ``x̂(0) = X0[i]`` in
        place of the x0 they were added with: bit-identical to adding observers built with
        x0 = X0[i] (x0 only seeds x̂; Px, Pθ, Γ and θ̂ do not depend on it), at the cost of a
        row write instead of building and checking a WyNDAObserver per plant (~0.4 ms). The
        caller guarantees the plants have not been stepped; the bank cannot tell.

        Raises:
            InvalidArgumentError: a bad slot, X0 not (len(slots), n), or not finite.
        """
        slot_array = np.asarray(slots)
        if slot_array.ndim != 1:
            raise InvalidArgumentError("slots", "a 1-D sequence of slots",
                                       f"shape {slot_array.shape}")
        for i, slot in enumerate(slot_array.tolist()):
            self._check_slot(slot, f"slots[{i}]")
        n = self.n_states
        X = as_array(X0, "X0", (slot_array.shape[0], n))
        if not np.isfinite(X).all():
            raise InvalidArgumentError("X0", "finite numbers", "NaN or inf")
        start = self._layout.s_x_prior
        self._states[slot_array.astype(np.int64), start : start + n] = X

    def copy(self, rows: int | None = None) -> ObserverBank:
        """An independent bank in exactly this state (for a consistent checkpoint: copying the
        arrays is a memcpy, so the caller can hold its lock for microseconds and serialise the
        copy at leisure). `rows`: copy slots 0 … rows-1 only (the copy's capacity); a checkpoint
        needs no more than the highest occupied slot, and a bank's capacity doubles."""
        rows = self.capacity if rows is None else min(check_count(rows, "rows"), self.capacity)
        return self._twin(self._states[:rows].copy(), self._configs[:rows].copy(),
                          self._occupied[:rows].copy(),
                          [slot for slot in self._free if slot < rows], min(self._unused, rows))

    def take(self, slots: Sequence[int] | np.ndarray) -> ObserverBank:
        """An independent bank of the plants in `slots` only: its slot i holds a copy of the
        plant in ``slots[i]``. What a checkpoint copies when it saves a few plants at a time
        (their rows, not the bank).

        Raises:
            InvalidArgumentError: a slot that is not occupied.
        """
        rows = self._occupied_rows(slots)
        return self._twin(self._states[rows], self._configs[rows],
                          np.ones(rows.shape[0], dtype=bool), [], int(rows.shape[0]))

    def _twin(self, states: np.ndarray, configs: np.ndarray, occupied: np.ndarray,
              free: list[int], unused: int) -> ObserverBank:
        twin = ObserverBank.__new__(ObserverBank)
        twin._layout, twin._offsets = self._layout, self._offsets
        twin._output_blocks, twin._stream_blocks = self._output_blocks, self._stream_blocks
        twin._all_columns, twin._stream_columns = self._all_columns, self._stream_columns
        twin._stream_starts = self._stream_starts
        twin._scratch = self._scratch
        twin._states, twin._configs, twin._occupied = states, configs, occupied
        twin._free, twin._unused = free, unused
        return twin

    def step_rounds(self, slots: Sequence[int] | np.ndarray, Y: np.ndarray, Psi: np.ndarray,
                    bounds: Sequence[int] | np.ndarray) -> BankStepResult:
        """Several successive steps in one call: rows ``bounds[r]:bounds[r+1]`` are round r.

        Equal to ``step`` called once per round, in order (so a plant may appear once in
        every round: its samples are applied in round order), bit for bit. Slots must be
        distinct within a round. A rejected row leaves its plant as it was before that row;
        the plant's rows in later rounds still step. Plain-mode (``safeguards=False``) plants
        are stepped round by round through the reference path.
        """
        slot_array = np.asarray(slots)
        bound_array = np.asarray(bounds)
        if slot_array.ndim != 1:
            raise InvalidArgumentError("slots", "a 1-D sequence of integer slots",
                                       f"{slot_array!r}"[:120])
        m = int(slot_array.shape[0])
        if bound_array.ndim != 1 or bound_array.size < 1 or (
            bound_array.dtype.kind not in "iu") or int(bound_array[0]) != 0 or int(
                bound_array[-1]) != m or (np.diff(bound_array) < 0).any():
            raise InvalidArgumentError(
                "bounds", f"non-decreasing round starts from 0 to len(slots) = {m}",
                f"{bound_array!r}"[:120],
            )
        bound_array = bound_array.astype(np.int64)
        slot_array = self._checked_slots(slot_array, bound_array)
        n, p = self.n_states, self.n_params
        Y_arr, Psi_arr = as_array(Y, "Y", (m, n)), as_array(Psi, "Psi", (m, n, p))
        # Rows in round order are each plant's rows in order: grouped by plant (a stable
        # sort), they are the runs `step_runs_unchecked` steps, with the same results.
        by_plant = np.argsort(slot_array, kind="stable")
        grouped = slot_array[by_plant]
        grouped_outs, grouped_status = self._step_runs(
            grouped, Y_arr[by_plant], Psi_arr[by_plant], run_bounds(grouped), None,
            self._all_columns)
        outs, status = np.empty_like(grouped_outs), np.empty_like(grouped_status)
        outs[by_plant], status[by_plant] = grouped_outs, grouped_status  # back to round order
        return self._result(slot_array, Y_arr, Psi_arr, outs, status)

    def step_runs_unchecked(self, slots: np.ndarray, Y: np.ndarray, Psi: np.ndarray,
                            runs: np.ndarray, parts: np.ndarray | None = None
                            ) -> StreamStepResult:
        """Several samples per plant, grouped by plant: rows ``runs[i]:runs[i+1]`` are all of
        one plant's rows, to be applied in row order, and no plant has two runs.

        Equal, bit for bit, to `step` called once per round with round r holding each plant's
        r-th row, but each block of plants is gathered once for all its rows instead of once
        per round (1,000 (2, 6) plants with 100 rows each: 417 → 277 ns a row split over two
        cores, 523 → 472 ns on one, against the earlier round-by-round kernel). The result's
        rows are these rows, in this order.

        Without argument checks, for a caller that built the arrays itself in the checked
        forms (the Fleet: the checks cost ≈ 30 µs a call): `slots` int64 and occupied, `runs`
        int64 from 0 to len(slots), strictly increasing (no empty run; `run_bounds`), `Y`
        (m, n) and `Psi` (m, n, p) float64. Wrong arrays here corrupt the bank: never pass
        anything from outside. `parts`: int64 bounds of runs,
        ``runs[parts[q]:parts[q+1]]`` being group q, to be stepped concurrently (see
        `_parallel.py`); None: one loop.

        Only the outputs of `StreamStepResult` are written out: at (2, 6) 33 floats a row of
        94, which took a third off the stepping and detection of a micro-batch of 30,000 rows
        (the rows the detector then reads are that much narrower too)."""
        outs, status = self._step_runs(slots, Y, Psi, runs, parts, self._stream_columns)
        ok, errors, row_errors = self._errors(slots, Y, Psi, outs, status)
        views = _views(outs, self._stream_blocks)
        return StreamStepResult(slots=slots, ok=ok, errors=errors, row_errors=row_errors,
                                **views)

    def kernel_arrays(self) -> KernelArrays:
        """The bank's arrays as the compiled kernels take them, for a compiled caller that
        steps the bank itself (`service._singles`). Valid until the bank grows (`add`)."""
        return KernelArrays(self._offsets, self._states, self._configs, self._stream_columns,
                            self._scratch, self._stream_starts)

    def stream_views(self, outs: np.ndarray) -> dict[str, np.ndarray]:
        """Stream output rows (`kernel_arrays().stream_columns` of the kernel's) as the
        `StreamStepResult` fields: views, by name."""
        return _views(outs, self._stream_blocks)

    def _step_runs(self, slots: np.ndarray, Y: np.ndarray, Psi: np.ndarray, runs: np.ndarray,
                   parts: np.ndarray | None, columns: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """The output rows (`columns` of the full output row) and status of
        `step_runs_unchecked`, before they are read."""
        m = int(slots.shape[0])
        n, p, lay = self.n_states, self.n_params, self._layout
        outs = np.empty((m, columns.shape[0]))
        status = np.empty(m, dtype=np.int64)
        lengths = np.diff(runs)
        run_slots = slots[runs[:-1]]
        if (self._configs[run_slots, CFG_SAFEGUARDS] == 0.0).any():
            # Plain-mode plants go through the reference path, round by round.
            rank = np.arange(m) - np.repeat(runs[:-1], lengths)
            for r in range(int(lengths.max(initial=0))):
                rows = np.flatnonzero(rank == r)
                sub_outs = np.empty((rows.shape[0], lay.output_size))
                sub_status = np.empty(rows.shape[0], dtype=np.int64)
                self._step_into(slots[rows], Y[rows], Psi[rows], sub_outs, sub_status)
                outs[rows], status[rows] = sub_outs[:, columns], sub_status
            return outs, status
        # Within each part the runs longest first (what the kernel's blocks need).
        longest = int(lengths.max(initial=0)) + 1
        if parts is None:
            order = np.argsort(-lengths, kind="stable")
            _kernel.step_bank_runs(n, p, self._offsets, self._states, self._configs, run_slots,
                                   runs, order, Y, Psi, outs, columns, status, self._scratch)
        else:
            part_of = np.repeat(np.arange(parts.shape[0] - 1), np.diff(parts))
            order = np.argsort(part_of * longest + (longest - lengths), kind="stable")
            _kernel.step_bank_runs_parts(n, p, self._offsets, self._states, self._configs,
                                         run_slots, runs, order, Y, Psi, outs, columns,
                                         status, self._scratch, parts)
        return outs, status

    def _checked_slots(self, slots: np.ndarray, bounds: np.ndarray) -> np.ndarray:
        """Integer, occupied slots, distinct within each round ``bounds[r]:bounds[r+1]``."""
        if slots.ndim != 1 or (slots.size and slots.dtype.kind not in "iu"):
            raise InvalidArgumentError(
                "slots", "a 1-D sequence of integer slots", f"{slots!r}"[:120]
            )
        slot_array = self._occupied_rows(slots.astype(np.int64))  # (astype: a copy)
        if slot_array.size:
            # A repeat within a round shows as equal neighbours once rows are sorted by
            # (round, slot).
            rounds = np.repeat(np.arange(bounds.shape[0] - 1), np.diff(bounds))
            order = np.lexsort((slot_array, rounds))
            same = (slot_array[order][1:] == slot_array[order][:-1]) & (
                rounds[order][1:] == rounds[order][:-1])
            if same.any():
                slot = int(slot_array[order][1:][same][0])
                raise InvalidArgumentError(
                    "slots", "distinct slots (step a plant's samples in successive calls)",
                    f"slot {slot} repeated",
                )
        return slot_array

    def _result(self, slots: np.ndarray, Y: np.ndarray, Psi: np.ndarray, outs: np.ndarray,
                status: np.ndarray) -> BankStepResult:
        ok, errors, row_errors = self._errors(slots, Y, Psi, outs, status)
        return BankStepResult(slots=slots, ok=ok, errors=errors, row_errors=row_errors,
                              **_views(outs, self._output_blocks))

    @staticmethod
    def _errors(slots: np.ndarray, Y: np.ndarray, Psi: np.ndarray, outs: np.ndarray,
                status: np.ndarray) -> tuple[np.ndarray, dict[int, InvalidArgumentError
                                                               | NumericalError],
                                             dict[int, InvalidArgumentError | NumericalError]]:
        """Which rows committed; the rejected ones' outputs set to NaN and their errors, by
        slot and by row."""
        ok = status == _kernel.STATUS_OK
        errors: dict[int, InvalidArgumentError | NumericalError] = {}
        row_errors: dict[int, InvalidArgumentError | NumericalError] = {}
        for row in np.flatnonzero(~ok).tolist():
            outs[row] = np.nan
            row_errors[row] = status_error(
                int(status[row]), Y[row], Psi[row], f"Y[{row}]", f"Psi[{row}]"
            )
            errors.setdefault(int(slots[row]), row_errors[row])
        return ok, errors, row_errors

    def _step_into(self, slots: np.ndarray, Y: np.ndarray, Psi: np.ndarray, outs: np.ndarray,
                   status: np.ndarray) -> None:
        """Step distinct, checked `slots`, writing `outs` and `status` in place."""
        n, p, lay = self.n_states, self.n_params, self._layout
        # The plain recursion (safeguards off) goes through the numpy reference, row by row,
        # exactly as WyNDAObserver.step does; the safeguarded rows go through the kernel.
        plain = self._configs[slots, CFG_SAFEGUARDS] == 0.0
        if plain.any():
            guarded = np.flatnonzero(~plain)
            sub_status = np.empty(guarded.shape[0], dtype=np.int64)
            sub_outs = np.empty((guarded.shape[0], lay.output_size))
            _kernel.step_bank(n, p, self._offsets, self._states, self._configs, slots[guarded],
                              Y[guarded], Psi[guarded], sub_outs, sub_status, self._scratch)
            outs[guarded], status[guarded] = sub_outs, sub_status
            for row in np.flatnonzero(plain).tolist():
                slot = int(slots[row])
                status[row] = step_plain(lay, self._states[slot], self._configs[slot], Y[row],
                                         Psi[row], outs[row])
        else:
            _kernel.step_bank(n, p, self._offsets, self._states, self._configs, slots, Y, Psi,
                              outs, status, self._scratch)

    def step(self, slots: Sequence[int] | np.ndarray, Y: np.ndarray, Psi: np.ndarray
             ) -> BankStepResult:
        """Step m distinct plants: row r of Y (m, n) and Psi (m, n, p) goes to ``slots[r]``."""
        n, p, lay = self.n_states, self.n_params, self._layout
        raw = np.asarray(slots)
        slot_array = self._checked_slots(raw, np.array([0, raw.shape[0] if raw.ndim else 0]))
        m = slot_array.shape[0]
        Y_arr = as_array(Y, "Y", (m, n))
        Psi_arr = as_array(Psi, "Psi", (m, n, p))
        outs = np.empty((m, lay.output_size))
        status = np.empty(m, dtype=np.int64)
        self._step_into(slot_array, Y_arr, Psi_arr, outs, status)
        return self._result(slot_array, Y_arr, Psi_arr, outs, status)

    # --- re-adaptation hooks (used by the drift actions of `_drift.py`) ----------------------

    def lambda_theta(self, slot: int) -> float:
        """The λθ the plant in `slot` is currently stepped with."""
        slot = self._check_slot(slot)
        return float(self._configs[slot, CFG_LAMBDA_THETA])

    def set_lambda_theta(self, slot: int, value: float) -> None:
        """Change the plant's λθ in place (a temporary faster forgetting, then back)."""
        slot = self._check_slot(slot)
        if isinstance(value, bool) or not isinstance(value, int | float | np.floating) or not (
            0.0 < float(value) <= 1.0
        ):
            raise InvalidArgumentError("value", "a forgetting factor in (0, 1]", repr(value))
        self._configs[slot, CFG_LAMBDA_THETA] = float(value)

    def reopen(self, slot: int, params: Sequence[int] | np.ndarray, variance: float | None,
               state_variance: float, y: np.ndarray, x_hat: np.ndarray) -> None:
        """Re-open the identification of θ[params] after a detected change.

        Pθ's rows and columns `params` are zeroed (their old cross-covariances describe the
        old plant) and their diagonal set to `variance` (None: trace cap / p, the prior level
        of a default Pθ0 = c·I), never beyond the trace cap; the other directions keep what
        they learned. The sensitivity Γ, which carries the old plant's history, is reset to
        0, Px to ``state_variance``·I, and the prior is re-anchored on the last measurement,
        x̂⁻ ← x̂⁻ + (y − x̂). Restarting only the changed directions is what makes re-adaptation
        fast: re-opening every direction makes the observer re-learn all p at once.
        """
        slot = self._check_slot(slot)
        lay = self._layout
        n, p = lay.n, lay.p
        idx = np.asarray(params)
        if idx.ndim != 1 or idx.size == 0 or idx.dtype.kind not in "iu" or (
                idx.min() < 0 or idx.max() >= p):
            raise InvalidArgumentError("params", f"a non-empty 1-D array of indices < {p}",
                                       f"{idx!r}"[:120])
        if not (isinstance(state_variance, int | float) and state_variance > 0.0
                and np.isfinite(state_variance)):
            raise InvalidArgumentError("state_variance", "a finite number > 0",
                                       repr(state_variance))
        y_arr = as_array(y, "y", (n,))
        x_arr = as_array(x_hat, "x_hat", (n,))
        if not (np.isfinite(y_arr).all() and np.isfinite(x_arr).all()):
            raise InvalidArgumentError("y, x_hat", "finite values", "a non-finite value")
        row = self._states[slot]
        P = row[lay.s_P_theta : lay.s_P_theta + p * p].reshape(p, p).copy()
        cap = float(self._configs[slot, CFG_TRACE_CAP])
        level = cap / p if variance is None else float(variance)
        if not (level > 0.0 and np.isfinite(level)):
            raise InvalidArgumentError("variance", "a finite number > 0 or None", repr(variance))
        P[idx, :] = 0.0
        P[:, idx] = 0.0
        room = cap - float(np.trace(P))
        level = min(level, max(room, 0.0) / idx.size)
        P[idx, idx] = level
        row[lay.s_P_theta : lay.s_P_theta + p * p] = P.ravel()
        row[lay.s_Gamma : lay.s_Gamma + n * p] = 0.0
        row[lay.s_P_x : lay.s_P_x + n * n] = (state_variance * np.eye(n)).ravel()
        row[lay.s_x_prior : lay.s_x_prior + n] += y_arr - x_arr
