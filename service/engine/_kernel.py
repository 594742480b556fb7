"""The compiled WyNDA recursion with safeguards (the default mode), for one plant or a block.

Pure numerics: float64 arrays in, float64 arrays out, no Python objects, clocks or I/O. Every
entry point is called from `_observer.py` / `_bank.py`, which validate shapes and types first;
this module checks only what is cheap to check in the loop itself (finite inputs, solvable
systems, finite results) and reports it as a STATUS_* code. The plain recursion
(``safeguards=False``) is evaluated by `_reference.py` instead, through numpy, for parity.

The recursion (Hasan 2024, MethodsX 12:102625, "paper form"; benchmarks.md §1), per sample,
with priors x̂⁻, θ̂⁻, Px, Pθ, Γ::

    Kx  = Px (Px + Rx)⁻¹
    Ω   = Γ Pθ Γᵀ + Rθ
    Kθ  = Pθ Γᵀ Ω⁻¹  = (Ω⁻¹ Γ Pθ)ᵀ       (Pθ and Ω symmetric)
    Γ⁺  = (I − Kx) Γ
    e   = y − x̂⁻
    x̂   = x̂⁻ + Kx e + Γ⁺ Kθ e
    θ̂   = θ̂⁻ − Kθ e                      (MATLAB form: θ̂⁻ − Kθ (y − x̂))
    x̂⁻  ← x̂ + Ψ θ̂
    Px  ← λx⁻¹ (Px − Kx Px)
    Pθ  ← λθ⁻¹ (Pθ − Kθ (Γ Pθ))           (MATLAB form: Γ⁺ in place of Γ)
    Γ   ← Γ⁺ − Ψ

Pθ − Kθ (Γ Pθ) costs O(n p²) instead of the O(p³) of (I − KθΓ) Pθ, and reuses Γ Pθ.

Safeguards, after the measurement update:

* symmetrisation of Px and Pθ — without it the asymmetry of Pθ grows like λθ⁻ᵏ and θ̂ diverges
  after ~26 forgetting time constants even under good excitation (measured on pywynda 0.1.2);
* information-budgeted forgetting — forgetting may re-inflate Pθ only by as much uncertainty as
  the data removed: each step earns a credit equal to the fraction of trace(Pθ) the update took
  away, forgetting spends (1 − λθ) of credit per step at the full rate, and the credit is capped
  at 1 (one e-fold of inflation). Under persistent excitation the update removes ≈ (1 − λθ) per
  step, so forgetting runs at the configured rate; with no excitation it stops, so unexcited
  directions cannot wind up as λθ⁻ᵏ. This is excitation-dependent forgetting in the sense of
  Fortescue, Kershenbaum & Ydstie (1981, Automatica 17:831) — forgetting tied to the
  information content of the data — applied to the covariance rather than to λ directly;
* a trace cap — trace(Pθ) ≤ cap after forgetting (the cap defaults to trace(Pθ0), "never more
  uncertain than the prior"), as in the bounded/constant-trace algorithms (Goodwin & Sin 1984).
  The cap bounds what partial excitation could still wind up in the unexcited subspace.

Two kernels, one arithmetic. `_step_block` steps a block of up to BLOCK plants in "structure of
arrays" form — every scalar of the recursion is a row of lanes, one lane per plant — so each
operation is a long loop over plants that the compiler vectorises (a loop over one plant's tiny
n × p matrices is dominated by loop overhead: 1 µs per (2, 6) plant against 0.2 µs here).
`_step_plant` steps one plant with loops along its own rows, which is what a large p needs.
Both compute every output element with the same operations in the same order (IEEE, no
fastmath, no FMA contraction), so a bank step equals the single-plant step bit for bit.

The small n × n systems are solved by LU *without* pivoting. The matrices factored (Px + Rx,
Γ Pθ Γᵀ + Rθ, Px + Rx + Γ Pθ Γᵀ) are symmetric positive definite whenever the observer is
healthy, and elimination without pivoting is stable for those; a pivot that is not > 0 means
the matrix has lost definiteness, and the step is refused.

A step commits completely or not at all: outputs are computed into the output row, and the
plant's state row is overwritten only when every output is finite. That is what keeps one NaN
(or one overflow) from poisoning a plant forever.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from service.engine import _parallel  # noqa: F401  (configures numba's threads first)

STATUS_OK = 0
STATUS_Y_NOT_FINITE = 1
STATUS_PSI_NOT_FINITE = 2
STATUS_SINGULAR_GAIN = 3  # Px + Rx is not positive definite
STATUS_SINGULAR_OMEGA = 4  # Γ Pθ Γᵀ + Rθ is not positive definite
STATUS_SINGULAR_INNOVATION = 5  # Px + Rx + Γ Pθ Γᵀ is not positive definite (for the NIS)
STATUS_NOT_FINITE_RESULT = 6

BLOCK = 64  # plants per block: the block's working set stays in L1/L2 for (n, p) ≲ (3, 30)

# Cached on disk next to this module, so only the first process pays the compile (~15 s).
_jit = nb.njit(cache=True, error_model="numpy", nogil=True)
_jit_parallel = nb.njit(cache=True, error_model="numpy", nogil=True, parallel=True)


@_jit
def _lu_factor(A: np.ndarray, base: int, m: int, lanes: int, status: np.ndarray,
               code: int) -> None:  # pragma: no cover - compiled
    """In place, per lane: A[base + i*m + j, lane] ← the L\\U factors (Doolittle, no pivoting).

    A lane whose pivot is not > 0 (or not finite) gets `code` in `status` if it had none.
    """
    for k in range(m):
        kk = base + k * m + k
        for b in range(lanes):
            pivot = A[kk, b]
            if not (pivot > 0.0 and pivot < np.inf) and status[b] == 0:
                status[b] = code
        for i in range(k + 1, m):
            ik = base + i * m + k
            for b in range(lanes):
                A[ik, b] = A[ik, b] / A[kk, b]
            for j in range(k + 1, m):
                ij = base + i * m + j
                kj = base + k * m + j
                for b in range(lanes):
                    A[ij, b] -= A[ik, b] * A[kj, b]


@_jit
def _lu_solve(A: np.ndarray, base: int, m: int, v: np.ndarray, vbase: int,
              lanes: int) -> None:  # pragma: no cover - compiled
    """Per lane, solve (L U) z = v[vbase : vbase + m] in place."""
    for i in range(m):
        for j in range(i):
            ij = base + i * m + j
            for b in range(lanes):
                v[vbase + i, b] -= A[ij, b] * v[vbase + j, b]
    for i in range(m - 1, -1, -1):
        for j in range(i + 1, m):
            ij = base + i * m + j
            for b in range(lanes):
                v[vbase + i, b] -= A[ij, b] * v[vbase + j, b]
        ii = base + i * m + i
        for b in range(lanes):
            v[vbase + i, b] = v[vbase + i, b] / A[ii, b]


@_jit
def _step_block(
    n: int, p: int, off: np.ndarray, X: np.ndarray, C: np.ndarray, Yb: np.ndarray,
    Pb: np.ndarray, O: np.ndarray, T: np.ndarray, st: np.ndarray, lanes: int,
) -> None:  # pragma: no cover - compiled
    """One WyNDA step for `lanes` plants in SoA form (module docstring).

    X: state rows × lanes (updated in place for lanes that succeed), C: config, Yb: y (n),
    Pb: Ψ (n·p, row-major), O: outputs, T: scratch, st: per-lane status (in: 0, out: code).
    """
    sx, sth, sPx, sPt, sG, scr = off[0], off[1], off[2], off[3], off[4], off[5]
    cRx, cRt = off[6], off[7]
    oxh, oxp, oth, othp, oPx, oPt = off[8], off[9], off[10], off[11], off[12], off[13]
    oG, oKx, oKt, oe, ostd, onis, ofg, oGk = (
        off[14], off[15], off[16], off[17], off[18], off[19], off[20], off[21]
    )
    nn, np_ = n * n, n * p
    # Scratch rows in T.
    tS = 0
    tOm = tS + nn
    tM = tOm + nn
    tGP = tM + nn
    tGp = tGP + np_
    tGpP = tGp + np_
    tv = tGpP + np_  # n: solve vector
    tr = tv + n  # n: MATLAB posterior residual
    tkte = tr + n  # p: Kθ e
    tacc = tkte + p  # scalars per lane from here on
    t_trace_prior, t_trace_removed, t_trace_post = tacc, tacc + 1, tacc + 2
    t_inflate, t_credit, t_nonfinite = tacc + 3, tacc + 4, tacc + 5

    for i in range(n):
        for b in range(lanes):
            if not np.isfinite(Yb[i, b]) and st[b] == 0:
                st[b] = STATUS_Y_NOT_FINITE
    for i in range(np_):
        for b in range(lanes):
            if not np.isfinite(Pb[i, b]) and st[b] == 0:
                st[b] = STATUS_PSI_NOT_FINITE
    for i in range(np_):  # Γ(k), which the drift detector's score needs
        for b in range(lanes):
            O[oGk + i, b] = X[sG + i, b]

    # Kx = Px (Px + Rx)⁻¹: factor (Px + Rx)ᵀ and solve Sᵀ Kx[i, :]ᵀ = Px[i, :]ᵀ row by row.
    for i in range(n):
        for j in range(n):
            for b in range(lanes):
                T[tS + i * n + j, b] = X[sPx + j * n + i, b] + C[cRx + j * n + i, b]
    _lu_factor(T, tS, n, lanes, st, STATUS_SINGULAR_GAIN)
    for i in range(n):
        for j in range(n):
            for b in range(lanes):
                T[tv + j, b] = X[sPx + i * n + j, b]
        _lu_solve(T, tS, n, T, tv, lanes)
        for j in range(n):
            for b in range(lanes):
                O[oKx + i * n + j, b] = T[tv + j, b]

    # GP = Γ Pθ (n × p): the O(n p²) product the paper form needs.
    for i in range(n):
        for j in range(p):
            r = tGP + i * p + j
            for b in range(lanes):
                T[r, b] = 0.0
            for k in range(p):
                g = sG + i * p + k
                q = sPt + k * p + j
                for b in range(lanes):
                    T[r, b] += X[g, b] * X[q, b]

    # Ω = Γ Pθ Γᵀ + Rθ and M = Px + Rx + Γ Pθ Γᵀ (the innovation covariance, for the NIS).
    for i in range(n):
        for j in range(n):
            r = tOm + i * n + j
            for b in range(lanes):
                T[r, b] = 0.0
            for k in range(p):
                a = tGP + i * p + k
                g = sG + j * p + k
                for b in range(lanes):
                    T[r, b] += T[a, b] * X[g, b]
            mr = tM + i * n + j
            for b in range(lanes):
                T[mr, b] = T[r, b] + X[sPx + i * n + j, b] + C[cRx + i * n + j, b]
                T[r, b] += C[cRt + i * n + j, b]
    # Kθ = (Ω⁻¹ Γ Pθ)ᵀ: column c of Γ Pθ solved by Ω gives row c of Kθ. (= Pθ Γᵀ Ω⁻¹ for a
    # symmetric Pθ; for the plain recursion's drifting asymmetric Pθ this is the form pywynda
    # 0.1.2 computes, which parity with it requires.)
    _lu_factor(T, tOm, n, lanes, st, STATUS_SINGULAR_OMEGA)
    for i in range(p):
        for j in range(n):
            for b in range(lanes):
                T[tv + j, b] = T[tGP + j * p + i, b]
        _lu_solve(T, tOm, n, T, tv, lanes)
        for j in range(n):
            for b in range(lanes):
                O[oKt + i * n + j, b] = T[tv + j, b]

    # Γ⁺ = Γ − Kx Γ
    for i in range(n):
        for j in range(p):
            r = tGp + i * p + j
            for b in range(lanes):
                T[r, b] = 0.0
            for k in range(n):
                kx = oKx + i * n + k
                g = sG + k * p + j
                for b in range(lanes):
                    T[r, b] += O[kx, b] * X[g, b]
            for b in range(lanes):
                T[r, b] = X[sG + i * p + j, b] - T[r, b]

    # Innovation and corrections: x̂ = x̂⁻ + Kx e + Γ⁺ Kθ e ; θ̂ = θ̂⁻ − Kθ e (or posterior).
    for i in range(n):
        for b in range(lanes):
            O[oe + i, b] = Yb[i, b] - X[sx + i, b]
    for i in range(p):
        r = tkte + i
        for b in range(lanes):
            T[r, b] = 0.0
        for j in range(n):
            for b in range(lanes):
                T[r, b] += O[oKt + i * n + j, b] * O[oe + j, b]
    for i in range(n):
        a1 = tv + i
        a2 = tr + i
        for b in range(lanes):
            T[a1, b] = 0.0
            T[a2, b] = 0.0
        for j in range(n):
            for b in range(lanes):
                T[a1, b] += O[oKx + i * n + j, b] * O[oe + j, b]
        for k in range(p):
            for b in range(lanes):
                T[a2, b] += T[tGp + i * p + k, b] * T[tkte + k, b]
        for b in range(lanes):
            O[oxh + i, b] = X[sx + i, b] + (T[a1, b] + T[a2, b])
    # Which lanes use the MATLAB form: when none does (the default), the loops below have no
    # per-lane branch, and vectorise (measured on (2, 6): 50 and 28 ns a row less).
    matlab_any = False
    for b in range(lanes):
        if C[3, b] != 0.0:
            matlab_any = True
    if matlab_any:
        for i in range(n):
            for b in range(lanes):
                T[tr + i, b] = Yb[i, b] - O[oxh + i, b]  # posterior residual (MATLAB form)
        for i in range(p):
            for b in range(lanes):
                if C[3, b] != 0.0:
                    acc = 0.0
                    for j in range(n):
                        acc += O[oKt + i * n + j, b] * T[tr + j, b]
                    O[oth + i, b] = X[sth + i, b] - acc
                else:
                    O[oth + i, b] = X[sth + i, b] - T[tkte + i, b]
                O[othp + i, b] = O[oth + i, b]
    else:
        for i in range(p):
            for b in range(lanes):
                O[oth + i, b] = X[sth + i, b] - T[tkte + i, b]
                O[othp + i, b] = O[oth + i, b]

    # Prediction: x̂⁻ ← x̂ + Ψ θ̂ ;  Γ ← Γ⁺ − Ψ
    for i in range(n):
        for b in range(lanes):
            O[oxp + i, b] = 0.0
        for j in range(p):
            for b in range(lanes):
                O[oxp + i, b] += Pb[i * p + j, b] * O[oth + j, b]
        for b in range(lanes):
            O[oxp + i, b] = O[oxh + i, b] + O[oxp + i, b]
        for j in range(p):
            for b in range(lanes):
                O[oG + i * p + j, b] = T[tGp + i * p + j, b] - Pb[i * p + j, b]

    # Px ← λx⁻¹ (Px − Kx Px), symmetrised.
    for i in range(n):
        for j in range(n):
            r = oPx + i * n + j
            for b in range(lanes):
                O[r, b] = 0.0
            for k in range(n):
                for b in range(lanes):
                    O[r, b] += O[oKx + i * n + k, b] * X[sPx + k * n + j, b]
            for b in range(lanes):
                O[r, b] = (X[sPx + i * n + j, b] - O[r, b]) * (1.0 / C[0, b])
    for i in range(n):
        for j in range(i + 1, n):
            for b in range(lanes):
                a = 0.5 * (O[oPx + i * n + j, b] + O[oPx + j * n + i, b])
                O[oPx + i * n + j, b] = a
                O[oPx + j * n + i, b] = a

    # Pθ − Kθ (Γ Pθ)   [MATLAB form: Γ⁺ Pθ]
    if matlab_any:
        for i in range(n):
            for j in range(p):
                r = tGpP + i * p + j
                for b in range(lanes):
                    T[r, b] = 0.0
                for k in range(p):
                    for b in range(lanes):
                        T[r, b] += T[tGp + i * p + k, b] * X[sPt + k * p + j, b]
    for b in range(lanes):
        T[t_trace_prior, b] = 0.0
        T[t_trace_removed, b] = 0.0
        T[t_trace_post, b] = 0.0
    for i in range(p):
        for j in range(p):
            r = oPt + i * p + j
            for b in range(lanes):
                O[r, b] = 0.0
            for k in range(n):
                kt = oKt + i * n + k
                if matlab_any:
                    for b in range(lanes):
                        if C[3, b] != 0.0:
                            O[r, b] += O[kt, b] * T[tGpP + k * p + j, b]
                        else:
                            O[r, b] += O[kt, b] * T[tGP + k * p + j, b]
                else:
                    for b in range(lanes):
                        O[r, b] += O[kt, b] * T[tGP + k * p + j, b]
            if i == j:
                for b in range(lanes):
                    T[t_trace_prior, b] += X[sPt + i * p + i, b]
                    T[t_trace_removed, b] += O[r, b]
            for b in range(lanes):
                O[r, b] = X[sPt + i * p + j, b] - O[r, b]
        for b in range(lanes):
            T[t_trace_post, b] += O[oPt + i * p + i, b]

    # Information-budgeted forgetting and the trace cap (module docstring).
    for b in range(lanes):
        lam_t = C[1, b]
        credit = X[scr, b]
        if T[t_trace_prior, b] > 0.0 and T[t_trace_removed, b] > 0.0:
            credit += T[t_trace_removed, b] / T[t_trace_prior, b]
        credit = min(credit, 1.0)
        want = 1.0 - lam_t
        gate = 1.0
        if want > 0.0:
            gate = min(1.0, credit / want)
            credit -= gate * want
        inflate = 1.0 + (1.0 / lam_t - 1.0) * gate
        trace_post = T[t_trace_post, b]
        if trace_post > 0.0 and trace_post * inflate > C[2, b]:
            inflate = C[2, b] / trace_post
        T[t_inflate, b] = inflate
        T[t_credit, b] = max(credit, 0.0)
        O[ofg, b] = 1.0 / inflate
    for i in range(p):
        for b in range(lanes):
            O[oPt + i * p + i, b] *= T[t_inflate, b]
        for j in range(i + 1, p):
            u = oPt + i * p + j
            w = oPt + j * p + i
            for b in range(lanes):
                a = 0.5 * (O[u, b] + O[w, b]) * T[t_inflate, b]
                O[u, b] = a
                O[w, b] = a
    for i in range(p):
        for b in range(lanes):
            d = O[oPt + i * p + i, b]
            O[ostd + i, b] = np.sqrt(d if d > 0.0 else 0.0)  # (a select and a sqrt: vectorises)

    # NIS = eᵀ (Px + Rx + Γ Pθ Γᵀ)⁻¹ e with this step's priors.
    _lu_factor(T, tM, n, lanes, st, STATUS_SINGULAR_INNOVATION)
    for i in range(n):
        for b in range(lanes):
            T[tv + i, b] = O[oe + i, b]
    _lu_solve(T, tM, n, T, tv, lanes)
    for b in range(lanes):
        O[onis, b] = 0.0
    for i in range(n):
        for b in range(lanes):
            O[onis, b] += O[oe + i, b] * T[tv + i, b]

    # Commit only a fully finite result. x − x is 0 for a finite x and NaN otherwise, so a
    # lane's sum of them is NaN if any of its outputs is not finite: a branch-free loop over
    # the lanes, which vectorises (a test and a branch per output and lane did not).
    for b in range(lanes):
        T[t_nonfinite, b] = 0.0
    for r in range(O.shape[0]):
        for b in range(lanes):
            T[t_nonfinite, b] += O[r, b] - O[r, b]
    every_lane = True
    for b in range(lanes):
        if st[b] == 0 and T[t_nonfinite, b] != 0.0:
            st[b] = STATUS_NOT_FINITE_RESULT
        if st[b] != 0:
            every_lane = False
    # Row by row over the lanes, and without a per-lane test when every lane succeeded (the
    # common case), which vectorises: lane by lane, the copy strode through X and O and was a
    # quarter of the block step's time ((2, 6), measured: 424 -> 313 ns a row without it).
    for dst, src, size in ((sx, oxp, n), (sth, oth, p), (sPx, oPx, nn), (sPt, oPt, p * p),
                           (sG, oG, np_)):
        for i in range(size):
            if every_lane:
                for b in range(lanes):
                    X[dst + i, b] = O[src + i, b]
            else:
                for b in range(lanes):
                    if st[b] == 0:
                        X[dst + i, b] = O[src + i, b]
    for b in range(lanes):
        if st[b] == 0:
            X[scr, b] = T[t_credit, b]


@_jit
def _lu_factor_1(A: np.ndarray, base: int, m: int) -> bool:  # pragma: no cover - compiled
    """`_lu_factor` for one plant: same operations in the same order; False on a bad pivot."""
    flat = A[base : base + m * m]
    if flat.shape[0] != m * m:
        raise ValueError("_lu_factor_1: buffer too short")
    # A row-major m × m view with constant strides (see _step_plant): cheap, and vectorisable.
    F = np.lib.stride_tricks.as_strided(flat, shape=(m, m), strides=(m * 8, 8))
    ok = True
    for k in range(m):
        pivot = F[k, k]
        if not (pivot > 0.0 and pivot < np.inf):
            ok = False
        for i in range(k + 1, m):
            lik = F[i, k] / pivot
            F[i, k] = lik
            for j in range(k + 1, m):
                F[i, j] -= lik * F[k, j]
    return ok


@_jit
def _lu_solve_1(A: np.ndarray, base: int, m: int, v: np.ndarray,
                vbase: int) -> None:  # pragma: no cover - compiled
    """`_lu_solve` for one plant (the running value of v[i] is kept in a register)."""
    for i in range(m):
        acc = v[vbase + i]
        for j in range(i):
            acc -= A[base + i * m + j] * v[vbase + j]
        v[vbase + i] = acc
    for i in range(m - 1, -1, -1):
        acc = v[vbase + i]
        for j in range(i + 1, m):
            acc -= A[base + i * m + j] * v[vbase + j]
        v[vbase + i] = acc / A[base + i * m + i]


@_jit
def _step_plant(
    n: int, p: int, off: np.ndarray, X: np.ndarray, C: np.ndarray, y: np.ndarray,
    Psi: np.ndarray, O: np.ndarray, T: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """`_step_block` for a single plant, with loops along the plant's own rows.

    Every output element is computed by the same operations in the same order as in
    `_step_block`: each sum starts from 0.0 and adds its terms in the same order, each product
    has its operands in the same order. Only the loop nesting and the memory layout differ:

    * the buffers are viewed once as 2-D arrays (`view`), and the inner loops run along
      contiguous rows, ``A[i, j]`` with i fixed, which LLVM vectorises;
    * matrix products are blocked: a pass over a row adds up to four consecutive terms of
      each sum, ``d[j] = (((d[j] + t0) + t1) + t2) + t3`` (the same left-to-right additions as
      four passes, with a quarter of the loads and stores), and two output rows share a pass;
    * the n × n solves for Kx and Kθ treat all their right-hand sides at once, as row
      operations on a block whose columns are the right-hand sides;
    * long running sums are interleaved, four independent sums at a time.

    Results are therefore identical to the bank's; the contract tests check it.
    """
    sx, sth, sPx, sPt, sG, scr = off[0], off[1], off[2], off[3], off[4], off[5]
    cRx, cRt = off[6], off[7]
    oxh, oxp, oth, othp, oPx, oPt = off[8], off[9], off[10], off[11], off[12], off[13]
    oG, oKx, oKt, oe, ostd, onis, ofg, oGk = (
        off[14], off[15], off[16], off[17], off[18], off[19], off[20], off[21]
    )
    nn, np_ = n * n, n * p
    # Scratch in T: three n × p blocks, three n × n systems, then vectors.
    tS = 3 * np_
    tOm = tS + nn
    tM = tOm + nn
    tv = tM + nn
    tr = tv + n
    tkte = tr + n
    matlab = C[3] != 0.0

    for i in range(n):
        if not np.isfinite(y[i]):
            return STATUS_Y_NOT_FINITE
    bad = False
    for i in range(n):
        for j in range(p):
            v = Psi[i, j]
            bad |= v - v != 0.0  # not finite (NaN or ±inf); branch-free, so it vectorises
    if bad:
        return STATUS_PSI_NOT_FINITE
    status = STATUS_OK
    for i in range(np_):  # Γ(k), which the drift detector's score needs
        O[oGk + i] = X[sG + i]

    # 2-D views, made once. A[i, j] with i fixed in the inner loop is a plain vector loop to
    # LLVM, where A[base + j] is not (numba's negative-index fix-up stays in the loop) and a
    # slice taken inside a loop costs a reference-count update per pass. as_strided with
    # constant strides is as cheap as a slice and keeps the rows unit-stride for LLVM; a
    # reshape would cost ~20 ns per view, which small plants notice.
    def view(a: np.ndarray, start: int, rows: int, cols: int) -> np.ndarray:
        # a[start:] as a rows × cols float64 matrix, without a copy
        flat = a[start : start + rows * cols]
        if flat.shape[0] != rows * cols:
            raise ValueError("_step_plant: buffer too short for its layout")
        return np.lib.stride_tricks.as_strided(flat, shape=(rows, cols), strides=(cols * 8, 8))

    Pt, G = view(X, sPt, p, p), view(X, sG, n, p)  # priors Pθ, Γ
    Po, Go = view(O, oPt, p, p), view(O, oG, n, p)  # outputs Pθ, Γ
    Kx, Kt = view(O, oKx, n, n), view(O, oKt, p, n)
    # Scratch: Γ Pθ, Γ⁺ Pθ (MATLAB form) and Γ⁺; V, the right-hand side Γ Pθ solved in place
    # into Kθᵀ, is Γ Pθ itself in the MATLAB form (which needs Γ Pθ only for Ω) and a copy in
    # the unused Γ⁺ Pθ rows otherwise. Sx = (Px + Rx)ᵀ, Om = Ω and M (in W, which holds the Kx
    # solve block first, then Γ Pθ Γᵀ) are each replaced by their LU factors.
    GP, GpP, Gp = view(T, 0, n, p), view(T, np_, n, p), view(T, 2 * np_, n, p)
    V = GP if matlab else GpP
    S = GpP if matlab else GP  # the product Kθ multiplies in the Pθ update
    Sx, Om, W = view(T, tS, n, n), view(T, tOm, n, n), view(T, tM, n, n)

    def solve_rows(F: np.ndarray, R: np.ndarray, m: int) -> None:
        # Solve (L U) z = r in place for every column r of the m-row block R, L U being the
        # factors in F: _lu_solve's row operations, each applied to a whole row of R, up to
        # four per pass, R[i] = (((R[i] − a0 R[j]) − a1 R[j + 1]) − ...) (the same
        # subtractions in the same order).
        L = R.shape[1]
        for i in range(m):
            j = 0
            while j + 4 <= i:
                a0, a1, a2, a3 = F[i, j], F[i, j + 1], F[i, j + 2], F[i, j + 3]
                for c in range(L):
                    R[i, c] = (
                        ((R[i, c] - a0 * R[j, c]) - a1 * R[j + 1, c]) - a2 * R[j + 2, c]
                    ) - a3 * R[j + 3, c]
                j += 4
            while j < i:
                a0 = F[i, j]
                for c in range(L):
                    R[i, c] -= a0 * R[j, c]
                j += 1
        for i in range(m - 1, -1, -1):
            j = i + 1
            while j + 4 <= m:
                a0, a1, a2, a3 = F[i, j], F[i, j + 1], F[i, j + 2], F[i, j + 3]
                for c in range(L):
                    R[i, c] = (
                        ((R[i, c] - a0 * R[j, c]) - a1 * R[j + 1, c]) - a2 * R[j + 2, c]
                    ) - a3 * R[j + 3, c]
                j += 4
            while j < m:
                a0 = F[i, j]
                for c in range(L):
                    R[i, c] -= a0 * R[j, c]
                j += 1
            d = F[i, i]
            for c in range(L):
                R[i, c] = R[i, c] / d

    def minus_products(
        D: np.ndarray, B: np.ndarray, A: np.ndarray, S: np.ndarray, m: int, q: int
    ) -> None:
        # D[i, :] = B[i, :] − Σ_{k<q} A[i, k] S[k, :] for the m rows i, each sum starting from
        # 0.0 with k ascending. Two rows (i0, i1) per pass over rows of S: the first pass adds
        # q mod 4 (or 4) terms, the others four each, and the last one also subtracts from B.
        # When m is odd the last row is paired with the row before it, which is recomputed
        # identically (m = 1: with itself; each pass reads both rows before writing them).
        L = D.shape[1]
        f = q % 4
        if f == 0:
            f = 4
        i = 0
        while i < m:
            i0 = i if i + 1 < m else max(i - 1, 0)
            i1 = i0 + 1 if i0 + 1 < m else i0
            a0, c0 = A[i0, 0], A[i1, 0]
            if f == 1:
                for j in range(L):
                    x0 = S[0, j]
                    D[i0, j] = 0.0 + a0 * x0
                    D[i1, j] = 0.0 + c0 * x0
            elif f == 2:
                a1, c1 = A[i0, 1], A[i1, 1]
                for j in range(L):
                    x0, x1 = S[0, j], S[1, j]
                    D[i0, j] = (0.0 + a0 * x0) + a1 * x1
                    D[i1, j] = (0.0 + c0 * x0) + c1 * x1
            elif f == 3:
                a1, a2, c1, c2 = A[i0, 1], A[i0, 2], A[i1, 1], A[i1, 2]
                for j in range(L):
                    x0, x1, x2 = S[0, j], S[1, j], S[2, j]
                    D[i0, j] = ((0.0 + a0 * x0) + a1 * x1) + a2 * x2
                    D[i1, j] = ((0.0 + c0 * x0) + c1 * x1) + c2 * x2
            else:
                a1, a2, a3 = A[i0, 1], A[i0, 2], A[i0, 3]
                c1, c2, c3 = A[i1, 1], A[i1, 2], A[i1, 3]
                for j in range(L):
                    x0, x1, x2, x3 = S[0, j], S[1, j], S[2, j], S[3, j]
                    D[i0, j] = (((0.0 + a0 * x0) + a1 * x1) + a2 * x2) + a3 * x3
                    D[i1, j] = (((0.0 + c0 * x0) + c1 * x1) + c2 * x2) + c3 * x3
            k = f
            if k == q:
                for j in range(L):
                    u, w = D[i0, j], D[i1, j]
                    D[i0, j] = B[i0, j] - u
                    D[i1, j] = B[i1, j] - w
            while k < q:
                a0, a1, a2, a3 = A[i0, k], A[i0, k + 1], A[i0, k + 2], A[i0, k + 3]
                c0, c1, c2, c3 = A[i1, k], A[i1, k + 1], A[i1, k + 2], A[i1, k + 3]
                k0 = k
                k += 4
                if k < q:
                    for j in range(L):
                        x0, x1 = S[k0, j], S[k0 + 1, j]
                        x2, x3 = S[k0 + 2, j], S[k0 + 3, j]
                        u, w = D[i0, j], D[i1, j]
                        D[i0, j] = (((u + a0 * x0) + a1 * x1) + a2 * x2) + a3 * x3
                        D[i1, j] = (((w + c0 * x0) + c1 * x1) + c2 * x2) + c3 * x3
                else:
                    for j in range(L):
                        x0, x1 = S[k0, j], S[k0 + 1, j]
                        x2, x3 = S[k0 + 2, j], S[k0 + 3, j]
                        u, w = D[i0, j], D[i1, j]
                        D[i0, j] = B[i0, j] - ((((u + a0 * x0) + a1 * x1) + a2 * x2) + a3 * x3)
                        D[i1, j] = B[i1, j] - ((((w + c0 * x0) + c1 * x1) + c2 * x2) + c3 * x3)
            i += 2

    e = O[oe : oe + n]
    th = O[oth : oth + p]
    kte = T[tkte : tkte + p]

    # Kx = Px (Px + Rx)⁻¹: Sᵀ Kx[i, :]ᵀ = Px[i, :]ᵀ for all rows i at once, on the transposed
    # right-hand sides W[j, i] = Px[i, j] (the same arithmetic as n separate solves).
    for i in range(n):
        for j in range(n):
            Sx[i, j] = X[sPx + j * n + i] + C[cRx + j * n + i]
    if not _lu_factor_1(T, tS, n):
        status = STATUS_SINGULAR_GAIN
    for i in range(n):
        for j in range(n):
            W[j, i] = X[sPx + i * n + j]
    for i in range(n):
        for j in range(i):
            a = Sx[i, j]
            for c in range(n):
                W[i, c] -= a * W[j, c]
    for i in range(n - 1, -1, -1):
        for j in range(i + 1, n):
            a = Sx[i, j]
            for c in range(n):
                W[i, c] -= a * W[j, c]
        d = Sx[i, i]
        for c in range(n):
            W[i, c] = W[i, c] / d
    for i in range(n):
        for j in range(n):
            Kx[i, j] = W[j, i]

    # Γ⁺ = Γ − Kx Γ (it needs only Kx, so it is formed first: the MATLAB form's Γ⁺ Pθ then
    # shares the passes over Pθ with Γ Pθ).
    for i in range(n):
        for j in range(p):
            Gp[i, j] = 0.0
        k = 0
        while k + 4 <= n:
            a0, a1, a2, a3 = Kx[i, k], Kx[i, k + 1], Kx[i, k + 2], Kx[i, k + 3]
            for j in range(p):
                Gp[i, j] = (
                    ((Gp[i, j] + a0 * G[k, j]) + a1 * G[k + 1, j]) + a2 * G[k + 2, j]
                ) + a3 * G[k + 3, j]
            k += 4
        if k + 2 <= n:
            a0, a1 = Kx[i, k], Kx[i, k + 1]
            for j in range(p):
                Gp[i, j] = (Gp[i, j] + a0 * G[k, j]) + a1 * G[k + 1, j]
            k += 2
        if k < n:
            a0 = Kx[i, k]
            for j in range(p):
                Gp[i, j] = Gp[i, j] + a0 * G[k, j]
        for j in range(p):
            Gp[i, j] = G[i, j] - Gp[i, j]

    # GP[i, j] = Σ_k Γ[i, k] Pθ[k, j] and (MATLAB form) GpP[i, j] = Σ_k Γ⁺[i, k] Pθ[k, j], k
    # ascending from 0.0; each pass over four rows of Pθ updates two output rows: rows i and
    # i + 1 of GP, or row i of both GP and GpP.
    for i in range(n):
        for j in range(p):
            GP[i, j] = 0.0
            if matlab:
                GpP[i, j] = 0.0
    k = 0
    while k + 4 <= p:
        if matlab:
            for i in range(n):
                a0, a1, a2, a3 = G[i, k], G[i, k + 1], G[i, k + 2], G[i, k + 3]
                c0, c1, c2, c3 = Gp[i, k], Gp[i, k + 1], Gp[i, k + 2], Gp[i, k + 3]
                for j in range(p):
                    x0, x1, x2, x3 = Pt[k, j], Pt[k + 1, j], Pt[k + 2, j], Pt[k + 3, j]
                    GP[i, j] = (((GP[i, j] + a0 * x0) + a1 * x1) + a2 * x2) + a3 * x3
                    GpP[i, j] = (((GpP[i, j] + c0 * x0) + c1 * x1) + c2 * x2) + c3 * x3
        else:
            i = 0
            while i + 2 <= n:
                a0, a1, a2, a3 = G[i, k], G[i, k + 1], G[i, k + 2], G[i, k + 3]
                c0, c1 = G[i + 1, k], G[i + 1, k + 1]
                c2, c3 = G[i + 1, k + 2], G[i + 1, k + 3]
                for j in range(p):
                    x0, x1, x2, x3 = Pt[k, j], Pt[k + 1, j], Pt[k + 2, j], Pt[k + 3, j]
                    GP[i, j] = (((GP[i, j] + a0 * x0) + a1 * x1) + a2 * x2) + a3 * x3
                    GP[i + 1, j] = (((GP[i + 1, j] + c0 * x0) + c1 * x1) + c2 * x2) + c3 * x3
                i += 2
            if i < n:
                a0, a1, a2, a3 = G[i, k], G[i, k + 1], G[i, k + 2], G[i, k + 3]
                for j in range(p):
                    x0, x1, x2, x3 = Pt[k, j], Pt[k + 1, j], Pt[k + 2, j], Pt[k + 3, j]
                    GP[i, j] = (((GP[i, j] + a0 * x0) + a1 * x1) + a2 * x2) + a3 * x3
        k += 4
    while k < p:
        for i in range(n):
            a0 = G[i, k]
            for j in range(p):
                GP[i, j] = GP[i, j] + a0 * Pt[k, j]
            if matlab:
                c0 = Gp[i, k]
                for j in range(p):
                    GpP[i, j] = GpP[i, j] + c0 * Pt[k, j]
        k += 1

    # W[i, j] = Σ_k GP[i, k] Γ[j, k], as running sums along the rows, four j at a time;
    # Ω = W + Rθ, M = W + Px + Rx.
    for i in range(n):
        j = 0
        while j + 4 <= n:
            s0 = s1 = s2 = s3 = 0.0
            for k in range(p):
                g = GP[i, k]
                s0 += g * G[j, k]
                s1 += g * G[j + 1, k]
                s2 += g * G[j + 2, k]
                s3 += g * G[j + 3, k]
            W[i, j] = s0
            W[i, j + 1] = s1
            W[i, j + 2] = s2
            W[i, j + 3] = s3
            j += 4
        while j < n:
            s0 = 0.0
            for k in range(p):
                s0 += GP[i, k] * G[j, k]
            W[i, j] = s0
            j += 1
    for i in range(n):
        for j in range(n):
            w = W[i, j]
            Om[i, j] = w + C[cRt + i * n + j]
            W[i, j] = w + X[sPx + i * n + j] + C[cRx + i * n + j]
    if not _lu_factor_1(T, tOm, n) and status == STATUS_OK:
        status = STATUS_SINGULAR_OMEGA

    if not matlab:
        for i in range(n):
            for j in range(p):
                V[i, j] = GP[i, j]
    # Kθ = (Ω⁻¹ Γ Pθ)ᵀ for all p columns of Γ Pθ at once.
    solve_rows(Om, V, n)
    for i in range(p):
        for j in range(n):
            Kt[i, j] = V[j, i]

    # Innovation and corrections: x̂ = x̂⁻ + Kx e + Γ⁺ Kθ e ; θ̂ = θ̂⁻ − Kθ e (or posterior).
    # Kθ e and Kθ r run along the rows of V = Kθᵀ; the long sums Γ⁺ (Kθ e) are interleaved.
    for i in range(n):
        e[i] = y[i] - X[sx + i]
    for i in range(p):
        kte[i] = 0.0
    for j in range(n):
        ej = e[j]
        for i in range(p):
            kte[i] = kte[i] + V[j, i] * ej
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += Kx[i, j] * e[j]
        T[tv + i] = acc
    i = 0
    while i + 4 <= n:
        s0 = s1 = s2 = s3 = 0.0
        for k in range(p):
            q = kte[k]
            s0 += Gp[i, k] * q
            s1 += Gp[i + 1, k] * q
            s2 += Gp[i + 2, k] * q
            s3 += Gp[i + 3, k] * q
        T[tr + i] = s0
        T[tr + i + 1] = s1
        T[tr + i + 2] = s2
        T[tr + i + 3] = s3
        i += 4
    if i + 2 <= n:
        s0 = s1 = 0.0
        for k in range(p):
            q = kte[k]
            s0 += Gp[i, k] * q
            s1 += Gp[i + 1, k] * q
        T[tr + i] = s0
        T[tr + i + 1] = s1
        i += 2
    if i < n:
        s0 = 0.0
        for k in range(p):
            s0 += Gp[i, k] * kte[k]
        T[tr + i] = s0
    for i in range(n):
        O[oxh + i] = X[sx + i] + (T[tv + i] + T[tr + i])
    for i in range(n):
        T[tr + i] = y[i] - O[oxh + i]  # posterior residual (MATLAB form)
    if matlab:
        for i in range(p):
            th[i] = 0.0
        for j in range(n):
            rj = T[tr + j]
            for i in range(p):
                th[i] = th[i] + V[j, i] * rj
        for i in range(p):
            th[i] = X[sth + i] - th[i]
    else:
        for i in range(p):
            th[i] = X[sth + i] - kte[i]
    for i in range(p):
        O[othp + i] = th[i]

    # Prediction: x̂⁻ ← x̂ + Ψ θ̂ ;  Γ ← Γ⁺ − Ψ
    i = 0
    while i + 4 <= n:
        s0 = s1 = s2 = s3 = 0.0
        for k in range(p):
            q = th[k]
            s0 += Psi[i, k] * q
            s1 += Psi[i + 1, k] * q
            s2 += Psi[i + 2, k] * q
            s3 += Psi[i + 3, k] * q
        O[oxp + i] = O[oxh + i] + s0
        O[oxp + i + 1] = O[oxh + i + 1] + s1
        O[oxp + i + 2] = O[oxh + i + 2] + s2
        O[oxp + i + 3] = O[oxh + i + 3] + s3
        i += 4
    if i + 2 <= n:
        s0 = s1 = 0.0
        for k in range(p):
            q = th[k]
            s0 += Psi[i, k] * q
            s1 += Psi[i + 1, k] * q
        O[oxp + i] = O[oxh + i] + s0
        O[oxp + i + 1] = O[oxh + i + 1] + s1
        i += 2
    if i < n:
        s0 = 0.0
        for k in range(p):
            s0 += Psi[i, k] * th[k]
        O[oxp + i] = O[oxh + i] + s0
    for i in range(n):
        for j in range(p):
            Go[i, j] = Gp[i, j] - Psi[i, j]

    # Px ← λx⁻¹ (Px − Kx Px), symmetrised.
    inv_lx = 1.0 / C[0]
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += Kx[i, k] * X[sPx + k * n + j]
            O[oPx + i * n + j] = (X[sPx + i * n + j] - acc) * inv_lx
    for i in range(n):
        for j in range(i + 1, n):
            a = 0.5 * (O[oPx + i * n + j] + O[oPx + j * n + i])
            O[oPx + i * n + j] = a
            O[oPx + j * n + i] = a

    # Pθ − Kθ S, and the traces (the diagonal of Kθ S formed on its own, by the same
    # operations).
    trace_prior = 0.0
    trace_removed = 0.0
    for i in range(p):
        s0 = 0.0
        for k in range(n):
            s0 += Kt[i, k] * S[k, i]
        trace_prior += Pt[i, i]
        trace_removed += s0
    minus_products(Po, Pt, Kt, S, p, n)
    trace_post = 0.0
    for i in range(p):
        trace_post += Po[i, i]

    # Information-budgeted forgetting and the trace cap (module docstring).
    lam_t = C[1]
    credit = X[scr]
    if trace_prior > 0.0 and trace_removed > 0.0:
        credit += trace_removed / trace_prior
    credit = min(credit, 1.0)
    want = 1.0 - lam_t
    gate = 1.0
    if want > 0.0:
        gate = min(1.0, credit / want)
        credit -= gate * want
    inflate = 1.0 + (1.0 / lam_t - 1.0) * gate
    if trace_post > 0.0 and trace_post * inflate > C[2]:
        inflate = C[2] / trace_post
    new_credit = max(credit, 0.0)
    O[ofg] = 1.0 / inflate
    # ½ (Pθ[i, j] + Pθ[j, i]) · inflate for each pair i < j, two rows i at a time so
    # that the partners Pθ[j, i], Pθ[j, i + 1] are adjacent.
    for i in range(p):
        Po[i, i] *= inflate
    i = 0
    while i + 1 < p:
        a = 0.5 * (Po[i, i + 1] + Po[i + 1, i]) * inflate
        Po[i, i + 1] = a
        Po[i + 1, i] = a
        for j in range(i + 2, p):
            a0 = 0.5 * (Po[i, j] + Po[j, i]) * inflate
            a1 = 0.5 * (Po[i + 1, j] + Po[j, i + 1]) * inflate
            Po[i, j] = a0
            Po[j, i] = a0
            Po[i + 1, j] = a1
            Po[j, i + 1] = a1
        i += 2
    for i in range(p):
        d = Po[i, i]
        O[ostd + i] = np.sqrt(d) if d > 0.0 else 0.0

    # NIS = eᵀ (Px + Rx + Γ Pθ Γᵀ)⁻¹ e with this step's priors.
    if not _lu_factor_1(T, tM, n) and status == STATUS_OK:
        status = STATUS_SINGULAR_INNOVATION
    for i in range(n):
        T[tv + i] = e[i]
    _lu_solve_1(T, tM, n, T, tv)
    acc = 0.0
    for i in range(n):
        acc += e[i] * T[tv + i]
    O[onis] = acc

    # Commit only a fully finite result.
    if status != STATUS_OK:
        return status
    bad = False
    for i in range(O.shape[0]):
        v = O[i]
        bad |= v - v != 0.0  # not finite (NaN or ±inf); branch-free, so it vectorises
    if bad:
        return STATUS_NOT_FINITE_RESULT
    for i in range(n):
        X[sx + i] = O[oxp + i]
    for i in range(p):
        X[sth + i] = th[i]
    for i in range(n):
        for j in range(n):
            X[sPx + i * n + j] = O[oPx + i * n + j]
    for i in range(p):
        for j in range(p):
            Pt[i, j] = Po[i, j]
    for i in range(n):
        for j in range(p):
            G[i, j] = Go[i, j]
    X[scr] = new_credit
    return STATUS_OK


def scratch_rows(n: int, p: int) -> int:
    """Rows of scratch `_step_block` needs for (n, p)."""
    return 3 * n * n + 3 * n * p + 2 * n + p + 6


@_jit
def _workspace(n: int, p: int, ls: int, lc: int, lo: int, n_scratch: int, width: int):  # type: ignore[no-untyped-def]  # pragma: no cover
    """SoA buffers for blocks of `width` plants: X, C, O, Yb, Pb, T, st."""
    return (
        np.empty((ls, width)), np.empty((lc, width)), np.empty((lo, width)),
        np.empty((n, width)), np.empty((n * p, width)), np.empty((n_scratch, width)),
        np.empty(width, dtype=np.int64),
    )


@_jit
def _gather_inputs(n: int, p: int, Y: np.ndarray, Psi: np.ndarray, rows: np.ndarray,
                   lanes: int, Yb: np.ndarray, Pb: np.ndarray) -> None:  # pragma: no cover
    """Lane b of Yb (n) and Pb (n·p) ← Y[rows[b]], Psi[rows[b]], element by element over the
    lanes: row by row, each of a row's n (p + 1) elements went to a line of its own (measured
    on (2, 6) runs of 100: ≈ 40 ns a row more)."""
    for i in range(n):
        for b in range(lanes):
            Yb[i, b] = Y[rows[b], i]
        for j in range(p):
            for b in range(lanes):
                Pb[i * p + j, b] = Psi[rows[b], i, j]


@_jit
def _step_rows(  # pragma: no cover - compiled
    n: int, p: int, off: np.ndarray, states: np.ndarray, cfgs: np.ndarray, slots: np.ndarray,
    Y: np.ndarray, Psi: np.ndarray, outs: np.ndarray, status: np.ndarray, X: np.ndarray,
    C: np.ndarray, O: np.ndarray, Yb: np.ndarray, Pb: np.ndarray, T: np.ndarray,
    st: np.ndarray,
) -> None:
    """Gather rows `slots` block by block into the SoA buffers, step, scatter back."""
    m = slots.shape[0]
    ls, lc, lo = states.shape[1], cfgs.shape[1], outs.shape[1]
    width = X.shape[1]
    rows = np.empty(width, dtype=np.int64)
    for start in range(0, m, width):
        lanes = min(width, m - start)
        for b in range(lanes):
            s = slots[start + b]
            for k in range(ls):
                X[k, b] = states[s, k]
            for k in range(lc):
                C[k, b] = cfgs[s, k]
            rows[b] = start + b
            st[b] = 0
        _gather_inputs(n, p, Y, Psi, rows, lanes, Yb, Pb)
        _step_block(n, p, off, X, C, Yb, Pb, O, T, st, lanes)
        for b in range(lanes):
            r = start + b
            status[r] = st[b]
            for k in range(lo):
                outs[r, k] = O[k, b]
            if st[b] == 0:
                s = slots[r]
                for k in range(ls):
                    states[s, k] = X[k, b]


@_jit
def step_bank(  # pragma: no cover - compiled
    n: int, p: int, off: np.ndarray, states: np.ndarray, cfgs: np.ndarray, slots: np.ndarray,
    Y: np.ndarray, Psi: np.ndarray, outs: np.ndarray, status: np.ndarray, n_scratch: int,
) -> None:
    """Step bank rows `slots`: row r uses Y[r], Psi[r] and writes outs[r], status[r]."""
    width = min(BLOCK, max(slots.shape[0], 1))
    X, C, O, Yb, Pb, T, st = _workspace(
        n, p, states.shape[1], cfgs.shape[1], outs.shape[1], n_scratch, width
    )
    _step_rows(n, p, off, states, cfgs, slots, Y, Psi, outs, status, X, C, O, Yb, Pb, T, st)


@_jit
def _step_run_range(  # pragma: no cover - compiled
    n: int, p: int, off: np.ndarray, states: np.ndarray, cfgs: np.ndarray,
    run_slots: np.ndarray, run_starts: np.ndarray, order: np.ndarray, Y: np.ndarray,
    Psi: np.ndarray, outs: np.ndarray, cols: np.ndarray, status: np.ndarray, n_scratch: int,
    first: int, last: int,
) -> None:
    """Runs ``order[first:last]``, `BLOCK` of them at a time, each in a lane of its own.

    Run i is rows ``run_starts[i] : run_starts[i+1]``, all of plant ``run_slots[i]``, in the
    order they are to be applied. A block's plants are gathered into the SoA buffers once,
    stepped through all their rows and scattered back once: against gathering, stepping and
    scattering once per row (as `_step_rows` does for `step_bank`), this saves two copies of the
    state per row.
    The runs of the range must be sorted longest first, so that the lanes still stepping are
    always the block's first ones and `_step_block` needs no mask. A lane's X only changes on
    a committed step, so the scatter at the end writes back exactly the committed states.
    Column k of an output row is column ``cols[k]`` of the full output row (`_layout.py`: all
    of them, or just the stream outputs).
    """
    if last <= first:
        return
    width = min(BLOCK, last - first)
    full_outputs = off[22]  # (`Layout.offsets`: the full output row's size comes last)
    X, C, O, Yb, Pb, T, st = _workspace(
        n, p, states.shape[1], cfgs.shape[1], full_outputs, n_scratch, width
    )
    ls, lc, lo = states.shape[1], cfgs.shape[1], cols.shape[0]
    rows = np.empty(width, dtype=np.int64)  # each lane's row in this step
    for start in range(first, last, width):
        lanes = min(width, last - start)
        for b in range(lanes):
            s = run_slots[order[start + b]]
            for k in range(ls):
                X[k, b] = states[s, k]
            for k in range(lc):
                C[k, b] = cfgs[s, k]
        head = order[start]
        depth = run_starts[head + 1] - run_starts[head]
        active = lanes
        for step in range(depth):
            while active > 0:
                tail = order[start + active - 1]
                if run_starts[tail + 1] - run_starts[tail] > step:
                    break
                active -= 1
            for b in range(active):
                rows[b] = run_starts[order[start + b]] + step
                st[b] = 0
            _gather_inputs(n, p, Y, Psi, rows, active, Yb, Pb)
            _step_block(n, p, off, X, C, Yb, Pb, O, T, st, active)
            for b in range(active):
                row = rows[b]
                status[row] = st[b]
                for k in range(lo):
                    outs[row, k] = O[cols[k], b]
        for b in range(lanes):
            s = run_slots[order[start + b]]
            for k in range(ls):
                states[s, k] = X[k, b]


@_jit
def step_bank_runs(  # pragma: no cover - compiled
    n: int, p: int, off: np.ndarray, states: np.ndarray, cfgs: np.ndarray,
    run_slots: np.ndarray, run_starts: np.ndarray, order: np.ndarray, Y: np.ndarray,
    Psi: np.ndarray, outs: np.ndarray, cols: np.ndarray, status: np.ndarray, n_scratch: int,
) -> None:
    """Step every run (`_step_run_range`; `order`: the runs, longest first): row r uses Y[r],
    Psi[r] and writes outs[r] (output columns `cols`), status[r]."""
    _step_run_range(n, p, off, states, cfgs, run_slots, run_starts, order, Y, Psi, outs,
                    cols, status, n_scratch, 0, order.shape[0])


@_jit_parallel
def step_bank_runs_parts(  # pragma: no cover - compiled
    n: int, p: int, off: np.ndarray, states: np.ndarray, cfgs: np.ndarray,
    run_slots: np.ndarray, run_starts: np.ndarray, order: np.ndarray, Y: np.ndarray,
    Psi: np.ndarray, outs: np.ndarray, cols: np.ndarray, status: np.ndarray, n_scratch: int,
    parts: np.ndarray,
) -> None:
    """`step_bank_runs` with the runs split into parts run concurrently (`_parallel.py`):
    ``order[parts[q]:parts[q+1]]`` are part q's runs (each part sorted longest first); no
    plant has runs in two parts."""
    for q in nb.prange(parts.shape[0] - 1):
        _step_run_range(n, p, off, states, cfgs, run_slots, run_starts, order, Y, Psi, outs,
                        cols, status, n_scratch, parts[q], parts[q + 1])


@_jit
def step_one(  # pragma: no cover - compiled
    n: int, p: int, off: np.ndarray, state: np.ndarray, cfg: np.ndarray,
    y: np.ndarray, Psi: np.ndarray, out: np.ndarray, n_scratch: int,
) -> int:
    """Step one plant in place (its state row commits only on success); returns a status."""
    return _step_plant(n, p, off, state, cfg, y, Psi, out, np.empty(n_scratch))


@_jit
def run_sequence(  # pragma: no cover - compiled
    n: int, p: int, off: np.ndarray, state: np.ndarray, cfg: np.ndarray,
    Y: np.ndarray, Psi: np.ndarray, out: np.ndarray, n_scratch: int, x_hat: np.ndarray,
    theta_hat: np.ndarray, x_pred: np.ndarray, K_x: np.ndarray, K_theta: np.ndarray,
    innovation: np.ndarray, theta_std: np.ndarray, nis: np.ndarray, forgetting: np.ndarray,
) -> tuple[int, int]:
    """Step through a whole sequence, recording the history; stops at the first failure.

    Returns (status, index of the failing step or N). The caller restores the state row on
    failure so that a run is all or nothing.
    """
    oxh, oxp, oth, oKx, oKt, oe, ostd, onis, ofg = (
        off[8], off[9], off[10], off[15], off[16], off[17], off[18], off[19], off[20]
    )
    scratch = np.empty(n_scratch)
    for k in range(Y.shape[0]):
        code = _step_plant(n, p, off, state, cfg, Y[k], Psi[k], out, scratch)
        if code != STATUS_OK:
            return code, k
        for i in range(n):
            x_hat[k, i] = out[oxh + i]
            x_pred[k, i] = out[oxp + i]
            innovation[k, i] = out[oe + i]
            for j in range(n):
                K_x[k, i, j] = out[oKx + i * n + j]
        for i in range(p):
            theta_hat[k, i] = out[oth + i]
            theta_std[k, i] = out[ostd + i]
            for j in range(n):
                K_theta[k, i, j] = out[oKt + i * n + j]
        nis[k] = out[onis]
        forgetting[k] = out[ofg]
    return STATUS_OK, Y.shape[0]
