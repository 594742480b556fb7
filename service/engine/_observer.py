"""`WyNDAObserver`: one plant's adaptive observer, pywynda-compatible, safe by default.

Model (Hasan 2024, MethodsX 12:102625)::

    x(k+1) = x(k) + Ψ(y(k), u(k)) θ,      y(k) = x(k) + v(k)

estimated one sample at a time by the dual-gain recursion in `_kernel.py`. The constructor and
`step` / `run` / `inject_feedforward` take the same arguments as pywynda 0.1.2's
`WyNDAObserver`, so switching is one import. What differs is deliberate:

* every returned array is a copy — changing it never changes the observer;
* every argument is validated (exact shapes, finite values, λ in (0, 1], covariances
  symmetric positive (semi)definite) before anything changes; a refused step leaves the
  observer bit-identical;
* safeguards are on by default (symmetrisation, information-budgeted forgetting, a trace cap on
  Pθ; see `_kernel.py`); ``safeguards=False`` runs the recursion exactly as published;
* `snapshot()` / `from_snapshot()` give versioned plain data that restores bit-identically.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, cast

import numpy as np

from schemas.checks import (
    as_array,
    check_count,
    check_covariance,
    check_finite,
    check_forgetting,
    check_positive,
)
from schemas.errors import InvalidArgumentError
from service.engine import _kernel
from service.engine._errors import NumericalError, SnapshotError
from service.engine._layout import (
    CFG_LAMBDA_THETA,
    CFG_LAMBDA_X,
    CFG_SAFEGUARDS,
    CFG_TRACE_CAP,
    CFG_VARIANT,
    VARIANT_MATLAB,
    VARIANT_PAPER,
    Layout,
    layout,
)
from service.engine._reference import step_plain

__all__ = ["HealthReport", "ObserverHistory", "ObserverState", "Variant", "WyNDAObserver"]

Variant = Literal["paper", "matlab"]
_VARIANT_CODES: dict[str, int] = {"paper": VARIANT_PAPER, "matlab": VARIANT_MATLAB}
SNAPSHOT_FORMAT = "wynda.observer"
SNAPSHOT_VERSION = 1

_NUMERICAL_REASONS = {
    _kernel.STATUS_SINGULAR_GAIN: ("singular_gain", "P_x + R_x is singular"),
    _kernel.STATUS_SINGULAR_OMEGA: ("singular_omega", "Gamma P_theta Gammaᵀ + R_theta is singular"),
    _kernel.STATUS_SINGULAR_INNOVATION: (
        "singular_innovation", "the innovation covariance P_x + R_x + Gamma P_theta Gammaᵀ is "
        "singular"),
    _kernel.STATUS_NOT_FINITE_RESULT: (
        "not_finite_result", "the update overflowed to a non-finite value; state kept"),
}


@dataclass(slots=True)
class ObserverState:
    """What one step produced (pywynda's fields, plus three diagnostics). All arrays are copies.

    Attributes:
        x_hat: posterior state estimate x̂(k|k), (n,).
        theta_hat: posterior parameter estimate θ̂(k|k), (p,).
        x_pred: one-step prediction x̂(k+1|k) = x̂ + Ψ θ̂ (before any feed-forward), (n,).
        theta_pred: θ̂(k+1|k) (= θ̂: the model has no parameter dynamics), (p,).
        P_x: state covariance for the next step, (n, n).
        P_theta: parameter covariance for the next step, (p, p).
        Gamma: the sensitivity Γ for the next step, (n, p).
        K_x: state gain of this step, (n, n).
        K_theta: parameter gain of this step, (p, n).
        innovation: e = y − x̂(k|k−1), (n,).
        theta_std: σθ = √diag(P_theta), (p,).
        nis: normalised innovation squared eᵀ (Px + Rx + Γ Pθ Γᵀ)⁻¹ e under the observer's own
            covariances (χ²(n)-like only when Rx is the true noise covariance).
        forgetting: the factor λ_eff actually applied this step, Pθ ← Pθ_post / λ_eff. Without
            safeguards it is λθ; with them it lies between λθ (full forgetting) and 1 (no
            information arrived, no forgetting), and exceeds 1 when the trace cap shrinks Pθ.
    """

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
    nis: float
    forgetting: float


@dataclass(slots=True)
class ObserverHistory:
    """`run` outputs stacked over time (leading axis = step). pywynda's fields plus diagnostics."""

    x_hat: np.ndarray
    theta_hat: np.ndarray
    x_pred: np.ndarray
    theta_pred: np.ndarray
    K_x: np.ndarray
    K_theta: np.ndarray
    innovations: np.ndarray
    theta_std: np.ndarray
    nis: np.ndarray
    forgetting: np.ndarray


@dataclass(frozen=True, slots=True)
class HealthReport:
    """Invariants of an observer's covariances, checked on demand by `WyNDAObserver.health`."""

    finite: bool
    P_x_asymmetry: float  # max |P − Pᵀ| / max |P|
    P_theta_asymmetry: float
    P_x_min_eigenvalue: float
    P_theta_min_eigenvalue: float
    P_theta_max_eigenvalue: float
    P_theta_trace: float
    P_theta_trace_cap: float

    @property
    def problems(self) -> tuple[str, ...]:
        """Human-readable violations; empty when healthy."""
        found = []
        if not self.finite:
            found.append("state has non-finite entries")
        if self.P_x_asymmetry > 1e-12:
            found.append(f"P_x asymmetric ({self.P_x_asymmetry:.3g})")
        if self.P_theta_asymmetry > 1e-12:
            found.append(f"P_theta asymmetric ({self.P_theta_asymmetry:.3g})")
        if self.P_x_min_eigenvalue <= 0.0:
            found.append(
                f"P_x not positive definite (min eigenvalue {self.P_x_min_eigenvalue:.3g})"
            )
        tolerance = 1e-12 * max(self.P_theta_max_eigenvalue, 0.0)
        if self.P_theta_min_eigenvalue < -tolerance:
            found.append(
                f"P_theta not positive semidefinite (min eigenvalue "
                f"{self.P_theta_min_eigenvalue:.3g})"
            )
        if self.P_theta_trace > self.P_theta_trace_cap * (1.0 + 1e-12):
            found.append(
                f"trace(P_theta) {self.P_theta_trace:.6g} above its cap "
                f"{self.P_theta_trace_cap:.6g}"
            )
        return tuple(found)

    @property
    def ok(self) -> bool:
        return not self.problems


class WyNDAObserver:
    """The WyNDA adaptive observer for one plant (Hasan 2024; equations in `_kernel.py`).

    Args:
        n_states: n, the dimension of x and y.
        n_params: p, the dimension of θ (columns of Ψ).
        lambda_x: state forgetting factor λx in (0, 1].
        lambda_theta: parameter forgetting factor λθ in (0, 1]; θ memory ≈ 1/(1 − λθ) samples.
        P_x0: initial state covariance, (n, n), symmetric positive definite.
        P_theta0: initial parameter covariance, (p, p), symmetric positive definite. With
            Ψ = dt·φ (θ in physical units) scale it by 1/dt² to match dt-free settings.
        R_x: state noise covariance, (n, n), symmetric positive definite.
        R_theta: parameter pseudo-noise covariance, (n, n), symmetric positive definite — n,
            not p: it is added to Γ Pθ Γᵀ.
        x0_hat: the first prior x̂(0|−1), (n,) (usually the first measurement).
        theta0_hat: the first parameter estimate θ̂(0), (p,).
        variant: ``"paper"`` (default, benchmarks.md §1) or ``"matlab"`` (the author's script
            order: posterior residual for θ̂ and Γ⁺ in the Pθ update).
        safeguards: True (default) adds symmetrisation, information-budgeted forgetting and
            the trace cap; False is the plain recursion as published (for parity).
        P_theta_trace_cap: the bound on trace(Pθ) with safeguards on; default trace(P_theta0).

    Raises:
        InvalidArgumentError: naming the first argument that is out of shape, range or finite.
    """

    __slots__ = ("_cfg", "_layout", "_n", "_offsets", "_p", "_scratch", "_state")

    _layout: Layout
    _offsets: np.ndarray
    _state: np.ndarray
    _cfg: np.ndarray

    def __init__(
        self,
        n_states: int,
        n_params: int,
        lambda_x: float,
        lambda_theta: float,
        P_x0: np.ndarray,
        P_theta0: np.ndarray,
        R_x: np.ndarray,
        R_theta: np.ndarray,
        x0_hat: np.ndarray,
        theta0_hat: np.ndarray,
        *,
        variant: Variant = "paper",
        safeguards: bool = True,
        P_theta_trace_cap: float | None = None,
    ) -> None:
        n = check_count(n_states, "n_states")
        p = check_count(n_params, "n_params")
        lam_x = check_forgetting(lambda_x, "lambda_x")
        lam_t = check_forgetting(lambda_theta, "lambda_theta")
        Px = check_covariance(P_x0, "P_x0", n, definite=True)
        Pt = check_covariance(P_theta0, "P_theta0", p, definite=True)
        # Both noise covariances must be definite: Γ(0) = 0 makes Ω = Rθ at the first step, and
        # a singular direction of Rx drives Kx to I there and collapses Px for good.
        Rx = check_covariance(R_x, "R_x", n, definite=True)
        Rt = check_covariance(R_theta, "R_theta", n, definite=True)
        x0 = as_array(x0_hat, "x0_hat", (n,))
        check_finite(x0, "x0_hat")
        th0 = as_array(theta0_hat, "theta0_hat", (p,))
        check_finite(th0, "theta0_hat")
        if not isinstance(variant, str) or variant not in _VARIANT_CODES:
            raise InvalidArgumentError("variant", "'paper' or 'matlab'", repr(variant))
        if not isinstance(safeguards, bool):
            raise InvalidArgumentError("safeguards", "True or False", repr(safeguards))
        cap = (
            float(np.trace(Pt))
            if P_theta_trace_cap is None
            else check_positive(P_theta_trace_cap, "P_theta_trace_cap")
        )
        lay = layout(n, p)
        state = np.zeros(lay.state_size)
        state[lay.s_x_prior : lay.s_x_prior + n] = x0
        state[lay.s_theta : lay.s_theta + p] = th0
        state[lay.s_P_x : lay.s_P_x + n * n] = Px.ravel()
        state[lay.s_P_theta : lay.s_P_theta + p * p] = Pt.ravel()
        # Γ(0) = 0 and no forgetting credit yet: both already zero.
        cfg = np.zeros(lay.config_size)
        cfg[CFG_LAMBDA_X] = lam_x
        cfg[CFG_LAMBDA_THETA] = lam_t
        cfg[CFG_TRACE_CAP] = cap
        cfg[CFG_VARIANT] = _VARIANT_CODES[variant]
        cfg[CFG_SAFEGUARDS] = 1.0 if safeguards else 0.0
        cfg[lay.c_R_x : lay.c_R_x + n * n] = Rx.ravel()
        cfg[lay.c_R_theta : lay.c_R_theta + n * n] = Rt.ravel()
        self._adopt(lay, state, cfg)

    def _adopt(self, lay: Layout, state: np.ndarray, cfg: np.ndarray) -> None:
        self._layout = lay
        self._n, self._p = lay.n, lay.p
        self._offsets = lay.offsets()
        self._scratch = _kernel.scratch_rows(lay.n, lay.p)
        self._state = state
        self._cfg = cfg

    @classmethod
    def _from_rows(cls, lay: Layout, state: np.ndarray, cfg: np.ndarray) -> WyNDAObserver:
        """An observer owning copies of a bank's rows (no validation: the rows are trusted)."""
        observer = cls.__new__(cls)
        observer._adopt(lay, np.array(state, dtype=np.float64), np.array(cfg, dtype=np.float64))
        return observer

    # --- configuration and current estimates (copies) ---------------------------------------

    @property
    def n_states(self) -> int:
        return self._n

    @property
    def n_params(self) -> int:
        return self._p

    @property
    def lambda_x(self) -> float:
        return float(self._cfg[CFG_LAMBDA_X])

    @property
    def lambda_theta(self) -> float:
        return float(self._cfg[CFG_LAMBDA_THETA])

    @property
    def variant(self) -> Variant:
        return "matlab" if self._cfg[CFG_VARIANT] == VARIANT_MATLAB else "paper"

    @property
    def safeguards(self) -> bool:
        return bool(self._cfg[CFG_SAFEGUARDS])

    @property
    def P_theta_trace_cap(self) -> float:
        return float(self._cfg[CFG_TRACE_CAP])

    def _block(self, row: np.ndarray, start: int, shape: tuple[int, ...]) -> np.ndarray:
        size = int(np.prod(shape))
        return row[start : start + size].reshape(shape).copy()

    @property
    def x_pred(self) -> np.ndarray:
        """The prior x̂(k+1|k) the next step starts from (including any feed-forward)."""
        return self._block(self._state, self._layout.s_x_prior, (self._n,))

    @property
    def theta_hat(self) -> np.ndarray:
        return self._block(self._state, self._layout.s_theta, (self._p,))

    @property
    def theta_std(self) -> np.ndarray:
        std: np.ndarray = np.sqrt(np.clip(np.diag(self.P_theta), 0.0, None))
        return std

    @property
    def P_x(self) -> np.ndarray:
        return self._block(self._state, self._layout.s_P_x, (self._n, self._n))

    @property
    def P_theta(self) -> np.ndarray:
        return self._block(self._state, self._layout.s_P_theta, (self._p, self._p))

    @property
    def Gamma(self) -> np.ndarray:
        return self._block(self._state, self._layout.s_Gamma, (self._n, self._p))

    @property
    def R_x(self) -> np.ndarray:
        return self._block(self._cfg, self._layout.c_R_x, (self._n, self._n))

    @property
    def R_theta(self) -> np.ndarray:
        return self._block(self._cfg, self._layout.c_R_theta, (self._n, self._n))

    # --- the recursion -----------------------------------------------------------------------

    def step(self, y: np.ndarray, Psi: np.ndarray) -> ObserverState:
        """One measurement update and prediction with y (n,) and Ψ (n, p).

        Raises:
            InvalidArgumentError: y or Ψ has the wrong shape or a non-finite entry.
            NumericalError: the step would not be finite or solvable. Either way the observer
                is left exactly as it was.
        """
        n, p, lay = self._n, self._p, self._layout
        y = as_array(y, "y", (n,))
        Psi = as_array(Psi, "Psi", (n, p))
        out = np.empty(lay.output_size)
        if self._cfg[CFG_SAFEGUARDS]:
            status = _kernel.step_one(
                n, p, self._offsets, self._state, self._cfg, y, Psi, out, self._scratch
            )
        else:
            status = step_plain(lay, self._state, self._cfg, y, Psi, out)
        if status != _kernel.STATUS_OK:
            raise status_error(status, y, Psi, "y", "Psi")
        return ObserverState(
            out[lay.o_x_hat : lay.o_x_hat + n],
            out[lay.o_theta_hat : lay.o_theta_hat + p],
            out[lay.o_x_pred : lay.o_x_pred + n],
            out[lay.o_theta_pred : lay.o_theta_pred + p],
            out[lay.o_P_x : lay.o_P_x + n * n].reshape(n, n),
            out[lay.o_P_theta : lay.o_P_theta + p * p].reshape(p, p),
            out[lay.o_Gamma : lay.o_Gamma + n * p].reshape(n, p),
            out[lay.o_K_x : lay.o_K_x + n * n].reshape(n, n),
            out[lay.o_K_theta : lay.o_K_theta + p * n].reshape(p, n),
            out[lay.o_innovation : lay.o_innovation + n],
            out[lay.o_theta_std : lay.o_theta_std + p],
            float(out[lay.o_nis]),
            float(out[lay.o_forgetting]),
        )

    def run(self, Y: np.ndarray, Psi_seq: np.ndarray) -> ObserverHistory:
        """Step through Y (N, n) with Psi_seq (N, n, p); all or nothing.

        The whole input is validated first; if a step fails numerically the observer is rolled
        back to where it was before the run and NumericalError names the step.
        """
        n, p = self._n, self._p
        Y_arr = np.asarray(Y) if not isinstance(Y, np.ndarray) else Y
        if Y_arr.ndim != 2 or Y_arr.shape[1:] != (n,):
            raise InvalidArgumentError("Y", f"shape (N, {n})", f"shape {Y_arr.shape}")
        N = Y_arr.shape[0]
        Y_arr = as_array(Y_arr, "Y", (N, n))
        Psi_arr = as_array(Psi_seq, "Psi_seq", (N, n, p))
        check_finite(Y_arr, "Y")
        check_finite(Psi_arr, "Psi_seq")
        history = ObserverHistory(
            x_hat=np.empty((N, n)), theta_hat=np.empty((N, p)), x_pred=np.empty((N, n)),
            theta_pred=np.empty((N, p)), K_x=np.empty((N, n, n)), K_theta=np.empty((N, p, n)),
            innovations=np.empty((N, n)), theta_std=np.empty((N, p)), nis=np.empty(N),
            forgetting=np.empty(N),
        )
        saved = self._state.copy()
        if self._cfg[CFG_SAFEGUARDS]:
            status, index = _kernel.run_sequence(
                n, p, self._offsets, self._state, self._cfg, Y_arr, Psi_arr,
                np.empty(self._layout.output_size), self._scratch, history.x_hat,
                history.theta_hat, history.x_pred, history.K_x, history.K_theta,
                history.innovations, history.theta_std, history.nis, history.forgetting,
            )
        else:
            status, index = self._run_plain(Y_arr, Psi_arr, history)
        if status != _kernel.STATUS_OK:
            self._state[:] = saved
            reason, message = _NUMERICAL_REASONS[status]
            raise NumericalError(reason, message, index=int(index))
        history.theta_pred[:] = history.theta_hat
        return history

    def _run_plain(self, Y: np.ndarray, Psi: np.ndarray, history: ObserverHistory
                   ) -> tuple[int, int]:
        lay, n, p = self._layout, self._n, self._p
        out = np.empty(lay.output_size)
        for k in range(Y.shape[0]):
            status = step_plain(lay, self._state, self._cfg, Y[k], Psi[k], out)
            if status != _kernel.STATUS_OK:
                return status, k
            history.x_hat[k] = out[lay.o_x_hat : lay.o_x_hat + n]
            history.theta_hat[k] = out[lay.o_theta_hat : lay.o_theta_hat + p]
            history.x_pred[k] = out[lay.o_x_pred : lay.o_x_pred + n]
            history.K_x[k] = out[lay.o_K_x : lay.o_K_x + n * n].reshape(n, n)
            history.K_theta[k] = out[lay.o_K_theta : lay.o_K_theta + p * n].reshape(p, n)
            history.innovations[k] = out[lay.o_innovation : lay.o_innovation + n]
            history.theta_std[k] = out[lay.o_theta_std : lay.o_theta_std + p]
            history.nis[k] = out[lay.o_nis]
            history.forgetting[k] = out[lay.o_forgetting]
        return _kernel.STATUS_OK, Y.shape[0]

    def inject_feedforward(self, delta_x: np.ndarray) -> None:
        """Add a known increment to the next prior: x̂(k+1|k) ← x̂(k+1|k) + δx.

        For dynamics known exactly and kept out of the identified library (gravity, a
        kinematic x1' = x2 row, a known input gain). Changes neither θ̂, the covariances nor Γ.
        """
        delta = as_array(delta_x, "delta_x", (self._n,))
        check_finite(delta, "delta_x")
        start = self._layout.s_x_prior
        with np.errstate(over="ignore", invalid="ignore"):
            updated = self._state[start : start + self._n] + delta
        check_finite(updated, "x_pred + delta_x")
        self._state[start : start + self._n] = updated

    # --- invariants --------------------------------------------------------------------------

    def health(self) -> HealthReport:
        """Check the invariants: finite state, symmetric Px and Pθ, Px ≻ 0, Pθ ⪰ 0, cap."""
        Px, Pt = self.P_x, self.P_theta
        finite = bool(np.isfinite(self._state).all())

        def asymmetry(A: np.ndarray) -> float:
            scale = float(np.max(np.abs(A)))
            return float(np.max(np.abs(A - A.T))) / scale if scale > 0.0 else 0.0

        if finite:
            ex = np.linalg.eigvalsh(0.5 * (Px + Px.T))
            et = np.linalg.eigvalsh(0.5 * (Pt + Pt.T))
            ex_min, et_min, et_max = float(ex[0]), float(et[0]), float(et[-1])
        else:
            ex_min = et_min = et_max = float("nan")
        return HealthReport(
            finite=finite,
            P_x_asymmetry=asymmetry(Px) if finite else float("nan"),
            P_theta_asymmetry=asymmetry(Pt) if finite else float("nan"),
            P_x_min_eigenvalue=ex_min,
            P_theta_min_eigenvalue=et_min,
            P_theta_max_eigenvalue=et_max,
            P_theta_trace=float(np.trace(Pt)),
            P_theta_trace_cap=self.P_theta_trace_cap if self.safeguards else float("inf"),
        )

    # --- snapshots ---------------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """The observer as versioned plain data: config, arrays (copies) and scalars. No pickle.

        `from_snapshot(snapshot())` steps bit-identically to this observer. Arrays are numpy
        float64; nested lists of the same numbers restore identically too.
        """
        return snapshot_of_rows(self._layout, self._state, self._cfg)

    @classmethod
    def from_snapshot(cls, data: Mapping[str, Any]) -> WyNDAObserver:
        """Restore an observer from `snapshot()` data; SnapshotError names what is wrong."""
        if not isinstance(data, Mapping):
            raise SnapshotError("<root>", f"expected a mapping, got {type(data).__name__}")
        expected_keys = set(_SNAPSHOT_KEYS)
        missing = sorted(expected_keys - data.keys())
        extra = sorted(set(data.keys()) - expected_keys)
        if missing or extra:
            field = (missing or extra)[0]
            raise SnapshotError(field, f"missing {missing}, unexpected {extra}")
        if data["format"] != SNAPSHOT_FORMAT:
            raise SnapshotError("format", f"expected {SNAPSHOT_FORMAT!r}, got {data['format']!r}")
        if type(data["version"]) is not int or data["version"] != SNAPSHOT_VERSION:
            raise SnapshotError(
                "version", f"expected {SNAPSHOT_VERSION}, got {data['version']!r}"
            )
        try:
            n = check_count(data["n_states"], "n_states")
            p = check_count(data["n_params"], "n_params")
            observer = cls(
                n, p, data["lambda_x"], data["lambda_theta"],
                np.eye(n), np.eye(p), data["R_x"], data["R_theta"], np.zeros(n), np.zeros(p),
                variant=cast(Variant, data["variant"]), safeguards=data["safeguards"],
                P_theta_trace_cap=data["P_theta_trace_cap"],
            )
            # The estimator's covariances are checked for finiteness and shape, not
            # definiteness: a saved Pθ may legitimately be only semidefinite.
            arrays = {}
            for key, shape in (("x_pred", (n,)), ("theta_hat", (p,)), ("P_x", (n, n)),
                               ("P_theta", (p, p)), ("Gamma", (n, p))):
                arrays[key] = as_array(data[key], key, shape)
                check_finite(arrays[key], key)
            credit = data["forgetting_credit"]
            if isinstance(credit, bool) or not isinstance(credit, int | float) or not (
                0.0 <= float(credit) <= 1.0
            ):
                raise InvalidArgumentError("forgetting_credit", "a number in [0, 1]",
                                           repr(credit))
        except InvalidArgumentError as exc:
            raise SnapshotError(exc.argument, str(exc)) from exc
        lay, state = observer._layout, observer._state
        state[lay.s_x_prior : lay.s_x_prior + n] = arrays["x_pred"]
        state[lay.s_theta : lay.s_theta + p] = arrays["theta_hat"]
        state[lay.s_P_x : lay.s_P_x + n * n] = arrays["P_x"].ravel()
        state[lay.s_P_theta : lay.s_P_theta + p * p] = arrays["P_theta"].ravel()
        state[lay.s_Gamma : lay.s_Gamma + n * p] = arrays["Gamma"].ravel()
        state[lay.s_credit] = float(credit)
        # The constructor symmetrised R_x / R_theta; restore them exactly as saved.
        cfg = observer._cfg
        cfg[lay.c_R_x : lay.c_R_x + n * n] = as_array(data["R_x"], "R_x", (n, n)).ravel()
        cfg[lay.c_R_theta : lay.c_R_theta + n * n] = as_array(
            data["R_theta"], "R_theta", (n, n)
        ).ravel()
        return observer

    def copy(self) -> WyNDAObserver:
        """An independent observer in exactly this state."""
        return WyNDAObserver._from_rows(self._layout, self._state, self._cfg)

    def __repr__(self) -> str:
        return (
            f"WyNDAObserver(n_states={self._n}, n_params={self._p}, "
            f"lambda_x={self.lambda_x}, lambda_theta={self.lambda_theta}, "
            f"variant={self.variant!r}, safeguards={self.safeguards})"
        )


_SNAPSHOT_KEYS = (
    "format", "version", "n_states", "n_params", "lambda_x", "lambda_theta", "variant",
    "safeguards", "P_theta_trace_cap", "R_x", "R_theta", "x_pred", "theta_hat", "P_x",
    "P_theta", "Gamma", "forgetting_credit",
)


def snapshot_of_rows(lay: Layout, state: np.ndarray, cfg: np.ndarray) -> dict[str, Any]:
    """`WyNDAObserver.snapshot()` of the plant stored in rows (`state`, `cfg`): shared by the
    observer and by `ObserverBank.snapshot`, which need not build an observer first."""
    return row_of_columns(snapshot_columns(lay, state[None, :], cfg[None, :]), 0)


def row_of_columns(columns: dict[str, Any], row: int) -> dict[str, Any]:
    """Row `row` of snapshot columns (`snapshot_columns`, `DriftBank.snapshot_columns`) as one
    plant's snapshot: each array's row (a copy), or its value for a column of scalars."""
    return {key: (value[row].copy() if value.ndim > 1 else value[row].item())
            if isinstance(value, np.ndarray) else value for key, value in columns.items()}


def snapshot_columns(lay: Layout, states: np.ndarray, cfgs: np.ndarray) -> dict[str, Any]:
    """`snapshot_of_rows` of m plants at once, as columns: each numpy array holds the plants'
    values along its first axis (row i: plant i), every other value is the same for all. The
    plants must share one variant. For the service's checkpoint (`_store.pack_columns`)."""
    n, p = lay.n, lay.p
    m = states.shape[0]

    def block(rows: np.ndarray, start: int, shape: tuple[int, ...]) -> np.ndarray:
        return rows[:, start : start + math.prod(shape)].reshape((m, *shape))

    variants = cfgs[:, CFG_VARIANT]
    if m and not (variants == variants[0]).all():
        raise InvalidArgumentError("cfgs", "plants of one variant", "several variants")
    return {
        "format": SNAPSHOT_FORMAT,
        "version": SNAPSHOT_VERSION,
        "n_states": n,
        "n_params": p,
        "lambda_x": cfgs[:, CFG_LAMBDA_X],
        "lambda_theta": cfgs[:, CFG_LAMBDA_THETA],
        "variant": "matlab" if m and variants[0] == VARIANT_MATLAB else "paper",
        "safeguards": cfgs[:, CFG_SAFEGUARDS] != 0.0,
        "P_theta_trace_cap": cfgs[:, CFG_TRACE_CAP],
        "R_x": block(cfgs, lay.c_R_x, (n, n)),
        "R_theta": block(cfgs, lay.c_R_theta, (n, n)),
        "x_pred": block(states, lay.s_x_prior, (n,)),
        "theta_hat": block(states, lay.s_theta, (p,)),
        "P_x": block(states, lay.s_P_x, (n, n)),
        "P_theta": block(states, lay.s_P_theta, (p, p)),
        "Gamma": block(states, lay.s_Gamma, (n, p)),
        "forgetting_credit": states[:, lay.s_credit],
    }


def status_error(
    status: int, y: np.ndarray, Psi: np.ndarray, y_name: str, psi_name: str
) -> InvalidArgumentError | NumericalError:
    """The exception a kernel status stands for; the state is already untouched."""
    try:
        if status == _kernel.STATUS_Y_NOT_FINITE:
            check_finite(y, y_name)
        if status == _kernel.STATUS_PSI_NOT_FINITE:
            check_finite(Psi, psi_name)
        reason, message = _NUMERICAL_REASONS[status]
        raise NumericalError(reason, message)
    except (InvalidArgumentError, NumericalError) as exc:
        return exc
