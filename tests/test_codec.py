"""The wire codec (schemas.codec): byte layout, round trips, limits, errors, and the fast path
agreeing with the model path on every verdict."""

from __future__ import annotations

import contextlib
import json
import struct
import time
from collections.abc import Callable, Iterator
from typing import Any, get_args

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from schemas import codec, limits
from schemas.codec import (
    FastBatch,
    FastSample,
    SampleLayout,
    decode,
    decode_batch_fast,
    decode_sample_fast,
    decode_samples_fast,
    encode,
    encoding_for,
    format_of,
)
from schemas.errors import SchemaError
from schemas.library import CandidateLibrary, polynomial_terms
from schemas.messages import (
    MESSAGE_TYPES,
    ControlReply,
    DriftAlert,
    DriftSettings,
    ErrorCode,
    ErrorReport,
    HealthSummary,
    Message,
    ModelSnapshot,
    ParamUpdate,
    PlantSpec,
    PublishSettings,
    Sample,
    SampleBatch,
    ServiceStats,
    TermChange,
)

MSGPACK = "application/msgpack"
JSON = "application/json"
FORMATS = ("msgpack", "json")

# --- an independent reference encoder (struct + msgpack only, as a device author would) ---------


def ext(values: Any) -> msgpack.ExtType:
    array = np.asarray(values, dtype=np.float64)
    header = struct.pack(f"<B{array.ndim}I", array.ndim, *array.shape)
    return msgpack.ExtType(1, header + array.astype("<f8").tobytes())


def wire(obj: Any, arrays: str) -> Any:
    """Plain data with numpy arrays as ext type 1 ("ext") or nested lists ("list")."""
    if isinstance(obj, np.ndarray):
        return ext(obj) if arrays == "ext" else obj.tolist()
    if isinstance(obj, msgpack.ExtType):
        return obj
    if isinstance(obj, dict):
        return {k: wire(v, arrays) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [wire(v, arrays) for v in obj]
    return obj


def mp(obj: Any, arrays: str = "ext") -> bytes:
    out: bytes = msgpack.packb(wire(obj, arrays))
    return out


def js(obj: Any) -> bytes:
    return json.dumps(wire(obj, "list")).encode()


def raises(fn: Callable[[], Any]) -> SchemaError:
    with pytest.raises(SchemaError) as info:
        fn()
    return info.value


# --- encodings ----------------------------------------------------------------------------------


def test_encoding_strings() -> None:
    assert encoding_for("msgpack") == "application/msgpack"
    assert encoding_for("json") == "application/json"
    assert raises(lambda: encoding_for("xml")).argument == "format"  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("encoding", "fmt"),
    [
        ("application/msgpack", "msgpack"),
        ("application/msgpack;wynda", "msgpack"),
        ("Application/MsgPack; v=1", "msgpack"),
        ("application/json", "json"),
        ("application/json;v1", "json"),
        (" application/json ", "json"),
        ("zenoh/bytes", "msgpack"),
        ("", "msgpack"),
    ],
)
def test_format_of_accepts(encoding: str, fmt: str) -> None:
    assert format_of(encoding) == fmt


class _ZenohLikeEncoding:
    def __str__(self) -> str:
        return "application/json;x"


def test_format_of_takes_an_object_whose_str_is_an_encoding() -> None:
    assert format_of(_ZenohLikeEncoding()) == "json"  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "encoding", ["text/plain", "application/cbor", "application/jsonx", "json", None, b"x"]
)
def test_format_of_refuses(encoding: Any) -> None:
    error = raises(lambda: format_of(encoding))
    assert error.argument == "<encoding>"
    payload = encode(Sample(seq=1, t=0.0, y=[1.0]))
    assert raises(lambda: decode(payload, encoding, Sample)).argument == "<encoding>"


# --- the byte layout ----------------------------------------------------------------------------


def test_ext_layout_matches_the_protocol_example() -> None:
    payload = encode(Sample(seq=0, t=0.0, y=[0.12, -0.5]))
    y_ext = bytes.fromhex("c7 15 01 01 02000000 b81e85eb51b8be3f 000000000000e0bf")
    assert y_ext in payload
    assert payload == msgpack.packb(
        {"v": 1, "seq": 0, "t": 0.0, "y": ext([0.12, -0.5]), "u": None, "psi": None}
    )


@pytest.mark.parametrize("shape", [(1,), (0,), (3, 0), (2, 4), (2, 2, 3), (1000,)])
def test_ext_header_and_data_for_every_rank(shape: tuple[int, ...]) -> None:
    values = np.arange(float(np.prod(shape))).reshape(shape) - 1.5
    payload = codec._ext_payload(values)
    ndim = len(shape)
    assert payload[0] == ndim
    assert struct.unpack_from(f"<{ndim}I", payload, 1) == shape
    assert payload[1 + 4 * ndim :] == values.astype("<f8").tobytes()
    assert len(payload) == 1 + 4 * ndim + 8 * values.size


def test_encode_is_the_model_dump_packed() -> None:
    spec = PlantSpec(library=CandidateLibrary.polynomial(2, 1, 1), dt=0.1, P_x0=np.eye(2))
    snapshot = ModelSnapshot(plant_id="p", epoch=1, spec=spec, theta=np.zeros(spec.p),
                             theta_std=np.ones(spec.p), x_hat=[1.0, 2.0],
                             term_names=list(spec.library.qualified_names),  # type: ignore
                             alerts=[_alert(spec.p)])
    for msg in (spec, snapshot, Sample(seq=3, t=0.5, y=[1.0], psi=[[2.0]])):
        dumped = msgpack.packb(msg.model_dump(mode="python"),
                               default=lambda a: ext(a) if isinstance(a, np.ndarray) else a)
        assert encode(msg) == dumped
        assert encode(msg, "json") == msg.model_dump_json().encode()


def _alert(p: int) -> DriftAlert:
    return DriftAlert(alert_id="a", plant_id="p", epoch=0, seq=5, t=0.5, detector="cusum",
                      statistic=9.0, threshold=8.0, theta_before=np.zeros(p),
                      theta_now=np.ones(p), action="alert",
                      changes=[TermChange(term="x", index=0, before=0.0, now=1.0,
                                          delta_sigma=3.0)])


