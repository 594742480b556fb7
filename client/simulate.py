"""Simulated device fleets: N plants of a benchmark system, ready to register and stream.

Built on the pure simulators of :mod:`client.systems`. Each :class:`SimulatedPlant` is one
device: its own physical parameters (a seeded random draw around the system's truth), its own
pre-simulated, seeded trajectory, the :class:`~schemas.messages.PlantSpec` to register it with
the service, and its samples cut into batches. :func:`stream_schedule` interleaves the
batches of a fleet on a common timeline, and :class:`Streamer` publishes them through anything
with a ``publish_batch`` method (the real client, or a fake in tests), in real time or as fast
as possible.

Pure numpy: no Zenoh, no threads, no files. The only clock is the one a caller injects into
:meth:`Streamer.run`, so every rule here is testable without sleeping.

Example::

    from client.simulate import Streamer, simulated_fleet

    fleet = simulated_fleet("lorenz", 10, seed=1)
    for plant in fleet:
        client.register(plant.plant_id, plant.spec())
    report = Streamer(fleet, batch=50).run(client, realtime=True)

Why pre-simulated: a 5 s Lorenz run is 5000 Euler steps (≈ 0.1 s of CPU); doing it up front
keeps the streaming loop to slicing arrays, so pacing is limited by the publisher, not by the
simulator, and a seed fixes everything a plant will ever send.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np
import numpy.typing as npt

from client.systems import SYSTEMS, BenchmarkSystem, Trajectory, get_system
from schemas import limits
from schemas.errors import InvalidArgumentError
from schemas.keys import validate_plant_id
from schemas.messages import DriftSettings, PlantSpec, PublishSettings

__all__ = [
    "AUTHOR_LAMBDA_THETA",
    "DRIFT_LAMBDA_THETA",
    "FIXED_PARAMETERS",
    "SYSTEM_NAMES",
    "Chunk",
    "DriftScenario",
    "Publisher",
    "ScheduledChunk",
    "SimulatedPlant",
    "StreamReport",
    "Streamer",
    "simulated_fleet",
    "stream_schedule",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: λθ of the author's benchmark settings (θ memory ≈ 1000 samples).
AUTHOR_LAMBDA_THETA = 0.999
#: λθ for a plant with a drift scenario: a device expected to change forgets faster (θ memory
#: ≈ 200 samples). Besides re-converging sooner, the observer then settles before the drift
#: detector's warm-up (1000 samples) ends; at 0.999 it is still converging after 1 s, and the
#: detector reads that transient as a change on some stationary plants.
DRIFT_LAMBDA_THETA = 0.995

#: Physical parameters that are *not* drawn per plant: constants of nature or values the
#: library treats as known (maglev's mass: only c/m is identifiable, and
#: ``physical_from_theta`` assumes m = 0.1 kg; every maglev sits in the same gravity field).
FIXED_PARAMETERS: Mapping[str, frozenset[str]] = {"maglev": frozenset({"m", "g"})}


def _finite(name: str, value: object, *, low: float | None = None, low_open: bool = False,
            high: float | None = None, high_open: bool = False) -> float:
    """``value`` as a float within the given bounds, else InvalidArgumentError."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise InvalidArgumentError(name, "a finite number", repr(value))
    v = float(value)
    ok = math.isfinite(v)
    if ok and low is not None:
        ok = v > low if low_open else v >= low
    if ok and high is not None:
        ok = v < high if high_open else v <= high
    if not ok:
        lo = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
        hi = "" if high is None else f"{'<' if high_open else '<='} {high:g}"
        expected = "a finite number" + (" " + " and ".join(s for s in (lo, hi) if s)
                                        if lo or hi else "")
        raise InvalidArgumentError(name, expected, repr(value))
    return v


