"""Drift detection in the engine: a conformance suite run on every detector, the drifting-MSD
acceptance (alarm latency, re-adaptation, the named term) and cheap false-alarm checks.

The runs go through the service's path: an ObserverBank stepped in micro-batches of 10 samples
by `step_rounds`, then `DriftBank.update` (bench/drift.py does the same at full length).
Observer settings are the author's (benchmarks.md §2) with Ψ = dt·φ and Pθ0 = 0.1/dt² I.
"""

from __future__ import annotations

import itertools
import json
from typing import Any

import numpy as np
import pytest

from client.systems import Trajectory, drifting_msd, get_system
from schemas.errors import InvalidArgumentError
from service.engine import (
    DETECTORS,
    DriftBank,
    DriftConfig,
    DriftEvent,
    ObserverBank,
    SnapshotError,
    WyNDAObserver,
)
from service.engine._drift import _sum_variance, state_size


def plain(snapshot: dict[str, Any]) -> dict[str, Any]:
    """A detector snapshot with its state array as a list (comparable with ==, JSON-able)."""
    return {**snapshot, "state": snapshot["state"].tolist()}


def author_observer(traj: Trajectory) -> WyNDAObserver:
    lib = traj.library
    n, p, dt = lib.n_states, lib.n_params, traj.dt
    return WyNDAObserver(n, p, 0.995, 0.999, 0.1 * np.eye(n), 0.1 / dt**2 * np.eye(p),
                         np.eye(n), np.eye(n), traj.x[0], np.zeros(p))


def psi_of(traj: Trajectory) -> np.ndarray:
    u = traj.u if traj.u.shape[1] else None
    return traj.library.psi_batch(traj.y, u, dt=traj.dt)


class Fleet:
    """One plant per trajectory in one bank, fed in micro-batches (the service's path)."""

    def __init__(self, trajs: list[Trajectory], config: DriftConfig) -> None:
        # The benchmark settings carry no feed-forward (the MSD's force is in the library).
        assert all(not np.any(tr.feedforward) for tr in trajs)
        lib = trajs[0].library
        self.n, self.p, self.B = lib.n_states, lib.n_params, len(trajs)
        self.bank = ObserverBank(self.n, self.p, capacity=self.B)
        self.drift = DriftBank(self.n, self.p, capacity=self.B)
        self.slots = np.array([self.bank.add(author_observer(tr)) for tr in trajs])
        for s in self.slots.tolist():
            self.drift.configure(s, config)
        self.Y = np.stack([tr.y for tr in trajs], axis=1)
        self.Psi = np.stack([psi_of(tr) for tr in trajs], axis=1)
        self.t = trajs[0].t
        self.events: list[list[DriftEvent]] = [[] for _ in trajs]
        self.theta = np.zeros((self.B, trajs[0].n_steps, self.p))
        self.k = 0

    def run(self, until: int, chunk: int = 10) -> None:
        B, n, p = self.B, self.n, self.p
        for a in range(self.k, until, chunk):
            b = min(until, a + chunk)
            m = b - a
            slots = np.tile(self.slots, m)
            Y = self.Y[a:b].reshape(m * B, n)
            Psi = self.Psi[a:b].reshape(m * B, n, p)
            step = self.bank.step_rounds(slots, Y, Psi, np.arange(0, m * B + 1, B))
            seq = np.repeat(np.arange(a, b), B)
            for ev in self.drift.update(self.bank, slots, step, seq, self.t[seq], Y):
                self.events[list(self.slots).index(ev.slot)].append(ev)
            self.theta[:, a:b] = step.theta_hat.reshape(m, B, p).transpose(1, 0, 2)
        self.k = until


def alarms(events: list[DriftEvent]) -> list[DriftEvent]:
    return [e for e in events if e.kind == "alarm"]


# --- conformance: every detector ---------------------------------------------------------------


@pytest.fixture(scope="module")
def drift_traj() -> Trajectory:
    return drifting_msd().simulate(n_steps=3200, seed=11, noise_std=0.05)