def test_a_device_built_payload_decodes() -> None:
    payload = msgpack.packb({"seq": 0, "t": 0.0, "y": ext([0.12, -0.5]), "u": ext([1.0])})
    sample = decode(payload, MSGPACK, Sample)
    assert sample.seq == 0
    assert sample.y.tolist() == [0.12, -0.5]
    assert sample.u.tolist() == [1.0]
    as_lists = msgpack.packb({"seq": 0, "t": 0, "y": [0.12, -0.5], "u": [1]})
    again = decode(as_lists, MSGPACK, Sample)
    assert again.model_dump(mode="json") == sample.model_dump(mode="json")


def test_encode_refuses_what_cannot_be_sent() -> None:
    assert raises(lambda: encode({"seq": 1})).argument == "msg"  # type: ignore[arg-type]
    assert raises(lambda: encode(Sample(seq=1, t=0.0, y=[1.0]), "xml")).argument == "format"  # type: ignore[arg-type]
    bad_text = ErrorReport.model_construct(code="internal", message="\ud800")
    for fmt in FORMATS:
        raises(lambda fmt=fmt: encode(bad_text, fmt))  # type: ignore[misc]
    huge = SampleBatch(seq=list(range(4096)), t=np.zeros(4096), y=np.zeros((4096, 32)),
                       psi=np.zeros((4096, 32, 8)))
    error = raises(lambda: encode(huge))
    assert "bytes" in error.expected


# --- round trips (property-based) ---------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)
texts = st.text(max_size=12)
plant_ids = st.from_regex(r"[A-Za-z0-9_.-]{1,16}", fullmatch=True)
seqs = st.integers(0, 2**63 - 1)
counters = st.integers(0, 2**63 - 1)


def arrays(*shape: int) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, shape, elements=finite)


@st.composite
def libraries(draw: st.DrawFn) -> CandidateLibrary:
    n = draw(st.integers(1, 3))
    m = draw(st.integers(0, 2))
    states = [f"x{i + 1}" for i in range(n)]
    inputs = [f"u{i + 1}" for i in range(m)]
    pool = [*polynomial_terms(states + inputs, 2), f"sin({states[0]})", f"abs({states[-1]})"]
    if n > 1:
        pool.append("(x2/x1)^2")
    equations = [draw(st.lists(st.sampled_from(pool), min_size=1, max_size=4, unique=True))
                 for _ in range(n)]
    return CandidateLibrary.from_spec({"states": states, "inputs": inputs,
                                       "equations": equations})


def covariances(size: int) -> st.SearchStrategy[Any]:
    @st.composite
    def matrix(draw: st.DrawFn) -> np.ndarray:
        diagonal = draw(hnp.arrays(np.float64, (size,),
                                   elements=st.floats(0.1, 1e3)))
        out = np.diag(diagonal)
        for i in range(size):
            for j in range(i):
                out[i, j] = out[j, i] = draw(st.floats(-0.01, 0.01))
        return out

    return st.floats(1e-6, 1e6) | matrix()


@st.composite
def plant_specs(draw: st.DrawFn) -> PlantSpec:
    library = draw(st.none() | libraries())
    kwargs: dict[str, Any] = {"dt": draw(st.floats(1e-6, 10.0))}
    if library is None:
        n, p = draw(st.integers(1, 4)), draw(st.integers(1, 6))
        kwargs.update(n_states=n, n_params=p, n_inputs=draw(st.none() | st.integers(0, 3)))
    else:
        n, p = library.n_states, library.n_params
        kwargs["library"] = library
        if draw(st.booleans()):
            kwargs.update(n_states=n, n_params=p, n_inputs=library.n_inputs)
    forgetting = st.floats(0.0, 1.0, exclude_min=True)
    kwargs.update(
        lambda_x=draw(forgetting), lambda_theta=draw(forgetting), P_x0=draw(covariances(n)),
        P_theta0=draw(st.none() | covariances(p)), R_x=draw(covariances(n)),
        R_theta=draw(covariances(n)), x0=draw(st.none() | arrays(n)),
        theta0=draw(st.none() | arrays(p)), variant=draw(st.sampled_from(["paper", "matlab"])),
        safeguards=draw(st.booleans()), P_theta_trace_cap=draw(st.none() | st.floats(1e-3, 1e9)),
        publish=PublishSettings(every=draw(st.integers(1, 1000)),
                                max_rate_hz=draw(st.none() | st.floats(1e-3, 1e4))),
        drift=DriftSettings(enabled=draw(st.booleans()),
                            detector=draw(st.sampled_from(["cusum", "page_hinkley", "glr"])),
                            threshold=draw(st.floats(1e-3, 1e6)),
                            warmup=draw(st.integers(0, 10**7)),
                            cooldown=draw(st.integers(0, 10**7)),
                            action=draw(st.sampled_from(["alert", "inflate", "lower_lambda"]))),
    )
    return PlantSpec(**kwargs)


dims = st.tuples(st.integers(1, 4), st.integers(0, 3), st.integers(1, 6))


@st.composite
def samples(draw: st.DrawFn) -> Sample:
    n, m, p = draw(dims)
    return Sample(seq=draw(seqs), t=draw(finite), y=draw(arrays(n)),
                  u=draw(st.none() | arrays(m)), psi=draw(st.none() | arrays(n, p)))


@st.composite
def batches(draw: st.DrawFn) -> SampleBatch:
    n, m, p = draw(dims)
    seq = sorted(draw(st.sets(seqs, min_size=1, max_size=6)))
    K = len(seq)
    return SampleBatch(seq=seq, t=draw(arrays(K)), y=draw(arrays(K, n)),
                       u=draw(st.none() | arrays(K, m)), psi=draw(st.none() | arrays(K, n, p)))


@st.composite
def param_updates(draw: st.DrawFn) -> ParamUpdate:
    n, p = draw(st.integers(1, 4)), draw(st.integers(1, 6))
    return ParamUpdate(plant_id=draw(plant_ids), epoch=draw(counters), seq=draw(seqs),
                       t=draw(finite), theta=draw(arrays(p)), theta_std=draw(arrays(p)),
                       x_hat=draw(arrays(n)), innovation=draw(arrays(n)),
                       nis=draw(st.floats(0.0, allow_infinity=False)))


