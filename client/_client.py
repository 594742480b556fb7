"""`WyndaClient`: register plants, stream their samples, read what the service learned.

    with WyndaClient("tcp/127.0.0.1:7447") as client:
        client.register("motor-1", spec)            # → ModelSnapshot
        client.publish("motor-1", y, u)             # seq assigned per plant, t = seq·dt
        print(client.model("motor-1").theta)

Sequence numbers: the client numbers each plant's samples itself, continuing from the last seq
the service applied (read from the register reply, or from the model for a plant registered
elsewhere), so a device that restarts and registers again carries on without duplicates.

Validation: a sample is checked against the plant's spec (shapes, finite values, the plant id)
*before* it is sent; a refused sample raises `InvalidArgumentError` and consumes no seq.
Refusals by the service come back as `RemoteError` subclasses carrying its ErrorReport.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final, TypeVar

import numpy as np
import numpy.typing as npt
import zenoh
from pydantic import ValidationError

from client._errors import ClientClosedError, ServiceUnavailableError, remote_error
from client._subscription import Subscription
from client._transport import (
    DEFAULT_ENDPOINT,
    RawReply,
    SamplePublisher,
    Transport,
    ZenohTransport,
    client_config,
)
from schemas import codec, keys, limits
from schemas.codec import Format
from schemas.errors import InvalidArgumentError, SchemaError
from schemas.keys import PlantTopic
from schemas.messages import (
    ControlReply,
    DriftAlert,
    ErrorReport,
    Message,
    ModelSnapshot,
    ParamUpdate,
    PlantSpec,
    Sample,
    SampleBatch,
    ServiceStats,
)

__all__ = ["WyndaClient"]

log = logging.getLogger("wynda.client")

M = TypeVar("M", bound=Message)

DEFAULT_CACHE_SIZE: Final = 1_000
"""Messages (puts: a Sample or a whole SampleBatch) each plant's publisher keeps for recovery:
10 s of 100 Hz single samples, or of 1 kHz in batches of 10. A cache holds whole payloads, so
its memory is cache_size × message size per plant."""


@dataclass(slots=True)
class _Plant:
    spec: PlantSpec
    next_seq: int
    publisher: SamplePublisher | None = None


class WyndaClient:
    """A connection to wynda services through Zenoh (sync; a context manager).

    Args:
        connect: endpoint(s) of the Zenoh router to join — the service's own listener
            (default ``tcp/127.0.0.1:7447``) or zenohd routers.
        zenoh_config: a Zenoh config file or `zenoh.Config` to use instead of the defaults
            (client mode, multicast scouting off); `connect`, when given, replaces its
            ``connect/endpoints``.
        timeout: seconds a request (register, model, control, stats) waits for the service.
        format: the encoding of what this client sends (``"msgpack"`` or ``"json"``); the
            service answers and publishes a plant's messages in the format it registered with.
        cache_size: messages each plant's AdvancedPublisher keeps for recovery by an
            advanced subscriber (0: no cache); see `DEFAULT_CACHE_SIZE`.
        transport: a `Transport` to use instead of opening a Zenoh session (tests).

    A closed client cannot be reused: every method then raises `ClientClosedError`.
    """

    def __init__(self, connect: str | Sequence[str] | None = DEFAULT_ENDPOINT, *,
                 zenoh_config: str | Path | zenoh.Config | None = None,
                 timeout: float = 5.0, format: Format = "msgpack",
                 cache_size: int = DEFAULT_CACHE_SIZE,
                 transport: Transport | None = None) -> None:
        if not (isinstance(timeout, int | float) and 0 < timeout < 3600):
            raise InvalidArgumentError("timeout", "seconds in (0, 3600)", repr(timeout))
        if format not in ("msgpack", "json"):
            raise InvalidArgumentError("format", "'msgpack' or 'json'", repr(format))
        if not (isinstance(cache_size, int) and 0 <= cache_size <= 10_000_000):
            raise InvalidArgumentError("cache_size", "an integer in [0, 10000000]",
                                       repr(cache_size))
        self.timeout = float(timeout)
        self.format: Format = format
        self.cache_size = cache_size
        self._encoding = codec.encoding_for(format)
        self._transport: Transport = transport if transport is not None else ZenohTransport(
            client_config(connect, zenoh_config))
        self._plants: dict[str, _Plant] = {}
        self._subscriptions: list[Subscription[ParamUpdate] | Subscription[DriftAlert]
                                  | Subscription[ErrorReport]] = []
        self._lock = threading.Lock()
        self._closed = False

    # --- lifecycle ------------------------------------------------------------------------

    def __enter__(self) -> WyndaClient:
        self._check_open()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Undeclare every publisher and subscription and close the session. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            plants, self._plants = self._plants, {}
            subscriptions, self._subscriptions = self._subscriptions, []
        for sub in subscriptions:
            sub.close()
        for plant in plants.values():
            if plant.publisher is not None:
                plant.publisher.undeclare()
        self._transport.close()

    def _check_open(self) -> None:
        if self._closed:
            raise ClientClosedError("this WyndaClient is closed; open a new one")

    # --- requests -------------------------------------------------------------------------

    def _request(self, selector: str, payload: bytes | None = None) -> list[RawReply]:
        self._check_open()
        return self._transport.get(selector, payload, self._encoding, self.timeout)

    def _decode_reply(self, reply: RawReply, type_: type[M], what: str) -> M:
        """The reply as `type_`, or the typed error of a reply_err."""
        if not reply.ok:
            try:
                report = codec.decode(reply.payload, reply.encoding, ErrorReport)
            except SchemaError:  # Zenoh's own error reply (a timeout, no route)
                text = reply.payload[:200].decode("utf-8", "replace")
                raise ServiceUnavailableError(f"{what}: {text}") from None
            raise remote_error(report)
        try:
            return codec.decode(reply.payload, reply.encoding, type_)
        except SchemaError as exc:
            raise ServiceUnavailableError(
                f"{what}: the reply is not a {type_.__name__} ({exc})") from exc

    def _one(self, selector: str, type_: type[M], what: str, payload: bytes | None = None
             ) -> M:
        replies = self._request(selector, payload)
        if not replies:
            raise ServiceUnavailableError(
                f"{what}: no wynda service answered within {self.timeout:g} s")
        # Several services may answer (a replica): an answer wins over refusals.
        for reply in replies:
            if reply.ok:
                return self._decode_reply(reply, type_, what)
        return self._decode_reply(replies[0], type_, what)

    def register(self, plant_id: str, spec: PlantSpec, *, replace: bool = False
                 ) -> ModelSnapshot:
        """Register `plant_id` with `spec`; returns the plant's ModelSnapshot.

        Registering the same spec again is a no-op that keeps the plant's state (and this
        client continues its seq); a different spec raises `SpecConflictError` unless
        `replace` (a new epoch: the observer restarts from the spec).
        """
        if not isinstance(spec, PlantSpec):
            raise InvalidArgumentError("spec", "a schemas.messages.PlantSpec",
                                       type(spec).__name__)
        key = keys.plant_key(plant_id, PlantTopic.REGISTER)
        selector = key + ("?replace=true" if replace else "")
        snapshot = self._one(selector, ModelSnapshot, f"register {plant_id}",
                             codec.encode(spec, self.format))
        # Keep the caller's spec when the service echoes it: a fleet registered with one
        # spec object then shares it, instead of holding a decoded copy (~4 kB) per plant.
        self._remember(plant_id, snapshot, spec if snapshot.spec == spec else None)
        log.debug("registered %s (epoch %d)", plant_id, snapshot.epoch)
        return snapshot

    def _remember(self, plant_id: str, snapshot: ModelSnapshot,
                  spec: PlantSpec | None = None) -> _Plant:
        next_seq = 0 if snapshot.last_seq is None else snapshot.last_seq + 1
        spec = snapshot.spec if spec is None else spec
        with self._lock:
            self._check_open()
            plant = self._plants.get(plant_id)
            if plant is None:
                plant = self._plants[plant_id] = _Plant(spec, next_seq)
            else:
                plant.spec = spec
                plant.next_seq = max(plant.next_seq, next_seq)
        return plant

    def model(self, plant_id: str) -> ModelSnapshot:
        """The plant's current model (θ̂, σθ, x̂, equations, counters, recent alerts).

        Raises:
            UnknownPlantError: no such plant is registered.
        """
        return self._one(keys.plant_key(plant_id, PlantTopic.MODEL), ModelSnapshot,
                         f"model {plant_id}")

    def models(self, pattern: str = "*") -> dict[str, ModelSnapshot]:
        """Every plant whose id matches `pattern` (``*``, an id, or e.g. ``motor-*``), by id."""
        found: dict[str, ModelSnapshot] = {}
        for reply in self._request(keys.plant_wildcard(PlantTopic.MODEL, pattern)):
            snapshot = self._decode_reply(reply, ModelSnapshot, f"models {pattern}")
            found[snapshot.plant_id] = snapshot
        return dict(sorted(found.items()))

    def _control(self, plant_id: str, verb: str) -> ControlReply:
        return self._one(keys.control_key(plant_id, verb), ControlReply,
                         f"{verb} {plant_id}")

    def reset(self, plant_id: str) -> ControlReply:
        """Restart the plant's observer from its spec (a new epoch; seq numbering goes on)."""
        return self._control(plant_id, "reset")

    def unregister(self, plant_id: str) -> ControlReply:
        """Forget the plant on the service; this client stops publishing for it."""
        reply = self._control(plant_id, "unregister")
        with self._lock:  # no publish of this plant is under way while we hold it
            plant = self._plants.pop(plant_id, None)
            if plant is not None and plant.publisher is not None:
                plant.publisher.undeclare()
                plant.publisher = None
        return reply

    def stats(self) -> list[ServiceStats]:
        """ServiceStats of every wynda service reachable (one per service), by zid."""
        found = [self._decode_reply(reply, ServiceStats, "stats")
                 for reply in self._request(keys.service_wildcard())]
        return sorted(found, key=lambda stats: stats.zid)

    def services(self) -> list[str]:
        """The Zenoh ids of the wynda services alive now (their liveliness tokens)."""
        self._check_open()
        prefix = keys.liveliness_key("0")[:-1]
        return sorted(key.removeprefix(prefix)
                      for key in self._transport.live_tokens(prefix + "*", self.timeout))

    def wait_for_service(self, timeout: float = 30.0) -> str:
        """Block until a wynda service is alive and answering; returns its zid."""
        deadline = time.monotonic() + timeout
        while True:
            live = self.services()
            if live:
                try:
                    if self.stats():
                        return live[0]
                except ServiceUnavailableError:
                    pass
            if time.monotonic() > deadline:
                raise ServiceUnavailableError(f"no wynda service came up within {timeout:g} s")
            time.sleep(0.05)

    # --- publishing -----------------------------------------------------------------------

    def _plant(self, plant_id: str) -> _Plant:
        with self._lock:
            self._check_open()
            plant = self._plants.get(plant_id)
        if plant is None:  # registered elsewhere: learn its spec and last seq
            plant = self._remember(plant_id, self.model(plant_id))
        return plant

    def _publisher(self, plant_id: str, plant: _Plant) -> SamplePublisher:
        if plant.publisher is None:
            plant.publisher = self._transport.publisher(
                keys.plant_key(plant_id, PlantTopic.SAMPLE), self._encoding, self.cache_size)
        return plant.publisher

    def publish(self, plant_id: str, y: npt.ArrayLike, u: npt.ArrayLike | None = None,
                psi: npt.ArrayLike | None = None, t: float | None = None) -> int:
        """Publish one sample of `plant_id`; returns the seq it was given.

        `y` is the (n,) measurement, `u` the (m,) input (required when the plant's library has
        inputs), `psi` the (n, p) regressor (only for a plant without a library), `t` the plant
        clock in seconds (default ``seq · dt``).

        Raises:
            InvalidArgumentError: the sample does not fit the plant's spec; nothing was sent.
            UnknownPlantError: the plant is not registered.
        """
        plant = self._plant(plant_id)
        with self._lock:
            self._check_open()
            seq = plant.next_seq
            sample = _sample(plant.spec, seq, t, y, u, psi)
            payload = codec.encode(sample, self.format)
            self._publisher(plant_id, plant).put(payload)
            plant.next_seq = seq + 1
        return seq

    def publish_batch(self, plant_id: str, y: npt.ArrayLike, u: npt.ArrayLike | None = None,
                      psi: npt.ArrayLike | None = None, t: npt.ArrayLike | None = None
                      ) -> range:
        """Publish K samples of `plant_id` as SampleBatches; returns their seqs.

        `y` is (K, n), `u` (K, m), `psi` (K, n, p), `t` (K,) (default ``seq · dt``). Batches
        longer than the protocol's limit (4096) are split.
        """
        plant = self._plant(plant_id)
        Y = _matrix(y, "y")
        K = Y.shape[0]
        U = None if u is None else _matrix(u, "u", K)
        Psi = None if psi is None else _array3(psi, K)
        T = None if t is None else _vector(t, "t", K)
        with self._lock:
            self._check_open()
            first = plant.next_seq
            seqs = np.arange(first, first + K, dtype=np.int64)
            times = seqs * plant.spec.dt if T is None else T
            payloads = []
            for start in range(0, K, limits.MAX_BATCH):
                stop = min(start + limits.MAX_BATCH, K)
                batch = _batch(plant.spec, seqs[start:stop], times[start:stop], Y[start:stop],
                               None if U is None else U[start:stop],
                               None if Psi is None else Psi[start:stop])
                payloads.append(codec.encode(batch, self.format))
            publisher = self._publisher(plant_id, plant)
            for payload in payloads:
                publisher.put(payload)
            plant.next_seq = first + K
        return range(first, first + K)

    def wait_applied(self, plant_id: str, timeout: float = 30.0) -> ModelSnapshot:
        """Block until the service has applied every sample this client published for
        `plant_id` (or skipped it as a duplicate); returns the plant's model then.

        Raises:
            ServiceUnavailableError: not within `timeout` seconds (samples lost in transit,
                or a service that is behind).
        """
        target = self._plant(plant_id).next_seq - 1
        deadline = time.monotonic() + timeout
        while True:
            snapshot = self.model(plant_id)
            if target < 0 or (snapshot.last_seq is not None and snapshot.last_seq >= target):
                return snapshot
            if time.monotonic() > deadline:
                raise ServiceUnavailableError(
                    f"{plant_id}: the service applied up to seq {snapshot.last_seq}, not "
                    f"{target}, within {timeout:g} s")
            time.sleep(0.02)

    def next_seq(self, plant_id: str) -> int:
        """The seq the plant's next sample will get from this client."""
        return self._plant(plant_id).next_seq

    # --- subscriptions --------------------------------------------------------------------

    def _subscribe(self, topic: PlantTopic, pattern: str, type_: type[M],
                   callback: Callable[[M], None] | None, maxsize: int) -> Subscription[M]:
        self._check_open()
        if not (isinstance(maxsize, int) and maxsize > 0):
            raise InvalidArgumentError("maxsize", "a positive integer", repr(maxsize))
        sub = Subscription(self._transport, keys.plant_wildcard(topic, pattern), type_,
                           callback, maxsize)
        with self._lock:
            if self._closed:
                sub.close()
                self._check_open()
            self._subscriptions.append(sub)  # type: ignore[arg-type]
        return sub

    def subscribe_params(self, pattern: str = "*",
                         callback: Callable[[ParamUpdate], None] | None = None, *,
                         maxsize: int = 100_000) -> Subscription[ParamUpdate]:
        """ParamUpdates of the plants matching `pattern`: to `callback` (in a thread of the
        subscription's own) or, without one, by iterating the returned `Subscription`."""
        return self._subscribe(PlantTopic.PARAMS, pattern, ParamUpdate, callback, maxsize)

    def subscribe_alerts(self, pattern: str = "*",
                         callback: Callable[[DriftAlert], None] | None = None, *,
                         maxsize: int = 10_000) -> Subscription[DriftAlert]:
        """DriftAlerts (and their ``cleared`` follow-ups) of the plants matching `pattern`."""
        return self._subscribe(PlantTopic.ALERT, pattern, DriftAlert, callback, maxsize)

    def subscribe_errors(self, pattern: str = "*",
                         callback: Callable[[ErrorReport], None] | None = None, *,
                         maxsize: int = 10_000) -> Subscription[ErrorReport]:
        """ErrorReports the service publishes about refused samples (rate-limited)."""
        return self._subscribe(PlantTopic.ERROR, pattern, ErrorReport, callback, maxsize)