@pytest.mark.parametrize("detector", DETECTORS)
def test_deterministic_under_a_seed(detector: str, drift_traj: Trajectory) -> None:
    config = DriftConfig(detector=detector)  # type: ignore[arg-type]
    runs = []
    for _ in range(2):
        fleet = Fleet([drift_traj], config)
        fleet.run(3200)
        runs.append(fleet)
    a, b = runs
    assert np.array_equal(a.theta, b.theta)
    assert [(e.kind, e.seq, e.statistic) for e in a.events[0]] == [
        (e.kind, e.seq, e.statistic) for e in b.events[0]]
    assert alarms(a.events[0]), "the change must be detected"


@pytest.mark.parametrize("detector", DETECTORS)
def test_snapshot_round_trip_is_bit_exact(detector: str, drift_traj: Trajectory) -> None:
    config = DriftConfig(detector=detector)  # type: ignore[arg-type]
    fleet = Fleet([drift_traj], config)
    fleet.run(2400)
    slot = int(fleet.slots[0])
    data = json.loads(json.dumps(plain(fleet.drift.snapshot(slot))))  # plain data survives JSON
    twin = Fleet([drift_traj], config)
    twin.bank.set(slot, fleet.bank.get(slot))
    twin.k = 2400
    twin.drift.restore(slot, data)
    assert plain(twin.drift.snapshot(slot)) == plain(fleet.drift.snapshot(slot))
    fleet.run(3200)
    twin.run(3200)
    assert np.array_equal(fleet.theta[:, 2400:], twin.theta[:, 2400:])
    assert [(e.kind, e.seq, e.statistic) for e in fleet.events[0]] == [
        (e.kind, e.seq, e.statistic) for e in twin.events[0]]
    assert plain(fleet.drift.snapshot(slot)) == plain(twin.drift.snapshot(slot))


@pytest.mark.parametrize("detector", DETECTORS)
def test_update_does_not_mutate_its_inputs(detector: str, drift_traj: Trajectory) -> None:
    fleet = Fleet([drift_traj], DriftConfig(detector=detector))  # type: ignore[arg-type]
    fleet.run(1200)
    slots = fleet.slots.copy()
    Y, Psi = fleet.Y[1200:1201, 0].copy(), fleet.Psi[1200:1201, 0].copy()
    step = fleet.bank.step(slots, Y, Psi)
    saved = {name: np.array(getattr(step, name)) for name in (
        "innovation", "Gamma_prior", "Gamma", "K_x", "theta_hat", "x_hat")}
    seq, t = np.array([1200]), np.array([1.2])
    copies = (slots.copy(), Y.copy(), Psi.copy(), seq.copy(), t.copy())
    fleet.drift.update(fleet.bank, slots, step, seq, t, Y)
    for before, after in zip(copies, (slots, Y, Psi, seq, t), strict=True):
        assert np.array_equal(before, after)
    for name, value in saved.items():
        assert np.array_equal(value, getattr(step, name), equal_nan=True)


@pytest.mark.parametrize("detector", DETECTORS)
def test_clear_resets_to_a_fresh_detector(detector: str, drift_traj: Trajectory) -> None:
    config = DriftConfig(detector=detector)  # type: ignore[arg-type]
    fleet = Fleet([drift_traj], config)
    fleet.run(1500)
    slot = int(fleet.slots[0])
    fresh = DriftBank(fleet.n, fleet.p, capacity=1)
    fresh.configure(0, config)
    assert plain(fleet.drift.snapshot(slot))["state"] != plain(fresh.snapshot(0))["state"]
    fleet.drift.clear(slot)
    assert plain(fleet.drift.snapshot(slot)) == plain(fresh.snapshot(0))


@pytest.mark.parametrize("detector", DETECTORS)
def test_warmup_and_cooldown_hold_alarms_back(detector: str, drift_traj: Trajectory) -> None:
    # A warm-up past the change: no alarm may come before it ends.
    config = DriftConfig(detector=detector, warmup=2700)  # type: ignore[arg-type]
    fleet = Fleet([drift_traj], config)
    fleet.run(3200)
    assert all(e.seq > 2700 for e in alarms(fleet.events[0]))
    # Alert only, short cooldown vs. long cooldown: alarms are at least `cooldown` apart.
    for cooldown in (50, 400):
        cfg = DriftConfig(detector=detector, action="alert", cooldown=cooldown)  # type: ignore[arg-type]
        fleet = Fleet([drift_traj], cfg)
        fleet.run(3200)
        seqs = [e.seq for e in alarms(fleet.events[0])]
        assert seqs, cooldown
        assert all(b - a > cooldown for a, b in itertools.pairwise(seqs))