@st.composite
def drift_alerts(draw: st.DrawFn, p: int | None = None) -> DriftAlert:
    p = p or draw(st.integers(1, 6))
    changes = draw(st.lists(st.builds(
        TermChange, term=texts, index=st.integers(0, limits.MAX_PARAMS - 1), before=finite,
        now=finite, delta_sigma=finite), max_size=3))
    return DriftAlert(alert_id=draw(texts), plant_id=draw(plant_ids), epoch=draw(counters),
                      seq=draw(seqs), t=draw(finite), change_seq=draw(st.none() | seqs),
                      change_t=draw(st.none() | finite), detector=draw(texts),
                      statistic=draw(finite), threshold=draw(finite),
                      theta_before=draw(arrays(p)), theta_now=draw(arrays(p)), changes=changes,
                      action=draw(texts), cleared=draw(st.booleans()))


@st.composite
def snapshots(draw: st.DrawFn) -> ModelSnapshot:
    spec = draw(plant_specs())
    n, p = spec.n, spec.p
    return ModelSnapshot(
        plant_id=draw(plant_ids), epoch=draw(counters), spec=spec, theta=draw(arrays(p)),
        theta_std=draw(arrays(p)), x_hat=draw(arrays(n)),
        term_names=draw(st.lists(texts, min_size=p, max_size=p)),
        equations=draw(st.lists(texts, max_size=n)), last_seq=draw(st.none() | seqs),
        samples_applied=draw(counters), duplicates=draw(counters), gaps=draw(counters),
        unrecovered=draw(counters), rejected=draw(counters),
        health=HealthSummary(ok=draw(st.booleans()),
                             problems=draw(st.lists(texts, max_size=3))),
        alerts=draw(st.lists(drift_alerts(p), max_size=2)),
    )


error_reports = st.builds(
    ErrorReport, code=st.sampled_from(get_args(ErrorCode)), message=texts,
    plant_id=st.none() | plant_ids, field=st.none() | texts, expected=st.none() | texts,
    received=st.none() | texts, seq=st.none() | seqs)
control_replies = st.builds(ControlReply, plant_id=plant_ids,
                            verb=st.sampled_from(["reset", "unregister"]), epoch=counters)
service_stats = st.builds(
    ServiceStats, zid=texts, uptime_s=st.floats(0.0, allow_infinity=False),
    **{name: counters for name in ServiceStats.model_fields if name not in ("v", "zid",
                                                                           "uptime_s")})

STRATEGIES: dict[str, st.SearchStrategy[Any]] = {
    "PlantSpec": plant_specs(),
    "Sample": samples(),
    "SampleBatch": batches(),
    "ParamUpdate": param_updates(),
    "DriftAlert": drift_alerts(),
    "ModelSnapshot": snapshots(),
    "ErrorReport": error_reports,
    "ControlReply": control_replies,
    "ServiceStats": service_stats,
}


def test_every_message_type_has_a_strategy() -> None:
    assert set(STRATEGIES) == set(MESSAGE_TYPES)


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_round_trip_is_identity(name: str) -> None:
    cls = MESSAGE_TYPES[name]

    @settings(max_examples=60, deadline=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(STRATEGIES[name])
    def check(msg: Message) -> None:
        assert type(msg) is cls
        expected = msg.model_dump(mode="json")
        for fmt in FORMATS:
            payload = encode(msg, fmt)
            back = decode(payload, encoding_for(fmt), cls)
            assert back.model_dump(mode="json") == expected
            assert encode(back, fmt) == payload  # bit for bit (-0.0, subnormals, float repr)

    check()


# --- limits and hostile payloads ----------------------------------------------------------------

SPEC = PlantSpec(n_states=2, n_params=3, dt=0.01)
GOOD = {"seq": 7, "t": 0.07, "y": np.array([0.1, -0.2]), "psi": np.arange(6.0).reshape(2, 3)}


def all_decoders(payload: bytes, encoding: str) -> Iterator[Callable[[], Any]]:
    for cls in MESSAGE_TYPES.values():
        yield lambda cls=cls: decode(payload, encoding, cls)  # type: ignore[misc]
    for fast in (decode_sample_fast, decode_batch_fast, decode_samples_fast):
        yield lambda fast=fast: fast(payload, encoding, SPEC)  # type: ignore[misc]


def refused_everywhere(payload: bytes, encoding: str) -> list[SchemaError]:
    return [raises(fn) for fn in all_decoders(payload, encoding)]


def test_payload_size_is_checked_first() -> None:
    big = b"\x00" * (limits.MAX_PAYLOAD_BYTES + 1)
    for encoding in (MSGPACK, JSON):
        for error in refused_everywhere(big, encoding):
            assert error.argument == "<payload>"
            assert "bytes" in error.expected
    for empty in (b"", bytearray(), memoryview(b"")):
        assert raises(lambda empty=empty: decode(empty, MSGPACK, Sample)).argument == "<payload>"  # type: ignore[misc]
    assert raises(lambda: decode("text", JSON, Sample)).argument == "<payload>"  # type: ignore[arg-type]


def test_bytearray_and_memoryview_payloads_decode() -> None:
    payload = mp(GOOD)
    for data in (bytearray(payload), memoryview(payload)):
        assert decode(data, MSGPACK, Sample).seq == 7  # type: ignore[arg-type]
        assert decode_sample_fast(data, MSGPACK, SPEC).seq == 7  # type: ignore[arg-type]


HOSTILE_MSGPACK = {
    "1e6-deep fixarray nesting": b"\x91" * 10**6 + b"\x00",
    "1e6-deep map nesting": b"\x81\xa1a" * 300_000 + b"\x00",
    "nested 4096-element array headers": b"\xdc\x10\x00" * 2000,
    "nested 65535-element array headers": b"\xdc\xff\xff" * 2000,
    "array32 header of 2^32-1": b"\xdd\xff\xff\xff\xff" + b"\x00" * 64,
    "map32 header of 2^32-1": b"\xdf\xff\xff\xff\xff" + b"\xa1a\x00" * 16,
    "str32 header of 2^32-1": b"\x81\xa1a\xdb\xff\xff\xff\xff" + b"x" * 64,
    "bin32 header of 2^32-1": b"\x81\xa1a\xc6\xff\xff\xff\xff" + b"x" * 64,
    "ext32 header of 2^32-1": b"\x81\xa1y\xc9\xff\xff\xff\xff\x01" + b"x" * 64,
    "ext with dims 2^32-1 x 2^32-1": mp({"seq": 1, "t": 0.0, "y": msgpack.ExtType(
        1, b"\x02\xff\xff\xff\xff\xff\xff\xff\xff" + bytes(16))}),
    "ext with dims 5000 (over the limit, honest length)": mp({"seq": 1, "t": 0.0,
        "y": msgpack.ExtType(1, b"\x01\x88\x13\x00\x00" + bytes(8 * 5000))}),
    "ext with ndim 200": mp({"seq": 1, "t": 0.0, "y": msgpack.ExtType(1, b"\xc8" + bytes(64))}),
    "ext with ndim 0": mp({"seq": 1, "t": 0.0, "y": msgpack.ExtType(1, b"\x00" + bytes(8))}),
    "ext shorter than its shape": mp(
        {"seq": 1, "t": 0.0, "y": msgpack.ExtType(1, b"\x01\x03\x00\x00\x00" + bytes(16))}),
    "ext longer than its shape": mp(
        {"seq": 1, "t": 0.0, "y": msgpack.ExtType(1, b"\x01\x01\x00\x00\x00" + bytes(16))}),
    "ext type 2": mp({"seq": 1, "t": 0.0, "y": msgpack.ExtType(2, ext([1.0]).data)}),
    "ext inside an array": mp({"seq": 1, "t": 0.0, "y": [1.0],
                               "psi": [ext([1.0]), ext([2.0])]}, arrays="list"),
    "msgpack timestamp": mp({"seq": 1, "t": msgpack.Timestamp(1, 0), "y": [1.0]}),
    "invalid byte 0xc1": b"\x83\xa3seq\x01\xa1t\xc1\xa1y\x91\x00",
    "truncated": mp(GOOD)[:-3],
    "trailing bytes": mp(GOOD) + b"\x00",
    "two messages": mp(GOOD) + mp(GOOD),
    "int map key": b"\x81\x01\x02",
    "bytes map key": b"\x81\xc4\x03seq\x01",
    "array map key": b"\x81\x91\x01\x02",
    "duplicate key": b"\x84\xa3seq\x01\xa3seq\x02\xa1t\x00\xa1y\x91\x00",
    "invalid UTF-8 in a key": b"\x81\xa2\xff\xfe\x00",
    "a bare array": msgpack.packb([1, 2, 3]),
    "a bare ext": msgpack.packb(ext([1.0, 2.0])),
    "random bytes": bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8)),
}

