"""Fuzzing the codec: 100 000 random, mutated and hostile payloads through every decoder.

Every payload goes through ``decode`` for all nine message types and through the three fast
paths. The only exception allowed out is SchemaError; the fast paths must agree with the model
path (``decode`` + ``PlantSpec.check_sample`` / ``check_batch``) on every verdict and, when they
accept, on every value, bit for bit. The time each payload takes is measured as a hang detector
(thread CPU time, so that a busy machine does not fail it: a hang in a pure-Python decoder burns
CPU). A seeded numpy RNG drives everything (reproducible; the seed is printed on failure).
"""

from __future__ import annotations

import gc
import json
import multiprocessing
import os
import struct
import time
import traceback
import tracemalloc
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import msgpack
import numpy as np
import pytest

from schemas import limits
from schemas.codec import (
    FastBatch,
    FastSample,
    decode,
    decode_batch_fast,
    decode_sample_fast,
    decode_samples_fast,
    encode,
    encoding_for,
)
from schemas.errors import SchemaError
from schemas.library import CandidateLibrary
from schemas.messages import (
    MESSAGE_TYPES,
    ControlReply,
    DriftAlert,
    ErrorReport,
    HealthSummary,
    Message,
    ModelSnapshot,
    ParamUpdate,
    PlantSpec,
    Sample,
    SampleBatch,
    ServiceStats,
    TermChange,
)

SEED = 20_240_613
N_PAYLOADS = int(os.environ.get("WYNDA_FUZZ_PAYLOADS", "100000"))
MAX_SECONDS_PER_PAYLOAD = 0.1  # a hang detector, not a speed test
MSGPACK = "application/msgpack"
JSON = "application/json"

LIB_U = CandidateLibrary.from_spec({"states": ["x1", "x2"], "inputs": ["u"],
                                    "equations": [["x2"], ["x1", "x2", "u"]]})
SPECS = [
    PlantSpec(n_states=2, n_params=3, dt=0.01),
    PlantSpec(n_states=2, n_params=3, n_inputs=1, dt=0.01),
    PlantSpec(library=LIB_U, dt=0.01),
    PlantSpec(library=CandidateLibrary.polynomial(3), dt=0.01),  # Lorenz: (3, 30)
]


def ext(values: Any) -> msgpack.ExtType:
    array = np.asarray(values, dtype=np.float64)
    return msgpack.ExtType(1, struct.pack(f"<B{array.ndim}I", array.ndim, *array.shape)
                           + array.astype("<f8").tobytes())


def wire(obj: Any, arrays: str) -> Any:
    if isinstance(obj, np.ndarray):
        return ext(obj) if arrays == "ext" else obj.tolist()
    if isinstance(obj, dict):
        return {k: wire(v, arrays) for k, v in obj.items() if v is not None}
    return obj


