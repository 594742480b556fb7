"""The client's transport seam: the handful of Zenoh operations `WyndaClient` needs.

`WyndaClient` speaks only to the `Transport` protocol below, so the logic above it (sequence
numbers, validation, error mapping, subscriptions) can be unit-tested with an in-memory
transport, and `ZenohTransport` is the one place that touches zenoh-python.

Why an AdvancedPublisher per plant: it keeps the last `cache_size` messages and announces its
sequence numbers (miss detection, heartbeats), so that an advanced subscriber that missed some
— a service that restarted, a congested link — can fetch them from the device's cache
(PROTOCOL.md "Publisher QoS"; the service side of that recovery is the reliability issue's).
Samples are put with `CongestionControl.BLOCK`: the default drops 40–50 % of a burst on
loopback.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import zenoh
import zenoh.ext as zenoh_ext

from client._errors import ServiceUnavailableError
from schemas.errors import InvalidArgumentError

__all__ = ["Handle", "RawMessage", "RawReply", "SamplePublisher", "Transport", "ZenohTransport",
           "client_config"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True, slots=True)
class RawMessage:
    """A received put: its key, payload bytes and encoding string."""

    key: str
    payload: bytes
    encoding: str


@dataclass(frozen=True, slots=True)
class RawReply:
    """One reply of a get; ``ok`` is False for a reply_err (or a timeout report)."""

    key: str
    payload: bytes
    encoding: str
    ok: bool


class Handle(Protocol):
    """Something declared that can be undeclared."""

    def undeclare(self) -> None: ...


class SamplePublisher(Protocol):
    def put(self, payload: bytes) -> None: ...

    def undeclare(self) -> None: ...


class Transport(Protocol):
    """What the client needs from the network."""

    def publisher(self, key: str, encoding: str, cache_size: int) -> SamplePublisher: ...

    def get(self, selector: str, payload: bytes | None, encoding: str, timeout: float
            ) -> list[RawReply]: ...

    def subscribe(self, key: str, callback: Callable[[RawMessage], None]) -> Handle: ...

    def live_tokens(self, key: str, timeout: float) -> list[str]: ...

    def close(self) -> None: ...


def client_config(connect: str | Sequence[str] | None = DEFAULT_ENDPOINT,
                  zenoh_config: str | Path | zenoh.Config | None = None) -> zenoh.Config:
    """The Zenoh config of a client session.

    With `zenoh_config` (a path or a `zenoh.Config`, which is then modified) that config is
    used, its ``connect/endpoints`` replaced by `connect` if given. Otherwise: client mode,
    multicast scouting off (so a client never talks to anything it was not pointed at),
    connecting to `connect`.

    Raises:
        InvalidArgumentError: a missing or malformed config file, or a malformed endpoint.
    """
    try:
        return _client_config(connect, zenoh_config)
    except zenoh.ZError as exc:
        raise InvalidArgumentError("connect" if zenoh_config is None else "zenoh_config",
                                   "a valid Zenoh endpoint and configuration",
                                   str(exc).split(" at ", 1)[0][:200]) from None


def _client_config(connect: str | Sequence[str] | None,
                   zenoh_config: str | Path | zenoh.Config | None) -> zenoh.Config:
    if isinstance(connect, str):
        connect = [connect]
    if zenoh_config is not None:
        if isinstance(zenoh_config, zenoh.Config):
            config = zenoh_config
        else:
            path = Path(zenoh_config)
            if not path.is_file():
                raise InvalidArgumentError("zenoh_config", "a Zenoh config file",
                                           f"{str(path)!r} (no such file)")
            config = zenoh.Config.from_file(str(path))
        if connect:
            config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        return config
    if not connect:
        raise InvalidArgumentError("connect", "at least one endpoint such as "
                                   f"{DEFAULT_ENDPOINT!r}, or a zenoh_config", repr(connect))
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


class _AdvancedPublisher:
    def __init__(self, publisher: Any) -> None:
        self._publisher = publisher

    def put(self, payload: bytes) -> None:
        self._publisher.put(payload)

    def undeclare(self) -> None:
        self._publisher.undeclare()


class ZenohTransport:
    """`Transport` over one zenoh-python session (opened here, closed by `close`)."""

    def __init__(self, config: zenoh.Config) -> None:
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as exc:  # nothing listens there, a bad config value
            raise ServiceUnavailableError(f"cannot open a Zenoh session: {exc}") from None

    @property
    def session(self) -> zenoh.Session:
        """The underlying Zenoh session (for advanced use; the client owns its lifecycle)."""
        return self._session

    def publisher(self, key: str, encoding: str, cache_size: int) -> SamplePublisher:
        miss = zenoh_ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=1.0)
        return _AdvancedPublisher(zenoh_ext.declare_advanced_publisher(
            self._session, key, encoding=zenoh.Encoding(encoding),
            congestion_control=zenoh.CongestionControl.BLOCK,
            cache=zenoh_ext.CacheConfig(cache_size) if cache_size > 0 else None,
            sample_miss_detection=miss, publisher_detection=True,
        ))

    def get(self, selector: str, payload: bytes | None, encoding: str, timeout: float
            ) -> list[RawReply]:
        kwargs: dict[str, Any] = {"timeout": timeout}
        if payload is not None:
            kwargs.update(payload=payload, encoding=zenoh.Encoding(encoding))
        replies = []
        for reply in self._session.get(selector, **kwargs):
            if reply.ok is not None:
                sample = reply.ok
                replies.append(RawReply(str(sample.key_expr), sample.payload.to_bytes(),
                                        str(sample.encoding), True))
            elif reply.err is not None:
                err = reply.err
                replies.append(RawReply("", err.payload.to_bytes(), str(err.encoding), False))
        return replies

    def subscribe(self, key: str, callback: Callable[[RawMessage], None]) -> Handle:
        def on_sample(sample: zenoh.Sample) -> None:
            callback(RawMessage(str(sample.key_expr), sample.payload.to_bytes(),
                                str(sample.encoding)))

        subscriber: Handle = self._session.declare_subscriber(key, on_sample)
        return subscriber

    def live_tokens(self, key: str, timeout: float) -> list[str]:
        return [str(reply.ok.key_expr) for reply in
                self._session.liveliness().get(key, timeout=timeout) if reply.ok is not None]

    def close(self) -> None:
        self._session.close()  # type: ignore[no-untyped-call]