HOSTILE_JSON = {
    "1e6-deep list nesting": b"[" * 10**6 + b"]" * 10**6,
    "1e6 unbalanced open brackets": b"[" * 10**6,
    "9 levels": b'{"seq": 1, "t": 0, "y": [[[[[[[[1]]]]]]]]}',
    "NaN": b'{"seq": 1, "t": NaN, "y": [1.0]}',
    "Infinity in an array": b'{"seq": 1, "t": 0, "y": [Infinity]}',
    "-Infinity": b'{"seq": 1, "t": -Infinity, "y": [1.0]}',
    "overflow to inf": b'{"seq": 1, "t": 1e999, "y": [1.0]}',
    "5000-digit integer": b'{"seq": 1, "t": 0, "y": [' + b"1" * 5000 + b"]}",
    "400-digit integer": b'{"seq": 1, "t": 0, "y": [' + b"1" * 400 + b"]}",
    "duplicate key": b'{"seq": 1, "seq": 2, "t": 0, "y": [1.0]}',
    "lone surrogate key": b'{"seq": 1, "t": 0, "y": [1.0], "\\ud800": 1}',
    "lone surrogate value": b'{"code": "internal", "message": "\\udc00"}',
    "BOM": b'\xef\xbb\xbf{"seq": 1, "t": 0, "y": [1.0]}',
    "UTF-16": '{"seq": 1}'.encode("utf-16"),
    "invalid UTF-8": b'{"seq": 1, "t": 0, "y": [1.0], "a": "\xff"}',
    "truncated": b'{"seq": 1, "t": 0, "y": [1.0',
    "a bare array": b"[1, 2, 3]",
    "trailing garbage": b'{"seq": 1, "t": 0, "y": [1.0]} x',
    "single quotes": b"{'seq': 1}",
    "brackets inside strings are not nesting": b'{"code": "internal", "message": "[[[[[[[[[[["}',
}


@pytest.mark.parametrize("name", sorted(HOSTILE_MSGPACK))
def test_hostile_msgpack_is_refused_with_schema_error(name: str) -> None:
    refused_everywhere(HOSTILE_MSGPACK[name], MSGPACK)


@pytest.mark.parametrize("name", sorted(set(HOSTILE_JSON) - {
    "brackets inside strings are not nesting"}))
def test_hostile_json_is_refused_with_schema_error(name: str) -> None:
    refused_everywhere(HOSTILE_JSON[name], JSON)


def test_brackets_in_json_strings_do_not_count_as_nesting() -> None:
    report = decode(HOSTILE_JSON["brackets inside strings are not nesting"], JSON, ErrorReport)
    assert report.message == "[[[[[[[[[[["
    deep_text = ErrorReport(code="internal", message='{"a": [[[[[[[[[[[\\"]]]]]]]]]]]}')
    assert decode(encode(deep_text, "json"), JSON, ErrorReport) == deep_text


def test_nesting_limit_is_exactly_eight() -> None:
    def nested(levels: int) -> Any:
        value: Any = "x"
        for _ in range(levels - 1):
            value = [value]
        return {"code": "internal", "message": "m", "field": value}

    for levels in (8, 9):
        for payload, encoding in ((mp(nested(levels)), MSGPACK), (js(nested(levels)), JSON)):
            error = raises(lambda p=payload, e=encoding: decode(p, e, ErrorReport))  # type: ignore[misc]
            if levels == 8:  # accepted by the parser, refused by the model (field is a str)
                assert error.argument == "field", error
            else:
                assert "nested at most 8" in error.expected, error


def test_specific_refusals_name_the_field() -> None:
    cases = {
        "ext with dims 2^32-1 x 2^32-1": ("y", "every dimension at most 4096"),
        "ext shorter than its shape": ("y", "bytes for shape (3,)"),
        "ext type 2": ("y", "ext type 1"),
        "ext inside an array": ("psi.0", "never an element of an array"),
        "duplicate key": ("seq", "each key at most once"),
        "bytes map key": ("<payload>", "a msgpack bin of at most 0 bytes"),
        "int map key": ("<payload>", "valid msgpack"),
        "array32 header of 2^32-1": ("<payload>", "at most 4096 elements"),
    }
    for name, (argument, expected) in cases.items():
        error = raises(lambda name=name: decode(HOSTILE_MSGPACK[name], MSGPACK, Sample))  # type: ignore[misc]
        assert error.argument == argument, (name, error)
        assert expected in error.expected, (name, error)
    error = raises(lambda: decode(HOSTILE_JSON["NaN"], JSON, Sample))
    assert error.received == "NaN"
    error = raises(lambda: decode(HOSTILE_JSON["overflow to inf"], JSON, Sample))
    assert error.argument == "t"