def interesting_floats(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    values = rng.normal(0.0, 10.0 ** rng.integers(-3, 4), shape)
    specials = np.array([0.0, -0.0, 5e-324, 1.7976931348623157e308, -1e-300, 1.0, 2.0**53])
    mask = rng.random(shape) < 0.1
    values[mask] = rng.choice(specials, int(mask.sum()))
    return values


def sample_seeds(rng: np.random.Generator) -> list[tuple[bytes, str, int]]:
    """Valid Samples and SampleBatches of every spec, in every encoding form."""
    out: list[tuple[bytes, str, int]] = []
    for index, spec in enumerate(SPECS):
        n, m, p = spec.n, spec.m, spec.p
        for K in (1, 2, 5, 40):
            seq = np.sort(rng.choice(10**6, K, replace=False)) + int(rng.integers(0, 2)) * 2**40
            y = interesting_floats(rng, (K, n))
            u = interesting_floats(rng, (K, m)) if m else None
            psi = interesting_floats(rng, (K, n, p)) if spec.library is None or K == 2 else None
            one = {"v": 1, "seq": int(seq[0]), "t": float(rng.normal()), "y": y[0],
                   "u": None if u is None else u[0], "psi": None if psi is None else psi[0]}
            many = {"seq": seq.tolist(), "t": rng.random(K), "y": y, "u": u, "psi": psi}
            for obj in (one, many):
                for arrays in ("ext", "list"):
                    out.append((msgpack.packb(wire(obj, arrays)), MSGPACK, index))
                out.append((json.dumps(wire(obj, "list")).encode(), JSON, index))
    return out


def message_seeds() -> list[Message]:
    spec = SPECS[2]
    alert = DriftAlert(alert_id="m/1/9", plant_id="m", epoch=1, seq=9, t=0.09, change_seq=7,
                       change_t=0.07, detector="cusum", statistic=9.5, threshold=8.0,
                       theta_before=[1.0, -84.0, -0.5, 1.0], theta_now=[1.0, -96.0, -0.5, 1.0],
                       changes=[TermChange(term="x2':x1", index=1, before=-84.0, now=-96.0,
                                           delta_sigma=-12.0)], action="alert")
    return [
        spec,
        PlantSpec(n_states=2, n_params=2, n_inputs=1, dt=0.5, P_x0=np.eye(2) * 0.2,
                  P_theta0=[[2.0, 0.1], [0.1, 3.0]], x0=[0.0, 1.0], theta0=[0.5, -0.5]),
        Sample(seq=3, t=0.03, y=[1.0, 2.0], u=[0.5]),
        SampleBatch(seq=[5, 6, 9], t=[0.05, 0.06, 0.09], y=np.ones((3, 2)), u=np.zeros((3, 1))),
        ParamUpdate(plant_id="m", epoch=0, seq=1000, t=10.0, theta=[1.0, -84.0, -0.5, 1.0],
                    theta_std=[0.01, 0.9, 0.05, 0.02], x_hat=[0.1, -0.4],
                    innovation=[0.001, -0.02], nis=1.3),
        alert,
        ModelSnapshot(plant_id="m", epoch=1, spec=spec, theta=[1.0, -84.0, -0.5, 1.0],
                      theta_std=[0.01, 0.9, 0.05, 0.02], x_hat=[0.1, -0.4],
                      term_names=list(LIB_U.qualified_names), equations=["x1' = x2"],
                      last_seq=9, health=HealthSummary(ok=False, problems=["cap"]),
                      alerts=[alert]),
        ErrorReport(code="bad_shape", message="y: expected shape (2,), got shape (3,)",
                    plant_id="m", field="y", expected="shape (2,)", received="shape (3,)",
                    seq=42),
        ControlReply(plant_id="m", verb="reset", epoch=4),
        ServiceStats(zid="a1b2", uptime_s=3.5, plants=1, samples_received=10,
                     samples_applied=9, samples_rejected=1, duplicates=0, gaps=0,
                     unrecovered=0, queue_depth=3, queue_capacity=64, queue_dropped=0,
                     params_published=1, alerts_published=0, errors_published=1,
                     samples_held=0),
    ]


def crafted() -> list[tuple[bytes, str]]:
    """Hostile payloads built on purpose (also used for the allocation bound)."""
    huge_dims = msgpack.packb({"seq": 1, "t": 0.0, "y": msgpack.ExtType(
        1, b"\x03" + b"\xff\xff\xff\xff" * 3 + bytes(64))})
    out = [
        (b"\x91" * 10**6 + b"\x00", MSGPACK),  # 10^6-deep nesting
        (b"\x81\xa1a" * 200_000 + b"\x00", MSGPACK),
        (b"\xdc\x10\x00" * 3000, MSGPACK),  # nested 4096-element array headers
        (b"\xde\x00\x40" + b"\xa1a\xde\x00\x40" * 3000, MSGPACK),
        (b"\xdd\xff\xff\xff\xff" + bytes(100), MSGPACK),  # a 2^32-1 array length header
        (b"\xdf\xff\xff\xff\xff" + bytes(100), MSGPACK),
        (b"\x81\xa1y\xdb\xff\xff\xff\xff" + bytes(100), MSGPACK),
        (b"\x81\xa1y\xc6\xff\xff\xff\xff" + bytes(100), MSGPACK),
        (b"\x81\xa1y\xc9\xff\xff\xff\xff\x01" + bytes(100), MSGPACK),
        (huge_dims, MSGPACK),  # ext declaring (2^32-1)^3 values
        (b"[" * 10**6, JSON),
        (b"[" * 200_000 + b"]" * 200_000, JSON),
        (b'{"a": ' * 10**5 + b"1" + b"}" * 10**5, JSON),
        (b'{"seq": 1, "t": NaN, "y": [1.0]}', JSON),
        (b'{"seq": 1, "t": 0, "y": [Infinity, -Infinity]}', JSON),
        (b'{"seq": 1, "t": 1e999, "y": [1.0]}', JSON),
        (b'{"seq": 1, "t": 0, "y": [' + b"9" * 4300 + b"]}", JSON),
        (b'{"seq": 1, "t": 0, "y": [' + b"9" * 5000 + b"]}", JSON),
        (b'"' + b"\\" * 10**5 + b'"', JSON),
    ]
    return out


def honest_but_large() -> list[tuple[bytes, str]]:
    """Big payloads whose declared sizes are true: they cost what they carry (a Python float
    object per msgpack float), so they are fuzzed but not held to the 2× allocation bound."""
    return [
        (msgpack.packb({"seq": [1] * 4096, "t": 0.0, "y": [[1.0] * 4096]}), MSGPACK),
        (b'{"seq": [' + b"1," * 5000 + b'1], "t": [], "y": []}', JSON),
    ]


MUTATION_BYTES = np.frombuffer(
    bytes([0x00, 0xFF, 0x7F, 0x80, 0xC1, 0xC0, 0xC2, 0xC3, 0xC7, 0xC8, 0xC9, 0xCB, 0xCC,
           0xCD, 0xCE, 0xCF, 0xD3, 0xD4, 0xD9, 0xDA, 0xDB, 0xDC, 0xDD, 0xDE, 0xDF, 0x91, 0x9F,
           0x81, 0x8F, 0xA3, 0x01, 0x02, 0x03, 0x04])
    + b'[]{}",:-+.eE0123456789NaIfinytrulsf\\ \n', dtype=np.uint8)


def mutate(rng: np.random.Generator, data: bytes, pool: list[bytes]) -> bytes:
    buf = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(0, 9))
        size = len(buf)
        at = int(rng.integers(0, size + 1))
        if op == 0 and size:  # flip bits
            for _ in range(int(rng.integers(1, 9))):
                i = int(rng.integers(0, size))
                buf[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1 and size:  # set a byte to an interesting value
            buf[int(rng.integers(0, size))] = int(rng.choice(MUTATION_BYTES))
        elif op == 2:  # truncate
            del buf[at:]
        elif op == 3:  # insert random or interesting bytes
            count = int(rng.integers(1, 17))
            chunk = (rng.integers(0, 256, count, dtype=np.uint8) if rng.random() < 0.5
                     else rng.choice(MUTATION_BYTES, count))
            buf[at:at] = bytes(chunk)
        elif op == 4:  # delete a range
            del buf[at:at + int(rng.integers(1, 17))]
        elif op == 5 and size:  # duplicate a range
            end = min(size, at + int(rng.integers(1, 33)))
            buf[at:at] = buf[at:end]
        elif op == 6:  # splice with another seed
            other = pool[int(rng.integers(0, len(pool)))]
            cut = int(rng.integers(0, len(other) + 1))
            buf = buf[:at] + bytearray(other[cut:])
        elif op == 7 and size >= 4:  # a big uint32 (dims, lengths) somewhere
            i = int(rng.integers(0, size - 3))
            buf[i:i + 4] = struct.pack("<I" if rng.random() < 0.5 else ">I",
                                       int(rng.choice([2**32 - 1, 2**31, 4097, 65536, 0])))
        elif op == 8 and size:  # overwrite a float64 with NaN / inf / huge
            i = int(rng.integers(0, size))
            buf[i:i + 8] = struct.pack("<d", float(rng.choice([np.nan, np.inf, -np.inf,
                                                                1e308, -0.0])))
    return bytes(buf)


def payloads(rng: np.random.Generator, count: int, fixed: bool
             ) -> Iterator[tuple[bytes, str, int]]:
    """`count` payloads: with `fixed`, first every seed unchanged and every crafted one, then
    mutants of the seeds and random bytes. (bytes, encoding, index of the spec to decode for)."""
    pool: list[tuple[bytes, str, int]] = sample_seeds(rng)
    for msg in message_seeds():
        for fmt in ("msgpack", "json"):
            pool.append((encode(msg, fmt), encoding_for(fmt), int(rng.integers(0, len(SPECS)))))
    raw_pool = [p for p, _, _ in pool]
    made = 0
    if fixed:
        extra = [(p, e, i % len(SPECS)) for i, (p, e) in enumerate(crafted() + honest_but_large())]
        for item in (pool + extra)[:count]:
            made += 1
            yield item
    for _ in range(count - made):
        if rng.random() < 0.08:  # pure random bytes
            data = bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8))
            yield data, MSGPACK if rng.random() < 0.5 else JSON, int(rng.integers(0, len(SPECS)))
            continue
        data, encoding, index = pool[int(rng.integers(0, len(pool)))]
        data = mutate(rng, data, raw_pool)
        if rng.random() < 0.05:  # the other encoding, or an equivalent spelling
            encoding = str(rng.choice([MSGPACK, JSON, "application/json;x", "zenoh/bytes",
                                       "text/plain"]))
        yield data, encoding, index


