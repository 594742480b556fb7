"""Drift detection and re-adaptation for the plants of one `ObserverBank` (pure numerics).

No Zenoh, threads, clocks or files: `DriftBank.update` takes a bank step's outputs, runs one
detector per plant (state in flat float64 rows indexed by bank slot, stepped by one compiled
loop) and applies each plant's configured action to the bank. It returns `DriftEvent` objects;
the service turns them into `schemas.messages.DriftAlert` messages.

**What is tested: a windowed score (Rao) statistic.** In the WyNDA recursion the innovation
obeys, to first order in a parameter error δθ = θ − θ̂ (benchmarks.md §1; Γ accumulates −Ψ, so
the sensitivity of the prior x̂⁻ to θ̂ is −Γ)::

    e(k) = y(k) − x̂⁻(k) ≈ −Γ(k) δθ + w(k)

so the log-likelihood gradient w.r.t. θ (the score) and the Fisher information of one sample
are, with the innovation whitened per equation by its empirically tracked variance σᵢ²::

    s(k) = −Γ(k)ᵀ D e(k),     I(k) = diag(Γ(k)ᵀ D Γ(k)),     D = diag(1/σᵢ²)

Under "no change" s(k) has mean zero; after a change E[s] ≈ Γᵀ D Γ δθ, whose sign does *not*
alternate with the oscillation of the state (Γ and e flip together) — which is why a CUSUM on
the raw signed innovation is weak and the score is strong. Exponentially windowed (β = 1 − 1/W)::

    M(k) = β M(k−1) + s(k),   Q(k) = β² Q(k−1) + I(k),   ζⱼ = Mⱼ / √Qⱼ

ζⱼ is the windowed score test of parameter j (Rao 1948; the "local approach" to change
detection, Benveniste, Basseville & Moustakides 1987; Basseville & Nikiforov 1993, §4.2, §8.2),
self-normalised by its own windowed information, so it is unit-free whatever the plant's scale
or excitation. The innovations are not white (x̂ is mostly an open-loop prediction, Kx ≈ 1 − λx),
so ζ is finally calibrated by its own empirical variance, learned during the warm-up and then
tracked slowly and robustly (Huber-clipped updates, frozen during an alarm episode)::

    zⱼ = ζⱼ / √Cⱼ,   Cⱼ ← b Cⱼ + (1 − b) min(ζⱼ², c² Cⱼ),   b = 1 − 1/T

so that z is in σ units on every plant and thresholds mean the same everywhere (the "never cry
wolf" requirement: a poorly identified plant has a large C, not a false alarm).

**Detectors** (per parameter, two-sided, the alarm is the maximum over parameters):

* ``cusum`` — Page (1954) two-sided CUSUM on z with allowance ν:
  g⁺ ← max(0, g⁺ + z − ν), g⁻ ← max(0, g⁻ − z − ν); alarm when max(g⁺, g⁻) > h
  (h in σ·samples). Change time: the sample after the last time the alarmed sum was 0
  (Basseville & Nikiforov 1993, §2.2).
* ``page_hinkley`` — the Page–Hinkley test (Hinkley 1971) with the reference mean estimated:
  the same recursion on z − z̄, z̄ a slow running mean of z (which absorbs a small persistent
  bias the calibration cannot).
* ``glr`` — windowed GLR for a mean change of unknown size and onset (Willsky & Jones 1976;
  Lai 1995 on windowed/grid GLR): over candidate onsets τ on a grid of blocks of B samples
  (the last K blocks plus the current partial one), √(2 GLR) = |Σ_{τ..k} z| / √V(n_τ), with
  V(m) = m τc − 2β (1 − β^m)/(1 − β)² the variance of a sum of m β-windowed z (autocorrelation
  β^|lag|) and τc = (1 + β)/(1 − β) its long-run limit per sample. Statistic in σ; change
  time = the maximising onset.

**Which parameters changed.** The windowed score normalised by the *long-run* information
(rⱼ = Mⱼ / √(Īⱼ/(1 − β²)), Ī a slow mean of I) ranks the parameters; unlike ζ it does not
over-weight a component whose excitation just burst, and on the drifting MSD it singles out
x2':x1. The action re-opens the parameters with rⱼ ≥ `select_ratio`·maxⱼ rⱼ.

**Actions** (separate from detection, per plant): ``alert`` (nothing), ``inflate``
(`ObserverBank.reopen`: the chosen directions of Pθ back to their prior variance, Γ ← 0, Px
reset, prior re-anchored on the measurement), ``lower_lambda`` (λθ ← `lambda_low` for `hold`
samples, then the configured λθ again). An action decided at row r takes effect from the next
`ObserverBank` call (the service's next micro-batch).

**Cleared.** After the cooldown, once max |z| stays below `clear_sigma` for `settle` samples,
a ``cleared`` event reports θ̂ before (the slow reference mean of θ̂ frozen at the alarm) and
now, with Δ in σ units of θ̂'s own empirical fluctuation (σθ = √diag Pθ is not a calibrated
standard error: Rθ = I is arbitrary).

Per-plant state: ``24 + n + 12 p`` float64 (98 for (n, p) = (2, 6)); a bank in which some plant
uses GLR keeps ``24 + n + 16 p + K`` (130), plus the config row (15 floats) either way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, Literal

import numba as nb
import numpy as np

from schemas.checks import as_array, check_count
from schemas.errors import InvalidArgumentError
from service.engine._bank import BankStepResult, ObserverBank, StreamStepResult
from service.engine._capacity import zeros
from service.engine._errors import SnapshotError
from service.engine._observer import row_of_columns

__all__ = ["DETECTORS", "DriftBank", "DriftConfig", "DriftEvent"]

Detector = Literal["cusum", "page_hinkley", "glr"]
Action = Literal["alert", "inflate", "lower_lambda"]
DETECTORS: tuple[Detector, ...] = ("cusum", "page_hinkley", "glr")
ACTIONS: tuple[Action, ...] = ("alert", "inflate", "lower_lambda")
#: The default threshold of each detector: h in σ·samples beyond the allowance (CUSUM, PH), or
#: σ of the windowed GLR. Alone, these fire on some stationary plants: the windowed scores are
#: autocorrelated (so are the innovations of an observer with Kx ≈ 1 − λx), and excursions of
#: 4–5 σ lasting tens of samples occur. The innovation-size gate (`DriftConfig.gate`) removes
#: those: with it, no false alarm on 400 stationary drifting-MSD plants with ±10 % parameter
#: spread (5 s each, noise 0.05, through the service's fleet; 9 per 200 without it), and the
#: benchmark's drifting MSD alarms in 24–69 ms on all 10 seeds (bench/drift.py).
DEFAULT_THRESHOLDS: dict[str, float] = {"cusum": 8.0, "page_hinkley": 8.0, "glr": 7.0}
SNAPSHOT_FORMAT = "wynda.drift"
SNAPSHOT_VERSION = 2  # 2: the state's last-seq slot holds seq + 1 (v1 held seq, −1 = none)
GLR_BLOCKS = 8  # K: onsets on a grid of the last K blocks (+ the current partial block)

# config row
_C_ENABLED, _C_DETECTOR, _C_THRESHOLD, _C_WARMUP, _C_COOLDOWN, _C_ACTION = 0, 1, 2, 3, 4, 5
_C_BETA, _C_ALLOWANCE, _C_TS, _C_CLIP, _C_SETTLE, _C_CLEAR = 6, 7, 8, 9, 10, 11
_C_BLOCK, _C_SELECT, _C_GATE = 12, 13, 14
CONFIG_SIZE = 15
# state row, scalars
_S_COUNT, _S_COOL, _S_ACTIVE, _S_CALM, _S_HOLD, _S_LAMBDA = 0, 1, 2, 3, 4, 5
_S_ALARM_SEQ, _S_ALARM_T, _S_CHANGE_SEQ, _S_CHANGE_T, _S_STAT = 6, 7, 8, 9, 10
_S_FILL, _S_HEAD, _S_NB, _S_SEQ0, _S_VE_N, _S_LAST_T, _S_DT, _S_LAST_SEQ = (
    11, 12, 13, 14, 15, 16, 17, 18)
_S_WNIS = 19  # windowed, whitened NIS per equation (the innovation-size gate)
_S_SCALARS = 24

EV_NONE, EV_ALARM, EV_CLEARED, EV_HOLD_OVER = 0, 1, 2, 3


def state_size(n: int, p: int) -> int:
    """Floats of detector state per plant, as a snapshot holds it: 24 scalars, σ² (n), M, Q, Ī,
    C, θ̄, var θ, θ_before (7p) and the detector's own accumulators (max of 5p for CUSUM/PH,
    (K+1)p + K for GLR)."""
    return _S_SCALARS + n + 7 * p + max(5 * p, (GLR_BLOCKS + 1) * p + GLR_BLOCKS)


def _state_size_without_glr(n: int, p: int) -> int:
    """The row a bank with no GLR detector keeps: CUSUM and Page–Hinkley use 5p accumulators
    (the rest of a snapshot's state is zero for them)."""
    return _S_SCALARS + n + 7 * p + 5 * p


@dataclass(frozen=True, slots=True)
class DriftConfig:
    """One plant's drift settings (the service maps `schemas.messages.DriftSettings` here).

    Attributes:
        enabled: run the detector at all.
        detector: ``cusum`` | ``page_hinkley`` | ``glr`` (module docstring).
        threshold: decision threshold h; None takes `DEFAULT_THRESHOLDS[detector]`.
        warmup: samples before the first alarm; the calibration C is learned over them.
        cooldown: samples after an alarm with no new alarm (and no clearing).
        action: ``alert`` | ``inflate`` | ``lower_lambda``.
        window: W, the score window in samples (β = 1 − 1/W).
        allowance: ν in σ units (CUSUM / Page–Hinkley reference value).
        calibration: T, the time constant (samples) of the slow calibration tracker.
        clip: c, Huber clip of calibration updates, in σ.
        settle: calm samples needed before ``cleared``.
        clear_sigma: "calm" means max |z| below this.
        glr_block: B, samples per onset block of the GLR grid.
        select_ratio: re-open the parameters whose long-run-normalised score is within this
            fraction of the largest.
        gate: an alarm also needs the innovations' windowed RMS (whitened per equation by its
            tracked variance, averaged over equations) above this many σ.
        variance: Pθ diagonal for re-opened parameters (None: trace cap / p).
        state_variance: Px ← this·I on ``inflate``.
        lambda_low: the temporary λθ of ``lower_lambda``.
        hold: samples that λθ stays lowered.
    """

    enabled: bool = True
    detector: Detector = "cusum"
    threshold: float | None = None
    warmup: int = 1000
    cooldown: int = 1000
    action: Action = "inflate"
    window: int = 10
    allowance: float = 4.0
    calibration: int = 1000
    clip: float = 4.0
    settle: int = 200
    clear_sigma: float = 3.0
    glr_block: int = 8
    select_ratio: float = 0.85
    gate: float = 2.5
    variance: float | None = None
    state_variance: float = 0.1
    lambda_low: float = 0.99
    hold: int = 300

    def __post_init__(self) -> None:
        def bad(name: str, expected: str) -> InvalidArgumentError:
            return InvalidArgumentError(name, expected, repr(getattr(self, name)))

        def number(name: str, lo: float, hi: float, *, open_lo: bool = True) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or (
                    v <= lo if open_lo else v < lo) or v > hi:
                raise bad(name, f"a number in {'(' if open_lo else '['}{lo}, {hi}]")

        def integer(name: str, lo: int, hi: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise bad(name, f"an integer in [{lo}, {hi}]")

        if not isinstance(self.enabled, bool):
            raise bad("enabled", "True or False")
        if self.detector not in DETECTORS:
            raise bad("detector", " | ".join(DETECTORS))
        if self.action not in ACTIONS:
            raise bad("action", " | ".join(ACTIONS))
        if self.threshold is not None:
            number("threshold", 0.0, 1e6)
        for name in ("warmup", "cooldown", "settle"):
            integer(name, 0, 10_000_000)
        integer("window", 1, 100_000)
        integer("calibration", 1, 10_000_000)
        integer("glr_block", 1, 100_000)
        integer("hold", 1, 10_000_000)
        number("allowance", 0.0, 1e6, open_lo=False)
        number("clip", 1.0, 1e6, open_lo=False)
        number("clear_sigma", 0.0, 1e6)
        number("select_ratio", 0.0, 1.0)
        number("gate", 0.0, 1e6, open_lo=False)
        number("state_variance", 0.0, 1e300)
        number("lambda_low", 0.0, 1.0)
        if self.variance is not None:
            number("variance", 0.0, 1e300)

    @property
    def effective_threshold(self) -> float:
        return DEFAULT_THRESHOLDS[self.detector] if self.threshold is None else float(
            self.threshold)

    def as_dict(self) -> dict[str, Any]:
        # Every field is a scalar: a shallow dict is what dataclasses.asdict would give, at
        # a tenth of its cost (a checkpoint asks once per plant).
        return {name: getattr(self, name) for name in _CONFIG_FIELDS}


_CONFIG_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(DriftConfig))
_SHARED_CONFIGS = 256  # distinct DriftConfigs a DriftBank shares among its plants (`configure`)


@dataclass(slots=True)
class DriftEvent:
    """An alarm or its ``cleared`` follow-up, for one plant (one row of an update).

    Attributes:
        kind: ``"alarm"`` or ``"cleared"``.
        slot: the bank slot; row: index into the update's rows.
        seq, t: the sample at which the event was raised.
        change_seq, change_t: the estimated change sample (the alarm's, repeated on cleared).
        detector, statistic, threshold: what fired and by how much (statistic at the alarm).
        theta_before: θ̂ before the change (slow reference mean, frozen at the alarm), (p,).
        theta_now: θ̂ at this event, (p,).
        delta_sigma: (θ_now − θ_before) / σ̂, σ̂ θ̂'s empirical fluctuation before the change.
        scores: the long-run-normalised windowed score rⱼ at the alarm (signed), (p,).
        changed: the parameters judged changed (re-opened by ``inflate``), ascending.
        order: all parameters by decreasing evidence: |scores| for an alarm, |delta_sigma|
            for cleared (the order of DriftAlert.changes).
        action: the action taken (``alert`` | ``inflate`` | ``lower_lambda``; on cleared:
            the alarm's action).
    """

    kind: Literal["alarm", "cleared"]
    slot: int
    row: int
    seq: int
    t: float
    change_seq: int
    change_t: float
    detector: str
    statistic: float
    threshold: float
    theta_before: np.ndarray
    theta_now: np.ndarray
    delta_sigma: np.ndarray
    scores: np.ndarray
    changed: np.ndarray
    order: np.ndarray
    action: str


_jit = nb.njit(cache=True, error_model="numpy", nogil=True)


@_jit
def _sum_variance(count: float, beta: float, tau_c: float) -> float:  # pragma: no cover
    """Var(z(1) + … + z(m)) for m = `count` samples of a unit-variance z whose
    autocorrelation is β^|lag| (the β-windowed score):

        m (1 + β)/(1 − β) − 2β (1 − β^m)/(1 − β)²

    The first term alone (m τc, the long-run variance) is the large-m limit. It overstates
    the variance of short sums: 3.1× for m = 8 at β = 0.9, 1.6× for m = 24, 19× for m = 1.
    Dividing by it shrinks the GLR of a recent onset (√3.1 = 1.75× one block back, more
    within the current block), and a sudden change has a recent onset."""
    if beta >= 1.0:
        return count
    gap = 1.0 - beta
    return count * tau_c - 2.0 * beta * (1.0 - math.pow(beta, count)) / (gap * gap)


@_jit
def _update_rows(  # pragma: no cover - compiled
    n: int, p: int, states: np.ndarray, cfgs: np.ndarray, slots: np.ndarray, ok: np.ndarray,
    innov: np.ndarray, gamma: np.ndarray, theta: np.ndarray, seq: np.ndarray, t: np.ndarray,
    events: np.ndarray, stat_out: np.ndarray, scores_out: np.ndarray,
) -> None:
    """The detector recursion of the module docstring over the rows, in order; gamma[r] is
    the Γ(k) row r's step started from (`BankStepResult.Gamma_prior`)."""
    K = GLR_BLOCKS
    o_ve = _S_SCALARS
    o_M = o_ve + n
    o_Q = o_M + p
    o_QL = o_Q + p
    o_C = o_QL + p
    o_TR = o_C + p
    o_TV = o_TR + p
    o_TB = o_TV + p
    o_D = o_TB + p  # detector accumulators
    z = np.empty(p)
    root = np.empty(K + 1)  # GLR: √V of the sums from each candidate onset
    inv_var = np.empty(n)
    white = np.empty(n)
    for r in range(slots.shape[0]):
        events[r] = EV_NONE
        stat_out[r] = 0.0
        s = slots[r]
        X = states[s]
        c = cfgs[s]
        if c[_C_ENABLED] == 0.0 or not ok[r]:
            continue
        if X[_S_HOLD] > 0.0:
            X[_S_HOLD] -= 1.0
            if X[_S_HOLD] == 0.0:
                events[r] = EV_HOLD_OVER
        G = gamma[r]
        beta = c[_C_BETA]
        bs = 1.0 - 1.0 / c[_C_TS]
        clip2 = c[_C_CLIP] * c[_C_CLIP]
        warm = c[_C_WARMUP]
        count = X[_S_COUNT]
        active = X[_S_ACTIVE] != 0.0
        # sampling interval, for change_t (the engine has no clock: it learns dt from t)
        # _S_LAST_SEQ holds seq + 1, so that an all-zero row is a fresh detector (and the
        # unused capacity of a bank is never written: its pages stay unallocated).
        if X[_S_LAST_SEQ] > 0.0 and seq[r] + 1.0 > X[_S_LAST_SEQ]:
            step_dt = (t[r] - X[_S_LAST_T]) / (seq[r] + 1.0 - X[_S_LAST_SEQ])
            X[_S_DT] = step_dt if X[_S_DT] == 0.0 else 0.99 * X[_S_DT] + 0.01 * step_dt
        X[_S_LAST_T] = t[r]
        X[_S_LAST_SEQ] = seq[r] + 1.0
        # per-equation innovation variance: running mean first, then robust EW
        nve = X[_S_VE_N]
        for i in range(n):
            e2 = innov[r, i] * innov[r, i]
            if nve < c[_C_TS]:
                X[o_ve + i] = (X[o_ve + i] * nve + e2) / (nve + 1.0)
            else:
                X[o_ve + i] = bs * X[o_ve + i] + (1.0 - bs) * min(e2, clip2 * X[o_ve + i])
        X[_S_VE_N] = nve + 1.0
        # The gate's statistic: the innovations' windowed mean square, each equation in units
        # of its tracked variance (≈ 1 under no change; a real change makes the prediction
        # error grow — ~5–10 σ within 50 ms on the drifting MSD). D = diag(1/σᵢ²) (0 for an
        # equation with no variance yet) and D e are computed once a row: the score and the
        # information of every parameter reuse them (a division per parameter and equation
        # was a sixth of the detector's time).
        wn = 0.0
        for i in range(n):
            w = X[o_ve + i]
            inv_var[i] = 1.0 / w if w > 0.0 else 0.0
            white[i] = innov[r, i] * inv_var[i]
            wn += innov[r, i] * white[i]
        X[_S_WNIS] = beta * X[_S_WNIS] + (1.0 - beta) * wn / n
        # score, information, windowed sums
        zmax = 0.0
        for j in range(p):
            sj = 0.0
            ij = 0.0
            for i in range(n):
                sj -= G[i, j] * white[i]
                ij += G[i, j] * G[i, j] * inv_var[i]
            X[o_M + j] = beta * X[o_M + j] + sj
            X[o_Q + j] = beta * beta * X[o_Q + j] + ij
            if count < c[_C_TS]:
                X[o_QL + j] = (X[o_QL + j] * count + ij) / (count + 1.0)
            else:
                X[o_QL + j] = bs * X[o_QL + j] + (1.0 - bs) * ij
            q = X[o_Q + j]
            # ζ² = M²/Q calibrates C; z = ζ/√C = M/√(Q C): one square root, not two.
            mj = X[o_M + j]
            zeta2 = mj * mj / q if q > 0.0 else 0.0
            cj = X[o_C + j]
            if count < warm:
                X[o_C + j] = (cj * count + zeta2) / (count + 1.0)
            elif X[_S_COOL] == 0.0 and not active:
                X[o_C + j] = bs * cj + (1.0 - bs) * min(zeta2, clip2 * cj)
            cj = X[o_C + j]
            z[j] = mj / math.sqrt(q * cj) if q > 0.0 and cj > 0.0 else 0.0
            zmax = max(zmax, abs(z[j]))
            # θ̂ reference mean and fluctuation, learned while no alarm episode is open
            if not active:
                th = theta[r, j]
                if count < c[_C_TS]:
                    d = th - X[o_TR + j]
                    X[o_TR + j] += d / (count + 1.0)
                    X[o_TV + j] = (X[o_TV + j] * count + d * (th - X[o_TR + j])) / (count + 1.0)
                else:
                    d = th - X[o_TR + j]
                    X[o_TR + j] += (1.0 - bs) * d
                    X[o_TV + j] = bs * (X[o_TV + j] + (1.0 - bs) * d * d)
        count += 1.0
        X[_S_COUNT] = count
        cooling = X[_S_COOL] > 0.0
        if cooling:
            X[_S_COOL] -= 1.0
        if count <= warm or cooling:
            continue
        # --- detector ---
        det = c[_C_DETECTOR]
        nu = c[_C_ALLOWANCE]
        h = c[_C_THRESHOLD]
        best = 0.0
        onset = seq[r]
        if det < 2.0:
            o_gp, o_gm, o_sp, o_sm, o_mu = o_D, o_D + p, o_D + 2 * p, o_D + 3 * p, o_D + 4 * p
            for j in range(p):
                x = z[j]
                if det == 1.0:
                    if not active:
                        X[o_mu + j] = bs * X[o_mu + j] + (1.0 - bs) * x
                    x -= X[o_mu + j]
                gp = max(0.0, X[o_gp + j] + x - nu)
                gm = max(0.0, X[o_gm + j] - x - nu)
                if gp == 0.0:
                    X[o_sp + j] = seq[r]
                if gm == 0.0:
                    X[o_sm + j] = seq[r]
                X[o_gp + j] = gp
                X[o_gm + j] = gm
                if gp > best:
                    best, onset = gp, X[o_sp + j] + 1.0
                if gm > best:
                    best, onset = gm, X[o_sm + j] + 1.0
        else:
            o_cur = o_D
            o_blk = o_D + p
            o_bseq = o_blk + K * p
            if X[_S_FILL] == 0.0:
                X[_S_SEQ0] = seq[r]
            for j in range(p):
                X[o_cur + j] += z[j]
            X[_S_FILL] += 1.0
            tau_c = (1.0 + beta) / (1.0 - beta) if beta < 1.0 else 1.0
            nb_ = int(X[_S_NB])
            head = int(X[_S_HEAD])
            # (a sum's variance depends on its length only: once per onset, not per parameter)
            cnt = X[_S_FILL]
            root[0] = math.sqrt(_sum_variance(cnt, beta, tau_c))
            for b in range(nb_):
                cnt += c[_C_BLOCK]
                root[b + 1] = math.sqrt(_sum_variance(cnt, beta, tau_c))
            for j in range(p):
                S = X[o_cur + j]
                v = abs(S) / root[0]
                if v > best:
                    best, onset = v, X[_S_SEQ0]
                for b in range(nb_):
                    slot_b = (head - 1 - b) % K
                    S += X[o_blk + slot_b * p + j]
                    v = abs(S) / root[b + 1]
                    if v > best:
                        best, onset = v, X[o_bseq + slot_b]
            if X[_S_FILL] >= c[_C_BLOCK]:
                for j in range(p):
                    X[o_blk + head * p + j] = X[o_cur + j]
                    X[o_cur + j] = 0.0
                X[o_bseq + head] = X[_S_SEQ0]
                X[_S_HEAD] = float((head + 1) % K)
                X[_S_NB] = float(min(nb_ + 1, K))
                X[_S_FILL] = 0.0
        stat_out[r] = best
        # Alarm only when the innovations are large too: the score's excursions on a
        # stationary plant (it is autocorrelated) rarely coincide with large innovations.
        if best > h and math.sqrt(X[_S_WNIS]) > c[_C_GATE]:
            events[r] = EV_ALARM
            X[_S_ACTIVE] = 1.0
            X[_S_COOL] = c[_C_COOLDOWN]
            X[_S_CALM] = 0.0
            X[_S_ALARM_SEQ] = seq[r]
            X[_S_ALARM_T] = t[r]
            X[_S_CHANGE_SEQ] = onset
            X[_S_CHANGE_T] = t[r] - (seq[r] - onset) * X[_S_DT]
            X[_S_STAT] = best
            for j in range(p):
                X[o_TB + j] = X[o_TR + j]
                ql = X[o_QL + j]
                scores_out[r, j] = (X[o_M + j] / math.sqrt(ql / (1.0 - beta * beta))
                                    if ql > 0.0 and beta < 1.0 else 0.0)
            # a fresh start for the accumulators: the episode is now open
            for k in range(o_D, X.shape[0]):
                X[k] = 0.0
            X[_S_FILL] = 0.0
            X[_S_NB] = 0.0
            X[_S_HEAD] = 0.0
            if c[_C_ACTION] == 1.0:  # the observer restarts: old innovations say nothing new
                for j in range(p):
                    X[o_M + j] = 0.0
                    X[o_Q + j] = 0.0
        elif active:
            if zmax < c[_C_CLEAR]:
                X[_S_CALM] += 1.0
            else:
                X[_S_CALM] = 0.0
            if X[_S_CALM] >= c[_C_SETTLE]:
                events[r] = EV_CLEARED
                X[_S_ACTIVE] = 0.0
                X[_S_CALM] = 0.0
                for j in range(p):
                    X[o_TR + j] = theta[r, j]


@nb.njit(cache=True, error_model="numpy", nogil=True, parallel=True)
def _update_parts(  # pragma: no cover - compiled
    n: int, p: int, states: np.ndarray, cfgs: np.ndarray, slots: np.ndarray, ok: np.ndarray,
    innov: np.ndarray, gamma: np.ndarray, theta: np.ndarray, seq: np.ndarray, t: np.ndarray,
    events: np.ndarray, stat_out: np.ndarray, scores_out: np.ndarray, parts: np.ndarray,
) -> None:
    """`_update_rows` over the row ranges parts[q]:parts[q+1], concurrently: no plant has
    rows in two ranges, so each range runs in order on a thread of its own (`_parallel.py`)."""
    for q in nb.prange(parts.shape[0] - 1):
        a, b = parts[q], parts[q + 1]
        if b > a:
            _update_rows(n, p, states, cfgs, slots[a:b], ok[a:b], innov[a:b], gamma[a:b],
                         theta[a:b], seq[a:b], t[a:b], events[a:b],
                         stat_out[a:b], scores_out[a:b])


class DriftBank:
    """Drift-detector state for the plants of one (n, p) `ObserverBank`, by bank slot.

    Args:
        n_states, n_params: the bank's shape.
        capacity: rows to allocate (grow with `fit` when the bank grows).
    """

    def __init__(self, n_states: int, n_params: int, capacity: int) -> None:
        self._n = check_count(n_states, "n_states")
        self._p = check_count(n_params, "n_params")
        capacity = check_count(capacity, "capacity")
        # Rows as long as the bank's detectors need: the GLR accumulators ((K+1)p + K floats,
        # a quarter of a (2, 6) row) only once a plant is configured for GLR (`_widen`).
        self._size = _state_size_without_glr(self._n, self._p)
        self._states = zeros((capacity, self._size))
        self._cfgs = zeros((capacity, CONFIG_SIZE))
        self._configs: list[DriftConfig | None] = [None] * capacity
        # One object per distinct config (the first _SHARED_CONFIGS of them): plants configured
        # alike then hold the same DriftConfig, and a snapshot groups them by identity. Why:
        # each plant's spec brings its own, equal one, and grouping 32 plants by value hashed
        # every field of each (≈ 1.4 µs a plant, a tenth of a checkpoint step).
        self._shared: dict[DriftConfig, DriftConfig] = {}
        self._saved_lambda: dict[int, float] = {}  # an all-zero row is a fresh detector

    @property
    def state_floats(self) -> int:
        """Floats of detector state per plant at most (a bank with a GLR detector; the config
        row adds CONFIG_SIZE)."""
        return state_size(self._n, self._p)

    def _widen(self) -> None:
        """Rows long enough for GLR (once; the added floats are zero, as in a fresh row)."""
        full = state_size(self._n, self._p)
        if self._size < full:
            states = zeros((self.capacity, full))
            states[:, : self._size] = self._states
            self._states, self._size = states, full

    @property
    def capacity(self) -> int:
        return int(self._states.shape[0])

    def fit(self, capacity: int) -> None:
        """Grow to at least `capacity` rows (never shrinks); new rows are unconfigured."""
        capacity = check_count(capacity, "capacity")
        old = self.capacity
        if capacity <= old:
            return
        # Rows not yet used cost no memory until written (`_capacity.py`).
        states = zeros((capacity, self._size))
        states[:old] = self._states
        cfgs = zeros((capacity, CONFIG_SIZE))
        cfgs[:old] = self._cfgs
        self._states, self._cfgs = states, cfgs
        self._configs.extend([None] * (capacity - old))

    def _slot(self, slot: Any) -> int:
        if isinstance(slot, bool) or not isinstance(slot, int | np.integer) or not (
                0 <= int(slot) < self.capacity):
            raise InvalidArgumentError("slot", f"an integer in [0, {self.capacity})", repr(slot))
        return int(slot)

    def _slots(self, slots: Sequence[int] | np.ndarray) -> list[int]:
        """Each of `slots` checked as `_slot`; an integer array as a whole (a checkpoint
        takes a few plants at a time, and a check a slot was ≈ 1 µs each)."""
        if isinstance(slots, np.ndarray) and slots.ndim == 1 and slots.dtype.kind in "iu":
            rows = slots.astype(np.int64, copy=False)
            if not rows.size or (int(rows.min()) >= 0 and int(rows.max()) < self.capacity):
                chosen: list[int] = rows.tolist()
                return chosen
        return [self._slot(slot) for slot in (
            slots.tolist() if isinstance(slots, np.ndarray) else slots)]

    def _reset_row(self, slot: int) -> None:
        self._states[slot] = 0.0

    def configure(self, slot: int, config: DriftConfig) -> None:
        """Set the plant's drift settings (keeps its learned state; `clear` resets it)."""
        slot = self._slot(slot)
        if not isinstance(config, DriftConfig):
            raise InvalidArgumentError("config", "a DriftConfig", type(config).__name__)
        if config.detector == "glr":
            self._widen()
        row = np.zeros(CONFIG_SIZE)
        row[_C_ENABLED] = 1.0 if config.enabled else 0.0
        row[_C_DETECTOR] = float(DETECTORS.index(config.detector))
        row[_C_THRESHOLD] = config.effective_threshold
        row[_C_WARMUP] = float(config.warmup)
        row[_C_COOLDOWN] = float(config.cooldown)
        row[_C_ACTION] = float(ACTIONS.index(config.action))
        row[_C_BETA] = 1.0 - 1.0 / config.window
        row[_C_ALLOWANCE] = config.allowance
        row[_C_TS] = float(config.calibration)
        row[_C_CLIP] = config.clip
        row[_C_SETTLE] = float(config.settle)
        row[_C_CLEAR] = config.clear_sigma
        row[_C_BLOCK] = float(config.glr_block)
        row[_C_SELECT] = config.select_ratio
        row[_C_GATE] = config.gate
        self._cfgs[slot] = row
        self._configs[slot] = (self._shared.setdefault(config, config)
                               if len(self._shared) < _SHARED_CONFIGS
                               else self._shared.get(config, config))

    def config(self, slot: int) -> DriftConfig | None:
        return self._configs[self._slot(slot)]

    def clear(self, slot: int, bank: ObserverBank | None = None) -> None:
        """Forget what the detector learned (plant reset / slot reuse); keeps the config. With
        `bank`, a λθ still lowered by ``lower_lambda`` is restored first."""
        slot = self._slot(slot)
        if bank is not None and slot in self._saved_lambda and slot in bank:
            bank.set_lambda_theta(slot, self._saved_lambda[slot])
        self._saved_lambda.pop(slot, None)
        self._reset_row(slot)

    def update(self, bank: ObserverBank, slots: np.ndarray,
               step: BankStepResult | StreamStepResult,
               seq: np.ndarray, t: np.ndarray, Y: np.ndarray) -> list[DriftEvent]:
        """Run detection on the rows of `step` (rows in round order, as given to
        `ObserverBank.step_rounds` / `step`) and apply each alarmed plant's action to `bank`.

        Args:
            bank: the ObserverBank that produced `step` (actions change it).
            slots: (m,) the slots of the rows. step: the step's result.
            seq: (m,) integer sample numbers; t: (m,) sample times.
            Y: (m, n) the measurements of the rows.
        Returns:
            The alarm and cleared events, in row order.
        """
        n, p = self._n, self._p
        if not isinstance(bank, ObserverBank) or (bank.n_states, bank.n_params) != (n, p):
            raise InvalidArgumentError("bank", f"an ObserverBank of shape {(n, p)}",
                                       type(bank).__name__)
        if not isinstance(step, BankStepResult | StreamStepResult):
            raise InvalidArgumentError("step", "a BankStepResult or StreamStepResult",
                                       type(step).__name__)
        slot_arr = np.asarray(slots)
        m = int(step.slots.shape[0])
        if slot_arr.shape != (m,) or slot_arr.dtype.kind not in "iu" or not np.array_equal(
                slot_arr, step.slots):
            raise InvalidArgumentError("slots", "the step's slots", f"{slot_arr!r}"[:120])
        if m and (slot_arr.min() < 0 or slot_arr.max() >= self.capacity):
            raise InvalidArgumentError("slots", f"slots below capacity {self.capacity}",
                                       f"{slot_arr!r}"[:120])
        seq_arr = np.asarray(seq)
        if seq_arr.shape != (m,) or seq_arr.dtype.kind not in "iu":
            raise InvalidArgumentError("seq", f"{m} integers", f"{seq_arr!r}"[:120])
        t_arr = as_array(t, "t", (m,))
        Y_arr = as_array(Y, "Y", (m, n))
        if not np.isfinite(t_arr).all():
            raise InvalidArgumentError("t", "finite times", "a non-finite value")
        return self.update_unchecked(bank, slot_arr.astype(np.int64), step,
                                     seq_arr.astype(np.float64), t_arr, Y_arr)

    def update_unchecked(self, bank: ObserverBank, slots: np.ndarray,
                         step: BankStepResult | StreamStepResult,
                         seq: np.ndarray, t: np.ndarray, Y: np.ndarray,
                         parts: np.ndarray | None = None) -> list[DriftEvent]:
        """`update` without its argument checks, for a caller that built every array itself
        in the checked forms: `slots` int64 (the step's), `seq` float64, `t` (m,) finite,
        `Y` (m, n), all float64 (the Fleet: its micro-batches are small,
        and the checks cost ≈ 20 µs each time). `parts`: int64 row bounds of groups of rows
        that share no plant, to run concurrently (see `_parallel.py`); None: one loop."""
        n, p = self._n, self._p
        slot_arr, seq_arr, t_arr, Y_arr = slots, seq, t, Y
        m = int(slot_arr.shape[0])
        events = np.zeros(m, dtype=np.int64)
        stats = np.zeros(m)
        scores = np.zeros((m, p))
        # The loop reads row r of the step's arrays only when ok[r] (refused rows may hold
        # anything).
        ok = step.ok
        if parts is None:
            _update_rows(n, p, self._states, self._cfgs, slot_arr, ok, step.innovation,
                         step.Gamma_prior, step.theta_hat, seq_arr, t_arr, events, stats,
                         scores)
        else:
            _update_parts(n, p, self._states, self._cfgs, slot_arr, ok, step.innovation,
                          step.Gamma_prior, step.theta_hat, seq_arr, t_arr, events, stats,
                          scores, parts)
        if not events.any():  # the common case: nothing to report or undo
            return []
        return self.report(bank, slot_arr, events, scores, ok, step.theta_hat, step.x_hat,
                           seq_arr, t_arr, Y_arr)

    def kernel_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The detectors' (capacity, ·) states and configs as `_update_rows` takes them, for
        a compiled caller that runs it itself (`service._singles`). Valid until `fit`."""
        return self._states, self._cfgs

    def report(self, bank: ObserverBank, slots: np.ndarray, events: np.ndarray,
               scores: np.ndarray, ok: np.ndarray, theta_hat: np.ndarray, x_hat: np.ndarray,
               seq: np.ndarray, t: np.ndarray, Y: np.ndarray) -> list[DriftEvent]:
        """The events that `_update_rows` flagged (`events`, `scores`: its outputs over the
        rows of `slots`, with the step's `ok`, `theta_hat`, `x_hat` and the rows' `seq`
        float64, `t`, `Y`): each as a DriftEvent, in row order, after its action on the bank
        (an alarm's reopening, from the plant's newest committed row; the end of a
        hold-over's raised forgetting)."""
        out: list[DriftEvent] = []
        pending: dict[int, DriftEvent] = {}
        for r in np.flatnonzero(events).tolist():
            slot, code = int(slots[r]), int(events[r])
            if code == EV_HOLD_OVER:
                if slot in self._saved_lambda:
                    bank.set_lambda_theta(slot, self._saved_lambda.pop(slot))
                continue
            event = self._event(slot, r, code, theta_hat[r], float(seq[r]), float(t[r]),
                                scores[r])
            out.append(event)
            if code == EV_ALARM:
                pending[slot] = event
        for slot, event in pending.items():
            last = int(np.flatnonzero(ok & (slots == slot))[-1])  # its newest row
            self._act(bank, slot, event, Y[last], x_hat[last])
        return out

    def _event(self, slot: int, row: int, code: int, theta_now: np.ndarray, seq: float,
               t: float, scores: np.ndarray) -> DriftEvent:
        n, p = self._n, self._p
        X = self._states[slot]
        config = self._configs[slot]
        assert config is not None
        o_tv = _S_SCALARS + n + 5 * p
        before = X[o_tv + p : o_tv + 2 * p].copy()
        spread = np.sqrt(np.maximum(X[o_tv : o_tv + p], 0.0))
        floor = 1e-12 * max(float(np.max(np.abs(before))), 1e-300)
        delta = (theta_now - before) / np.maximum(spread, floor)
        if code == EV_ALARM:
            mags = np.abs(scores)
            changed = np.flatnonzero(mags >= config.select_ratio * mags.max()) if mags.max(
            ) > 0.0 else np.arange(0)
            order = np.argsort(-mags, kind="stable")
        else:
            changed = np.flatnonzero(np.abs(delta) >= config.select_ratio * np.abs(delta).max())
            order = np.argsort(-np.abs(delta), kind="stable")
        return DriftEvent(
            kind="alarm" if code == EV_ALARM else "cleared", slot=slot, row=row, seq=int(seq),
            t=t, change_seq=int(X[_S_CHANGE_SEQ]), change_t=float(X[_S_CHANGE_T]),
            detector=config.detector, statistic=float(X[_S_STAT]),
            threshold=config.effective_threshold, theta_before=before,
            theta_now=np.array(theta_now, dtype=np.float64), delta_sigma=delta,
            scores=np.array(scores), changed=changed.astype(np.int64),
            order=order.astype(np.int64), action=config.action,
        )

    def _act(self, bank: ObserverBank, slot: int, event: DriftEvent, y: np.ndarray,
             x_hat: np.ndarray) -> None:
        config = self._configs[slot]
        assert config is not None
        if config.action == "inflate" and event.changed.size:
            bank.reopen(slot, event.changed, config.variance, config.state_variance, y, x_hat)
        elif config.action == "lower_lambda":
            if slot not in self._saved_lambda:
                self._saved_lambda[slot] = bank.lambda_theta(slot)
            bank.set_lambda_theta(slot, config.lambda_low)
            self._states[slot, _S_HOLD] = float(config.hold)

    # --- snapshots ---------------------------------------------------------------------------

    def copy(self, rows: int | None = None) -> DriftBank:
        """An independent copy (arrays copied, one memcpy each): what a checkpoint takes under
        the service's lock before serialising outside it. `rows`: slots 0 … rows-1 only."""
        rows = self.capacity if rows is None else min(check_count(rows, "rows"), self.capacity)
        return self._twin(self._states[:rows].copy(), self._cfgs[:rows].copy(),
                          self._configs[:rows],
                          {slot: value for slot, value in self._saved_lambda.items()
                           if slot < rows})

    def take(self, slots: Sequence[int] | np.ndarray) -> DriftBank:
        """An independent bank of the detectors in `slots` only: its slot i holds a copy of
        slot ``slots[i]`` (a checkpoint of a few plants copies their rows, not the bank)."""
        chosen = self._slots(slots)
        rows = np.asarray(chosen, dtype=np.int64)
        return self._twin(self._states[rows], self._cfgs[rows],
                          [self._configs[slot] for slot in chosen],
                          {i: self._saved_lambda[slot] for i, slot in enumerate(chosen)
                           if slot in self._saved_lambda})

    def _twin(self, states: np.ndarray, cfgs: np.ndarray, configs: list[DriftConfig | None],
              saved_lambda: dict[int, float]) -> DriftBank:
        clone = DriftBank.__new__(DriftBank)
        clone._n, clone._p, clone._size = self._n, self._p, self._size
        clone._states, clone._cfgs = states, cfgs
        clone._configs = configs  # DriftConfig is frozen: sharing is safe
        clone._shared = self._shared
        clone._saved_lambda = saved_lambda
        return clone

    def snapshot(self, slot: int) -> dict[str, Any]:
        """The plant's detector as plain data (numbers, strings, a dict, and the state as one
        float64 array, like an observer snapshot); bit-exact. ``state.tolist()`` makes it
        JSON-safe."""
        ((_, columns),) = self.snapshot_columns(np.array([self._slot(slot)]))
        return row_of_columns(columns, 0)

    def snapshot_columns(self, slots: np.ndarray) -> list[tuple[np.ndarray, dict[str, Any]]]:
        """`snapshot` of many slots as columns (each array: the slots' values along its first
        axis), one set per configuration and kind of saved λθ: (positions in `slots`,
        columns of those slots)."""
        rows = self._slots(np.asarray(slots))
        # (by identity: plants configured alike share one DriftConfig, see `configure`; two
        # equal ones that do not are two sets, packed alike)
        sets: dict[tuple[int, bool], list[int]] = {}
        configs, saved_lambda = self._configs, self._saved_lambda
        for i, slot in enumerate(rows):
            sets.setdefault((id(configs[slot]), slot in saved_lambda), []).append(i)
        out = []
        all_rows = np.asarray(rows, dtype=np.int64)
        for (_, saved), members in sets.items():
            where = np.asarray(members, dtype=np.int64)
            chosen = all_rows[where]
            config = configs[rows[members[0]]]
            state = np.zeros((chosen.shape[0], state_size(self._n, self._p)))
            state[:, : self._size] = self._states[chosen]
            out.append((where, {
                "format": SNAPSHOT_FORMAT, "version": SNAPSHOT_VERSION, "n_states": self._n,
                "n_params": self._p, "config": None if config is None else config.as_dict(),
                "state": state,
                "saved_lambda": np.array([self._saved_lambda[slot] for slot in chosen.tolist()])
                if saved else None,
            }))
        return out

    def restore(self, slot: int, data: Mapping[str, Any]) -> None:
        """Restore `snapshot()` data into `slot`; SnapshotError names what is wrong."""
        slot = self._slot(slot)
        if not isinstance(data, Mapping):
            raise SnapshotError("<root>", f"expected a mapping, got {type(data).__name__}")
        keys = {"format", "version", "n_states", "n_params", "config", "state", "saved_lambda"}
        if set(data.keys()) != keys:
            raise SnapshotError("<root>", f"expected keys {sorted(keys)}, got "
                                f"{sorted(data.keys())}")
        if data["format"] != SNAPSHOT_FORMAT or data["version"] not in (1, SNAPSHOT_VERSION):
            raise SnapshotError("format", f"expected {SNAPSHOT_FORMAT!r} v1 or "
                                          f"v{SNAPSHOT_VERSION}")
        if (data["n_states"], data["n_params"]) != (self._n, self._p):
            raise SnapshotError("n_states", f"expected shape {(self._n, self._p)}")
        try:
            config = None if data["config"] is None else DriftConfig(**data["config"])
            state = as_array(data["state"], "state", (state_size(self._n, self._p),))
        except (InvalidArgumentError, TypeError) as exc:
            raise SnapshotError("config" if not isinstance(exc, InvalidArgumentError) or
                                exc.argument != "state" else "state", str(exc)) from exc
        if not np.isfinite(state).all():
            raise SnapshotError("state", "non-finite value")
        if data["version"] == 1:
            state = state.copy()
            state[_S_LAST_SEQ] += 1.0
        saved = data["saved_lambda"]
        if saved is not None and (isinstance(saved, bool) or not isinstance(saved, int | float)
                                  or not 0.0 < float(saved) <= 1.0):
            raise SnapshotError("saved_lambda", f"expected None or a λ in (0, 1], got {saved!r}")
        if state[self._size :].any():  # (a GLR detector's accumulators, whatever its config)
            self._widen()
        if config is not None:
            self.configure(slot, config)
        else:
            self._cfgs[slot] = 0.0
            self._configs[slot] = None
        self._states[slot] = state[: self._size]
        if saved is None:
            self._saved_lambda.pop(slot, None)
        else:
            self._saved_lambda[slot] = float(saved)