def test_largest_legal_arrays_pass_the_limits() -> None:
    spec = PlantSpec(n_states=1, n_params=limits.MAX_PARAMS, dt=1.0)
    batch = SampleBatch(seq=list(range(limits.MAX_BATCH)), t=np.zeros(limits.MAX_BATCH),
                        y=np.zeros((limits.MAX_BATCH, 1)))
    lib = PlantSpec(library=CandidateLibrary.polynomial(1, 0, 1), dt=1.0)
    for fmt in FORMATS:
        assert decode_batch_fast(encode(batch, fmt), encoding_for(fmt), lib).K == limits.MAX_BATCH
    sample = Sample(seq=1, t=0.0, y=[1.0], psi=np.ones((1, limits.MAX_PARAMS)))
    for fmt in FORMATS:
        assert decode_sample_fast(encode(sample, fmt), encoding_for(fmt), spec).psi.shape == (
            1, limits.MAX_PARAMS)
        back = decode(encode(batch, fmt), encoding_for(fmt), SampleBatch)
        assert len(back.seq) == limits.MAX_BATCH
    too_many = {"seq": list(range(limits.MAX_BATCH + 1)), "t": [0.0] * (limits.MAX_BATCH + 1),
                "y": [[0.0]] * (limits.MAX_BATCH + 1)}
    for payload, encoding in ((mp(too_many), MSGPACK), (js(too_many), JSON)):
        raises(lambda p=payload, e=encoding: decode(p, e, SampleBatch))  # type: ignore[misc]


# --- errors of the model path -------------------------------------------------------------------


def test_validation_errors_become_schema_errors_with_dotted_paths() -> None:
    spec = {"dt": 0.1, "library": {"states": ["x1", "x2"], "equations": [["x1"], 5]}}
    snapshot = {"plant_id": "p", "epoch": 0, "spec": spec, "theta": [0.0],
                "theta_std": [1.0], "x_hat": [0.0, 0.0], "term_names": ["a"]}
    for payload, encoding in ((mp(snapshot), MSGPACK), (js(snapshot), JSON)):
        error = raises(lambda p=payload, e=encoding: decode(p, e, ModelSnapshot))  # type: ignore[misc]
        assert error.argument == "spec.library.equations.1", error
    cases: list[tuple[dict[str, Any], str, str, str]] = [
        ({"t": 0.0, "y": [1.0]}, "seq", "a value (the field is required)", "nothing"),
        ({**GOOD, "plant": "x"}, "plant", "no such field (unknown fields are refused)", "'x'"),
        ({**GOOD, "seq": -1}, "seq", "greater than or equal to 0", "-1"),
        ({**GOOD, "seq": True}, "seq", "an integer", "bool"),
        ({**GOOD, "t": "0.5"}, "t", "a number", "str"),
        ({**GOOD, "v": 2}, "v", "1", "2"),
        ({**GOOD, "y": []}, "y", "1 to 32 states", "0"),
        ({**GOOD, "y": [1.0, None]}, "y", "numbers", "NoneType"),
        ({**GOOD, "y": [[1.0]]}, "y", "a 1-D array", "shape (1, 1)"),
    ]
    for obj, argument, expected, received in cases:
        for payload, encoding in ((mp(obj), MSGPACK), (js(obj), JSON)):
            error = raises(lambda p=payload, e=encoding: decode(p, e, Sample))  # type: ignore[misc]
            assert (error.argument, error.expected, error.received) == (
                argument, expected, received), error
    lib = {"states": ["x1"], "equations": [["x1", "x9"]]}
    error = raises(lambda: decode(mp({"dt": 1.0, "library": lib}), MSGPACK, PlantSpec))
    assert error.argument == "library.equations.0.1"
    assert "'x9'" in error.received
    bad_cov = {"n_states": 2, "n_params": 1, "dt": 1.0, "R_x": np.array([[1.0, 2.0], [0, 1.0]])}
    error = raises(lambda: decode(mp(bad_cov), MSGPACK, PlantSpec))
    assert error.argument == "R_x"
    assert "symmetric" in error.expected


def test_an_oversized_library_is_refused_before_its_terms_are_parsed() -> None:
    states = [f"x{i + 1}" for i in range(32)]
    terms = list(polynomial_terms(states, 3))[:4096]
    hostile = {"dt": 0.1, "library": {"states": states, "equations": [terms] * 32}}
    started = time.perf_counter()
    error = raises(lambda: decode(mp(hostile), MSGPACK, PlantSpec))
    assert time.perf_counter() - started < 2.0  # parsing its 131 072 terms takes ~15 s
    assert error.argument == "library"
    assert "131072 in all" in error.received
    one_long = {"dt": 0.1, "library": {"states": states[:2], "equations": [terms[:257], ["1"]]}}
    assert raises(lambda: decode(js(one_long), JSON, PlantSpec)).argument == "library"
    snapshot = {"plant_id": "p", "epoch": 0, "spec": hostile, "theta": [0.0],
                "theta_std": [1.0], "x_hat": [0.0], "term_names": ["a"]}
    assert raises(lambda: decode(mp(snapshot), MSGPACK, ModelSnapshot)).argument == (
        "spec.library")


def test_decode_refuses_a_type_that_is_not_a_message() -> None:
    assert raises(lambda: decode(mp(GOOD), MSGPACK, dict)).argument == "type_"  # type: ignore[type-var]


# --- the fast path agrees with the model path ---------------------------------------------------

LIB_U = CandidateLibrary.from_spec({"states": ["x1", "x2"], "inputs": ["u"],
                                    "equations": [["x2"], ["x1", "x2", "u"]]})
SPECS = {
    "psi": PlantSpec(n_states=2, n_params=3, dt=0.01),
    "psi+u": PlantSpec(n_states=2, n_params=3, n_inputs=1, dt=0.01),
    "lib+u": PlantSpec(library=LIB_U, dt=0.01),
    "lib": PlantSpec(library=CandidateLibrary.polynomial(2, 0, 1), dt=0.01),
}
Y = np.array([0.12, -0.5])
PSI = np.array([[-0.005, 0.0, 0.25], [0.0, 0.0012, -1.5e-7]])