# --- building messages ----------------------------------------------------------------------


def _as_float(value: npt.ArrayLike, name: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidArgumentError(name, "an array of numbers", repr(value)[:80]) from None


def _vector(value: npt.ArrayLike, name: str, K: int) -> np.ndarray:
    array = _as_float(value, name)
    if array.shape != (K,):
        raise InvalidArgumentError(name, f"shape ({K},)", f"shape {array.shape}")
    return array


def _matrix(value: npt.ArrayLike, name: str, K: int | None = None) -> np.ndarray:
    array = _as_float(value, name)
    if array.ndim != 2 or (K is not None and array.shape[0] != K) or array.shape[0] == 0:
        want = f"({K}, ·)" if K is not None else "(K, ·) with K ≥ 1"
        raise InvalidArgumentError(name, f"a 2-D array of shape {want}", f"shape {array.shape}")
    return array


def _array3(value: npt.ArrayLike, K: int) -> np.ndarray:
    array = _as_float(value, "psi")
    if array.ndim != 3 or array.shape[0] != K:
        raise InvalidArgumentError("psi", f"a 3-D array of shape ({K}, n, p)",
                                   f"shape {array.shape}")
    return array


def _sample(spec: PlantSpec, seq: int, t: float | None, y: npt.ArrayLike,
            u: npt.ArrayLike | None, psi: npt.ArrayLike | None) -> Sample:
    try:
        sample = Sample(seq=seq, t=seq * spec.dt if t is None else t, y=_as_float(y, "y"),
                        u=None if u is None else _as_float(u, "u"),
                        psi=None if psi is None else _as_float(psi, "psi"))
    except ValueError as exc:  # pydantic's ValidationError is a ValueError
        raise _invalid(exc) from None
    spec.check_sample(sample)
    return sample


def _batch(spec: PlantSpec, seq: np.ndarray, t: np.ndarray, Y: np.ndarray,
           U: np.ndarray | None, Psi: np.ndarray | None) -> SampleBatch:
    try:
        batch = SampleBatch(seq=seq.tolist(), t=t, y=Y, u=U, psi=Psi)
    except ValueError as exc:
        raise _invalid(exc) from None
    spec.check_batch(batch)
    return batch


def _invalid(exc: ValueError) -> InvalidArgumentError:
    """A pydantic ValidationError as the SchemaError the service would have sent."""
    if isinstance(exc, ValidationError):
        return codec.schema_error(exc)
    if isinstance(exc, InvalidArgumentError):
        return exc
    return SchemaError("<sample>", "a valid sample", str(exc)[:200])
