"""The compiled WyNDA recursion: one function steps one plant; the bank and `run` loop over it.

Pure numerics: float64 arrays in, float64 arrays out, no Python objects, clocks or I/O. Every
entry point here is called from `_observer.py` / `_bank.py`, which validate shapes and types
first; this module trusts shapes and checks only what is cheap to check in the loop itself
(finite inputs, solvable systems, finite results) and reports it as a status code.

The recursion (Hasan 2024, MethodsX 12:102625, "paper form"; benchmarks.md §1), per sample,
with priors x̂⁻, θ̂⁻, Px, Pθ, Γ::

    Kx  = Px (Px + Rx)⁻¹
    Ω   = Γ Pθ Γᵀ + Rθ
    Kθ  = Pθ Γᵀ Ω⁻¹
    Γ⁺  = (I − Kx) Γ
    e   = y − x̂⁻
    x̂   = x̂⁻ + Kx e + Γ⁺ Kθ e
    θ̂   = θ̂⁻ − Kθ e                      (MATLAB form: θ̂⁻ − Kθ (y − x̂))
    x̂⁻  ← x̂ + Ψ θ̂
    Px  ← λx⁻¹ (Px − Kx Px)
    Pθ  ← λθ⁻¹ (Pθ − Kθ (Γ Pθ))           (MATLAB form: Γ⁺ in place of Γ)
    Γ   ← Γ⁺ − Ψ

The Pθ update is written as Pθ − Kθ (Γ Pθ): O(n p²) instead of the O(p³) of (I − KθΓ) Pθ.

A step either commits completely or not at all: outputs are computed into the output row, and
the plant's state row is overwritten only when every output is finite. That is what keeps one
NaN (or one overflow) from poisoning a plant forever.

Safeguards (cfg[CFG_SAFEGUARDS] = 1) add, after the measurement update:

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
"""

from __future__ import annotations

import numba as nb
import numpy as np

STATUS_OK = 0
STATUS_Y_NOT_FINITE = 1
STATUS_PSI_NOT_FINITE = 2
STATUS_SINGULAR_GAIN = 3  # Px + Rx cannot be inverted
STATUS_SINGULAR_OMEGA = 4  # Γ Pθ Γᵀ + Rθ cannot be inverted
STATUS_SINGULAR_INNOVATION = 5  # Px + Rx + Γ Pθ Γᵀ cannot be inverted (for the NIS)
STATUS_NOT_FINITE_RESULT = 6

_CACHE = True
# Reassociation and FMA contraction let LLVM vectorise the small reductions; "nnan"/"ninf"
# are deliberately absent: the kernel must see NaN and inf to refuse them.
_FASTMATH = {"reassoc", "contract", "arcp", "nsz"}


@nb.njit(cache=_CACHE, error_model="numpy", fastmath=_FASTMATH)
def _lu_factor(A: np.ndarray, piv: np.ndarray, m: int) -> bool:  # pragma: no cover - compiled
    """In-place LU with partial pivoting of A[:m, :m]; False if a pivot is 0, inf or NaN."""
    for k in range(m):
        best = k
        best_value = abs(A[k, k])
        for i in range(k + 1, m):
            value = abs(A[i, k])
            if value > best_value:
                best = i
                best_value = value
        if not (best_value > 0.0) or best_value == np.inf:
            return False
        piv[k] = best
        if best != k:
            for j in range(m):
                tmp = A[k, j]
                A[k, j] = A[best, j]
                A[best, j] = tmp
        inv_pivot = 1.0 / A[k, k]
        for i in range(k + 1, m):
            A[i, k] *= inv_pivot
            factor = A[i, k]
            if factor != 0.0:
                for j in range(k + 1, m):
                    A[i, j] -= factor * A[k, j]
    return True


@nb.njit(cache=_CACHE, error_model="numpy", fastmath=_FASTMATH)
def _lu_solve(LU: np.ndarray, piv: np.ndarray, b: np.ndarray, m: int) -> None:  # pragma: no cover
    """Solve (P L U) z = b in place, with the factors from `_lu_factor`."""
    for k in range(m):
        pk = piv[k]
        if pk != k:
            tmp = b[k]
            b[k] = b[pk]
            b[pk] = tmp
    for i in range(m):
        acc = b[i]
        for j in range(i):
            acc -= LU[i, j] * b[j]
        b[i] = acc
    for i in range(m - 1, -1, -1):
        acc = b[i]
        for j in range(i + 1, m):
            acc -= LU[i, j] * b[j]
        b[i] = acc / LU[i, i]


