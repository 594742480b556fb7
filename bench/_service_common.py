"""Shared pieces of ``bench/service.py`` and its child processes (``_service_roles.py``).

Plant ids, the Zenoh configurations of the benchmark's routers and clients, the JSON-lines
protocol between the orchestrator and its children, and the payload factories.

Payloads are the codec's real canonical bytes. Encoding 10⁵–10⁶ Samples through
``codec.encode(Sample(...))`` costs ~18 µs each, and the latency phase needs the send time in
``t``, so `SampleFactory` encodes one template per (plant, variant) with sentinel ``seq`` and
``t`` and later splices the real values into those byte positions. Every sequence number the
benchmark uses lies in [2¹⁶, 2³²), where the codec writes ``seq`` as a 4-byte uint32, so the
template's layout holds for all of them. `SampleFactory.verify` compares spliced payloads with
``codec.encode(Sample(...))`` byte for byte; when the codec's layout ever differs, the factory
falls back to encoding every payload through the codec.
"""

from __future__ import annotations

import json
import struct
import sys
from typing import Any, Final

import numpy as np
import zenoh

from schemas import codec, keys
from schemas.messages import Sample, SampleBatch

N_STATES: Final = 2
N_PARAMS: Final = 6
DT: Final = 0.01
SEQ0: Final = 1_000_000  # first seq of every plant: inside the codec's uint32 range
SEQ_MAX: Final = 2**32 - 1
ENCODING: Final = codec.MSGPACK_ENCODING

_SENTINEL_SEQ: Final = 0x9E3779B1  # uint32, an unlikely byte pattern
_SENTINEL_T: Final = 7.0e-77 * 3.141592653589793  # an unlikely float64 pattern
_BE_DOUBLE: Final = struct.Struct(">d")
_VARIANTS: Final = 4  # templates per plant, cycled by seq, so that y and Ψ vary


def plant_id(index: int) -> str:
    """The benchmark's plant id number `index`."""
    return f"bench-{index:05d}"


def sample_key(index: int) -> str:
    return keys.plant_key(plant_id(index), "sample")


def _base_config() -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def client_config(endpoint: str) -> zenoh.Config:
    """A client session that connects to `endpoint` only."""
    config = _base_config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return config


def router_config(endpoint: str) -> zenoh.Config:
    """A router session listening on `endpoint` (the service's own topology)."""
    config = _base_config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    return config


def emit(event: str, **fields: Any) -> None:
    """One protocol line on stdout: ``{"event": ..., ...}``."""
    sys.stdout.write(json.dumps({"event": event, **fields}) + "\n")
    sys.stdout.flush()


class SampleFactory:
    """Canonical Sample payloads of plants ``0 .. plants-1`` for any (seq, t)."""

    def __init__(self, plants: int, seed: int = 1) -> None:
        rng = np.random.default_rng(seed)
        self.plants = plants
        # (plant, variant) -> the payload's bytes around the seq and t fields.
        self._y = rng.normal(size=(plants, _VARIANTS, N_STATES))
        self._psi = rng.normal(scale=0.5, size=(plants, _VARIANTS, N_STATES, N_PARAMS))
        self._parts: list[tuple[bytes, bytes, bytes]] = []
        self.spliced = True
        seq_marker = _SENTINEL_SEQ.to_bytes(4, "big")
        t_marker = _BE_DOUBLE.pack(_SENTINEL_T)
        for i in range(plants):
            for v in range(_VARIANTS):
                raw = codec.encode(self._sample(i, v, _SENTINEL_SEQ, _SENTINEL_T))
                s_at, t_at = raw.find(seq_marker), raw.find(t_marker)
                if s_at < 0 or t_at < s_at + 4 or raw.count(seq_marker) != 1 \
                        or raw.count(t_marker) != 1:
                    self.spliced = False
                    self._parts = []
                    return
                self._parts.append((raw[:s_at], raw[s_at + 4 : t_at], raw[t_at + 8 :]))

    def _sample(self, index: int, variant: int, seq: int, t: float) -> Sample:
        return Sample(seq=seq, t=t, y=self._y[index, variant], psi=self._psi[index, variant])

    def payload(self, index: int, seq: int, t: float) -> bytes:
        """The canonical bytes of Sample(seq, t, y, Ψ) of plant `index`."""
        variant = seq % _VARIANTS
        if not self.spliced:
            return codec.encode(self._sample(index, variant, seq, t))
        head, mid, tail = self._parts[index * _VARIANTS + variant]
        return b"".join((head, seq.to_bytes(4, "big"), mid, _BE_DOUBLE.pack(t), tail))

    def verify(self, checks: int = 200, seed: int = 2) -> None:
        """Spliced payloads must equal the codec's bytes; else fall back to the codec."""
        if not self.spliced:
            return
        rng = np.random.default_rng(seed)
        for _ in range(checks):
            i = int(rng.integers(self.plants))
            seq = int(rng.integers(2**16, SEQ_MAX))
            t = float(rng.uniform(0.0, 2e9))
            if self.payload(i, seq, t) != codec.encode(self._sample(i, seq % _VARIANTS, seq, t)):
                self.spliced = False
                self._parts = []
                return


def batch_payload(index: int, seq_start: int, K: int, pool: tuple[np.ndarray, np.ndarray]
                  ) -> bytes:
    """A canonical SampleBatch of K samples of plant `index`, from a pool of (y, Ψ) rows."""
    Y, Psi = pool
    offset = (index * 7 + seq_start) % (Y.shape[0] - K)
    seq = list(range(seq_start, seq_start + K))
    batch = SampleBatch(seq=seq, t=np.asarray(seq, dtype=np.float64) * DT,
                        y=Y[offset : offset + K], psi=Psi[offset : offset + K])
    return codec.encode(batch)


def batch_pool(size: int = 4096, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(size, N_STATES)),
            rng.normal(scale=0.5, size=(size, N_STATES, N_PARAMS)))