def _count(name: str, value: object, *, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not (
            low <= int(value) <= high):
        raise InvalidArgumentError(name, f"an integer from {low} to {high}", repr(value))
    return int(value)


# --- drift ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DriftScenario:
    """An abrupt parameter change: from ``t_change`` (seconds) on, some physical parameters
    take new values.

    Give exactly one of

    - ``physical_after``: absolute values, e.g. ``{"k": 40.0}`` (every plant of the fleet gets
      the same new value), or
    - ``relative``: multipliers of each plant's own drawn value, e.g. ``{"k": 40 / 84}`` (each
      plant drops by the same fraction: the usual way to model wear across a fleet).

    Parameters not named keep their values. The change applies at the first sample with
    ``t[k] >= t_change`` (as :func:`client.systems.drifting_msd` does).
    """

    t_change: float
    physical_after: Mapping[str, float] | None = None
    relative: Mapping[str, float] | None = None

    def __post_init__(self) -> None:
        _finite("t_change", self.t_change, low=0.0, low_open=True)
        if (self.physical_after is None) == (self.relative is None):
            raise InvalidArgumentError(
                "physical_after, relative", "exactly one of the two",
                "both" if self.physical_after is not None else "neither")
        values = self.physical_after if self.physical_after is not None else self.relative
        name = "physical_after" if self.physical_after is not None else "relative"
        assert values is not None
        if not values:
            raise InvalidArgumentError(name, "at least one parameter", "an empty mapping")
        for key, value in values.items():
            _finite(f"{name}[{key!r}]", value)
        object.__setattr__(self, name, dict(values))

    def after(self, system: BenchmarkSystem, physical: Mapping[str, float]) -> dict[str, float]:
        """The physical parameters after the change, for a plant whose own are ``physical``."""
        values = self.physical_after if self.physical_after is not None else self.relative
        name = "physical_after" if self.physical_after is not None else "relative"
        assert values is not None
        fixed = FIXED_PARAMETERS.get(system.name, frozenset())
        out = dict(physical)
        for key, value in values.items():
            if key not in physical or key in fixed:
                allowed = sorted(k for k in physical if k not in fixed)
                raise InvalidArgumentError(
                    f"{name}[{key!r}]", f"a parameter of {system.name}: {', '.join(allowed)}",
                    repr(key))
            out[key] = float(value) if self.physical_after is not None else (
                physical[key] * float(value))
        return out


def _default_drift(system: BenchmarkSystem) -> DriftScenario | None:
    """A drifting system's built-in change, as a relative one (so each plant keeps its draw):
    for ``drifting_msd``, k × 40/84 at 2.5 s."""
    if system.t_change is None or system.physical_after is None:
        return None
    relative = {k: v / system.physical[k] for k, v in system.physical_after.items()
                if v != system.physical[k]}
    if not relative:
        return None
    return DriftScenario(t_change=system.t_change, relative=relative)


# --- one plant ----------------------------------------------------------------------------------


class Chunk(NamedTuple):
    """Consecutive samples of one plant: ``seq`` (k,) int64, ``t`` (k,), ``y`` (k, n) and
    ``u`` (k, m), or None for a plant without inputs."""

    seq: IntArray
    t: FloatArray
    y: FloatArray
    u: FloatArray | None


@dataclass(frozen=True, eq=False)
class SimulatedPlant:
    """One simulated device.

    Attributes:
        plant_id: its id, one key chunk (``"lorenz-000"``).
        system_name: the benchmark's name (a key of :data:`client.systems.SYSTEMS`).
        system: the benchmark system *with this plant's parameters* (``physical``,
            ``theta_true``, and any drift as ``t_change`` / ``physical_after``), so that
            ``system.physical_from_theta`` reads this plant's estimates.
        physical: this plant's true physical parameters (before any drift).
        physical_after: after the drift, or None for a stationary plant.
        trajectory: the pre-simulated, seeded run it streams.
    """

    plant_id: str
    system_name: str
    system: BenchmarkSystem = field(repr=False)
    physical: Mapping[str, float]
    physical_after: Mapping[str, float] | None
    trajectory: Trajectory = field(repr=False)

    @property
    def dt(self) -> float:
        """The sample period in seconds."""
        return float(self.trajectory.dt)

    @property
    def n_samples(self) -> int:
        """N, the samples the plant will send."""
        return self.trajectory.n_steps

    @property
    def duration_s(self) -> float:
        """The simulated time covered, N·dt seconds."""
        return self.n_samples * self.dt

    @property
    def theta(self) -> FloatArray:
        """(p,) the true θ before any drift, in the library's order (physical units)."""
        return self.system.theta_true

    @property
    def theta_after(self) -> FloatArray | None:
        """(p,) the true θ after the drift, or None for a stationary plant."""
        return self.system.theta_after if self.physical_after is not None else None

    @property
    def t_change(self) -> float | None:
        """When the drift happens (seconds), or None."""
        return self.system.t_change if self.physical_after is not None else None

    @property
    def term_names(self) -> tuple[str, ...]:
        """The qualified θ names (``"x2':x1"``), as the service reports them."""
        return tuple(self.system.library.qualified_names)

    def spec(self, *, lambda_theta: float | None = None,
             publish: PublishSettings | None = None,
             drift: DriftSettings | None = None) -> PlantSpec:
        """The PlantSpec to register this plant with: the system's library and dt and the
        author's settings (benchmarks.md §2) in this project's units.

        The author uses λx 0.995, λθ 0.999, Rx = Rθ = I, Px0 = Pθ0 = 0.1 I with a dt-free Ψ
        (θ = dt × coefficient). Our Ψ carries dt (θ in physical units), so Pθ0 = 0.1/dt² I
        behaves the same; the service derives it from dt, and it is written out here so the
        spec says what it means. ``x0`` is left None: the service starts from the first
        measurement, as the author does with x̂0 = x(0).

        Args:
            lambda_theta: λθ; default 0.999, or 0.995 for a plant with a drift scenario
                (:data:`DRIFT_LAMBDA_THETA`: it re-converges within the run).
            publish: when the service publishes ParamUpdates; default every 20 ms of plant
                time (``every = round(0.02/dt)``: 50 points per simulated second, enough for
                smooth convergence plots) and at most 50 per second of wall time (real time
                is never limited; a flat-out stream is).
            drift: drift-detection settings; default the service's.
        """
        dt = self.dt
        lam = (DRIFT_LAMBDA_THETA if self.physical_after is not None else AUTHOR_LAMBDA_THETA
               ) if lambda_theta is None else lambda_theta
        return PlantSpec(
            library=self.system.library,
            dt=dt,
            lambda_x=0.995,
            lambda_theta=lam,
            P_x0=0.1,
            P_theta0=0.1 / dt**2,
            R_x=1.0,
            R_theta=1.0,
            publish=publish if publish is not None else PublishSettings(
                every=max(1, round(0.02 / dt)), max_rate_hz=50.0),
            drift=drift if drift is not None else DriftSettings(),
        )

    def chunks(self, batch: int) -> Iterator[Chunk]:
        """The trajectory in consecutive chunks of ``batch`` samples (the last may be shorter);
        ``seq`` counts from 0. Arrays are read-only views."""
        size = _count("batch", batch, low=1, high=limits.MAX_BATCH)
        traj = self.trajectory
        has_u = traj.u.shape[1] > 0
        seq = np.arange(traj.n_steps, dtype=np.int64)
        seq.setflags(write=False)
        for start in range(0, traj.n_steps, size):
            sl = slice(start, start + size)
            yield Chunk(seq[sl], traj.t[sl], traj.y[sl], traj.u[sl] if has_u else None)


# --- a fleet ----------------------------------------------------------------------------------


def _draw(system: BenchmarkSystem, spread: float, rng: np.random.Generator) -> dict[str, float]:
    """Each free parameter times an independent factor uniform in [1 − spread, 1 + spread].

    Uniform and multiplicative so that a parameter never changes sign (spread < 1): every
    benchmark parameter is positive, and a sign flip would make another system (a stable
    damper an unstable one)."""
    fixed = FIXED_PARAMETERS.get(system.name, frozenset())
    out: dict[str, float] = {}
    for key in sorted(system.physical):  # sorted: the draw does not depend on dict order
        value = system.physical[key]
        factor = 1.0 if key in fixed else 1.0 + spread * float(rng.uniform(-1.0, 1.0))
        out[key] = value * factor
    return out


def simulated_fleet(
    system: str,
    count: int,
    *,
    seed: int,
    spread: float = 0.1,
    noise_std: float | None = None,
    duration_s: float | None = None,
    drift: DriftScenario | None = None,
    id_prefix: str | None = None,
) -> list[SimulatedPlant]:
    """``count`` plants of the benchmark ``system``, each with its own parameters and noise.

    Args:
        system: a key of :data:`client.systems.SYSTEMS` (all eight are supported).
        count: how many plants, 1 … 100 000.
        seed: fixes everything: plant i's parameter draw and its measurement noise come from
            ``numpy.random.default_rng([seed, i])``, so plant i is the same whatever ``count``.
        spread: relative half-width of the uniform draw of each physical parameter around the
            truth, in [0, 1) (0: every plant is the benchmark). Constants
            (:data:`FIXED_PARAMETERS`) are not drawn.
        noise_std: measurement-noise std; default the system's (the author's).
        duration_s: simulated seconds per plant; default the system's horizon.
        drift: a parameter change during the run; default none, except for
            ``"drifting_msd"``, whose built-in change (k 84 → 40 N/m at 2.5 s, i.e. k × 40/84
            for every plant) is used.
        id_prefix: plant ids are ``f"{id_prefix}-{i:03d}"``; default the system's name with
            ``_`` as ``-`` (``"van-der-pol-000"``).

    Raises:
        InvalidArgumentError: an unknown system, a bad count, spread, noise, duration, drift or
            an id prefix that makes invalid plant ids.
    """
    base = get_system(system)
    n = _count("count", count, low=1, high=100_000)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InvalidArgumentError("seed", "an integer >= 0", repr(seed))
    sp = _finite("spread", spread, low=0.0, high=1.0, high_open=True)
    noise = None if noise_std is None else _finite("noise_std", noise_std, low=0.0)
    horizon = base.horizon if duration_s is None else _finite(
        "duration_s", duration_s, low=0.0, low_open=True)
    n_steps = max(1, round(horizon / base.dt))
    if n_steps > 10_000_000:
        raise InvalidArgumentError("duration_s", f"at most {10_000_000 * base.dt:g} s",
                                   repr(duration_s))
    scenario = _default_drift(base) if drift is None else drift
    if scenario is not None and not isinstance(scenario, DriftScenario):
        raise InvalidArgumentError("drift", "a DriftScenario or None", type(drift).__name__)
    if scenario is not None and scenario.t_change >= n_steps * base.dt:
        raise InvalidArgumentError(
            "drift.t_change", f"a time within the run, < {n_steps * base.dt:g} s",
            repr(scenario.t_change))
    prefix = base.name.replace("_", "-") if id_prefix is None else id_prefix
    width = max(3, len(str(n - 1)))
    ids = [validate_plant_id(f"{prefix}-{i:0{width}d}") for i in range(n)]

    plants: list[SimulatedPlant] = []
    for i, plant_id in enumerate(ids):
        rng = np.random.default_rng([int(seed), i])
        physical = _draw(base, sp, rng)
        after = None if scenario is None else scenario.after(base, physical)
        own = dataclasses.replace(
            base,
            description=f"{base.description}; plant {plant_id}",
            physical=physical,
            theta_true=base.theta_from_physical(physical),
            t_change=None if scenario is None else scenario.t_change,
            physical_after=after,
        )
        noise_seed = int(rng.integers(0, 2**63 - 1))
        traj = own.simulate(n_steps=n_steps, seed=noise_seed, noise_std=noise)
        plants.append(SimulatedPlant(
            plant_id=plant_id, system_name=base.name, system=own, physical=physical,
            physical_after=after, trajectory=traj))
    return plants


# --- pacing -----------------------------------------------------------------------------------


class ScheduledChunk(NamedTuple):
    """A chunk and when to send it: ``due_s`` seconds after the stream's start."""

    due_s: float
    plant: int
    chunk: Chunk


def stream_schedule(plants: Sequence[SimulatedPlant], *, batch: int,
                    speed: float | None = 1.0) -> Iterator[ScheduledChunk]:
    """Every chunk of every plant, interleaved on one timeline, in the order to send them.

    A chunk is due when its last sample has been taken: at ``t_last / speed`` seconds after the
    start (``speed`` 1.0: real time, each plant at its own dt; 2.0: twice as fast). With
    ``speed=None`` (as fast as possible) every offset is 0, but the order is the same: by the
    plant time of the chunk's last sample, ties by plant index, so a flat-out stream still
    interleaves the plants as real time would (no plant runs ahead of the others).

    Lazy (a heap over one chunk per plant), so a large fleet is never materialised. Pure: the
    caller owns the clock and sleeps until ``due_s``.
    """
    size = _count("batch", batch, low=1, high=limits.MAX_BATCH)
    rate = None if speed is None else _finite("speed", speed, low=0.0, low_open=True)
    for plant in plants:
        if not isinstance(plant, SimulatedPlant):
            raise InvalidArgumentError("plants", "a sequence of SimulatedPlant",
                                       f"a {type(plant).__name__}")
    iterators = [plant.chunks(size) for plant in plants]
    heap: list[tuple[float, int, Chunk]] = []
    for index, it in enumerate(iterators):
        first = next(it, None)
        if first is not None:
            heap.append((float(first.t[-1]), index, first))
    heapq.heapify(heap)
    while heap:
        t_last, index, chunk = heapq.heappop(heap)
        yield ScheduledChunk(0.0 if rate is None else t_last / rate, index, chunk)
        following = next(iterators[index], None)
        if following is not None:
            heapq.heappush(heap, (float(following.t[-1]), index, following))


# --- streaming --------------------------------------------------------------------------------


class Publisher(Protocol):
    """What :class:`Streamer` publishes through; the real client's ``publish_batch`` fits.

    The publisher assigns the sequence numbers itself (per plant, counting on from the last
    one it sent), so the chunk's own ``seq`` is not passed.
    """

    def publish_batch(self, plant_id: str, y: FloatArray, *, u: FloatArray | None = None,
                      t: FloatArray | None = None) -> object: ...


@dataclass(frozen=True)
class StreamReport:
    """What :meth:`Streamer.run` did.

    Attributes:
        samples: samples published.
        messages: ``publish_batch`` calls.
        elapsed_s: time from start to end on the injected clock.
        total_samples: samples the fleet has in all.
        completed: every sample was sent (False: stopped by ``stop_after_s``).
        late_s: the largest lateness of a send behind its due time (real time only; 0
            otherwise): how far the publisher fell behind the schedule.
    """

    samples: int
    messages: int
    elapsed_s: float
    total_samples: int
    completed: bool
    late_s: float = 0.0

    @property
    def samples_per_s(self) -> float:
        """Throughput on the injected clock (0 when no time elapsed)."""
        return self.samples / self.elapsed_s if self.elapsed_s > 0 else 0.0


class Streamer:
    """Publishes a simulated fleet's samples, chunk by chunk, in schedule order.

    Args:
        plants: the fleet (e.g. from :func:`simulated_fleet`).
        batch: samples per ``publish_batch`` call, 1 … 4096 (the SampleBatch limit).
        speed: the real-time multiplier used by ``run(realtime=True)`` (1.0: each plant at its
            own sample rate).
    """

    def __init__(self, plants: Sequence[SimulatedPlant], *, batch: int = 50,
                 speed: float = 1.0) -> None:
        self._plants = list(plants)
        if not self._plants:
            raise InvalidArgumentError("plants", "at least one SimulatedPlant", "none")
        for plant in self._plants:
            if not isinstance(plant, SimulatedPlant):
                raise InvalidArgumentError("plants", "a sequence of SimulatedPlant",
                                           f"a {type(plant).__name__}")
        ids = [p.plant_id for p in self._plants]
        if len(set(ids)) != len(ids):
            raise InvalidArgumentError("plants", "distinct plant ids", "a repeated id")
        self._batch = _count("batch", batch, low=1, high=limits.MAX_BATCH)
        self._speed = _finite("speed", speed, low=0.0, low_open=True)

    @property
    def plants(self) -> list[SimulatedPlant]:
        """The fleet, in index order."""
        return list(self._plants)

    @property
    def total_samples(self) -> int:
        """Samples of the whole fleet."""
        return sum(p.n_samples for p in self._plants)

    def run(
        self,
        publisher: Publisher,
        *,
        realtime: bool,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        progress: Callable[[int, int], None] | None = None,
        stop_after_s: float | None = None,
    ) -> StreamReport:
        """Publish every chunk once, in :func:`stream_schedule` order.

        Args:
            publisher: receives ``publish_batch(plant_id, y, u, t)``.
            realtime: sleep until each chunk is due (at ``speed``); False: as fast as the
                publisher takes them.
            clock: seconds, monotonic (injected so tests drive time).
            sleep: waits the given seconds (injected likewise).
            progress: called as ``progress(samples_sent, total_samples)`` after every message.
            stop_after_s: stop once this much time has passed on ``clock`` (a chunk due later
                than this is not waited for).

        Bounded: at most one ``publish_batch`` per chunk, and with ``stop_after_s`` at most
        that long plus one publish.
        """
        if not isinstance(realtime, bool):
            raise InvalidArgumentError("realtime", "True or False", repr(realtime))
        limit = None if stop_after_s is None else _finite("stop_after_s", stop_after_s,
                                                          low=0.0)
        total = self.total_samples
        start = float(clock())
        samples = messages = 0
        late = 0.0
        completed = True
        speed = self._speed if realtime else None
        for due, index, chunk in stream_schedule(self._plants, batch=self._batch, speed=speed):
            now = float(clock()) - start
            if limit is not None and (now >= limit or (realtime and due > limit)):
                completed = False
                break
            if realtime:
                wait = due - now
                if wait > 0:
                    sleep(wait)
                else:
                    late = max(late, -wait)
            plant = self._plants[index]
            publisher.publish_batch(plant.plant_id, chunk.y, u=chunk.u, t=chunk.t)
            samples += int(chunk.seq.shape[0])
            messages += 1
            if progress is not None:
                progress(samples, total)
        return StreamReport(samples=samples, messages=messages,
                            elapsed_s=float(clock()) - start, total_samples=total,
                            completed=completed, late_s=late)


#: Every benchmark name (re-exported for CLIs that offer ``--system``).
SYSTEM_NAMES: tuple[str, ...] = tuple(SYSTEMS)
