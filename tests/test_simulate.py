"""Simulated fleets (client.simulate): per-plant draws, drift, chunks, the schedule, the streamer,
and the register-spec sanity check: every system's spec(), fed through the observer exactly as
the service builds it, identifies each plant's own parameters."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from client.simulate import (
    DRIFT_LAMBDA_THETA,
    DriftScenario,
    SimulatedPlant,
    Streamer,
    simulated_fleet,
    stream_schedule,
)
from client.systems import SYSTEMS, get_system
from schemas import codec
from schemas.errors import InvalidArgumentError
from schemas.keys import PLANT_ID_PATTERN
from schemas.messages import PlantSpec, SampleBatch
from service._fleet import Fleet


def identify(plant: SimulatedPlant) -> np.ndarray:
    """The final θ̂ of `plant` through the service's pipeline without the network: a `Fleet`
    registered with spec() ingests the plant's SampleBatches (x0 = the first measurement,
    Ψ from the library, drift detection and its action included)."""
    fleet = Fleet()
    fleet.register(plant.plant_id, plant.spec())
    for k, chunk in enumerate(plant.chunks(50)):
        batch = SampleBatch(seq=chunk.seq.tolist(), t=chunk.t, y=chunk.y, u=chunk.u)
        result = fleet.ingest([(plant.plant_id, codec.encode(batch), codec.MSGPACK_ENCODING)],
                              now=float(k))
        assert result.rejected == 0
    return fleet.model(plant.plant_id).theta


# --- register-spec sanity ------------------------------------------------------------------------

IDENTIFIED = ["lorenz", "lotka_volterra", "van_der_pol", "maglev"]


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_spec_identifies_each_plant_through_the_service_observer(name: str) -> None:
    plants = simulated_fleet(name, 2, seed=11)
    for plant in plants:
        spec = plant.spec()
        # What goes over the wire comes back equal (the service registers the decoded spec).
        assert codec.decode(codec.encode(spec), codec.MSGPACK_ENCODING, PlantSpec) == spec
        assert spec.x0 is None
        assert np.all(plant.trajectory.feedforward == 0.0)  # the service has no feed-forward
        final = identify(plant)
        assert np.isfinite(final).all()
        if name in IDENTIFIED:
            estimate = plant.system.physical_from_theta(final)
            for key, truth in plant.physical.items():
                assert estimate[key] == pytest.approx(truth, rel=1e-2), (plant.plant_id, key)
        elif name == "drifting_msd":
            # θ(x2':x1) = −k/m tracks the change (k 84 → 40 × the plant's draw); the physical
            # read-out k = −θ(x1)/θ(u) is ill-conditioned through θ(u), so θ is compared.
            assert plant.theta_after is not None
            j = plant.term_names.index("x2':x1")
            assert final[j] == pytest.approx(plant.theta_after[j], rel=0.1)
            assert abs(final[j] - plant.theta[j]) > 20.0  # it did move away from before
        else:
            # msd (noise 0.62), Rössler (20 s) and the DC motor: the main terms within 10 %.
            big = np.abs(plant.theta) >= 0.5
            assert np.allclose(final[big], plant.theta[big], rtol=0.1), plant.plant_id


def test_drifting_plants_get_faster_forgetting() -> None:
    (drifting,) = simulated_fleet("drifting_msd", 1, seed=0)
    (stationary,) = simulated_fleet("msd", 1, seed=0)
    assert drifting.spec().lambda_theta == DRIFT_LAMBDA_THETA
    assert stationary.spec().lambda_theta == 0.999
    assert stationary.spec(lambda_theta=0.99).lambda_theta == 0.99
    spec = stationary.spec()
    assert spec.matrix("P_theta0")[0, 0] == pytest.approx(0.1 / spec.dt**2)
    assert spec.publish.every == 20  # 20 ms of plant time at dt = 1 ms


# --- the fleet ----------------------------------------------------------------------------------


def test_fleet_draws_distinct_valid_plants_around_the_truth() -> None:
    fleet = simulated_fleet("lorenz", 20, seed=3, spread=0.2, duration_s=0.2)
    ids = [p.plant_id for p in fleet]
    assert ids[0] == "lorenz-000"
    assert ids[-1] == "lorenz-019"
    assert all(PLANT_ID_PATTERN.fullmatch(i) for i in ids)
    truth = get_system("lorenz").physical
    sigmas = np.array([p.physical["sigma"] for p in fleet])
    assert len(set(sigmas)) == 20
    assert np.all(np.abs(sigmas / truth["sigma"] - 1) <= 0.2)
    assert sigmas.std() > 0.02 * truth["sigma"]
    for plant in fleet:
        np.testing.assert_array_equal(plant.theta, plant.system.theta_from_physical(plant.physical))
        np.testing.assert_array_equal(plant.trajectory.theta[-1], plant.theta)
        assert plant.theta_after is None
        assert plant.t_change is None
    # Different plants, different noise: not the same measurement sequence.
    assert not np.array_equal(fleet[0].trajectory.y - fleet[0].trajectory.x,
                              fleet[1].trajectory.y - fleet[1].trajectory.x)


def test_fleet_is_reproducible_and_plant_i_does_not_depend_on_count() -> None:
    a = simulated_fleet("van_der_pol", 3, seed=5, duration_s=0.2)
    b = simulated_fleet("van_der_pol", 5, seed=5, duration_s=0.2)
    c = simulated_fleet("van_der_pol", 3, seed=6, duration_s=0.2)
    assert a[2].plant_id == "van-der-pol-002"
    assert a[2].physical == b[2].physical
    np.testing.assert_array_equal(a[2].trajectory.y, b[2].trajectory.y)
    assert a[0].physical != c[0].physical


def test_spread_zero_noise_and_duration() -> None:
    (plant,) = simulated_fleet("lotka_volterra", 1, seed=1, spread=0.0, noise_std=0.05,
                               duration_s=1.0, id_prefix="lv.site_a")
    assert plant.plant_id == "lv.site_a-000"
    assert plant.physical == get_system("lotka_volterra").physical
    assert plant.n_samples == 100
    assert plant.duration_s == pytest.approx(1.0)
    noise = plant.trajectory.y - plant.trajectory.x
    assert 0.03 < noise.std() < 0.07


def test_maglev_mass_and_gravity_are_not_drawn() -> None:
    for plant in simulated_fleet("maglev", 3, seed=2, spread=0.3, duration_s=0.05):
        assert plant.physical["m"] == 0.1
        assert plant.physical["g"] == 9.8
        assert plant.physical["R"] != 6.0


def test_drifting_msd_default_change_is_k_times_40_over_84() -> None:
    (exact,) = simulated_fleet("drifting_msd", 1, seed=0, spread=0.0)
    assert exact.physical_after is not None
    assert exact.physical_after["k"] == pytest.approx(40.0)
    assert exact.t_change == 2.5
    for plant in simulated_fleet("drifting_msd", 3, seed=4):
        assert plant.physical_after is not None
        assert plant.physical_after["k"] == pytest.approx(plant.physical["k"] * 40 / 84)
        assert plant.physical_after["c"] == plant.physical["c"]
        traj = plant.trajectory
        k = int(np.searchsorted(traj.t, 2.5))
        assert plant.theta_after is not None
        np.testing.assert_array_equal(traj.theta[k - 1], plant.theta)
        np.testing.assert_array_equal(traj.theta[k], plant.theta_after)


def test_drift_scenario_on_any_system() -> None:
    drift = DriftScenario(t_change=1.0, physical_after={"rho": 35.0})
    (plant,) = simulated_fleet("lorenz", 1, seed=0, drift=drift, duration_s=2.0)
    assert plant.physical_after is not None
    assert plant.physical_after["rho"] == 35.0
    assert plant.spec().lambda_theta == DRIFT_LAMBDA_THETA
    assert plant.theta_after is not None
    assert plant.system.physical_from_theta(plant.theta_after)["rho"] == pytest.approx(35.0)
    np.testing.assert_array_equal(plant.trajectory.theta[-1], plant.theta_after)


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"system": "nope", "count": 1}, "name"),
        ({"system": "lorenz", "count": 0}, "count"),
        ({"system": "lorenz", "count": 1.5}, "count"),
        ({"system": "lorenz", "count": 1, "spread": 1.0}, "spread"),
        ({"system": "lorenz", "count": 1, "spread": -0.1}, "spread"),
        ({"system": "lorenz", "count": 1, "noise_std": float("nan")}, "noise_std"),
        ({"system": "lorenz", "count": 1, "duration_s": 0.0}, "duration_s"),
        ({"system": "lorenz", "count": 1, "id_prefix": "a/b"}, "plant_id"),
        ({"system": "lorenz", "count": 1, "seed": -1}, "seed"),
        ({"system": "drifting_msd", "count": 1, "duration_s": 2.0}, "drift.t_change"),
        ({"system": "lorenz", "count": 1,
          "drift": DriftScenario(t_change=1.0, relative={"mass": 2.0})}, "relative['mass']"),
        ({"system": "maglev", "count": 1,
          "drift": DriftScenario(t_change=0.5, relative={"m": 2.0})}, "relative['m']"),
    ],
)
def test_bad_fleet_arguments(kwargs: dict[str, object], argument: str) -> None:
    kwargs = {"seed": 0, **kwargs}
    with pytest.raises(InvalidArgumentError) as info:
        simulated_fleet(**kwargs)  # type: ignore[arg-type]
    assert info.value.argument == argument


def test_bad_drift_scenarios() -> None:
    with pytest.raises(InvalidArgumentError):
        DriftScenario(t_change=1.0)
    with pytest.raises(InvalidArgumentError):
        DriftScenario(t_change=1.0, physical_after={"k": 1.0}, relative={"k": 1.0})
    with pytest.raises(InvalidArgumentError):
        DriftScenario(t_change=0.0, relative={"k": 1.0})
    with pytest.raises(InvalidArgumentError):
        DriftScenario(t_change=1.0, relative={"k": float("inf")})


# --- chunks and the schedule ---------------------------------------------------------------------


def test_chunks_cover_the_trajectory_once_in_order() -> None:
    (plant,) = simulated_fleet("dc_motor", 1, seed=0, duration_s=0.0105)  # 105 samples, m = 1
    chunks = list(plant.chunks(25))
    assert [len(c.seq) for c in chunks] == [25, 25, 25, 25, 5]
    np.testing.assert_array_equal(np.concatenate([c.seq for c in chunks]), np.arange(105))
    np.testing.assert_array_equal(np.concatenate([c.y for c in chunks]), plant.trajectory.y)
    assert all(c.u is not None and c.u.shape == (len(c.seq), 1) for c in chunks)
    (autonomous,) = simulated_fleet("lorenz", 1, seed=0, duration_s=0.01)
    assert all(c.u is None for c in autonomous.chunks(4))
    with pytest.raises(InvalidArgumentError):
        list(plant.chunks(0))
    with pytest.raises(InvalidArgumentError):
        list(plant.chunks(5000))


def test_schedule_interleaves_plants_of_different_rates_by_plant_time() -> None:
    slow = simulated_fleet("lotka_volterra", 1, seed=0, duration_s=0.5)  # dt 10 ms, 50 samples
    fast = simulated_fleet("lorenz", 2, seed=0, duration_s=0.1)  # dt 1 ms, 100 samples
    plants = slow + fast
    schedule = list(stream_schedule(plants, batch=10, speed=1.0))
    dues = [s.due_s for s in schedule]
    assert dues == sorted(dues)
    assert len(schedule) == 5 + 10 + 10
    # A chunk is due when its last sample exists.
    for item in schedule:
        assert item.due_s == pytest.approx(float(item.chunk.t[-1]))
    # Per plant, chunks come in seq order and cover every sample.
    for index, plant in enumerate(plants):
        seqs = np.concatenate([s.chunk.seq for s in schedule if s.plant == index])
        np.testing.assert_array_equal(seqs, np.arange(plant.n_samples))
    # Twice the speed halves every offset; as fast as possible keeps the order at offset 0.
    double = list(stream_schedule(plants, batch=10, speed=2.0))
    assert [d.due_s for d in double] == pytest.approx([s.due_s / 2 for s in schedule])
    flat = list(stream_schedule(plants, batch=10, speed=None))
    assert all(f.due_s == 0.0 for f in flat)
    assert [f.plant for f in flat] == [s.plant for s in schedule]
    with pytest.raises(InvalidArgumentError):
        list(stream_schedule(plants, batch=10, speed=0.0))


# --- the streamer --------------------------------------------------------------------------------


@dataclass
class FakePublisher:
    calls: list[tuple[str, np.ndarray, np.ndarray | None, np.ndarray | None]] = field(
        default_factory=list)

    def publish_batch(self, plant_id: str, y: np.ndarray, u: np.ndarray | None = None,
                      t: np.ndarray | None = None) -> None:
        self.calls.append((plant_id, y, u, t))


class FakeClock:
    """Time advances only when the streamer sleeps (plus `cost` per publish)."""

    def __init__(self) -> None:
        self.now = 100.0
        self.slept: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0
        self.slept.append(seconds)
        self.now += seconds


def test_realtime_run_sleeps_until_each_chunk_is_due() -> None:
    plants = simulated_fleet("maglev", 3, seed=0, duration_s=0.01)  # 100 samples at 0.1 ms
    fake, publisher = FakeClock(), FakePublisher()
    progress: list[tuple[int, int]] = []
    report = Streamer(plants, batch=20).run(
        publisher, realtime=True, clock=fake.clock, sleep=fake.sleep,
        progress=lambda done, total: progress.append((done, total)))
    assert report.completed
    assert report.samples == report.total_samples == 300
    assert report.messages == 15 == len(publisher.calls)
    # The stream ends when the last chunk is due: its last sample at t = 99 · dt.
    assert report.elapsed_s == pytest.approx(99 * 1e-4)
    assert report.late_s < 1e-9  # never behind (only rounding of the fake clock)
    assert progress[-1] == (300, 300)
    assert len(progress) == 15
    for plant in plants:
        sent = [c for c in publisher.calls if c[0] == plant.plant_id]
        np.testing.assert_array_equal(np.concatenate([c[1] for c in sent]), plant.trajectory.y)
        assert all(c[2] is not None and c[3] is not None for c in sent)


def test_fast_run_never_sleeps_and_stop_after_bounds_it() -> None:
    plants = simulated_fleet("lorenz", 2, seed=0, duration_s=0.2)
    fake, publisher = FakeClock(), FakePublisher()

    class Slow(FakePublisher):
        def publish_batch(self, plant_id: str, y: np.ndarray, u: np.ndarray | None = None,
                          t: np.ndarray | None = None) -> None:
            super().publish_batch(plant_id, y, u, t)
            fake.now += 0.01  # each publish costs 10 ms of the fake clock

    report = Streamer(plants, batch=10).run(publisher, realtime=False, clock=fake.clock,
                                            sleep=fake.sleep)
    assert report.completed
    assert report.samples == 400
    assert fake.slept == []
    slow = Slow()
    stopped = Streamer(plants, batch=10).run(slow, realtime=False, clock=fake.clock,
                                             sleep=fake.sleep, stop_after_s=0.05)
    assert not stopped.completed
    assert stopped.messages == 5
    assert stopped.samples == 50
    assert stopped.elapsed_s == pytest.approx(0.05)
    assert stopped.samples_per_s == pytest.approx(1000.0)


def test_realtime_stop_after_does_not_wait_for_a_later_chunk() -> None:
    plants = simulated_fleet("lotka_volterra", 1, seed=0)  # 20 s of plant time
    fake, publisher = FakeClock(), FakePublisher()
    report = Streamer(plants, batch=100).run(publisher, realtime=True, clock=fake.clock,
                                             sleep=fake.sleep, stop_after_s=5.0)
    assert not report.completed
    assert report.messages == 5  # chunks due at 0.99, 1.99, …, 4.99 s
    assert report.elapsed_s <= 5.0


def test_streamer_refuses_bad_arguments() -> None:
    plants = simulated_fleet("lorenz", 1, seed=0, duration_s=0.01)
    with pytest.raises(InvalidArgumentError):
        Streamer([])
    with pytest.raises(InvalidArgumentError):
        Streamer(plants + plants)
    with pytest.raises(InvalidArgumentError):
        Streamer(plants, batch=0)
    with pytest.raises(InvalidArgumentError):
        Streamer(plants, speed=-1.0)
    with pytest.raises(InvalidArgumentError):
        Streamer(plants).run(FakePublisher(), realtime=True, stop_after_s=float("nan"))