def test_bad_arguments_are_refused_without_state_change(drift_traj: Trajectory) -> None:
    fleet = Fleet([drift_traj], DriftConfig())
    fleet.run(100)
    slot = int(fleet.slots[0])
    before = plain(fleet.drift.snapshot(slot))
    step = fleet.bank.step(fleet.slots, fleet.Y[100, :1], fleet.Psi[100, :1])
    with pytest.raises(InvalidArgumentError):
        fleet.drift.update(fleet.bank, fleet.slots, step, np.array([1.5]), np.array([0.1]),
                           fleet.Y[100, :1])
    with pytest.raises(InvalidArgumentError):
        fleet.drift.update(fleet.bank, fleet.slots, step, np.array([100]), np.array([0.1]),
                           fleet.Y[100, :1, :1])
    with pytest.raises(InvalidArgumentError):
        fleet.drift.configure(slot, "cusum")  # type: ignore[arg-type]
    with pytest.raises(InvalidArgumentError):
        fleet.drift.snapshot(99)
    for bad in ({"detector": "ewma"}, {"window": 0}, {"threshold": -1.0}, {"action": "x"},
                {"lambda_low": 1.5}):
        with pytest.raises(InvalidArgumentError):
            DriftConfig(**bad)  # type: ignore[arg-type]
    with pytest.raises(SnapshotError):
        fleet.drift.restore(slot, {**before, "state": before["state"][:-1]})
    assert plain(fleet.drift.snapshot(slot)) == before


def test_fit_grows_and_keeps_state(drift_traj: Trajectory) -> None:
    fleet = Fleet([drift_traj], DriftConfig())
    fleet.run(300)
    before = plain(fleet.drift.snapshot(0))
    fleet.drift.fit(64)
    assert fleet.drift.capacity == 64
    assert plain(fleet.drift.snapshot(0)) == before
    assert fleet.drift.config(63) is None