def verdict(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except SchemaError as error:
        return error


def same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def agree_sample(fast: Any, model: Any) -> bool:
    if isinstance(model, SchemaError) or isinstance(fast, SchemaError):
        return isinstance(model, SchemaError) and isinstance(fast, SchemaError)
    return (isinstance(fast, FastSample) and fast.seq == model.seq and fast.t == model.t
            and same(fast.y, model.y) and same(fast.u, model.u) and same(fast.psi, model.psi))


def agree_batch(fast: Any, model: Any) -> bool:
    if isinstance(model, SchemaError) or isinstance(fast, SchemaError):
        return isinstance(model, SchemaError) and isinstance(fast, SchemaError)
    return (isinstance(fast, FastBatch) and fast.seq.tolist() == list(model.seq)
            and same(fast.t, model.t) and same(fast.y, model.y) and same(fast.u, model.u)
            and same(fast.psi, model.psi))


def as_batch(sample: Sample) -> SampleBatch:
    return SampleBatch.model_construct(
        seq=[sample.seq], t=np.array([sample.t]), y=sample.y[None],
        u=None if sample.u is None else sample.u[None],
        psi=None if sample.psi is None else sample.psi[None])


def run_one(data: bytes, encoding: str, spec: PlantSpec) -> list[str]:
    """All decoders on one payload; the list of disagreements (empty: all is well)."""
    results: dict[str, Any] = {}
    for name, cls in MESSAGE_TYPES.items():
        results[name] = verdict(lambda cls=cls: decode(data, encoding, cls))  # type: ignore[misc]
    model_sample = results["Sample"]
    if not isinstance(model_sample, SchemaError):
        model_sample = verdict(lambda: (spec.check_sample(model_sample), model_sample)[1])
    model_batch = results["SampleBatch"]
    if not isinstance(model_batch, SchemaError):
        model_batch = verdict(lambda: (spec.check_batch(model_batch), model_batch)[1])
    fast_sample = verdict(lambda: decode_sample_fast(data, encoding, spec))
    fast_batch = verdict(lambda: decode_batch_fast(data, encoding, spec))
    fast_many = verdict(lambda: decode_samples_fast(data, encoding, spec))
    problems = []
    if not agree_sample(fast_sample, model_sample):
        problems.append(f"sample: fast {fast_sample!r} vs model {model_sample!r}")
    if not agree_batch(fast_batch, model_batch):
        problems.append(f"batch: fast {fast_batch!r} vs model {model_batch!r}")
    model_many = (model_batch if not isinstance(model_batch, SchemaError)
                  else as_batch(model_sample) if not isinstance(model_sample, SchemaError)
                  else model_batch)
    if not agree_batch(fast_many, model_many):
        problems.append(f"samples: fast {fast_many!r} vs model {model_many!r}")
    return problems


def _timed_run(data: bytes, encoding: str, spec: PlantSpec) -> tuple[float, list[str], str]:
    """(thread CPU seconds, disagreements, the traceback if something else than SchemaError
    escaped)."""
    t0 = time.thread_time()
    try:
        problems = run_one(data, encoding, spec)
        crash = ""
    except Exception:  # anything but SchemaError escaping is the failure we look for
        problems = []
        crash = f"{encoding} {data[:80]!r}…\n{traceback.format_exc()}"
    return time.thread_time() - t0, problems, crash


CHUNKS = 8


def _fuzz_chunk(chunk: int) -> dict[str, Any]:
    """Run one chunk of the corpus (its own seeded RNG: reproducible, and parallel-safe)."""
    rng = np.random.default_rng([SEED, chunk])
    size = N_PAYLOADS // CHUNKS + (chunk < N_PAYLOADS % CHUNKS)
    crashes: list[str] = []
    disagreements: list[str] = []
    slowest: tuple[float, bytes, str] = (0.0, b"", "")
    count = 0
    gc.collect()
    gc.disable()  # collections are not the decoders' time: run them between payloads
    try:
        for data, encoding, index in payloads(rng, size, fixed=chunk == 0):
            if count % 2000 == 0:
                gc.collect()
            count += 1
            spent, problems, crash = _timed_run(data, encoding, SPECS[index])
            if crash:
                crashes.append(crash if len(crashes) < 10 else "")
            if problems:
                disagreements.append(f"{encoding} {data[:120]!r}: {problems}"
                                     if len(disagreements) < 10 else "")
            if spent > slowest[0]:
                slowest = (spent, data[:40], encoding)
    finally:
        gc.enable()
    return {"count": count, "crashes": crashes, "disagreements": disagreements,
            "slowest": slowest}


def test_fuzz_only_schema_errors_and_fast_equals_model() -> None:
    started = time.perf_counter()
    workers = min(2, os.cpu_count() or 1)
    if workers > 1:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
            results = list(pool.map(_fuzz_chunk, range(CHUNKS)))
    else:
        results = [_fuzz_chunk(chunk) for chunk in range(CHUNKS)]
    total = time.perf_counter() - started
    count = sum(r["count"] for r in results)
    crashes = [c for r in results for c in r["crashes"]]
    disagreements = [d for r in results for d in r["disagreements"]]
    slowest = max(r["slowest"] for r in results)
    print(f"\n{count} payloads (seed {SEED}, {workers} processes) in {total:.1f} s; slowest "
          f"{slowest[0] * 1e3:.1f} ms CPU: {slowest[2]} {slowest[1]!r}…")
    assert count == N_PAYLOADS
    assert not crashes, f"{len(crashes)} payloads raised something else:\n" + "\n".join(
        c for c in crashes if c)
    assert not disagreements, f"{len(disagreements)} disagreements:\n" + "\n".join(
        d for d in disagreements if d)
    assert slowest[0] < MAX_SECONDS_PER_PAYLOAD, f"a payload took {slowest[0]:.3f} s"


def test_fuzz_corpus_reaches_acceptance_and_every_decoder() -> None:
    """The corpus is not all garbage: a fair share of mutants still decodes as something."""
    rng = np.random.default_rng(SEED + 1)
    corpus = list(payloads(rng, 5000, fixed=True))
    decoded = {name: 0 for name in MESSAGE_TYPES}
    fast = 0
    for data, encoding, index in corpus:
        for name, cls in MESSAGE_TYPES.items():
            result = verdict(lambda cls=cls, d=data, e=encoding: decode(d, e, cls))  # type: ignore[misc]
            decoded[name] += not isinstance(result, SchemaError)
        spec = SPECS[index]
        many = verdict(lambda d=data, e=encoding, s=spec: decode_samples_fast(d, e, s))  # type: ignore[misc]
        fast += not isinstance(many, SchemaError)
    assert all(count > 0 for count in decoded.values()), decoded
    assert fast > 250, fast


# --- allocation bound ---------------------------------------------------------------------------

#: What decoding may allocate beyond 2× the payload: the msgpack unpacker's first pass can
#: build up to 1024 (its own stack limit) nested containers of ≤ 8 elements before refusing.
ALLOWANCE = 128 * 1024


def _hostile_for_allocation() -> list[tuple[str, bytes, str]]:
    out = [(f"crafted {i}", p, e) for i, (p, e) in enumerate(crafted())]
    lying = {
        "array16 4096 nested x 5000": b"\xdc\x10\x00" * 5000,
        "array32 2^32-1": b"\xdd\xff\xff\xff\xff",
        "map32 2^32-1": b"\xdf\xff\xff\xff\xff\xa1a",
        "map16 64 nested": b"\xde\x00\x40\xa1a" * 5000,
        "fixarray-8 nested 10^5": b"\x98" * 100_000,
        "fixarray-8 nested 1100 (the first pass's worst)": b"\x98" * 1100,
        "fixmap-8 nested 1100": b"\x88\xa1a" * 1100,
        "fixmap-8 nested 10^5": b"\x88\xa1a" * 100_000,
        "str32 2^32-1": b"\xdb\xff\xff\xff\xff",
        "ext32 2^32-1": b"\xc9\xff\xff\xff\xff\x01",
        "ext dims 2^32-1": msgpack.packb({"y": msgpack.ExtType(1, b"\x01\xff\xff\xff\xff")}),
        "ext dims 4096^3 with 24 bytes": msgpack.packb(
            {"y": msgpack.ExtType(1, b"\x03" + b"\x00\x10\x00\x00" * 3 + bytes(24))}),
        "seq ext dims lie": msgpack.packb({"seq": [1], "t": msgpack.ExtType(
            1, b"\x01\x00\x10\x00\x00" + bytes(8)), "y": [[1.0]]}),
        "json NaN": b'{"seq": 1, "t": NaN, "y": [1.0]}',
        "json 10^6 deep": b"[" * 10**6,
        "json 10^5 deep objects": b'{"a":' * 10**5,
    }
    out += [(name, p, JSON if name.startswith("json") else MSGPACK)
            for name, p in lying.items()]
    return out


@pytest.mark.parametrize(("name", "payload", "encoding"), _hostile_for_allocation(),
                         ids=[n for n, _, _ in _hostile_for_allocation()])
def test_hostile_payloads_allocate_at_most_twice_their_size(name: str, payload: bytes,
                                                            encoding: str) -> None:
    decoders: list[Callable[[], Any]] = [
        lambda: decode(payload, encoding, Sample),
        lambda: decode(payload, encoding, ModelSnapshot),
        lambda: decode_sample_fast(payload, encoding, SPECS[0]),
        lambda: decode_samples_fast(payload, encoding, SPECS[0]),
    ]
    for fn in decoders:
        tracemalloc.start()
        try:
            tracemalloc.reset_peak()
            before = tracemalloc.get_traced_memory()[0]
            with pytest.raises(SchemaError):
                fn()
            peak = tracemalloc.get_traced_memory()[1] - before
        finally:
            tracemalloc.stop()
        assert peak <= 2 * len(payload) + ALLOWANCE, (
            f"{name}: {peak} bytes for a {len(payload)}-byte payload")


def test_limits_are_those_of_schemas_limits() -> None:
    from schemas import codec

    assert max(limits.MAX_BATCH, limits.MAX_PARAMS) == codec.MAX_DIM
    assert codec.MAX_ARRAY_LEN >= limits.MAX_BATCH
    assert codec.MAX_STR_BYTES == 4 * limits.MAX_STRING
