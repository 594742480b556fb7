"""The device processes of ``bench/soak.py``: paced Samples or SampleBatches over a plant range.

    python bench/_soak_devices.py --connect EP --lo LO --plants P --K K

One client session (multicast scouting off) that ``session.put``s (BLOCK, no declared
publishers, as the session.put mode of ``bench/service.py``) on the sample keys of plants
``LO .. LO+P-1``. The protocol is that of ``_service_roles.py`` (JSON lines, the same
``_commands``/``_wait_go``, exit on ``quit`` or EOF): it prints ``ready``; then per
``{"cmd": "run", "msg_rate": R, "seconds": S}`` it answers ``prepared``, waits for ``go``,
sends R messages/s for S seconds and answers ``done``.

Message number n (counted over all runs of the process, so that a later run continues every
plant's seq without a hole) goes to plant ``LO + n % P`` and is that plant's message
``m = n // P``: a single Sample of seq ``SEQ0 + m`` (K = 1) or a SampleBatch of seq
``SEQ0 + m K … SEQ0 + m K + K - 1`` (t = seq * DT). Pacing: the messages due by now
(``elapsed * R``) are sent round-robin; when the process falls behind it sends flat out and
reports the largest backlog, and at S seconds it stops whatever is still due.

Payloads are spliced, not encoded per message: Samples by `SampleFactory`, SampleBatches by
`BatchFactory` (one codec-encoded template per plant; the seq list and the t column, which
are the same for every plant of one round, are written once per round). Both are checked
byte for byte against ``codec.encode`` and fall back to it if the layout differs.
"""

from __future__ import annotations

import argparse
import functools
import struct
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
import zenoh
from _service_common import (
    DT,
    ENCODING,
    N_PARAMS,
    N_STATES,
    SEQ0,
    SampleFactory,
    client_config,
    emit,
    sample_key,
)
from _service_roles import _commands, _wait_go

from schemas import codec
from schemas.messages import SampleBatch

_BLOCK: Final = zenoh.CongestionControl.BLOCK
_CHUNK: Final = 256  # messages between two clock reads when behind


class BatchFactory:
    """Canonical SampleBatch payloads of K samples for plants ``0 .. plants-1``."""

    def __init__(self, plants: int, K: int, seed: int = 4) -> None:
        rng = np.random.default_rng(seed)
        self.plants, self.K = plants, K
        self._y = rng.normal(size=(plants, K, N_STATES))
        self._psi = rng.normal(scale=0.5, size=(plants, K, N_STATES, N_PARAMS))
        self._seq_struct = struct.Struct(">" + "BI" * K)
        self._parts: list[tuple[bytes, bytes, bytes]] = []
        self.spliced = True
        self._round = -1
        self._cols = (b"", b"")
        base = SEQ0
        seq_bytes, t_bytes = self._columns(base)
        for i in range(plants):
            raw = codec.encode(self._batch(i, base))
            s_at, t_at = raw.find(seq_bytes), raw.find(t_bytes)
            if s_at < 0 or t_at < s_at + len(seq_bytes) or raw.count(seq_bytes) != 1 \
                    or raw.count(t_bytes) != 1:
                self.spliced = False
                self._parts = []
                return
            self._parts.append((raw[:s_at], raw[s_at + len(seq_bytes) : t_at],
                                raw[t_at + len(t_bytes) :]))

    def _seq(self, start: int) -> list[int]:
        return list(range(start, start + self.K))

    def _batch(self, index: int, start: int) -> SampleBatch:
        seq = self._seq(start)
        return SampleBatch(seq=seq, t=np.asarray(seq, dtype=np.float64) * DT,
                           y=self._y[index], psi=self._psi[index])

    def _columns(self, start: int) -> tuple[bytes, bytes]:
        """The bytes of the seq list's items (uint32 each) and of the t column (float64 LE)."""
        seq = self._seq(start)
        items = self._seq_struct.pack(*[v for s in seq for v in (0xCE, s)])
        t = (np.asarray(seq, dtype=np.float64) * DT).astype("<f8").tobytes()
        return items, t

    def payload(self, index: int, m: int) -> bytes:
        """Message m of plant `index`: seq ``SEQ0 + m K …``."""
        start = SEQ0 + m * self.K
        if not self.spliced:
            return codec.encode(self._batch(index, start))
        if m != self._round:
            self._round, self._cols = m, self._columns(start)
        head, mid, tail = self._parts[index]
        return b"".join((head, self._cols[0], mid, self._cols[1], tail))

    def verify(self, checks: int = 100, seed: int = 5) -> None:
        if not self.spliced:
            return
        rng = np.random.default_rng(seed)
        for _ in range(checks):
            i, m = int(rng.integers(self.plants)), int(rng.integers(0, 10**6))
            if self.payload(i, m) != codec.encode(self._batch(i, SEQ0 + m * self.K)):
                self.spliced = False
                self._parts = []
                return