def sample_corpus() -> Iterator[tuple[str, str, dict[str, Any]]]:
    """(label, spec name, plain Sample-like map): valid and invalid, for every rule."""
    base = {"seq": 7, "t": 0.07, "y": Y, "psi": PSI}
    yield "valid", "psi", base
    yield "valid with v", "psi", {"v": 1, **base}
    yield "valid keys reordered", "psi", {"psi": PSI, "y": Y, "t": 0.07, "seq": 7}
    yield "valid u nil", "psi", {**base, "u": None}
    yield "valid u empty (m = 0)", "psi", {**base, "u": np.zeros(0)}
    yield "valid t int", "psi", {**base, "t": 3}
    yield "valid t big int", "psi", {**base, "t": 2**62 + 1}
    yield "valid seq 0", "psi", {**base, "seq": 0}
    yield "valid seq max", "psi", {**base, "seq": 2**63 - 1}
    yield "valid huge finite", "psi", {**base, "psi": PSI * 1e308 / 0.25}
    yield "valid subnormal and -0", "psi", {**base, "y": np.array([5e-324, -0.0])}
    yield "valid int arrays", "psi", {**base, "y": np.array([1, -2], dtype=np.int64)}
    yield "valid with u", "psi+u", {**base, "u": np.array([1.5])}
    yield "valid without u", "psi+u", base
    yield "valid library", "lib+u", {"seq": 1, "t": 0.0, "y": Y, "u": np.array([1.0])}
    yield "valid library and psi", "lib+u", {"seq": 1, "t": 0.0, "y": Y, "u": np.array([1.0]),
                                             "psi": np.ones((2, 4))}
    yield "valid library no inputs", "lib", {"seq": 1, "t": 0.0, "y": Y}
    yield "missing seq", "psi", {k: v for k, v in base.items() if k != "seq"}
    yield "missing t", "psi", {k: v for k, v in base.items() if k != "t"}
    yield "missing y", "psi", {k: v for k, v in base.items() if k != "y"}
    yield "unknown key", "psi", {**base, "plant": "m"}
    for v in (2, 0, True, 1.0, "1", None):
        yield f"v {v!r}", "psi", {**base, "v": v}
    for seq in (-1, 2**63, 2**64 - 1, True, False, 1.5, 1.0, "3", None):
        yield f"seq {seq!r}", "psi", {**base, "seq": seq}
    for t in (float("nan"), float("inf"), -float("inf"), True, "0.1", None, [0.1]):
        yield f"t {t!r}", "psi", {**base, "t": t}
    yield "y too long", "psi", {**base, "y": np.zeros(3)}
    yield "y 2-D", "psi", {**base, "y": np.zeros((1, 2))}
    yield "y empty", "psi", {**base, "y": np.zeros(0)}
    yield "y 33 states", "psi", {**base, "y": np.zeros(33)}
    yield "y nan", "psi", {**base, "y": np.array([np.nan, 1.0])}
    yield "y inf", "psi", {**base, "y": np.array([1.0, -np.inf])}
    yield "y a number", "psi", {**base, "y": 1.0}
    yield "y a map", "psi", {**base, "y": {"a": 1}}
    yield "y nil", "psi", {**base, "y": None}
    yield "psi missing (no library)", "psi", {"seq": 7, "t": 0.07, "y": Y}
    yield "psi nil (no library)", "psi", {**base, "psi": None}
    yield "psi transposed", "psi", {**base, "psi": PSI.T.copy()}
    yield "psi 1-D", "psi", {**base, "psi": PSI.ravel()}
    yield "psi 3-D", "psi", {**base, "psi": PSI[None]}
    yield "psi nan", "psi", {**base, "psi": PSI * np.nan}
    yield "u too long (m = 0)", "psi", {**base, "u": np.ones(1)}
    yield "u wrong length", "psi+u", {**base, "u": np.ones(2)}
    yield "u missing (library inputs)", "lib+u", {"seq": 1, "t": 0.0, "y": Y}
    yield "u nil (library inputs)", "lib+u", {"seq": 1, "t": 0.0, "y": Y, "u": None}
    yield "psi wrong shape with library", "lib+u", {"seq": 1, "t": 0.0, "y": Y,
                                                    "u": np.ones(1), "psi": np.ones((2, 2))}
    yield "u 2-D", "lib+u", {"seq": 1, "t": 0.0, "y": Y, "u": np.ones((1, 1))}


def batch_corpus() -> Iterator[tuple[str, str, dict[str, Any]]]:
    K = 4
    base = {"seq": [3, 4, 9, 10], "t": np.linspace(0, 1, K), "y": np.ones((K, 2)) / 3,
            "psi": np.arange(K * 6.0).reshape(K, 2, 3)}
    yield "valid", "psi", base
    yield "valid one row", "psi", {"seq": [0], "t": np.zeros(1), "y": np.ones((1, 2)),
                                   "psi": np.ones((1, 2, 3))}
    yield "valid seq from 1", "psi", {**base, "seq": [1, 2, 3, 4]}
    yield "valid seq max", "psi", {**base, "seq": [2**63 - 4, 2**63 - 3, 2**63 - 2, 2**63 - 1]}
    yield "valid u empty rows", "psi", {**base, "u": np.zeros((K, 0))}
    yield "valid library", "lib+u", {**base, "psi": None, "u": np.ones((K, 1))}
    yield "valid 1000 rows", "psi", {"seq": list(range(5000, 6000)), "t": np.zeros(1000),
                                     "y": np.ones((1000, 2)), "psi": np.ones((1000, 2, 3))}
    yield "valid mixed-width seq", "psi", {"seq": list(range(100, 1100)), "t": np.zeros(1000),
                                           "y": np.ones((1000, 2)), "psi": np.ones((1000, 2, 3))}
    yield "seq empty", "psi", {**base, "seq": [], "t": np.zeros(0), "y": np.zeros((0, 2)),
                               "psi": np.zeros((0, 2, 3))}
    yield "seq not increasing", "psi", {**base, "seq": [3, 4, 4, 10]}
    yield "seq decreasing", "psi", {**base, "seq": [10, 9, 4, 3]}
    yield "seq negative", "psi", {**base, "seq": [-1, 4, 9, 10]}
    yield "seq over 2^63-1", "psi", {**base, "seq": [1, 2, 3, 2**63]}
    yield "seq with True", "psi", {**base, "seq": [0, True, 9, 10]}
    yield "seq with False", "psi", {**base, "seq": [False, 4, 9, 10]}
    yield "seq with a float", "psi", {**base, "seq": [3, 4.0, 9, 10]}
    yield "seq with nil", "psi", {**base, "seq": [3, None, 9, 10]}
    yield "seq with a string", "psi", {**base, "seq": [3, "4", 9, 10]}
    yield "seq as an ext", "psi", {**base, "seq": np.array([3.0, 4.0, 9.0, 10.0])}
    yield "seq an int", "psi", {**base, "seq": 3}
    yield "t short", "psi", {**base, "t": np.zeros(3)}
    yield "y short", "psi", {**base, "y": np.zeros((3, 2))}
    yield "y wrong n", "psi", {**base, "y": np.zeros((K, 3))}
    yield "y 1-D", "psi", {**base, "y": np.zeros(K)}
    yield "psi short", "psi", {**base, "psi": np.zeros((3, 2, 3))}
    yield "psi wrong p", "psi", {**base, "psi": np.zeros((K, 2, 4))}
    yield "psi wrong n", "psi", {**base, "psi": np.zeros((K, 3, 3))}
    yield "psi missing", "psi", {k: v for k, v in base.items() if k != "psi"}
    yield "psi inf", "psi", {**base, "psi": np.full((K, 2, 3), np.inf)}
    yield "u missing (library inputs)", "lib+u", {**base, "psi": None}
    yield "u wrong rows", "lib+u", {**base, "psi": None, "u": np.ones((3, 1))}
    yield "t nan", "psi", {**base, "t": np.array([0.0, np.nan, 1.0, 2.0])}
    yield "unknown key", "psi", {**base, "K": 4}


