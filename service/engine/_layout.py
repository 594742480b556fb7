"""Where each quantity lives in the flat per-plant buffers the kernels work on.

One plant is three float64 rows: its *state* (what changes every step), its *config* (what the
constructor fixed) and, per step, its *outputs*. Flat rows keep a numba call down to a handful
of arguments (the dispatcher spends ~50 ns per argument) and let a bank of B plants be three
2-D arrays, one row per plant, stepped in one compiled loop.

The layout depends only on (n, p); it is pure bookkeeping, shared by the kernels (which receive
the offsets as integers) and by the Python side (which turns output rows into named views).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np

__all__ = ["STREAM_FIELDS", "Layout", "layout"]

# Config row, fixed part: scalars first, then the two (n, n) noise covariances.
CFG_LAMBDA_X = 0
CFG_LAMBDA_THETA = 1
CFG_TRACE_CAP = 2
CFG_VARIANT = 3  # 0 = paper, 1 = matlab
CFG_SAFEGUARDS = 4  # 0 = plain recursion, 1 = safeguards on
CFG_SCALARS = 5

VARIANT_PAPER = 0
VARIANT_MATLAB = 1


# The outputs a streaming caller reads from each row (the Fleet: what a ParamUpdate carries,
# and what the drift detector needs), of the 14 the kernel computes. At (2, 6) they are 29 of
# the 106 floats of an output row: the covariances and Kθ of every row are not written out.
STREAM_FIELDS = ("x_hat", "theta_hat", "theta_std", "innovation", "nis", "Gamma_prior")


@dataclass(frozen=True, slots=True)
class Layout:
    """Offsets of every block in the state, config and output rows for one (n, p)."""

    n: int
    p: int
    # state row
    s_x_prior: int
    s_theta: int
    s_P_x: int
    s_P_theta: int
    s_Gamma: int
    s_credit: int
    state_size: int
    # config row
    c_R_x: int
    c_R_theta: int
    config_size: int
    # output row
    o_x_hat: int
    o_x_pred: int
    o_theta_hat: int
    o_theta_pred: int
    o_P_x: int
    o_P_theta: int
    o_Gamma: int
    o_K_x: int
    o_K_theta: int
    o_innovation: int
    o_theta_std: int
    o_nis: int
    o_forgetting: int
    o_Gamma_prior: int
    output_size: int

    def output_fields(self) -> tuple[tuple[str, int, tuple[int, ...]], ...]:
        """(name, offset, shape) of every named output, in ObserverState order."""
        n, p = self.n, self.p
        return (
            ("x_hat", self.o_x_hat, (n,)),
            ("theta_hat", self.o_theta_hat, (p,)),
            ("x_pred", self.o_x_pred, (n,)),
            ("theta_pred", self.o_theta_pred, (p,)),
            ("P_x", self.o_P_x, (n, n)),
            ("P_theta", self.o_P_theta, (p, p)),
            ("Gamma", self.o_Gamma, (n, p)),
            ("K_x", self.o_K_x, (n, n)),
            ("K_theta", self.o_K_theta, (p, n)),
            ("innovation", self.o_innovation, (n,)),
            ("theta_std", self.o_theta_std, (p,)),
            ("nis", self.o_nis, ()),
            ("forgetting", self.o_forgetting, ()),
        )

    def bank_fields(self) -> tuple[tuple[str, int, tuple[int, ...]], ...]:
        """`output_fields` and the Γ the step started from, Γ(k) (the state's before the
        step): a bank step's outputs (`BankStepResult`). The drift detector's score needs
        Γ(k); from the step's other outputs it would take solving (I − Kx) Γ(k) = Γ + Ψ, a
        third of the detector's time at (2, 6)."""
        return (*self.output_fields(), ("Gamma_prior", self.o_Gamma_prior, (self.n, self.p)))

    def stream_fields(self) -> tuple[tuple[str, int, tuple[int, ...]], ...]:
        """(name, offset, shape) of the `STREAM_FIELDS` in a stream output row, which holds
        just those blocks, one after the other."""
        blocks, at = [], 0
        named = {name: shape for name, _, shape in self.bank_fields()}
        for name in STREAM_FIELDS:
            blocks.append((name, at, named[name]))
            at += math.prod(named[name])
        return tuple(blocks)

    def stream_columns(self) -> np.ndarray:
        """int64: for each column of a stream output row, its column in the full output row
        (what the kernel copies out of its full outputs)."""
        starts = {name: start for name, start, _ in self.bank_fields()}
        return np.concatenate([
            np.arange(starts[name], starts[name] + math.prod(shape), dtype=np.int64)
            for name, _, shape in self.stream_fields()
        ])

    def offsets(self) -> np.ndarray:
        """All offsets as one int64 array, in the order the kernels unpack them, and the size
        of a full output row last."""
        return np.array(
            [
                self.s_x_prior, self.s_theta, self.s_P_x, self.s_P_theta, self.s_Gamma,
                self.s_credit, self.c_R_x, self.c_R_theta,
                self.o_x_hat, self.o_x_pred, self.o_theta_hat, self.o_theta_pred, self.o_P_x,
                self.o_P_theta, self.o_Gamma, self.o_K_x, self.o_K_theta, self.o_innovation,
                self.o_theta_std, self.o_nis, self.o_forgetting, self.o_Gamma_prior,
                self.output_size,
            ],
            dtype=np.int64,
        )


@cache
def layout(n: int, p: int) -> Layout:
    """The buffer layout for n states and p parameters (memoised: it is immutable)."""
    nn, pp, np_ = n * n, p * p, n * p
    s = [0]

    def take(size: int) -> int:
        start = s[0]
        s[0] += size
        return start

    s_x_prior, s_theta, s_P_x = take(n), take(p), take(nn)
    s_P_theta, s_Gamma, s_credit = take(pp), take(np_), take(1)
    state_size = s[0]

    c_R_x = CFG_SCALARS
    c_R_theta = c_R_x + nn
    config_size = c_R_theta + nn

    s[0] = 0
    sizes = {
        "o_x_hat": n, "o_x_pred": n, "o_theta_hat": p, "o_theta_pred": p, "o_P_x": nn,
        "o_P_theta": pp, "o_Gamma": np_, "o_K_x": nn, "o_K_theta": np_, "o_innovation": n,
        "o_theta_std": p, "o_nis": 1, "o_forgetting": 1, "o_Gamma_prior": np_,
    }
    outputs = {name: take(size) for name, size in sizes.items()}
    return Layout(
        n=n, p=p, s_x_prior=s_x_prior, s_theta=s_theta, s_P_x=s_P_x, s_P_theta=s_P_theta,
        s_Gamma=s_Gamma, s_credit=s_credit, state_size=state_size, c_R_x=c_R_x,
        c_R_theta=c_R_theta, config_size=config_size, output_size=s[0], **outputs,
    )