Sender = Callable[[bytes], object]


def _run(senders: list[Sender], make: Callable[[int, int], bytes], n0: int, msg_rate: float,
         seconds: float) -> dict[str, Any]:
    """Send messages n0, n0 + 1, … at `msg_rate` for `seconds` (see the module doc)."""
    plants = len(senders)
    sent, max_backlog = 0, 0
    per_s = [0] * (int(seconds) + 2)  # messages sent by the end of each second
    first = time.monotonic()
    end = first + seconds
    while True:
        now = time.monotonic()
        if now >= end:
            break
        due = int((now - first) * msg_rate) + 1
        max_backlog = max(max_backlog, due - sent)
        stop = min(due, sent + _CHUNK)
        while sent < stop:
            m, j = divmod(n0 + sent, plants)
            senders[j](make(j, m))
            sent += 1
        per_s[int(now - first)] = sent
        if sent >= due:
            time.sleep(0.0005)
    last = time.monotonic()
    for k in range(1, len(per_s)):  # seconds without a clock read carry the count on
        per_s[k] = max(per_s[k], per_s[k - 1])
    return {"n": sent, "first": first, "last": last,
            "rate": sent / (last - first) if last > first else 0.0,
            "max_backlog": max_backlog, "per_s": [b - a for a, b in
                                                  zip([0, *per_s[:-1]], per_s, strict=True)]}


def devices(connect: str, lo: int, plants: int, K: int) -> None:
    with zenoh.open(client_config(connect)) as session:
        senders: list[Sender] = [functools.partial(session.put, sample_key(lo + j),
                                                   encoding=ENCODING, congestion_control=_BLOCK)
                                 for j in range(plants)]
        make: Callable[[int, int], bytes]
        if K == 1:
            singles = SampleFactory(plants)
            singles.verify()
            spliced = singles.spliced

            def make(j: int, m: int) -> bytes:
                return singles.payload(j, SEQ0 + m, (SEQ0 + m) * DT)
        else:
            batches = BatchFactory(plants, K)
            batches.verify()
            spliced = batches.spliced
            make = batches.payload
        emit("ready", spliced=spliced, size=len(make(0, 0)))
        n_next = 0
        for command in _commands():
            if command["cmd"] != "run":
                emit("error", message=f"unknown command {command['cmd']!r}")
                continue
            emit("prepared")
            if not _wait_go():
                return
            done = _run(senders, make, n_next, float(command["msg_rate"]),
                        float(command["seconds"]))
            n_next += int(done["n"])
            emit("done", n_next=n_next, **done)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", required=True)
    parser.add_argument("--lo", type=int, required=True)
    parser.add_argument("--plants", type=int, required=True)
    parser.add_argument("--K", type=int, default=1, help="samples per message (1: Sample)")
    args = parser.parse_args()
    try:
        devices(args.connect, args.lo, args.plants, args.K)
    except KeyboardInterrupt:
        pass
    except Exception as exc:  # tell the orchestrator instead of hanging it
        emit("error", message=f"{type(exc).__name__}: {exc}")
        raise


if __name__ == "__main__":
    main()