def encodings_of(obj: dict[str, Any]) -> Iterator[tuple[str, bytes, str]]:
    yield "msgpack ext", mp(obj, "ext"), MSGPACK
    yield "msgpack lists", mp(obj, "list"), MSGPACK
    with contextlib.suppress(TypeError, ValueError):
        yield "json", js(obj), JSON


def model_sample(payload: bytes, encoding: str, spec: PlantSpec) -> Sample:
    sample = decode(payload, encoding, Sample)
    spec.check_sample(sample)
    return sample


def model_batch(payload: bytes, encoding: str, spec: PlantSpec) -> SampleBatch:
    batch = decode(payload, encoding, SampleBatch)
    spec.check_batch(batch)
    return batch


def outcome(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except SchemaError as error:
        return error


def same_arrays(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.dtype == b.dtype == np.float64 and a.shape == b.shape and a.tobytes() == b.tobytes()


def assert_same_sample(fast: FastSample, model: Sample) -> None:
    assert fast.seq == model.seq
    assert type(fast.seq) is int
    assert fast.t == model.t
    assert type(fast.t) is float
    for name in ("y", "u", "psi"):
        assert same_arrays(getattr(fast, name), getattr(model, name)), name


def assert_same_batch(fast: FastBatch, model: SampleBatch) -> None:
    assert fast.seq.dtype == np.int64
    assert fast.seq.tolist() == list(model.seq)
    for name in ("t", "y", "u", "psi"):
        assert same_arrays(getattr(fast, name), getattr(model, name)), name


def assert_result_arrays_are_safe(result: FastSample | FastBatch) -> None:
    for value in result:
        if isinstance(value, np.ndarray):
            assert value.flags.c_contiguous
            assert value.flags.aligned
            assert not value.flags.writeable


def _cases(kind: str, corpus: Callable[[], Iterator[tuple[str, str, dict[str, Any]]]]
           ) -> list[tuple[str, str, bytes, str]]:
    return [(f"{kind}: {label} / {how}", spec, payload, encoding)
            for label, spec, obj in corpus() for how, payload, encoding in encodings_of(obj)]


SAMPLE_CASES = _cases("sample", sample_corpus)
BATCH_CASES = _cases("batch", batch_corpus)
#: Valid, but the fast checks leave them to the model path on purpose (|t| > 2^53 as an int).
MODEL_PATH_BY_DESIGN = ("valid t big int",)


def _valid(label: str) -> bool:
    return label.split(": ", 1)[1].startswith("valid")


@pytest.mark.parametrize(("label", "spec_name", "payload", "encoding"), SAMPLE_CASES,
                         ids=[c[0] for c in SAMPLE_CASES])
def test_fast_sample_agrees_with_the_model(label: str, spec_name: str, payload: bytes,
                                           encoding: str) -> None:
    spec = SPECS[spec_name]
    model = outcome(lambda: model_sample(payload, encoding, spec))
    for layout in (spec, SampleLayout.of(spec)):
        fast = outcome(lambda layout=layout: decode_sample_fast(payload, encoding, layout))  # type: ignore[misc]
        if isinstance(model, SchemaError):
            assert isinstance(fast, SchemaError), f"fast accepted what the model refuses: {model}"
            assert str(fast) == str(model)
        else:
            assert isinstance(fast, FastSample), fast
            assert_same_sample(fast, model)
            assert_result_arrays_are_safe(fast)
    assert _valid(label) == (not isinstance(model, SchemaError)), model
    many = outcome(lambda: decode_samples_fast(payload, encoding, spec))
    if isinstance(model, SchemaError):
        assert isinstance(many, SchemaError)
        assert str(many) == str(model)
    else:
        assert isinstance(many, FastBatch)
        assert many.K == 1
        assert many.seq.tolist() == [model.seq]
        assert many.t.tolist() == [model.t]
        assert same_arrays(many.y, model.y[None])
        assert same_arrays(many.psi, None if model.psi is None else model.psi[None])
        assert_result_arrays_are_safe(many)


@pytest.mark.parametrize(("label", "spec_name", "payload", "encoding"), BATCH_CASES,
                         ids=[c[0] for c in BATCH_CASES])
def test_fast_batch_agrees_with_the_model(label: str, spec_name: str, payload: bytes,
                                          encoding: str) -> None:
    spec = SPECS[spec_name]
    model = outcome(lambda: model_batch(payload, encoding, spec))
    fast = outcome(lambda: decode_batch_fast(payload, encoding, spec))
    if isinstance(model, SchemaError):
        assert isinstance(fast, SchemaError), f"fast accepted what the model refuses: {model}"
        assert str(fast) == str(model)
    else:
        assert isinstance(fast, FastBatch), fast
        assert_same_batch(fast, model)
        assert_result_arrays_are_safe(fast)
    assert _valid(label) == (not isinstance(model, SchemaError)), model
    # …/sample carries both: a seq that is not an array makes it a Sample
    many = outcome(lambda: decode_samples_fast(payload, encoding, spec))
    if "seq an int" in label:
        single = outcome(lambda: model_sample(payload, encoding, spec))
        assert isinstance(single, SchemaError)
        assert str(many) == str(single)
    elif isinstance(model, SchemaError):
        assert isinstance(many, SchemaError)
        assert str(many) == str(model)
    else:
        assert isinstance(many, FastBatch)
        assert_same_batch(many, model)


FAST_VALID = [c for c in SAMPLE_CASES + BATCH_CASES
              if _valid(c[0]) and not any(s in c[0] for s in MODEL_PATH_BY_DESIGN)]


@pytest.mark.parametrize(("label", "spec_name", "payload", "encoding"), FAST_VALID,
                         ids=[c[0] for c in FAST_VALID])
def test_valid_payloads_never_need_the_model_path(
    label: str, spec_name: str, payload: bytes, encoding: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_model(*args: Any) -> Any:
        raise AssertionError("the fast path fell back to the model path")

    monkeypatch.setattr(codec, "_model_sample", no_model)
    monkeypatch.setattr(codec, "_model_batch", no_model)
    spec = SPECS[spec_name]
    if label.startswith("batch"):
        decode_batch_fast(payload, encoding, spec)
    else:
        decode_sample_fast(payload, encoding, spec)
    decode_samples_fast(payload, encoding, spec)


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_fast_path_equals_model_path_on_random_valid_samples(data: st.DataObject) -> None:
    spec = data.draw(st.sampled_from(list(SPECS.values())))
    n, m, p = spec.n, spec.m, spec.p
    K = data.draw(st.integers(1, 12))
    seq = sorted(data.draw(st.sets(seqs, min_size=K, max_size=K)))
    t = data.draw(arrays(K))
    y = data.draw(arrays(K, n))
    u = data.draw(arrays(K, m)) if spec.library is not None and m else data.draw(
        st.none() | arrays(K, m))
    psi = data.draw(arrays(K, n, p)) if spec.library is None else data.draw(
        st.none() | arrays(K, n, p))
    form = data.draw(st.sampled_from(["ext", "list"]))
    one = {"seq": seq[0], "t": float(t[0]), "y": y[0], "u": None if u is None else u[0],
           "psi": None if psi is None else psi[0]}
    many = {"seq": seq, "t": t, "y": y, "u": u, "psi": psi}
    for obj, kind in ((one, "sample"), (many, "batch")):
        obj = {k: v for k, v in obj.items() if v is not None or data.draw(st.booleans())}
        for payload, encoding in ((mp(obj, form), MSGPACK), (js(obj), JSON)):
            if kind == "sample":
                assert_same_sample(decode_sample_fast(payload, encoding, spec),
                                   model_sample(payload, encoding, spec))
            else:
                assert_same_batch(decode_batch_fast(payload, encoding, spec),
                                  model_batch(payload, encoding, spec))
            assert (
                1 if kind == "sample" else K) == decode_samples_fast(payload, encoding, spec).K


def test_fast_arrays_are_aligned_read_only_copies() -> None:
    payload = encode(SampleBatch(seq=[1, 2, 3], t=[0.0, 1.0, 2.0], y=np.ones((3, 2)),
                                 psi=np.ones((3, 2, 3))))
    batch = decode_batch_fast(payload, MSGPACK, SPECS["psi"])
    assert_result_arrays_are_safe(batch)
    with pytest.raises(ValueError, match="read-only"):
        batch.y[0, 0] = 5.0
    assert batch.K == 3


def test_fast_path_refuses_a_spec_that_is_not_one() -> None:
    assert raises(lambda: decode_sample_fast(mp(GOOD), MSGPACK, {"n": 2})).argument == "spec"  # type: ignore[arg-type]


def test_our_own_encoding_takes_the_positional_parser_and_truncation_is_refused() -> None:
    """`encode`'s canonical byte layout is parsed by position (`_canonical_sample`); any
    deviation falls back to the general path, and a cut-off payload is a SchemaError."""
    from schemas.codec import SampleLayout, _canonical_sample

    spec = PlantSpec(n_states=2, n_params=6, dt=1e-3)
    layout = SampleLayout.of(spec)
    sample = Sample(seq=70_000, t=1.5, y=np.array([0.1, -0.2]), psi=np.full((2, 6), 0.01))
    data = encode(sample)
    parsed = _canonical_sample(data, layout)
    assert parsed is not None
    assert parsed.seq == 70_000
    assert parsed.t == 1.5
    assert np.array_equal(parsed.y, sample.y)
    assert np.array_equal(parsed.psi, sample.psi)
    assert parsed.u is None
    for cut in (1, 8, 17, len(data) - 1):
        assert _canonical_sample(data[:cut], layout) is None
        with pytest.raises(SchemaError):
            decode_sample_fast(data[:cut], "application/msgpack", spec)
    nan_y = bytearray(data)
    nan_y[data.index(np.float64(0.1).tobytes()) : data.index(np.float64(0.1).tobytes()) + 8] = (
        np.float64("nan").tobytes()
    )
    assert _canonical_sample(bytes(nan_y), layout) is None
    with pytest.raises(SchemaError):
        decode_sample_fast(bytes(nan_y), "application/msgpack", spec)


@pytest.mark.parametrize("seq", [0, 5, 127, 128, 255, 256, 65_535, 65_536, 2**32 - 1, 2**32,
                                 2**63 - 1])
def test_direct_sample_encoder_writes_the_general_encoders_bytes(seq: int) -> None:
    from schemas.codec import _encode_sample, _msgpack_default

    rng = np.random.default_rng(seq % 1000)
    for u in (None, rng.normal(size=1), rng.normal(size=3)):
        for psi in (None, rng.normal(size=(2, 6)), rng.normal(size=(2, 1))):
            sample = Sample(seq=seq, t=float(rng.normal()), y=rng.normal(size=2), u=u, psi=psi)
            assert _encode_sample(sample) == msgpack.packb(sample, default=_msgpack_default)
            assert encode(sample) == _encode_sample(sample)