@nb.njit(cache=_CACHE, error_model="numpy", fastmath=_FASTMATH)
def _step_row(  # noqa: PLR0912, PLR0915 - one recursion, kept in one place on purpose
    n: int,
    p: int,
    off: np.ndarray,
    state: np.ndarray,
    cfg: np.ndarray,
    y: np.ndarray,
    Psi: np.ndarray,
    out: np.ndarray,
    S: np.ndarray,
    Om: np.ndarray,
    M: np.ndarray,
    GP: np.ndarray,
    PGt: np.ndarray,
    Gp: np.ndarray,
    GpP: np.ndarray,
    vn: np.ndarray,
    vn2: np.ndarray,
    vp: np.ndarray,
    piv: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """One WyNDA step of one plant (see the module docstring). Returns a STATUS_* code."""
    sx, sth, sPx, sPt, sG, scr = off[0], off[1], off[2], off[3], off[4], off[5]
    cRx, cRt = off[6], off[7]
    oxh, oxp, oth, othp, oPx, oPt = off[8], off[9], off[10], off[11], off[12], off[13]
    oG, oKx, oKt, oe, ostd, onis, ofg = (
        off[14], off[15], off[16], off[17], off[18], off[19], off[20]
    )

    for i in range(n):
        if not np.isfinite(y[i]):
            return STATUS_Y_NOT_FINITE
    for i in range(n):
        for j in range(p):
            if not np.isfinite(Psi[i, j]):
                return STATUS_PSI_NOT_FINITE

    lam_x = cfg[0]
    lam_t = cfg[1]
    cap = cfg[2]
    matlab = cfg[3] != 0.0
    safe = cfg[4] != 0.0

    # Kx = Px (Px + Rx)⁻¹, i.e. (Px + Rx)ᵀ Kx[i, :]ᵀ = Px[i, :]ᵀ row by row.
    for i in range(n):
        for j in range(n):
            S[i, j] = state[sPx + j * n + i] + cfg[cRx + j * n + i]
    if not _lu_factor(S, piv, n):
        return STATUS_SINGULAR_GAIN
    for i in range(n):
        for j in range(n):
            vn[j] = state[sPx + i * n + j]
        _lu_solve(S, piv, vn, n)
        for j in range(n):
            out[oKx + i * n + j] = vn[j]

    # GP = Γ Pθ (n × p), the one O(n p²) product the paper form needs.
    for i in range(n):
        for j in range(p):
            acc = 0.0
            for k in range(p):
                acc += state[sG + i * p + k] * state[sPt + k * p + j]
            GP[i, j] = acc
    if not safe:
        # The plain recursion does not assume Pθ symmetric: Pθ Γᵀ is its own product.
        for i in range(p):
            for j in range(n):
                acc = 0.0
                for k in range(p):
                    acc += state[sPt + i * p + k] * state[sG + j * p + k]
                PGt[i, j] = acc

    # Ω = Γ Pθ Γᵀ + Rθ, stored transposed for the row solves of Kθ Ω = Pθ Γᵀ;
    # M = Px + Rx + Γ Pθ Γᵀ is the innovation covariance used for the NIS.
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(p):
                acc += GP[i, k] * state[sG + j * p + k]
            Om[j, i] = acc + cfg[cRt + i * n + j]
            M[i, j] = acc + state[sPx + i * n + j] + cfg[cRx + i * n + j]
    if not _lu_factor(Om, piv, n):
        return STATUS_SINGULAR_OMEGA
    for i in range(p):
        if safe:
            # Pθ is exactly symmetric here, so (Γ Pθ)ᵀ = Pθ Γᵀ bit for bit.
            for j in range(n):
                vn[j] = GP[j, i]
        else:
            for j in range(n):
                vn[j] = PGt[i, j]
        _lu_solve(Om, piv, vn, n)
        for j in range(n):
            out[oKt + i * n + j] = vn[j]

    # Γ⁺ = Γ − Kx Γ
    for i in range(n):
        for j in range(p):
            acc = 0.0
            for k in range(n):
                acc += out[oKx + i * n + k] * state[sG + k * p + j]
            Gp[i, j] = state[sG + i * p + j] - acc

    # Innovation and the corrections.
    for i in range(n):
        out[oe + i] = y[i] - state[sx + i]
    for i in range(p):
        acc = 0.0
        for j in range(n):
            acc += out[oKt + i * n + j] * out[oe + j]
        vp[i] = acc  # Kθ e
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += out[oKx + i * n + j] * out[oe + j]
        acc2 = 0.0
        for k in range(p):
            acc2 += Gp[i, k] * vp[k]
        out[oxh + i] = state[sx + i] + (acc + acc2)
    if matlab:
        for i in range(n):
            vn2[i] = y[i] - out[oxh + i]  # posterior residual
        for i in range(p):
            acc = 0.0
            for j in range(n):
                acc += out[oKt + i * n + j] * vn2[j]
            out[oth + i] = state[sth + i] - acc
    else:
        for i in range(p):
            out[oth + i] = state[sth + i] - vp[i]
    for i in range(p):
        out[othp + i] = out[oth + i]

    # Prediction: x̂⁻ ← x̂ + Ψ θ̂ ;  Γ ← Γ⁺ − Ψ
    for i in range(n):
        acc = 0.0
        for j in range(p):
            acc += Psi[i, j] * out[oth + j]
        out[oxp + i] = out[oxh + i] + acc
        for j in range(p):
            out[oG + i * p + j] = Gp[i, j] - Psi[i, j]

    # Px ← λx⁻¹ (Px − Kx Px)
    inv_lam_x = 1.0 / lam_x
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += out[oKx + i * n + k] * state[sPx + k * n + j]
            out[oPx + i * n + j] = (state[sPx + i * n + j] - acc) * inv_lam_x
    if safe:
        for i in range(n):
            for j in range(i + 1, n):
                a = 0.5 * (out[oPx + i * n + j] + out[oPx + j * n + i])
                out[oPx + i * n + j] = a
                out[oPx + j * n + i] = a

    # Pθ ← λθ⁻¹ (Pθ − Kθ (Γ Pθ))   [MATLAB form: Γ⁺ Pθ]
    if matlab:
        for i in range(n):
            for j in range(p):
                acc = 0.0
                for k in range(p):
                    acc += Gp[i, k] * state[sPt + k * p + j]
                GpP[i, j] = acc
    trace_prior = 0.0
    trace_removed = 0.0
    for i in range(p):
        for j in range(p):
            acc = 0.0
            if matlab:
                for k in range(n):
                    acc += out[oKt + i * n + k] * GpP[k, j]
            else:
                for k in range(n):
                    acc += out[oKt + i * n + k] * GP[k, j]
            out[oPt + i * p + j] = state[sPt + i * p + j] - acc
            if i == j:
                trace_prior += state[sPt + i * p + i]
                trace_removed += acc

    if safe:
        # Information-budgeted forgetting and the trace cap (module docstring).
        credit = state[scr]
        if trace_prior > 0.0 and trace_removed > 0.0:
            credit += trace_removed / trace_prior
        credit = min(credit, 1.0)
        want = 1.0 - lam_t
        gate = 1.0
        if want > 0.0:
            gate = min(1.0, credit / want)
            credit -= gate * want
        credit = max(credit, 0.0)
        inflate = 1.0 + (1.0 / lam_t - 1.0) * gate
        trace_post = 0.0
        for i in range(p):
            trace_post += out[oPt + i * p + i]
        if trace_post > 0.0 and trace_post * inflate > cap:
            inflate = cap / trace_post
        for i in range(p):
            out[oPt + i * p + i] *= inflate
            for j in range(i + 1, p):
                a = 0.5 * (out[oPt + i * p + j] + out[oPt + j * p + i]) * inflate
                out[oPt + i * p + j] = a
                out[oPt + j * p + i] = a
        out[ofg] = 1.0 / inflate
        new_credit = credit
    else:
        inv_lam_t = 1.0 / lam_t
        for i in range(p * p):
            out[oPt + i] *= inv_lam_t
        out[ofg] = lam_t
        new_credit = state[scr]

    for i in range(p):
        d = out[oPt + i * p + i]
        out[ostd + i] = np.sqrt(d) if d > 0.0 else 0.0

    # NIS = eᵀ (Px + Rx + Γ Pθ Γᵀ)⁻¹ e with this step's priors.
    if not _lu_factor(M, piv, n):
        return STATUS_SINGULAR_INNOVATION
    for i in range(n):
        vn[i] = out[oe + i]
    _lu_solve(M, piv, vn, n)
    nis = 0.0
    for i in range(n):
        nis += out[oe + i] * vn[i]
    out[onis] = nis

    # Commit only a fully finite result.
    for i in range(out.shape[0]):
        if not np.isfinite(out[i]):
            return STATUS_NOT_FINITE_RESULT
    for i in range(n):
        state[sx + i] = out[oxp + i]
    for i in range(p):
        state[sth + i] = out[oth + i]
    for i in range(n * n):
        state[sPx + i] = out[oPx + i]
    for i in range(p * p):
        state[sPt + i] = out[oPt + i]
    for i in range(n * p):
        state[sG + i] = out[oG + i]
    state[scr] = new_credit
    return STATUS_OK


@nb.njit(cache=_CACHE, error_model="numpy", fastmath=_FASTMATH)
def _workspace(n: int, p: int):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    return (
        np.empty((n, n)), np.empty((n, n)), np.empty((n, n)), np.empty((n, p)),
        np.empty((p, n)), np.empty((n, p)), np.empty((n, p)), np.empty(n), np.empty(n),
        np.empty(p), np.empty(n, dtype=np.int64),
    )


@nb.njit(cache=_CACHE, error_model="numpy", fastmath=_FASTMATH)
def step_one(  # pragma: no cover - compiled
    n: int, p: int, off: np.ndarray, state: np.ndarray, cfg: np.ndarray,
    y: np.ndarray, Psi: np.ndarray, out: np.ndarray,
) -> int:
    """Step one plant: `state` is updated in place on success; `out` receives the outputs."""
    S, Om, M, GP, PGt, Gp, GpP, vn, vn2, vp, piv = _workspace(n, p)
    return _step_row(n, p, off, state, cfg, y, Psi, out, S, Om, M, GP, PGt, Gp, GpP,
                     vn, vn2, vp, piv)


@nb.njit(cache=_CACHE, error_model="numpy", fastmath=_FASTMATH)
def step_bank(  # pragma: no cover - compiled
    n: int, p: int, off: np.ndarray, states: np.ndarray, cfgs: np.ndarray, slots: np.ndarray,
    Y: np.ndarray, Psi: np.ndarray, outs: np.ndarray, status: np.ndarray,
) -> None:
    """Step rows `slots` of a bank; row r uses Y[r], Psi[r] and writes outs[r], status[r]."""
    S, Om, M, GP, PGt, Gp, GpP, vn, vn2, vp, piv = _workspace(n, p)
    for r in range(slots.shape[0]):
        s = slots[r]
        status[r] = _step_row(n, p, off, states[s], cfgs[s], Y[r], Psi[r], outs[r],
                              S, Om, M, GP, PGt, Gp, GpP, vn, vn2, vp, piv)


@nb.njit(cache=_CACHE, error_model="numpy", fastmath=_FASTMATH)
def run_sequence(  # pragma: no cover - compiled
    n: int, p: int, off: np.ndarray, state: np.ndarray, cfg: np.ndarray,
    Y: np.ndarray, Psi: np.ndarray, out: np.ndarray, x_hat: np.ndarray, theta_hat: np.ndarray,
    x_pred: np.ndarray, K_x: np.ndarray, K_theta: np.ndarray, innovation: np.ndarray,
    theta_std: np.ndarray, nis: np.ndarray, forgetting: np.ndarray,
) -> tuple[int, int]:
    """Step through a whole sequence, recording the history; stops at the first failure.

    Returns (status, index of the failing step or N). The caller restores the state row on
    failure so that a run is all or nothing.
    """
    S, Om, M, GP, PGt, Gp, GpP, vn, vn2, vp, piv = _workspace(n, p)
    oxh, oxp, oth, oKx, oKt, oe, ostd, onis, ofg = (
        off[8], off[9], off[10], off[15], off[16], off[17], off[18], off[19], off[20]
    )
    for k in range(Y.shape[0]):
        code = _step_row(n, p, off, state, cfg, Y[k], Psi[k], out, S, Om, M, GP, PGt, Gp, GpP,
                         vn, vn2, vp, piv)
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
