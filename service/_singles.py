"""The compiled path of the commonest micro-batch: single Samples, at most one per plant, each
the next seq of its plant.

Why: at a moderate rate (tens of thousands of samples a second spread over a fleet) the
worker's micro-batches hold one sample each of ~100 plants, and `Fleet._apply`'s general
bookkeeping — ordering, duplicates, gaps, reorder buffers, write-back, the publishing
schedule, the detector's arguments — is ≈ 100 numpy calls on arrays that small, each ≈ 1–3 µs
when the caches are cold: more than the kernel's own work. `step_singles` does all of it in
one call, with the same rules and bit-identical results, and refuses (returns `REFUSED`, having
changed nothing) any micro-batch that needs more than these rules:

* a plant twice, a duplicate or a seq jump (reorder buffers, gap reports): the general path;
* a plant waiting for its first measurement as x0, or with the plain recursion (safeguards
  off), which the kernel does not step: the general path.

The per-sample rules it applies are those of `Fleet._apply` and `Fleet._schedule`, for rows
sorted by slot (that order is the general path's too, so rows, reports and updates come in
the same order):

* the observer steps (`engine._kernel.step_bank_runs`, every run one row); a row the kernel
  refuses keeps its plant's state and watermark, and is reported by the caller;
* a committed row becomes its plant's x̂, θ̂, σθ, innovation, NIS, t and last seq; applied
  count + 1; the plant is dirty (to be checkpointed); a plant that lost samples to an
  overflow is no longer marked (its seq continued);
* ParamUpdates: row due when it is the plant's every-th applied sample; rate-limited plants
  (min interval > 0) only if the interval has passed since their last update (then
  ``last_publish = now``); due rows of plants without a limit first, then the limited ones;
* the drift detector's recursion (`engine._drift._update_rows`) over the committed rows.

`decode_samples` is the decoding before it, for the same reason: the codec's vectorised
decoder of many single Samples (`codec.decode_canonical_samples`) is ≈ 90 numpy calls, most of
a small micro-batch's decoding; for payloads of one length it gives the same verdict and values
in one compiled pass over the layouts `codec.canonical_plans` describes.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

import numba as nb
import numpy as np

from schemas.codec import (
    CanonicalSamples,
    SampleLayout,
    canonical_plans,
    decode_canonical_samples,
    encode,
)
from schemas.messages import PlantSpec, Sample
from service.engine import DriftBank, ObserverBank, _drift, _kernel, _layout
from service.engine._layout import CFG_SAFEGUARDS

__all__ = ["NO_SEQ", "REFUSED", "decode_samples", "step_singles", "warm_up"]

# What `step_singles` returns for a micro-batch it leaves to the general path.
REFUSED: Final = (-1, 0, 0)
# From about this many payloads on, the codec's vectorised decoder is as fast as the compiled
# row loop (paired in one process, (2, 6) Samples: 400 rows 111 against 85 µs, 4,000 rows 529
# against 530 µs).
_DECODE_MAX: Final = 2048
NO_SEQ: Final = -1  # the watermark (last applied seq) of a plant that has applied nothing yet


@nb.njit(cache=True, error_model="numpy", nogil=True)
def step_singles(  # pragma: no cover - compiled
    n: int, p: int, slots: np.ndarray, seq: np.ndarray, t: np.ndarray, Y: np.ndarray,
    Psi: np.ndarray,
    last_seq: np.ndarray, awaiting_x0: np.ndarray, lost: np.ndarray, applied: np.ndarray,
    every: np.ndarray, min_interval: np.ndarray, last_publish: np.ndarray,
    x_hat: np.ndarray, posterior: np.ndarray, theta: np.ndarray, theta_std: np.ndarray,
    innovation: np.ndarray, nis: np.ndarray, t_last: np.ndarray, dirty: np.ndarray,
    offsets: np.ndarray, states: np.ndarray, configs: np.ndarray, columns: np.ndarray,
    n_scratch: int, starts: np.ndarray, drift_states: np.ndarray, drift_configs: np.ndarray,
    now: float,
    order: np.ndarray, outs: np.ndarray, status: np.ndarray, publish: np.ndarray,
    events: np.ndarray, stats: np.ndarray, scores: np.ndarray,
) -> tuple[int, int, int]:
    """Apply K single samples (row r: plant `slots[r]`, `seq[r]`, `t[r]`, `Y[r]` (n,),
    `Psi[r]` (n, p)) as the module docstring says; the group's per-slot arrays, the bank's
    (`offsets` … `n_scratch`) and the detectors' are updated in place.

    Outputs, each of K rows, row i being the i-th row in slot order: `order` (its index in
    the arguments), `outs` (its stream output row, `columns` of the kernel's; `starts`: where
    x_hat, theta_hat, theta_std, innovation, nis, Gamma_prior begin in it), `status` (the
    kernel's), `events` / `stats` / `scores` (the detector's), `publish` (the rows to publish
    in ``publish[:count]``). Returns (count, whether the detector has any event: 0 or 1, how
    many rows the kernel refused), or `REFUSED` (nothing changed) for a micro-batch that needs
    the general path."""
    K = slots.shape[0]
    order[:] = np.argsort(slots)
    for i in range(K):
        s = slots[order[i]]
        if i > 0 and s == slots[order[i - 1]]:
            return REFUSED
        if awaiting_x0[s] or configs[s, CFG_SAFEGUARDS] == 0.0:
            return REFUSED
        if last_seq[s] != NO_SEQ and seq[order[i]] != last_seq[s] + 1:
            return REFUSED
    run_slots = np.empty(K, dtype=np.int64)
    Ys = np.empty((K, n))
    Psis = np.empty((K, n, p))
    for i in range(K):
        r = order[i]
        run_slots[i] = slots[r]
        Ys[i] = Y[r]
        Psis[i] = Psi[r]
    runs = np.arange(K + 1)
    _kernel.step_bank_runs(n, p, offsets, states, configs, run_slots, runs, runs[:K], Ys,
                           Psis, outs, columns, status, n_scratch)
    o_x, o_th, o_sd, o_in, o_nis, o_g = (starts[0], starts[1], starts[2], starts[3],
                                         starts[4], starts[5])
    ok = np.empty(K, dtype=np.bool_)
    refused = 0
    due = np.zeros(K, dtype=np.bool_)
    seq_f = np.empty(K)
    t_s = np.empty(K)
    for i in range(K):
        r = order[i]
        s = run_slots[i]
        lost[s] = False
        seq_f[i] = seq[r]
        t_s[i] = t[r]
        ok[i] = status[i] == _kernel.STATUS_OK
        if not ok[i]:
            refused += 1
            continue
        for j in range(n):
            x_hat[s, j] = outs[i, o_x + j]
            innovation[s, j] = outs[i, o_in + j]
        for j in range(p):
            theta[s, j] = outs[i, o_th + j]
            theta_std[s, j] = outs[i, o_sd + j]
        nis[s] = outs[i, o_nis]
        posterior[s] = True
        t_last[s] = t[r]
        last_seq[s] = seq[r]
        due[i] = (applied[s] + 1) % every[s] == 0
        applied[s] += 1
        dirty[s] = True
    count = 0
    for limited in (False, True):
        for i in range(K):
            s = run_slots[i]
            if not due[i] or (min_interval[s] > 0.0) != limited:
                continue
            if limited and now - last_publish[s] < min_interval[s]:
                continue
            publish[count] = i
            count += 1
    for c in range(count):
        last_publish[run_slots[publish[c]]] = now
    innov = np.empty((K, n))
    gamma = np.empty((K, n, p))
    theta_hat = np.empty((K, p))
    for i in range(K):
        for j in range(n):
            innov[i, j] = outs[i, o_in + j]
            for q in range(p):
                gamma[i, j, q] = outs[i, o_g + j * p + q]
        for j in range(p):
            theta_hat[i, j] = outs[i, o_th + j]
    _drift._update_rows(n, p, drift_states, drift_configs, run_slots, ok, innov, gamma,
                        theta_hat, seq_f, t_s, events, stats, scores)
    any_event = 0
    for i in range(K):
        if events[i] != 0:
            any_event = 1
    return count, any_event, refused


def flush_if_changed(dispatchers: Sequence[Any], sources: Sequence[str | Path],
                     stamp_name: str) -> bool:
    """Empty the on-disk caches of `dispatchers` (numba functions compiled with ``cache=True``)
    when the files `sources` have changed since their code was cached; returns whether it did.

    Why: numba keys a function's cache on its own source file only, yet a compiled function
    carries a copy of every compiled function it calls and every global it reads. After an
    update that changed `_kernel.py` or `_drift.py` but not this file, `step_singles` would run
    the old observer and detector from its cache while the general path runs the new ones —
    two answers for one plant (seen here, after a change to the detector's arithmetic), or a
    kernel reading a changed layout wrongly. The sources' digest is kept next to the cache
    (`stamp_name`); a cache that cannot be written is left alone (numba could not write it
    either)."""
    digest = hashlib.sha256()
    for source in sources:
        digest.update(Path(source).read_bytes())
    folder = dispatchers[0]._cache.cache_path
    if folder is None:  # (not cached on disk)
        return False
    stamp = Path(folder) / stamp_name
    try:
        if stamp.read_text(encoding="ascii") == digest.hexdigest():
            return False
    except (OSError, UnicodeDecodeError):
        pass  # no stamp yet (a fresh cache, or an older wynda): flushing is always safe
    for dispatcher in dispatchers:
        dispatcher._cache.flush()
    with contextlib.suppress(OSError):
        stamp.write_text(digest.hexdigest(), encoding="ascii")
    return True


def warm_up(bank: ObserverBank, drift: DriftBank, slot: int) -> None:
    """Load `step_singles` and the decoder of `decode_samples` (from numba's cache; compiling
    on a first run) by applying one sample to `slot` of a throwaway bank and detector bank,
    with throwaway per-slot arrays, and decoding one.

    One version of each serves every call: the Fleet passes C-contiguous, writeable arrays
    only (`_fleet._plain`), of the same dtypes and dimensions whatever the shape (n, p), and
    the decoder reads a read-only byte matrix."""
    n, p, cap = bank.n_states, bank.n_params, bank.capacity
    spec = PlantSpec(n_states=n, n_params=p, dt=1.0)
    sample = encode(Sample(seq=0, t=0.0, y=np.zeros(n), psi=np.zeros((n, p))))
    assert decode_samples([sample] * 2, SampleLayout.of(spec)).ok.all()
    arrays = bank.kernel_arrays()
    drift_states, drift_configs = drift.kernel_arrays()
    flags = [np.zeros(cap, dtype=np.bool_) for _ in range(4)]  # awaiting_x0 … dirty
    step_singles(
        n, p, np.array([slot], dtype=np.int64), np.zeros(1, dtype=np.int64), np.zeros(1),
        np.zeros((1, n)), np.zeros((1, n, p)), np.full(cap, NO_SEQ, dtype=np.int64),
        flags[0], flags[1], np.zeros(cap, dtype=np.int64), np.ones(cap, dtype=np.int64),
        np.zeros(cap), np.zeros(cap), np.zeros((cap, n)), flags[2], np.zeros((cap, p)),
        np.zeros((cap, p)), np.zeros((cap, n)), np.zeros(cap), np.zeros(cap), flags[3],
        arrays.offsets, arrays.states, arrays.configs, arrays.stream_columns,
        arrays.scratch, arrays.stream_starts, drift_states, drift_configs, 0.0,
        np.empty(1, dtype=np.int64), np.empty((1, arrays.stream_columns.shape[0])),
        np.empty(1, dtype=np.int64), np.empty(1, dtype=np.int64),
        np.empty(1, dtype=np.int64), np.empty(1), np.empty((1, p)))


@nb.njit(cache=True, error_model="numpy", nogil=True)
def _decode_rows(  # pragma: no cover - compiled
    matrix: np.ndarray, plans: np.ndarray, fixed: np.ndarray, widths: np.ndarray,
    seq: np.ndarray, t: np.ndarray, y: np.ndarray, u: np.ndarray, psi: np.ndarray,
    t_bytes: np.ndarray, y_bytes: np.ndarray, u_bytes: np.ndarray, psi_bytes: np.ndarray,
    has_u: np.ndarray, has_psi: np.ndarray, ok: np.ndarray,
) -> None:
    """`decode_samples` of payloads of one length, the rows of `matrix` (see
    `codec.CanonicalPlans` for `plans`, `fixed`, `widths`): each row's verdict and values,
    the uniformity rule included. The value columns `t` (K,), `y` (K, n), `u` (K, m), `psi`
    (K, n·p) come with their bytes as (K, 8·k) uint8 views, which are written."""
    n_y, n_u, n_psi = y_bytes.shape[1], u_bytes.shape[1], psi_bytes.shape[1]
    for r in range(matrix.shape[0]):
        row = matrix[r]
        ok[r] = False
        has_u[r] = False
        has_psi[r] = False
        width = widths[row[8]]
        plan = -1
        for q in range(plans.shape[0]):
            if plans[q, 0] == width:
                plan = q
        if plan < 0:
            continue
        good = True
        for f in range(plans[plan, 5], plans[plan, 6]):
            if row[fixed[f, 0]] & fixed[f, 1] != fixed[f, 2]:
                good = False
                break
        if not good:
            continue
        s = np.uint64(row[8])
        if width:
            s = np.uint64(0)
            for k in range(width):
                s = (s << np.uint64(8)) | np.uint64(row[9 + k])
            if s > np.uint64(9223372036854775807):  # seq ≤ 2^63 - 1
                continue
        seq[r] = np.int64(s)
        at = plans[plan, 1] + 3
        for k in range(8):  # (big-endian)
            t_bytes[r, 7 - k] = row[at + k]
        at = plans[plan, 2]
        for k in range(n_y):
            y_bytes[r, k] = row[at + k]
        at = plans[plan, 3]
        if at >= 0:
            has_u[r] = True
            for k in range(n_u):
                u_bytes[r, k] = row[at + k]
        at = plans[plan, 4]
        if at >= 0:
            has_psi[r] = True
            for k in range(n_psi):
                psi_bytes[r, k] = row[at + k]
        finite = math.isfinite(t[r])
        for k in range(y.shape[1]):
            finite = finite and math.isfinite(y[r, k])
        if has_u[r]:
            for k in range(u.shape[1]):
                finite = finite and math.isfinite(u[r, k])
        if has_psi[r]:
            for k in range(psi.shape[1]):
                finite = finite and math.isfinite(psi[r, k])
        ok[r] = finite
    for present in (has_u, has_psi):  # the fewer rows of a kind (on a tie, those with) fail
        with_it = without = 0
        for r in range(ok.shape[0]):
            present[r] = present[r] and ok[r]
            if present[r]:
                with_it += 1
            elif ok[r]:
                without += 1
        if with_it and without:
            for r in range(ok.shape[0]):
                ok[r] = ok[r] and present[r] == (with_it > without)
    for r in range(ok.shape[0]):
        has_u[r] = has_u[r] and ok[r]
        has_psi[r] = has_psi[r] and ok[r]


def decode_samples(payloads: Sequence[bytes], layout: SampleLayout) -> CanonicalSamples:
    """`codec.decode_canonical_samples(payloads, layout)`, the same verdict and values, in one
    compiled pass when every payload is a bytes object of one length and there are fewer
    than `_DECODE_MAX` (the usual micro-batch of single Samples: ≈ 90 numpy calls fewer);
    else that function itself.

    Rows that are not ok hold zeros here (the codec's may hold what it read before refusing
    them): callers read ok rows only."""
    count = len(payloads)
    arrays = None
    if 0 < count < _DECODE_MAX and set(map(type, payloads)) <= {bytes}:
        length = len(payloads[0])
        if list(map(len, payloads)).count(length) == count:
            arrays = canonical_plans(layout, length)
    if arrays is None:
        return decode_canonical_samples(payloads, layout)
    n, m, p = layout.n, layout.m, layout.p
    seq = np.zeros(count, dtype=np.int64)
    t, y, u, psi = np.zeros(count), np.zeros((count, n)), np.zeros((count, m)), np.zeros(
        (count, n * p))
    has_u, has_psi, ok = (np.empty(count, dtype=np.bool_) for _ in range(3))
    matrix = np.frombuffer(b"".join(payloads), np.uint8).reshape(count, length)
    _decode_rows(matrix, arrays.plans, arrays.fixed, arrays.widths, seq, t, y, u, psi,
                 t.view(np.uint8).reshape(count, 8), y.view(np.uint8), u.view(np.uint8),
                 psi.view(np.uint8), has_u, has_psi, ok)
    return CanonicalSamples(ok, seq, t, y, u if has_u.any() else None,
                            psi.reshape(count, n, p) if has_psi.any() else None, has_u,
                            has_psi)


# (the modules whose compiled functions and constants `step_singles` compiles in: see
# `flush_if_changed`)
flush_if_changed((step_singles, _decode_rows),
                 (_kernel.__file__, _drift.__file__, _layout.__file__), "_singles.depends")
