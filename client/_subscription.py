"""Subscriptions to what the service publishes (params, alerts, errors).

The Zenoh callback only enqueues the raw bytes (the zenoh-python rule: no work and no Zenoh
calls in callbacks). Decoding happens on the consumer's side: in the caller's thread when the
subscription is iterated, or in one dispatcher thread per subscription when it was given a
callback — so a user's callback may take its time and may call the client (e.g. `model()`)
without stalling Zenoh's network threads.

A message that does not decode as the expected type (a forged or foreign put on a wynda key) is
skipped and counted in `invalid`; when the queue is full the newest message is dropped and
counted in `dropped`.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

from client._transport import Handle, RawMessage, Transport
from schemas import codec
from schemas.errors import SchemaError
from schemas.messages import Message

__all__ = ["Subscription"]

log = logging.getLogger("wynda.client")

M = TypeVar("M", bound=Message)

_CLOSED = None  # the queue sentinel that wakes a blocked consumer at close


class Subscription(Generic[M]):
    """A live subscription to messages of type `M` on a key expression.

    Iterate it (``for update in sub:``) or give a callback to
    `WyndaClient.subscribe_params` / `subscribe_alerts`; close it (or use it as a context
    manager) to undeclare. Iteration ends when the subscription or its client is closed.

    Attributes:
        key: the Zenoh key expression subscribed to.
        received: messages decoded and delivered.
        invalid: messages skipped because they did not decode as `M`.
        dropped: messages dropped because the queue was full (`maxsize`).
    """

    def __init__(self, transport: Transport, key: str, type_: type[M],
                 callback: Callable[[M], None] | None, maxsize: int) -> None:
        self.key = key
        self.received = 0
        self.invalid = 0
        self.dropped = 0
        self._type = type_
        self._queue: queue.Queue[RawMessage | None] = queue.Queue(maxsize)
        self._closed = threading.Event()
        self._callback = callback
        self._thread: threading.Thread | None = None
        self._handle: Handle | None = transport.subscribe(key, self._enqueue)
        if callback is not None:  # after the subscribe: a failed one leaves no thread
            self._thread = threading.Thread(target=self._dispatch, name=f"wynda-sub {key}",
                                            daemon=True)
            self._thread.start()

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def _enqueue(self, message: RawMessage) -> None:
        try:
            self._queue.put_nowait(message)
        except queue.Full:
            self.dropped += 1

    def _decode(self, raw: RawMessage) -> M | None:
        try:
            message = codec.decode(raw.payload, raw.encoding, self._type)
        except SchemaError as exc:
            self.invalid += 1
            log.warning("skipped a message on %s that is not a %s: %s", raw.key,
                        self._type.__name__, exc)
            return None
        self.received += 1
        return message

    def recv(self, timeout: float | None = None) -> M | None:
        """The next message, or None when `timeout` seconds pass or the subscription closes.

        Only for a subscription without a callback."""
        if self._callback is not None:
            raise TypeError("this subscription delivers to its callback; recv() is for "
                            "subscriptions made without one")
        while not self._closed.is_set():
            try:
                raw = self._queue.get(timeout=timeout)
            except queue.Empty:
                return None
            if raw is _CLOSED:
                return None
            message = self._decode(raw)
            if message is not None:
                return message
        return None

    def __iter__(self) -> Iterator[M]:
        while True:
            message = self.recv()
            if message is None:
                return
            yield message

    def _dispatch(self) -> None:
        assert self._callback is not None
        while not self._closed.is_set():
            raw = self._queue.get()
            if raw is _CLOSED:
                return
            message = self._decode(raw)
            if message is None:
                continue
            try:
                self._callback(message)
            except Exception:  # a user's bug must not end the subscription
                log.exception("a %s callback on %s raised", self._type.__name__, self.key)

    def close(self) -> None:
        """Undeclare; a consumer blocked in `recv` or iteration returns. Idempotent."""
        if self._closed.is_set():
            return
        self._closed.set()
        handle, self._handle = self._handle, None
        if handle is not None:
            handle.undeclare()
        # Wake a blocked consumer even when the queue is full.
        while True:
            try:
                self._queue.put_nowait(_CLOSED)
                break
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._queue.get_nowait()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)

    def __enter__(self) -> Subscription[M]:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
