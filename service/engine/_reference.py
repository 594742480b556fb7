"""The plain recursion (``safeguards=False``) as numpy transcribes the equations, for parity.

Without symmetrisation the recursion amplifies rounding enormously: Pθ drifts asymmetric, and
on the author's 2,000-step Lorenz run two numpy evaluations of the *same* equations that merely
sum in a different order end 3e-7 apart in θ̂ (measured: BLAS vs sequential sums of
(I − KθΓ)Pθ). Parity with published results and with pywynda 0.1.2 is therefore only possible
by evaluating the very same matrix expressions through numpy, which is what this module does:

    Kx = ((Px + Rx)ᵀ \\ Pxᵀ)ᵀ          Ω = Γ Pθ Γᵀ + Rθ          Kθ = (Ω \\ (Γ Pθ))ᵀ
    Γ⁺ = (I − Kx) Γ                    e = y − x̂⁻
    x̂ = x̂⁻ + (Kx + Γ⁺ Kθ) e            θ̂ = θ̂⁻ − Kθ e           [MATLAB: − Kθ (y − x̂)]
    x̂⁻ ← x̂ + Ψ θ̂                       Px ← λx⁻¹ ((I − Kx) Px)
    Pθ ← λθ⁻¹ ((I − Kθ Γ) Pθ)         [MATLAB: Γ⁺]                Γ ← Γ⁺ − Ψ

(Kθ = (Ω⁻¹ Γ Pθ)ᵀ equals Pθ Γᵀ Ω⁻¹ for symmetric Pθ; for the drifting asymmetric Pθ of the
plain recursion it is the form pywynda evaluates.) Speed is pywynda's; the compiled kernels in
`_kernel.py` serve the default, safeguarded mode.

It reads and writes the same flat rows as the kernels (`_layout.py`) and commits atomically.
"""

from __future__ import annotations

import numpy as np

from service.engine import _kernel
from service.engine._layout import (
    CFG_LAMBDA_THETA,
    CFG_LAMBDA_X,
    CFG_VARIANT,
    VARIANT_MATLAB,
    Layout,
)

__all__ = ["step_plain"]


def step_plain(lay: Layout, state: np.ndarray, cfg: np.ndarray, y: np.ndarray,
               Psi: np.ndarray, out: np.ndarray) -> int:
    """One plain step of one plant; `state` is updated only on success. Returns a status."""
    n, p = lay.n, lay.p
    if not np.isfinite(y).all():
        return _kernel.STATUS_Y_NOT_FINITE
    if not np.isfinite(Psi).all():
        return _kernel.STATUS_PSI_NOT_FINITE
    x_prior = state[lay.s_x_prior : lay.s_x_prior + n]
    theta = state[lay.s_theta : lay.s_theta + p]
    Px = state[lay.s_P_x : lay.s_P_x + n * n].reshape(n, n)
    Pt = state[lay.s_P_theta : lay.s_P_theta + p * p].reshape(p, p)
    G = state[lay.s_Gamma : lay.s_Gamma + n * p].reshape(n, p)
    Rx = cfg[lay.c_R_x : lay.c_R_x + n * n].reshape(n, n)
    Rt = cfg[lay.c_R_theta : lay.c_R_theta + n * n].reshape(n, n)
    lam_x, lam_t = cfg[CFG_LAMBDA_X], cfg[CFG_LAMBDA_THETA]
    matlab = cfg[CFG_VARIANT] == VARIANT_MATLAB
    I_n = np.eye(n)
    with np.errstate(all="ignore"):
        S = Px + Rx
        GPt = G @ Pt
        Omega = GPt @ G.T + Rt
        M = S + (Omega - Rt)
        try:
            K_x = np.linalg.solve(S.T, Px.T).T
        except np.linalg.LinAlgError:
            return _kernel.STATUS_SINGULAR_GAIN
        try:
            K_t = np.linalg.solve(Omega, GPt).T
        except np.linalg.LinAlgError:
            return _kernel.STATUS_SINGULAR_OMEGA
        innovation = y - x_prior
        try:
            nis = float(innovation @ np.linalg.solve(M, innovation))
        except np.linalg.LinAlgError:
            return _kernel.STATUS_SINGULAR_INNOVATION
        I_minus_Kx = I_n - K_x
        G_plus = I_minus_Kx @ G
        x_hat = x_prior + (K_x + G_plus @ K_t) @ innovation
        residual = y - x_hat if matlab else innovation
        theta_hat = theta - K_t @ residual
        x_pred = x_hat + Psi @ theta_hat
        Px_next = (1.0 / lam_x) * (I_minus_Kx @ Px)
        Pt_next = (1.0 / lam_t) * ((np.eye(p) - K_t @ (G_plus if matlab else G)) @ Pt)
        G_next = G_plus - Psi
        theta_std = np.sqrt(np.clip(np.diag(Pt_next), 0.0, None))
    for name, value in (
        ("o_x_hat", x_hat), ("o_x_pred", x_pred), ("o_theta_hat", theta_hat),
        ("o_theta_pred", theta_hat), ("o_P_x", Px_next), ("o_P_theta", Pt_next),
        ("o_Gamma", G_next), ("o_K_x", K_x), ("o_K_theta", K_t), ("o_innovation", innovation),
        ("o_theta_std", theta_std), ("o_Gamma_prior", G),
    ):
        start = getattr(lay, name)
        out[start : start + value.size] = value.ravel()
    out[lay.o_nis] = nis
    out[lay.o_forgetting] = lam_t
    if not np.isfinite(out).all():
        return _kernel.STATUS_NOT_FINITE_RESULT
    x_prior[:] = x_pred
    theta[:] = theta_hat
    Px[:] = Px_next
    Pt[:] = Pt_next
    G[:] = G_next
    return _kernel.STATUS_OK