@pytest.mark.parametrize("beta", [0.9, 0.95])
def test_glr_normalises_a_sum_by_its_exact_variance(beta: float) -> None:
    """The GLR divides a sum of m windowed scores by the variance of such a sum. Here z is
    a unit-variance AR(1) with coefficient β, as the β-windowed score is. The empirical
    variance of its sums over m samples matches `_sum_variance` for short and long m. The
    long-run form m·τc, used before, is several times too large for short sums."""
    tau_c = (1.0 + beta) / (1.0 - beta)
    rng = np.random.default_rng(7)
    N = 400_000
    e = rng.standard_normal(N) * np.sqrt(1.0 - beta * beta)
    z = np.empty(N)
    z[0] = rng.standard_normal()
    for k in range(1, N):
        z[k] = beta * z[k - 1] + e[k]
    assert _sum_variance(1.0, beta, tau_c) == pytest.approx(1.0, rel=1e-12)
    for m in (1, 8, 24, 72):
        sums = z[: N // m * m].reshape(-1, m).sum(axis=1)
        expected = _sum_variance(float(m), beta, tau_c)
        # ≥ 5,555 sums: the variance's standard error is ≤ 2 %; 8 % is 4 of them.
        assert float(np.var(sums)) == pytest.approx(expected, rel=0.08), m
        assert expected < m * tau_c
    assert (8 * tau_c) / _sum_variance(8.0, beta, tau_c) > 3.0  # the short sums it overstated
    assert _sum_variance(10_000.0, beta, tau_c) / (10_000 * tau_c) == pytest.approx(1.0, abs=0.01)


def test_rows_hold_the_glr_accumulators_only_once_a_plant_uses_glr(
        drift_traj: Trajectory) -> None:
    """A bank of CUSUM / Page–Hinkley detectors keeps shorter rows (no GLR accumulators);
    configuring (or restoring) a GLR detector widens every row, and neither the widening nor
    the bank it shares changes any plant's numbers: snapshots are the same length and bit for
    bit what a bank of that detector alone gives, alarms included."""
    plain_cusum = Fleet([drift_traj, drift_traj], DriftConfig())
    assert plain_cusum.drift._states.shape[1] < state_size(plain_cusum.n, plain_cusum.p)
    plain_glr = Fleet([drift_traj], DriftConfig(detector="glr"))
    assert plain_glr.drift._states.shape[1] == state_size(plain_glr.n, plain_glr.p)
    mixed = Fleet([drift_traj, drift_traj], DriftConfig())
    mixed.run(200)
    before = plain(mixed.drift.snapshot(int(mixed.slots[0])))
    assert len(before["state"]) == state_size(mixed.n, mixed.p)
    mixed.drift.configure(int(mixed.slots[1]), DriftConfig(detector="glr"))
    mixed.drift.clear(int(mixed.slots[1]))
    assert mixed.drift._states.shape[1] == state_size(mixed.n, mixed.p)
    assert plain(mixed.drift.snapshot(int(mixed.slots[0]))) == before
    # the GLR plant from here on equals a GLR bank fed the same samples from the same point
    glr_late = Fleet([drift_traj], DriftConfig(detector="glr"))
    glr_late.bank.set(int(glr_late.slots[0]), mixed.bank.get(int(mixed.slots[1])))
    glr_late.k = 200
    plain_cusum.run(3200)
    mixed.run(3200)
    glr_late.run(3200)
    def seen(events: list[DriftEvent]) -> list[tuple[Any, ...]]:
        return [(e.kind, e.seq, e.change_seq, e.statistic, e.changed.tolist()) for e in events]

    assert seen(mixed.events[0]) == seen(plain_cusum.events[0])
    assert alarms(mixed.events[0])
    assert plain(mixed.drift.snapshot(int(mixed.slots[0]))) == plain(
        plain_cusum.drift.snapshot(int(plain_cusum.slots[0])))
    assert plain(mixed.drift.snapshot(int(mixed.slots[1]))) == plain(
        glr_late.drift.snapshot(int(glr_late.slots[0])))
    narrow = DriftBank(mixed.n, mixed.p, 2)
    narrow.restore(1, mixed.drift.snapshot(int(mixed.slots[1])))
    assert plain(narrow.snapshot(1)) == plain(mixed.drift.snapshot(int(mixed.slots[1])))


def test_take_copies_the_chosen_detectors_only(drift_traj: Trajectory) -> None:
    """take(slots): slot i of the copy is slots[i] bit for bit, the saved λθ of a plant in
    its lowered hold included; the copy is independent of the bank."""
    fleet = Fleet([drift_traj, drift_traj],
                  DriftConfig(action="lower_lambda", hold=10_000, lambda_low=0.99))
    fleet.run(3200)  # both plants alarmed: λθ lowered and the original saved
    first, second = (int(slot) for slot in fleet.slots)
    twin = fleet.drift.take([second, first])
    assert twin.capacity == 2
    assert plain(twin.snapshot(0)) == plain(fleet.drift.snapshot(second))
    assert plain(twin.snapshot(1)) == plain(fleet.drift.snapshot(first))
    assert twin.snapshot(0)["saved_lambda"] == 0.999
    before = plain(fleet.drift.snapshot(first))
    twin.clear(1)
    assert plain(fleet.drift.snapshot(first)) == before
    with pytest.raises(InvalidArgumentError, match="slot"):
        fleet.drift.take([fleet.drift.capacity])


# --- acceptance: the drifting MSD --------------------------------------------------------------


@pytest.fixture(scope="module")
def msd_fleet() -> tuple[Fleet, list[Trajectory]]:
    system = drifting_msd()
    trajs = [system.simulate(seed=s, noise_std=0.05) for s in range(10)]  # the harness's seeds
    fleet = Fleet(trajs, DriftConfig())
    fleet.run(trajs[0].n_steps)
    return fleet, trajs


def test_msd_alarm_within_100_ms_naming_the_stiffness(
        msd_fleet: tuple[Fleet, list[Trajectory]]) -> None:
    fleet, trajs = msd_fleet
    names = trajs[0].library.qualified_names
    k_change = drifting_msd().switch_step(trajs[0].t)
    onsets: list[int] = []
    for events in fleet.events:
        found = alarms(events)
        assert len(found) == 1, [(e.seq, e.statistic) for e in found]  # and none before
        alarm = found[0]
        assert 0 <= alarm.seq - k_change <= 100
        # The estimated onset lies between the true change (give or take 50 samples) and the
        # alarm; over the seeds it is within 30 samples of the truth at the median (below).
        assert k_change - 50 <= alarm.change_seq <= alarm.seq
        onsets.append(alarm.change_seq - k_change)
        assert alarm.statistic > alarm.threshold
        assert names[alarm.order[0]] == "x2':x1"
        assert names.index("x2':x1") in alarm.changed.tolist()
        cleared = [e for e in events if e.kind == "cleared"]
        assert cleared
        assert cleared[0].seq > alarm.seq
        assert names[cleared[0].order[0]] == "x2':x1"
        # Δ in σ units has the sign of the change: −k rose from −84 to −40.
        assert cleared[0].delta_sigma[names.index("x2':x1")] > 0.0
    assert abs(float(np.median(onsets))) <= 30


def test_msd_k_within_5_of_40_within_300_ms_and_staying(
        msd_fleet: tuple[Fleet, list[Trajectory]]) -> None:
    fleet, trajs = msd_fleet
    j = trajs[0].library.qualified_names.index("x2':x1")
    k_change = drifting_msd().switch_step(trajs[0].t)
    for i in range(len(trajs)):
        k_hat = -fleet.theta[i, k_change + 300 :, j]
        assert np.all(np.abs(k_hat - 40.0) <= 5.0), float(np.max(np.abs(k_hat - 40.0)))


def ew_rls(F: np.ndarray, d: np.ndarray, forgetting: float = 0.998) -> np.ndarray:
    """θ̂ after each sample of an exponentially weighted RLS of d[k] on F[k] (P0 = 10⁴ I);
    row 0 is the prior θ̂ = 0."""
    th, P = np.zeros(F.shape[1]), 1e4 * np.eye(F.shape[1])
    out = np.zeros((F.shape[0] + 1, F.shape[1]))
    for k, f in enumerate(F):
        Pf = P @ f
        g = Pf / (forgetting + f @ Pf)
        th = th + g * (d[k] - f @ th)
        P = (P - np.outer(g, Pf)) / forgetting
        out[k + 1] = th
    return out


def test_msd_k_rmse_below_ew_rls(msd_fleet: tuple[Fleet, list[Trajectory]]) -> None:
    fleet, trajs = msd_fleet
    lib = trajs[0].library
    j = lib.qualified_names.index("x2':x1")
    eq = int(lib.eq_of_param[j]) if hasattr(lib, "eq_of_param") else 1
    sl = lib.slices[eq]
    for i, traj in enumerate(trajs):
        dY = np.diff(traj.y[:, eq]) / traj.dt
        truth = traj.theta[:, j]
        rmse = np.sqrt(np.mean((fleet.theta[i, :, j] - truth) ** 2))
        # An RLS on finite differences with the observer's library ...
        est = ew_rls(lib.features(traj.y, traj.u)[:-1, sl], dY)[:, j - int(sl.start or 0)]
        rmse_rls = np.sqrt(np.mean((est - truth) ** 2))
        assert rmse < rmse_rls, (rmse, rmse_rls)
        # ... and one told the true structure x2' = −k x1 − c x2 + u.
        F = np.column_stack([traj.y[:-1, 0], traj.y[:-1, 1], traj.u[:-1, 0]])
        est = ew_rls(F, dY)[:, 0]
        assert rmse < np.sqrt(np.mean((est - truth) ** 2)), i


def test_micro_batch_size_does_not_change_the_outcome() -> None:
    traj = drifting_msd().simulate(n_steps=3000, seed=5, noise_std=0.05)
    results = []
    for chunk in (1, 10):
        fleet = Fleet([traj], DriftConfig())
        fleet.run(3000, chunk=chunk)
        results.append((alarms(fleet.events[0]), fleet.theta[0, -1]))
    (a1, th1), (a10, th10) = results
    assert len(a1) == len(a10) == 1
    assert abs(a1[0].seq - a10[0].seq) == 0  # detection is per row, independent of batching
    j = traj.library.qualified_names.index("x2':x1")
    assert abs(th1[j] - th10[j]) < 5.0


def test_alert_only_leaves_the_observer_alone(drift_traj: Trajectory) -> None:
    plain = Fleet([drift_traj], DriftConfig(enabled=False))
    alert = Fleet([drift_traj], DriftConfig(action="alert"))
    plain.run(3200)
    alert.run(3200)
    assert alarms(alert.events[0])
    assert not plain.events[0]
    assert np.array_equal(plain.theta, alert.theta)


def test_lower_lambda_is_temporary(drift_traj: Trajectory) -> None:
    fleet = Fleet([drift_traj], DriftConfig(action="lower_lambda", hold=200, lambda_low=0.99))
    slot = int(fleet.slots[0])
    fleet.run(3200)
    alarm = alarms(fleet.events[0])[0]
    assert alarm.action == "lower_lambda"
    assert fleet.bank.lambda_theta(slot) == 0.999  # restored after the hold
    fleet2 = Fleet([drift_traj], DriftConfig(action="lower_lambda", hold=200, lambda_low=0.99))
    fleet2.run(alarm.seq + 20)
    assert fleet2.bank.lambda_theta(slot) == 0.99


# --- never cry wolf (cheap version; bench/drift.py runs 10 seeds x 60 s on all eight) ----------


@pytest.mark.parametrize("name", ["msd", "lorenz", "van_der_pol", "dc_motor", "drifting_msd"])
def test_no_false_alarm_on_stationary_runs(name: str) -> None:
    system = get_system(name) if name != "drifting_msd" else drifting_msd(k_after=84.0)
    n_steps = 8000 if system.dt >= 1e-3 else 20000
    trajs = [system.simulate(n_steps=n_steps, seed=s, noise_std=0.05) for s in (21, 22)]
    fleet = Fleet(trajs, DriftConfig())
    fleet.run(n_steps)
    assert not any(alarms(ev) for ev in fleet.events), [
        [(e.seq, e.statistic) for e in ev] for ev in fleet.events]


def test_a_version_1_snapshot_is_restored(drift_traj: Trajectory) -> None:
    """v1 kept the last seq itself (−1 for none); v2 keeps seq + 1 so that a zero row is a
    fresh detector. A v1 snapshot restores to the same detector."""
    fleet = Fleet([drift_traj], DriftConfig())
    fleet.run(500)
    slot = int(fleet.slots[0])
    current = fleet.drift.snapshot(slot)
    old = {**current, "version": 1, "state": current["state"].copy()}
    old["state"][18] -= 1.0  # the last-seq slot as v1 wrote it
    twin = DriftBank(fleet.n, fleet.p, capacity=1)
    twin.restore(0, old)
    assert plain(twin.snapshot(0)) == plain(current)


def test_snapshot_columns_sets_plants_configured_alike_together() -> None:
    """Plants given equal (but distinct) DriftConfigs share one set of snapshot columns, a
    plant configured otherwise gets its own, and every set carries its own config; past the
    configs a bank shares, equal ones may be apart but still snapshot the same."""
    from service.engine._drift import _SHARED_CONFIGS

    bank = DriftBank(2, 6, 8)
    for slot in range(4):
        bank.configure(slot, DriftConfig(threshold=5.0))
    bank.configure(4, DriftConfig(threshold=6.0))
    sets = bank.snapshot_columns(np.arange(5))
    assert [where.tolist() for where, _ in sets] == [[0, 1, 2, 3], [4]]
    assert [columns["config"]["threshold"] for _, columns in sets] == [5.0, 6.0]
    assert bank.config(0) == bank.config(3) == DriftConfig(threshold=5.0)

    crowded = DriftBank(2, 6, 2)
    for i in range(_SHARED_CONFIGS):
        crowded.configure(0, DriftConfig(threshold=10.0 + i))
    crowded.configure(0, DriftConfig(threshold=1.0))
    crowded.configure(1, DriftConfig(threshold=1.0))
    (first, second) = crowded.snapshot_columns(np.arange(2))
    assert first[1]["config"] == second[1]["config"] == DriftConfig(threshold=1.0).as_dict()
    zero, one = crowded.snapshot(0), crowded.snapshot(1)
    assert zero["config"] == one["config"]
    np.testing.assert_array_equal(zero["state"], one["state"])
