"""The codec's service hot paths: many Samples decoded at once (`decode_canonical_samples`) and
ParamUpdates encoded directly (`encode_param_update`, `encode_param_updates`).

The oracle is always the model path (``decode`` + ``PlantSpec.check_sample``, or
``encode(ParamUpdate(...))``), never the positional parser these functions share with
``decode_sample_fast``: a parser that accepted too much would agree with itself.
"""

from __future__ import annotations

import pickle
import struct
import threading
from collections.abc import Callable
from functools import partial
from typing import Any, TypeVar

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydantic import ValidationError

from schemas import codec, limits
from schemas.codec import (
    CanonicalSamples,
    SampleLayout,
    decode,
    decode_canonical_samples,
    decode_sample_fast,
    encode,
    encode_param_update,
    encode_param_updates,
)
from schemas.errors import SchemaError
from schemas.library import CandidateLibrary
from schemas.messages import ParamUpdate, PlantSpec, Sample, SampleBatch

MSGPACK = "application/msgpack"
T = TypeVar("T")

# --- a reference Sample writer (msgpack + struct only, as a device author would) ----------------


def ext(values: np.ndarray) -> msgpack.ExtType:
    header = struct.pack(f"<B{values.ndim}I", values.ndim, *values.shape)
    return msgpack.ExtType(1, header + values.astype("<f8").tobytes())


def canonical(seq: int, t: float, y: np.ndarray, u: np.ndarray | None,
              psi: np.ndarray | None) -> bytes:
    """A Sample laid out as the service's encoder writes it: every field, in order."""
    out: bytes = msgpack.packb({"v": 1, "seq": seq, "t": float(t), "y": ext(y),
                          "u": None if u is None else ext(u),
                          "psi": None if psi is None else ext(psi)})
    return out


LIB_U = CandidateLibrary.from_spec({"states": ["x1", "x2"], "inputs": ["u"],
                                    "equations": [["x2"], ["x1", "x2", "u"]]})
LIB = CandidateLibrary.from_spec({"states": ["x1"], "equations": [["x1", "x1^2"]]})
SPECS = {
    "psi (2, 6)": PlantSpec(n_states=2, n_params=6, dt=0.01),
    "psi+u (1, 3)": PlantSpec(n_states=1, n_params=3, n_inputs=1, dt=0.01),
    "lib+u (2, 4)": PlantSpec(library=LIB_U, dt=0.01),
    "lib (1, 2)": PlantSpec(library=LIB, dt=0.01),
    # ext 16 headers: 9 + 8·n·p > 255 for Ψ, 5 + 8·n > 255 for y
    "psi (3, 30)": PlantSpec(n_states=3, n_params=30, dt=0.01),
    "psi (32, 1)": PlantSpec(n_states=32, n_params=1, n_inputs=2, dt=0.01),
}
LAYOUTS = {name: SampleLayout.of(spec) for name, spec in SPECS.items()}


def model(payload: object, spec: PlantSpec) -> Sample | SchemaError:
    """The model path's verdict on one payload."""
    try:
        sample = decode(payload, MSGPACK, Sample)  # type: ignore[arg-type]
        spec.check_sample(sample)
    except SchemaError as error:
        return error
    return sample


def bits(value: float) -> bytes:
    return struct.pack("<d", value)


def same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.shape == b.shape and a.astype("<f8").tobytes() == b.astype("<f8").tobytes()


def check_rows(payloads: list[Any], layout: SampleLayout, result: CanonicalSamples,
               *, uniform: bool) -> None:
    """Every claim of the contract, row by row, against the model path."""
    N = len(payloads)
    n, m, p = layout.n, layout.m, layout.p
    assert result.ok.shape == result.has_u.shape == result.has_psi.shape == (N,)
    assert result.ok.dtype == result.has_u.dtype == result.has_psi.dtype == np.bool_
    assert result.seq.shape == (N,)
    assert result.seq.dtype == np.int64
    assert result.t.shape == (N,)
    assert result.t.dtype == np.float64
    assert result.y.shape == (N, n)
    assert result.y.dtype == np.float64
    assert result.u is None or (result.u.shape == (N, m) and result.u.dtype == np.float64)
    assert result.psi is None or result.psi.shape == (N, n, p)
    assert not (result.has_u & ~result.ok).any()
    assert not (result.has_psi & ~result.ok).any()
    assert (result.u is None) == (not result.has_u.any())
    assert (result.psi is None) == (not result.has_psi.any())
    if uniform and result.u is not None:
        assert (result.has_u == result.ok).all()
    if uniform and result.psi is not None:
        assert (result.has_psi == result.ok).all()
    for i, payload in enumerate(payloads):
        if not result.ok[i]:
            continue
        reference = model(payload, layout.spec)
        assert isinstance(reference, Sample), f"row {i} is ok but the model refuses it"
        fast = decode_sample_fast(payload, MSGPACK, layout)
        for got in (reference, fast):
            assert int(result.seq[i]) == got.seq
            assert bits(float(result.t[i])) == bits(got.t)
            assert same(result.y[i], got.y)
            assert result.has_u[i] == (got.u is not None)
            assert result.has_psi[i] == (got.psi is not None)
            if got.u is not None:
                assert result.u is not None
                assert same(result.u[i], got.u)
            if got.psi is not None:
                assert result.psi is not None
                assert same(result.psi[i], got.psi)


def positional(payload: object, layout: SampleLayout) -> bool:
    return type(payload) is bytes and codec._canonical_sample(payload, layout) is not None


# --- decode_canonical_samples: examples ---------------------------------------------------------


def samples_2_6(count: int, rng: np.random.Generator, first_seq: int = 100_000) -> list[bytes]:
    return [encode(Sample(seq=first_seq + i, t=0.01 * i, y=rng.normal(size=2),
                          psi=rng.normal(size=(2, 6)))) for i in range(count)]


def test_a_batch_of_our_own_samples_decodes_whole_and_equals_the_per_message_path() -> None:
    rng = np.random.default_rng(1)
    payloads = samples_2_6(300, rng, first_seq=65_400)  # seq crosses the uint16 → uint32 form
    layout = LAYOUTS["psi (2, 6)"]
    result = decode_canonical_samples(payloads, layout)
    assert result.ok.all()
    assert result.u is None
    assert result.psi is not None
    assert result.seq.tolist() == list(range(65_400, 65_700))
    for array in (result.seq, result.t, result.y, result.psi):
        assert array.flags.c_contiguous
        assert array.flags.aligned
        assert array.flags.writeable
    check_rows(payloads, layout, result, uniform=True)
    assert decode_canonical_samples(payloads, SPECS["psi (2, 6)"]).ok.all()  # a spec works too


def test_an_empty_call_returns_empty_columns() -> None:
    result = decode_canonical_samples([], LAYOUTS["lib+u (2, 4)"])
    assert result.ok.shape == (0,)
    assert result.y.shape == (0, 2)
    assert result.u is None
    assert result.psi is None


def test_the_verdict_depends_only_on_the_shape_and_flags_of_the_layout() -> None:
    rng = np.random.default_rng(2)
    payloads = samples_2_6(40, rng)
    payloads[3] = payloads[3][:-1]
    other = SampleLayout.of(PlantSpec(n_states=2, n_params=6, dt=0.5, lambda_x=0.9, R_x=3.0))
    assert other.spec != LAYOUTS["psi (2, 6)"].spec
    a = decode_canonical_samples(payloads, LAYOUTS["psi (2, 6)"])
    b = decode_canonical_samples(payloads, other)
    for x, y in zip(a, b, strict=True):
        if x is None or y is None:
            assert x is y
        else:
            assert np.array_equal(x, y)
    assert a.ok.sum() == 39
    # Another shape refuses them all, as the model does.
    assert not decode_canonical_samples(payloads, LAYOUTS["psi (3, 30)"]).ok.any()


def test_every_seq_width_in_one_call_and_seq_above_int64_is_refused() -> None:
    layout = LAYOUTS["psi+u (1, 3)"]
    y, psi = np.array([0.5]), np.ones((1, 3))
    seqs = [0, 127, 128, 255, 256, 65_535, 65_536, 2**32 - 1, 2**32, 2**63 - 1]
    payloads = [canonical(s, 0.5, y, None, psi) for s in seqs]
    too_big = bytearray(canonical(2**63 - 1, 0.5, y, None, psi))
    too_big[9] = 0x80  # 0xcf then 2^63: a valid msgpack uint the model refuses
    payloads.append(bytes(too_big))
    result = decode_canonical_samples(payloads, layout)
    assert result.ok.tolist() == [True] * len(seqs) + [False]
    assert result.seq[: len(seqs)].tolist() == seqs
    assert isinstance(model(payloads[-1], layout.spec), SchemaError)
    check_rows(payloads, layout, result, uniform=True)


def test_non_finite_values_anywhere_are_refused() -> None:
    layout = LAYOUTS["psi+u (1, 3)"]
    good = canonical(7, 0.5, np.array([1e308]), np.array([-2.0]), np.full((1, 3), -1e308))
    payloads = [good]
    for field, shape in (("t", None), ("y", (1,)), ("u", (1,)), ("psi", (1, 3))):
        for bad in (np.nan, np.inf, -np.inf):
            values: dict[str, Any] = {"t": 0.5, "y": np.array([1.0]), "u": np.array([2.0]),
                                      "psi": np.ones((1, 3))}
            if shape is None:
                values[field] = bad
            else:
                values[field] = np.zeros(shape)
                values[field].flat[-1] = bad
            payloads.append(canonical(7, values["t"], values["y"], values["u"], values["psi"]))
    result = decode_canonical_samples(payloads, layout)
    assert result.ok.tolist() == [True] + [False] * 12
    assert all(isinstance(model(x, layout.spec), SchemaError) for x in payloads[1:])
    check_rows(payloads, layout, result, uniform=True)


def test_anything_but_bytes_is_left_to_the_caller() -> None:
    class Bytes(bytes):
        pass

    rng = np.random.default_rng(3)
    good = samples_2_6(4, rng)
    payloads: list[Any] = [good[0], bytearray(good[1]), Bytes(good[2]), None, "text", good[3],
                           memoryview(good[1]), b""]
    result = decode_canonical_samples(payloads, LAYOUTS["psi (2, 6)"])
    assert result.ok.tolist() == [True, False, False, False, False, True, False, False]
    with pytest.raises(SchemaError):
        decode_sample_fast(Bytes(good[2]), MSGPACK, LAYOUTS["psi (2, 6)"])


def _library_payloads() -> tuple[list[bytes], list[bool]]:
    """Samples of the (1, 2) library plant, 5 with Ψ and 3 without, interleaved."""
    with_psi = [True, False, True, True, False, True, False, True]
    payloads = [canonical(10 + i, 0.1 * i, np.array([0.1 * i]), None,
                          np.array([[0.5 * i, -1.0]]) if flag else None)
                for i, flag in enumerate(with_psi)]
    return payloads, with_psi


def test_mixed_psi_and_no_psi_in_one_call() -> None:
    payloads, with_psi = _library_payloads()
    layout = LAYOUTS["lib (1, 2)"]
    mixed = decode_canonical_samples(payloads, layout, mixed=True)
    assert mixed.ok.all()
    assert mixed.has_psi.tolist() == with_psi
    assert mixed.psi is not None
    assert not mixed.psi[~mixed.has_psi].any()  # rows without Ψ hold zeros
    check_rows(payloads, layout, mixed, uniform=False)
    uniform = decode_canonical_samples(payloads, layout)
    assert uniform.ok.tolist() == with_psi  # the 3 without Ψ go to the per-message path
    check_rows(payloads, layout, uniform, uniform=True)
    fewer = decode_canonical_samples([x for x, f in zip(payloads, with_psi, strict=True)
                                      if not f] + payloads[:1], layout)
    assert fewer.ok.tolist() == [True, True, True, False]  # now Ψ is the rarer kind
    assert fewer.psi is None


def test_a_tie_keeps_the_rows_without() -> None:
    payloads, _ = _library_payloads()
    pair = [payloads[0], payloads[1]]  # one with Ψ, one without
    result = decode_canonical_samples(pair, LAYOUTS["lib (1, 2)"])
    assert result.ok.tolist() == [False, True]
    assert result.psi is None


def test_mixed_u_nil_and_present_and_every_length_in_one_call() -> None:
    layout = LAYOUTS["psi+u (1, 3)"]
    rng = np.random.default_rng(4)
    payloads = [canonical(int(rng.integers(0, 2**40)) >> int(rng.integers(0, 40)),
                          float(rng.normal()), rng.normal(size=1),
                          rng.normal(size=1) if i % 3 else None, rng.normal(size=(1, 3)))
                for i in range(120)]
    mixed = decode_canonical_samples(payloads, layout, mixed=True)
    assert mixed.ok.all()
    assert mixed.has_u.tolist() == [bool(i % 3) for i in range(120)]
    check_rows(payloads, layout, mixed, uniform=False)
    uniform = decode_canonical_samples(payloads, layout)
    assert uniform.ok.tolist() == mixed.has_u.tolist()
    check_rows(payloads, layout, uniform, uniform=True)


def test_u_is_required_for_a_library_with_inputs_and_psi_without_one() -> None:
    y = np.array([0.1, 0.2])
    lib_u = [canonical(1, 0.0, y, None, None), canonical(2, 0.0, y, np.ones(1), None)]
    assert decode_canonical_samples(lib_u, LAYOUTS["lib+u (2, 4)"]).ok.tolist() == [False, True]
    no_psi = [canonical(1, 0.0, y, None, None), canonical(2, 0.0, y, None, np.ones((2, 6)))]
    assert decode_canonical_samples(no_psi, LAYOUTS["psi (2, 6)"]).ok.tolist() == [False, True]


def test_our_own_encoder_with_an_empty_u_is_canonical() -> None:
    spec = SPECS["psi (2, 6)"]  # m = 0: u may be sent as an empty array
    payload = encode(Sample(seq=3, t=1.0, y=np.ones(2), u=np.zeros(0), psi=np.ones((2, 6))))
    result = decode_canonical_samples([payload], spec)
    assert result.ok.tolist() == [True]
    assert result.u is not None
    assert result.u.shape == (1, 0)


# --- decode_canonical_samples: properties --------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)
seqs = st.one_of(st.integers(0, 127), st.integers(128, 2**16), st.integers(2**16, 2**32),
                 st.integers(2**32, 2**63 - 1))


@st.composite
def sample_payloads(draw: st.DrawFn, layout: SampleLayout) -> bytes:
    """A canonical payload for `layout`'s shape (u and Ψ present or nil, whatever the flags)."""
    n, m, p = layout.n, layout.m, layout.p

    def arr(*shape: int) -> np.ndarray:
        return draw(hnp.arrays(np.float64, shape, elements=finite))

    u = arr(m) if draw(st.booleans()) else None
    psi = arr(n, p) if draw(st.booleans()) else None
    return canonical(draw(seqs), draw(finite), arr(n), u, psi)


@st.composite
def mutated(draw: st.DrawFn, payload: bytes, others: list[bytes]) -> Any:
    """`payload`, or one of many ways to break it (some still valid, most not)."""
    how = draw(st.sampled_from(["keep", "keep", "flip", "set", "cut", "append", "nan", "other",
                                "object", "seq", "swap"]))
    if how == "flip":
        at = draw(st.integers(0, len(payload) - 1))
        return payload[:at] + bytes((payload[at] ^ (1 << draw(st.integers(0, 7))),)) + (
            payload[at + 1 :])
    if how == "set":
        at = draw(st.integers(0, len(payload) - 1))
        value = draw(st.sampled_from([0x00, 0x7F, 0xFF, 0xC0, 0xCB, 0xC7, 0x01, 0x02]))
        return payload[:at] + bytes((value,)) + payload[at + 1 :]
    if how == "cut":
        return payload[: draw(st.integers(0, len(payload) - 1))]
    if how == "append":
        return payload + draw(st.binary(min_size=1, max_size=9))
    if how == "nan":  # an all-ones exponent somewhere in the last 8·k bytes (the values)
        at = len(payload) - 1 - 8 * draw(st.integers(0, 3))
        return payload[:at - 1] + b"\xf8\x7f" + payload[at + 1 :]
    if how == "other":
        return draw(st.sampled_from(others))
    if how == "object":
        return draw(st.sampled_from([bytearray(payload), None, payload.decode("latin-1")]))
    if how == "seq":  # seq written in a wider form than the shortest: valid msgpack
        obj = msgpack.unpackb(payload)
        head = payload.index(b"\xa1t")
        return payload[:8] + b"\xcf" + struct.pack(">Q", obj["seq"]) + payload[head:]
    if how == "swap":  # fields out of order: valid, not canonical
        obj = msgpack.unpackb(payload)
        return msgpack.packb(dict(reversed(list(obj.items()))))
    return payload


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_rows_are_ok_exactly_when_the_positional_parser_accepts_and_then_equal_the_model(
    data: st.DataObject,
) -> None:
    name = data.draw(st.sampled_from(sorted(LAYOUTS)))
    layout = LAYOUTS[name]
    others = [encode(Sample(seq=1, t=0.0, y=np.ones(2), psi=np.ones((2, k)))) for k in (5, 6)]
    base = data.draw(st.lists(sample_payloads(layout), min_size=1, max_size=12))
    payloads = [data.draw(mutated(x, others)) for x in base]
    results = {mode: decode_canonical_samples(payloads, layout, mixed=mode == "mixed")
               for mode in ("mixed", "uniform")}
    expected = [positional(x, layout) for x in payloads]
    assert results["mixed"].ok.tolist() == expected
    assert not (results["uniform"].ok & ~results["mixed"].ok).any()
    check_rows(payloads, layout, results["mixed"], uniform=False)
    check_rows(payloads, layout, results["uniform"], uniform=True)


def test_a_large_random_mix_agrees_with_the_positional_parser() -> None:
    """Thousands of payloads of many lengths and forms in one call (grouping, sub-groups)."""
    rng = np.random.default_rng(5)
    layout = LAYOUTS["psi+u (1, 3)"]
    payloads: list[Any] = []
    for i in range(3000):
        seq = int(rng.integers(0, 2**63)) >> int(rng.integers(0, 63))
        payload = canonical(seq, float(rng.normal()), rng.normal(size=1),
                            rng.normal(size=1) if i % 2 else None, rng.normal(size=(1, 3)))
        if i % 7 == 0:
            at = int(rng.integers(0, len(payload)))
            payload = payload[:at] + bytes((int(rng.integers(0, 256)),)) + payload[at + 1 :]
        elif i % 11 == 0:
            payload = payload[: int(rng.integers(0, len(payload)))]
        payloads.append(payload)
    result = decode_canonical_samples(payloads, layout, mixed=True)
    assert result.ok.tolist() == [positional(x, layout) for x in payloads]
    assert 2000 < int(result.ok.sum()) < 3000
    check_rows(payloads[::10], layout, decode_canonical_samples(payloads[::10], layout,
                                                                mixed=True), uniform=False)


# --- the positional parser itself ---------------------------------------------------------------


def test_a_layout_stays_hashable_comparable_and_picklable() -> None:
    """The service keys dicts by layout and may pickle them; the precomputed plans inside
    must not change that."""
    spec = SPECS["lib+u (2, 4)"]
    a, b = SampleLayout.of(spec), SampleLayout.of(PlantSpec(library=LIB_U, dt=0.01))
    assert a == b
    assert hash(a) == hash(b)
    assert {a: 1}[b] == 1
    assert a != LAYOUTS["psi (2, 6)"]
    again = pickle.loads(pickle.dumps(a))
    assert again == a
    payload = canonical(5, 0.5, np.ones(2), np.ones(1), None)
    got = decode_canonical_samples([payload], again)
    assert got.ok.tolist() == [True]
    assert codec._canonical_sample(payload, again) is not None


def test_the_positional_parser_refuses_a_change_to_any_fixed_byte() -> None:
    """Each byte that is not a value (seq, t, y, u, Ψ) is checked: change it, and the parser
    refuses (the general path then decides)."""
    layout = LAYOUTS["psi+u (1, 3)"]
    payload = canonical(70_000, 1.5, np.array([0.25]), np.array([-1.0]), np.ones((1, 3)))
    values = {range(9, 13), range(16, 24)}  # seq's 4 bytes, t's 8 bytes
    plan = layout.canonical.plans[len(payload) << 4 | 4]
    assert plan.u0 is not None
    assert plan.psi0 is not None
    values |= {range(plan.y0, plan.y1), range(plan.u0, plan.u1), range(plan.psi0, plan.length)}
    value_bytes = {i for r in values for i in r}
    assert len(value_bytes) == 4 + 8 + 8 * 5
    for at in range(len(payload)):
        changed = payload[:at] + bytes((payload[at] ^ 0x10,)) + payload[at + 1 :]
        parsed = codec._canonical_sample(changed, layout)
        assert (parsed is not None) == (at in value_bytes), at
        assert bool(decode_canonical_samples([changed], layout).ok[0]) == (at in value_bytes)


# --- encode_param_update ------------------------------------------------------------------------

plant_ids = st.from_regex(r"[A-Za-z0-9_.-]{1,128}", fullmatch=True)
counters = st.one_of(st.integers(0, 127), st.integers(128, 300), st.integers(0, 2**17),
                     st.integers(0, 2**33), st.integers(0, 2**63 - 1))


def vectors(max_size: int = 7) -> st.SearchStrategy[np.ndarray]:
    return st.integers(0, max_size).flatmap(
        lambda k: hnp.arrays(np.float64, (k,), elements=finite))


def reference_update(*args: Any) -> bytes | SchemaError:
    """encode(ParamUpdate(...)), with the model's refusal as the SchemaError decode gives."""
    names = codec._PARAM_FIELDS[1:]
    try:
        msg = ParamUpdate(**dict(zip(names, args, strict=True)))
    except ValidationError as exc:
        return codec.schema_error(exc)
    try:
        return encode(msg)
    except SchemaError as error:
        return error


def outcome(fn: Callable[[], T]) -> T | SchemaError:
    try:
        return fn()
    except SchemaError as error:
        return error


def assert_same(got: bytes | SchemaError, want: bytes | SchemaError) -> None:
    if isinstance(want, SchemaError):
        assert isinstance(got, SchemaError), "accepted what the model refuses"
        assert (got.argument, got.expected, got.received) == (
            want.argument, want.expected, want.received)
    else:
        assert got == want


@settings(max_examples=150, deadline=None)
@given(plant_id=plant_ids, epoch=counters, seq=counters, t=finite, theta=vectors(),
       theta_std=vectors(), x_hat=vectors(3), innovation=vectors(3),
       nis=st.floats(0.0, allow_infinity=False) | st.just(-0.0))
def test_param_update_bytes_equal_the_general_encoder(
    plant_id: str, epoch: int, seq: int, t: float, theta: np.ndarray, theta_std: np.ndarray,
    x_hat: np.ndarray, innovation: np.ndarray, nis: float,
) -> None:
    args = (plant_id, epoch, seq, t, theta, theta_std, x_hat, innovation, nis)
    got = encode_param_update(*args)
    assert got == reference_update(*args)
    back = decode(got, MSGPACK, ParamUpdate)
    assert back.seq == seq
    assert bits(back.nis) == bits(nis)
    assert same(back.theta, theta)


def _args() -> list[Any]:
    rng = np.random.default_rng(6)
    return ["plant-7", 3, 123_456, 12.5, rng.normal(size=6), rng.random(6), rng.normal(size=2),
            rng.normal(size=2), 0.7]


FIELDS = codec._PARAM_FIELDS[1:]
INVALID: dict[str, list[Any]] = {
    "plant_id": ["", "a/b", "a b", "x" * 129, "é", "a\n", 7, None, b"a/b"],
    "epoch": [-1, 2**63, True, 1.0, "1", None],
    "seq": [-1, 2**63, 2**64, False, 2.5, None],
    "t": [np.nan, np.inf, -np.inf, True, "1.0", None],
    "theta": [np.ones((2, 3)), np.array([1.0, np.nan]), np.array([np.inf]), "abc", 1.0,
              np.ones(5000), [1.0, True]],
    "theta_std": [np.array([-np.inf]), None],
    "x_hat": [np.array([1.0, np.nan]), np.array(["a"])],
    "innovation": [np.array([1.0, np.inf, 2.0]), {"a": 1}],
    "nis": [-1.0, -1e-300, np.nan, np.inf, True, "0"],
}


@pytest.mark.parametrize(("field", "value"),
                         [(f, v) for f, values in INVALID.items() for v in values])
def test_param_update_refuses_what_the_model_refuses(field: str, value: Any) -> None:
    args = _args()
    args[FIELDS.index(field)] = value
    want = reference_update(*args)
    assert isinstance(want, SchemaError)
    error = outcome(lambda: encode_param_update(*args))
    assert_same(error, want)
    assert isinstance(error, SchemaError)
    assert error.argument == (field if value is not INVALID["theta"][5] else "<message>")


@pytest.mark.parametrize(("field", "value"), [
    ("plant_id", b"abc"), ("epoch", np.int64(5)), ("seq", np.uint32(70_000)),
    ("t", np.float64(0.5)), ("t", 3),
    ("nis", np.float32(0.25)), ("nis", 0), ("theta", [1.0, 2]), ("theta", (0.5,)),
    ("theta", np.arange(6)), ("theta", np.ones(6, dtype=np.float32)),
    ("theta_std", np.ones(12)[::2]), ("x_hat", np.ones(2, dtype=">f8")),
    ("innovation", np.array([1e308, -5e-324])),
])
def test_other_accepted_types_give_the_general_encoders_bytes(field: str, value: Any) -> None:
    args = _args()
    args[FIELDS.index(field)] = value
    want = reference_update(*args)
    assert isinstance(want, bytes)
    assert encode_param_update(*args) == want


def test_the_service_types_never_need_the_model(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_model(*args: Any) -> bytes:
        raise AssertionError("the direct encoder fell back to the model")

    monkeypatch.setattr(codec, "_model_param_update", no_model)
    group = np.random.default_rng(7).normal(size=(4, 6))
    for seq in (0, 200, 70_000, 2**40):
        encode_param_update("p.1", 0, seq, -0.0, group[1], np.abs(group[2]), group[3, :2],
                            group[0, ::3], 0.0)
    encode_param_update("q" * 128, 2**63 - 1, 2**63 - 1, 1e308, np.zeros(0), np.zeros(0),
                        np.full(3, 1e308), np.zeros(1), 1e308)


# --- encode_param_updates -----------------------------------------------------------------------


def per_row(ids: list[str], columns: list[Any]) -> list[bytes]:
    """The single encoder on each row, with the Python types the service passes."""
    out = []
    for i in range(len(ids)):
        row: list[Any] = [int(c[i]) if k < 2 else float(c[i]) if k in (2, 7) else c[i]
                          for k, c in enumerate(columns)]
        out.append(encode_param_update(ids[i], *row))
    return out


def updates(ids: list[str], columns: list[Any]) -> list[bytes]:
    return encode_param_updates(ids, *columns)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_many_param_updates_equal_one_by_one(data: st.DataObject) -> None:
    N = data.draw(st.integers(0, 60))
    p, n = data.draw(st.integers(0, 7)), data.draw(st.integers(0, 3))
    ids = data.draw(st.lists(st.sampled_from(["a", "plant-1", "plant-22", "x" * 40]) | plant_ids,
                             min_size=N, max_size=N))
    # few distinct forms, so that both the shared-matrix and the row-by-row parts run
    small = st.sampled_from([0, 1, 127, 128, 300, 70_000, 2**33, 2**63 - 1]) | counters
    epoch = np.array(data.draw(st.lists(small, min_size=N, max_size=N)), dtype=np.uint64)
    seq = np.array(data.draw(st.lists(small, min_size=N, max_size=N)), dtype=np.uint64)
    floats = hnp.arrays(np.float64, (N,), elements=finite)
    t = data.draw(floats)
    nis = np.abs(data.draw(floats))
    theta, theta_std = (data.draw(hnp.arrays(np.float64, (N, p), elements=finite))
                        for _ in range(2))
    x_hat, innovation = (data.draw(hnp.arrays(np.float64, (N, n), elements=finite))
                         for _ in range(2))
    columns = [epoch, seq, t, theta, theta_std, x_hat, innovation, nis]
    got = encode_param_updates(ids, *columns)
    assert got == per_row(ids, columns)
    assert all(type(x) is bytes for x in got)


def _fleet(N: int, rng: np.random.Generator) -> tuple[list[str], list[Any]]:
    ids = [f"plant-{i:05d}" for i in range(N)]
    return ids, [np.arange(N) % 100, 100_000 + 10 * np.arange(N), rng.normal(size=N),
                 rng.normal(size=(N, 6)), rng.random((N, 6)), rng.normal(size=(N, 2)),
                 rng.normal(size=(N, 2)), rng.random(N)]


def test_a_uniform_fleet_and_a_mixed_one_take_the_vectorised_path(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(8)
    ids, columns = _fleet(500, rng)
    want = per_row(ids, columns)
    mixed_ids = [("p" * (1 + i % 3)) + str(i) for i in range(500)]
    mixed_columns = [columns[0] * (1 + np.arange(500) % 3) ** 8, columns[1] << (np.arange(500)
                     % 40), *columns[2:]]
    want_mixed = per_row(mixed_ids, mixed_columns)

    def no_rows(*args: Any) -> bytes:
        raise AssertionError("fell back to one by one")

    monkeypatch.setattr(codec, "encode_param_update", no_rows)
    assert encode_param_updates(ids, *columns) == want
    assert encode_param_updates(mixed_ids, *mixed_columns) == want_mixed
    lists = [c.tolist() if c.ndim == 1 else c for c in columns]  # lists of int / float
    assert encode_param_updates(ids, *lists) == want
    wide = np.repeat(columns[3], 2, axis=1)  # a strided (non-contiguous) view of it
    assert updates(ids, [*columns[:3], wide[:, ::2], *columns[4:]]) == want
    for few in (1, 7, 15):  # fewer rows than _SMALL_GROUP: each joined from its parts
        assert few < codec._SMALL_GROUP
        assert updates(ids[:few], [c[:few] for c in columns]) == want[:few]
        assert updates(mixed_ids[-few:], [c[-few:] for c in mixed_columns]) == want_mixed[-few:]
        head, tail = [c[:few] for c in columns[:3]], [c[:few] for c in columns[4:]]
        assert updates(ids[:few], [*head, wide[:few, ::2], *tail]) == want[:few]


def test_many_param_updates_refuse_the_first_invalid_row() -> None:
    rng = np.random.default_rng(9)
    ids, columns = _fleet(50, rng)
    bad_theta = columns[3].copy()
    bad_theta[30, 2] = np.nan
    bad_theta[40, 0] = np.inf
    error = outcome(lambda: updates(ids, [*columns[:3], bad_theta, *columns[4:]]))
    assert isinstance(error, SchemaError)
    want = reference_update(ids[30], 30, int(columns[1][30]), float(columns[2][30]),
                            bad_theta[30], *(c[30] for c in columns[4:]))
    assert_same(error, want)
    bad_ids = [*ids[:10], "no/slash", *ids[11:]]
    error = outcome(lambda: encode_param_updates(bad_ids, *columns))
    assert isinstance(error, SchemaError)
    assert error.argument == "plant_id"
    negative = columns[0] - 5
    error = outcome(lambda: updates(ids, [negative, *columns[1:]]))
    assert isinstance(error, SchemaError)
    assert error.argument == "epoch"
    huge = columns[1].astype(np.uint64)
    huge[7] = 2**63
    error = outcome(lambda: updates(ids, [columns[0], huge, *columns[2:]]))
    assert isinstance(error, SchemaError)
    assert error.argument == "seq"
    flags = [True] * 50
    error = outcome(lambda: updates(ids, [flags, *columns[1:]]))
    assert isinstance(error, SchemaError)
    assert error.argument == "epoch"


def test_many_param_updates_refuse_columns_of_another_length() -> None:
    ids, columns = _fleet(5, np.random.default_rng(10))
    error = outcome(lambda: updates(ids, [*columns[:4], columns[4][:4], *columns[5:]]))
    assert isinstance(error, SchemaError)
    assert error.argument == "theta_std"
    assert error.received == "4 rows"
    error = outcome(lambda: updates(ids, [3, *columns[1:]]))
    assert isinstance(error, SchemaError)
    assert error.argument == "epoch"


# --- the canonical SampleBatch (decode_batch_fast / decode_samples_fast) -------------------------
#
# The oracle is the model path: ``decode(…, SampleBatch)`` + ``PlantSpec.check_batch``. Every
# payload, valid or not, must get the same verdict from the fast functions, the same values bit
# for bit, or the same SchemaError (argument, expected, received).


def batch_payload(seq: Any, t: Any, y: Any, u: Any, psi: Any, **extra: Any) -> bytes:
    """A SampleBatch laid out as the service's encoder writes it (every field, in order), from
    msgpack + struct only; arrays are written as given (any shape), `extra` appended."""
    fields = {"v": 1, "seq": seq, "t": t, "y": y, "u": u, "psi": psi, **extra}
    out: bytes = msgpack.packb({key: ext(value) if isinstance(value, np.ndarray) else value
                                for key, value in fields.items()})
    return out


def model_batch(payload: object, spec: PlantSpec) -> SampleBatch | SchemaError:
    try:
        batch = decode(payload, MSGPACK, SampleBatch)  # type: ignore[arg-type]
        spec.check_batch(batch)
    except SchemaError as error:
        return error
    return batch


def general_samples(payload: object, layout: SampleLayout) -> Any:
    """decode_samples_fast without the positional batch parser (the path it falls back to)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(codec, "_canonical_batch", lambda *args: None)
        return outcome(lambda: codec.decode_samples_fast(payload, MSGPACK, layout))  # type: ignore[arg-type]


def assert_same_outcome(got: Any, want: Any) -> None:
    """Equal SchemaErrors, or equal batches: seq as int64, every column bit for bit, and the
    fast result's arrays read-only, C-contiguous, aligned."""
    if isinstance(want, SchemaError):
        assert isinstance(got, SchemaError), f"accepted what the model refuses: {want}"
        assert (got.argument, got.expected, got.received) == (
            want.argument, want.expected, want.received)
        return
    assert isinstance(got, codec.FastBatch), got
    assert got.seq.dtype == np.int64
    assert got.seq.tolist() == list(want.seq)
    for name in ("t", "y", "u", "psi"):
        mine, theirs = getattr(got, name), getattr(want, name)
        assert same(mine, theirs), name
        if mine is not None:
            assert mine.dtype == np.float64
    for array in got[:5]:
        if array is not None:
            assert array.flags.c_contiguous
            assert array.flags.aligned
            assert not array.flags.writeable


def check_batch_payload(payload: Any, layout: SampleLayout) -> SampleBatch | SchemaError:
    """Both fast functions against the model path (and decode_samples_fast against its general
    path, for payloads that are Samples or not messages at all); returns the model's verdict."""
    want = model_batch(payload, layout.spec)
    assert_same_outcome(outcome(lambda: codec.decode_batch_fast(payload, MSGPACK, layout)), want)
    many = outcome(lambda: codec.decode_samples_fast(payload, MSGPACK, layout))
    general = general_samples(payload, layout)
    if isinstance(general, SchemaError):
        assert isinstance(many, SchemaError)
        assert (many.argument, many.expected, many.received) == (
            general.argument, general.expected, general.received)
    else:
        assert isinstance(many, codec.FastBatch)
        assert many.seq.tolist() == general.seq.tolist()
        for name in ("t", "y", "u", "psi"):
            assert same(getattr(many, name), getattr(general, name)), name
    if not isinstance(want, SchemaError):
        assert_same_outcome(many, want)
    return want


def canonical_batch(payload: object, layout: SampleLayout) -> bool:
    return type(payload) is bytes and codec._canonical_batch(payload, layout) is not None


BATCH_SPECS = [
    *SPECS.values(),
    PlantSpec(n_states=1, n_params=1, dt=0.01),
    PlantSpec(n_states=4, n_params=8, n_inputs=3, dt=0.01),
    PlantSpec(library=CandidateLibrary.polynomial(2, 1, degree=1), dt=0.01),
    PlantSpec(library=CandidateLibrary.polynomial(3, 2, degree=2), dt=0.01),  # (3, 2, 63)
]
BATCH_LAYOUTS = [SampleLayout.of(spec) for spec in BATCH_SPECS]
SEQ_MAX = 2**63 - 1


def mixed_seq(K: int, rng: np.random.Generator, start: int | None = None) -> list[int]:
    """K strictly increasing seqs, often crossing a msgpack width (128, 256, 2^16, 2^32)."""
    if start is None:
        start = int(rng.choice([0, 100, 120, 250, 65_500, 2**32 - 40, 2**63 - 10_000]))
    steps = rng.integers(1, 1 + int(rng.choice([1, 3, 1000, 2**20])), K - 1).tolist()
    seq = [start]
    for step in steps:  # Python ints: no int64 overflow near 2^63
        seq.append(seq[-1] + int(step))
    return seq if seq[-1] <= SEQ_MAX else [x - (seq[-1] - SEQ_MAX) for x in seq]


def columns(layout: SampleLayout, K: int, rng: np.random.Generator
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """t, y, u, Ψ of K rows, with some special (finite) values."""
    n, m, p = layout.n, layout.m, layout.p
    specials = np.array([0.0, -0.0, 5e-324, -1.7976931348623157e308, 2.0**53, 1e-300])

    def values(*shape: int) -> np.ndarray:
        out = rng.normal(0.0, 10.0 ** int(rng.integers(-3, 4)), shape)
        mask = rng.random(shape) < 0.1
        out[mask] = rng.choice(specials, int(mask.sum()))
        return out

    return values(K), values(K, n), values(K, m), values(K, n, p)


def test_our_batch_encoding_is_the_reference_layout_and_takes_the_positional_parser(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(11)

    def nothing_else(*args: Any) -> Any:
        raise AssertionError("a canonical batch was unpacked or sent to the model path")

    cases = []
    for layout in BATCH_LAYOUTS:
        for K in (1, 2, 15, 16, 40, 300):
            t, y, u, psi = columns(layout, K, rng)
            for with_u in (False, True):
                for with_psi in (False, True):
                    if (layout.inputs_required and not with_u) or not (layout.library
                                                                       or with_psi):
                        continue
                    batch = SampleBatch(seq=mixed_seq(K, rng), t=t, y=y,
                                        u=u if with_u else None, psi=psi if with_psi else None)
                    payload = encode(batch)
                    assert payload == batch_payload(batch.seq, t, y, batch.u, batch.psi)
                    cases.append((payload, layout, batch))
    monkeypatch.setattr(codec, "_unpack", nothing_else)
    monkeypatch.setattr(codec, "_model_batch", nothing_else)
    for payload, layout, batch in cases:
        for spec in (layout, layout.spec):
            for fast in (codec.decode_batch_fast, codec.decode_samples_fast):
                assert_same_outcome(fast(payload, MSGPACK, spec), batch)
    monkeypatch.undo()
    for payload, layout, _ in cases[::7]:
        assert_same_outcome(codec.decode_batch_fast(payload, MSGPACK, layout),
                            model_batch(payload, layout.spec))


def test_the_ext_headers_equal_msgpacks_at_every_length_form() -> None:
    """ext 8 / 16 / 32 around their limits, and empty u rows (m = 0)."""
    for shape in [(1,), (31,), (32,), (4095, 2), (4096, 2), (4, 0), (300, 2), (100, 3, 30),
                  (4096, 1, 1), (2, 32, 1024)]:
        assert codec._ext_head(shape) == codec._ext_header(shape), shape


def test_seq_in_every_width_and_mixed_and_at_the_limits() -> None:
    layout = LAYOUTS["psi+u (1, 3)"]
    rng = np.random.default_rng(12)
    seqs_ = [[0], [127], [0, 1, 2, 127], [127, 128], [128, 255, 256], [255, 65_535, 65_536],
             [2**32 - 1, 2**32], [2**63 - 2, 2**63 - 1], [0, 128, 256, 65_536, 2**32, 2**62],
             list(range(100, 1100)), list(range(65_000, 66_000, 3))]
    for seq in seqs_:
        K = len(seq)
        t, y, u, psi = columns(layout, K, rng)
        payload = batch_payload(seq, t, y, u, psi)
        assert isinstance(check_batch_payload(payload, layout), SampleBatch)
        assert canonical_batch(payload, layout), seq
    y, psi = np.ones((2, 1)), np.ones((2, 1, 3))
    refused: dict[str, list[Any]] = {
        "2^63": [1, 2**63], "2^63 uint 64 only": [2**63 - 1, 2**63], "2^64-1": [0, 2**64 - 1],
        "equal": [5, 5], "decreasing": [6, 5],
        "negative": [-1, 5], "a float": [1, 2.0], "true": [True, 2], "nil": [None, 3],
        "a string": [1, "2"], "not increasing late": [126, 127, 128, 128],
    }
    for name, seq in refused.items():
        rows = len(seq)
        payload = batch_payload(seq, np.zeros(rows), np.ones((rows, 1)), None,
                                np.ones((rows, 1, 3)))
        assert isinstance(check_batch_payload(payload, layout), SchemaError), name
        assert not canonical_batch(payload, layout), name
    # Valid msgpack our encoder does not write: non-shortest ints, a 16-bit array header for
    # a short seq. Not all of it is parsed by position, but all of it agrees with the model.
    base = batch_payload([1, 2], np.zeros(2), y, None, psi)
    wide = base.replace(b"\xa3seq\x92\x01\x02", b"\xa3seq\x92\xcc\x01\xcf" + bytes(7) + b"\x02")
    wide_all = base.replace(b"\xa3seq\x92\x01\x02", b"\xa3seq\x92\xcd\x00\x01\xcd\x00\x02")
    long_header = base.replace(b"\xa3seq\x92", b"\xa3seq\xdc\x00\x02")
    for payload in (wide, wide_all, long_header):
        assert payload != base
        assert isinstance(check_batch_payload(payload, layout), SampleBatch)
    # Widths alternating (more runs than a shortest-form seq can have): the general path's.
    K = 12
    ints = b"".join(bytes((i,)) if i % 2 else b"\xcc" + bytes((i,)) for i in range(K))
    many_runs = batch_payload(list(range(K)), np.zeros(K), np.ones((K, 1)), None,
                              np.ones((K, 1, 3))).replace(bytes(range(K)), ints, 1)
    assert isinstance(check_batch_payload(many_runs, layout), SampleBatch)
    assert not canonical_batch(many_runs, layout)


def test_batch_sizes_from_one_to_the_limit_and_beyond() -> None:
    layout = LAYOUTS["lib (1, 2)"]
    for K in (1, limits.MAX_BATCH):
        payload = batch_payload(list(range(K)), np.zeros(K), np.ones((K, 1)), None, None)
        assert isinstance(check_batch_payload(payload, layout), SampleBatch)
        assert canonical_batch(payload, layout)
    for K in (0, limits.MAX_BATCH + 1):
        payload = batch_payload(list(range(K)), np.zeros(K), np.ones((K, 1)), None, None)
        assert isinstance(check_batch_payload(payload, layout), SchemaError)
        assert not canonical_batch(payload, layout)


def test_the_rules_of_the_model_hold_on_the_canonical_layout() -> None:
    """Canonical-looking payloads breaking one rule each: refused alike, never by position."""
    rng = np.random.default_rng(13)
    for layout in BATCH_LAYOUTS:
        K = 6
        n, m, p = layout.n, layout.m, layout.p
        seq = mixed_seq(K, rng)
        t, y, u, psi = columns(layout, K, rng)
        u_ok = u if layout.inputs_required or m else None
        psi_ok = None if layout.library else psi
        assert isinstance(check_batch_payload(batch_payload(seq, t, y, u_ok, psi_ok), layout),
                          SampleBatch)
        variants: dict[str, bytes] = {
            "t short": batch_payload(seq, t[1:], y, u_ok, psi_ok),
            "t 2-D": batch_payload(seq, t[:, None], y, u_ok, psi_ok),
            "y short": batch_payload(seq, t, y[1:], u_ok, psi_ok),
            "y wrong n": batch_payload(seq, t, np.ones((K, n + 1)), u_ok, psi_ok),
            "u wrong m": batch_payload(seq, t, y, np.ones((K, m + 1)), psi_ok),
            "u short": batch_payload(seq, t, y, u[1:], psi_ok),
            "psi wrong p": batch_payload(seq, t, y, u_ok, np.ones((K, n, p + 1))),
            "psi wrong n": batch_payload(seq, t, y, u_ok, np.ones((K, n + 1, p))),
            "psi short": batch_payload(seq, t, y, u_ok, psi[1:]),
            "no psi": batch_payload(seq, t, y, u_ok, None),
            "no u": batch_payload(seq, t, y, None, psi_ok),
            "an extra key": batch_payload(seq, t, y, u_ok, psi_ok, K=K),
        }
        for name, column in (("t", t), ("y", y), ("u", u), ("psi", psi)):
            for bad in (np.nan, np.inf, -np.inf) if column.size else ():
                broken = column.copy()
                broken.flat[int(rng.integers(0, broken.size))] = bad
                fields = {"t": t, "y": y, "u": u_ok, "psi": psi_ok, name: broken}
                variants[f"{name} {bad}"] = batch_payload(seq, **fields)
        variants["v 2"] = variants["no u"].replace(b"\xa1v\x01", b"\xa1v\x02")
        variants["trailing byte"] = batch_payload(seq, t, y, u_ok, psi_ok) + b"\xc0"
        for name, payload in variants.items():
            verdict = check_batch_payload(payload, layout)
            if isinstance(verdict, SchemaError):
                assert not canonical_batch(payload, layout), (name, layout)


def _value_ranges(payload: bytes, layout: SampleLayout) -> tuple[set[int], set[int]]:
    """The byte positions of seq's ints and of the float64 values of a canonical batch."""
    head = payload[8]
    K, at = (head - 0x90, 9) if head != 0xDC else (payload[9] << 8 | payload[10], 11)
    parsed = codec._canonical_batch(payload, layout)
    assert parsed is not None
    plans = layout.canonical.plans.batches[K]
    for tail, plan in plans.items():
        end = len(payload) - tail
        if payload.startswith(plan.t_tpl, end) and payload.startswith(plan.psi_tpl, end + plan.u1):
            break
    ranges = [(plan.t0, plan.t1), (plan.y0, plan.y1)]
    if plan.u0 is not None:
        ranges.append((plan.u0, plan.u1))
    if plan.psi0 is not None:
        ranges.append((plan.psi0, plan.tail))
    values = {end + i for a, b in ranges for i in range(a, b)}
    return set(range(at, end)), values


def mutation_columns(layout: SampleLayout, seed: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """t, y, u, Ψ of a 5-sample batch (u / Ψ None where the layout has none to send) whose
    values stay finite under the byte changes of the mutation tests (their exponents are far
    from all ones)."""
    K = 5
    n, m, p = layout.n, layout.m, layout.p
    rng = np.random.default_rng(seed)
    values = rng.choice([0.25, -1.0, 1.5, -3.0], 8 * K * (1 + n + m + n * p))
    t, rest = values[:K], values[K:]
    y = rest[: K * n].reshape(K, n)
    u = rest[K * n : K * (n + m)].reshape(K, m) if m else None
    psi = None if layout.library else rest[K * (n + m) : K * (n + m + n * p)].reshape(K, n, p)
    return t, y, u, psi


@pytest.mark.parametrize("name", ["psi+u (1, 3)", "lib+u (2, 4)", "lib (1, 2)", "psi (2, 6)"])
def test_every_byte_of_a_batch_mutated_agrees_with_the_model(name: str) -> None:
    """Each byte changed (three ways) in turn: the verdict, values and errors of the model;
    a change to a fixed byte is never parsed by position, one to a value always is (when
    it leaves the values finite: these stay so)."""
    layout = LAYOUTS[name]
    t, y, u, psi = mutation_columns(layout, seed=14)
    payload = encode(SampleBatch(seq=[126, 127, 128, 300, 70_000], t=t, y=y, u=u, psi=psi))
    seq_bytes, value_bytes = _value_ranges(payload, layout)
    assert isinstance(check_batch_payload(payload, layout), SampleBatch)
    for at in range(len(payload)):
        for change in (0x01, 0x10, 0x80):
            changed = payload[:at] + bytes((payload[at] ^ change,)) + payload[at + 1 :]
            verdict = check_batch_payload(changed, layout)
            if at in value_bytes:
                assert isinstance(verdict, SampleBatch)
                assert canonical_batch(changed, layout), (at, change)
            elif at not in seq_bytes:
                assert not canonical_batch(changed, layout), (at, change)
    for cut in range(len(payload)):
        check_batch_payload(payload[:cut], layout)


@st.composite
def batch_cases(draw: st.DrawFn) -> tuple[bytes, SampleLayout, bool]:
    """(payload, layout, whether it is the untouched encoding of a valid batch): a random
    batch (random plant, K, seq widths, u / Ψ present or not) written as our encoder does,
    then perhaps broken in one of many ways."""
    layout = draw(st.sampled_from(BATCH_LAYOUTS))
    K = draw(st.integers(1, 20) | st.integers(1, 300))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    seq = mixed_seq(K, rng, draw(st.none() | seqs))
    t, y, u, psi = columns(layout, K, rng)
    with_u = draw(st.booleans()) if not layout.inputs_required else draw(
        st.sampled_from([True, True, True, False]))
    with_psi = draw(st.booleans()) if layout.library else draw(
        st.sampled_from([True, True, True, False]))
    payload = encode(SampleBatch(seq=seq, t=t, y=y, u=u if with_u else None,
                                 psi=psi if with_psi else None))
    how = draw(st.sampled_from(["keep", "keep", "keep", "flip", "set", "cut", "append", "nan",
                                "seq", "shuffle", "swap", "list"]))
    if how == "flip":
        at = draw(st.integers(0, len(payload) - 1))
        payload = payload[:at] + bytes((payload[at] ^ (1 << draw(st.integers(0, 7))),)) + (
            payload[at + 1 :])
    elif how == "set":
        at = draw(st.integers(0, len(payload) - 1))
        value = draw(st.sampled_from([0x00, 0x7F, 0x80, 0xFF, 0xC0, 0xCC, 0xCF, 0xD0, 0xDC]))
        payload = payload[:at] + bytes((value,)) + payload[at + 1 :]
    elif how == "cut":
        payload = payload[: draw(st.integers(0, len(payload) - 1))]
    elif how == "append":
        payload += draw(st.binary(min_size=1, max_size=9))
    elif how == "nan":  # an all-ones exponent on a last byte of some value (of Ψ, often)
        at = len(payload) - 1 - 8 * draw(st.integers(0, 8 * K - 1))
        payload = payload[: at - 1] + b"\xf8\x7f" + payload[at + 1 :]
    elif how in ("seq", "shuffle", "swap", "list"):
        obj = msgpack.unpackb(payload)
        if how == "seq" and K > 1:  # a seq repeated, or one out of order
            i = draw(st.integers(1, K - 1))
            obj["seq"][i] = obj["seq"][i - draw(st.integers(0, 1))] - draw(st.integers(0, 1))
        elif how == "shuffle":
            obj["seq"] = draw(st.permutations(obj["seq"]))
        elif how == "swap":  # fields out of order: valid, not canonical
            obj = dict(reversed(list(obj.items())))
        elif how == "list":  # seq as an ext, or t as a msgpack list
            if draw(st.booleans()):
                obj["seq"] = ext(np.array(obj["seq"], dtype=np.float64))
            else:
                obj["t"] = t.tolist()
        payload = msgpack.packb(obj)
    return payload, layout, how == "keep"


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=batch_cases())
def test_random_batches_and_their_mutations_agree_with_the_model(
    case: tuple[bytes, SampleLayout, bool],
) -> None:
    payload, layout, untouched = case
    verdict = check_batch_payload(payload, layout)
    if untouched and isinstance(verdict, SampleBatch):
        assert canonical_batch(payload, layout)
    if canonical_batch(payload, layout):
        assert isinstance(verdict, SampleBatch)


def test_a_layout_keeps_a_bounded_number_of_batch_plans_and_still_pickles() -> None:
    layout = SampleLayout.of(PlantSpec(library=LIB, dt=0.01))
    for K in range(1, codec._BATCH_PLANS_SIZE + 40):
        payload = batch_payload(list(range(K)), np.zeros(K), np.ones((K, 1)), None, None)
        assert canonical_batch(payload, layout)
        assert len(layout.canonical.plans.batches) <= codec._BATCH_PLANS_SIZE
    again = pickle.loads(pickle.dumps(layout))
    assert again == layout
    assert hash(again) == hash(layout)
    assert canonical_batch(payload, again)


def test_anything_but_msgpack_bytes_takes_the_general_path() -> None:
    class Bytes(bytes):
        pass

    layout = LAYOUTS["psi (2, 6)"]
    batch = SampleBatch(seq=[1, 2], t=np.zeros(2), y=np.ones((2, 2)), psi=np.ones((2, 2, 6)))
    payload = encode(batch)
    others: list[Any] = [bytearray(payload), memoryview(payload), Bytes(payload)]
    for data in others:
        want = model_batch(data, layout.spec)
        assert isinstance(want, SchemaError) == (type(data) is Bytes)  # a subclass: refused
        assert not canonical_batch(data, layout)
        for fast in (codec.decode_batch_fast, codec.decode_samples_fast):
            assert_same_outcome(outcome(partial(fast, data, MSGPACK, layout)), want)
    for encoding in ("zenoh/bytes", "application/msgpack;v1"):
        assert_same_outcome(codec.decode_batch_fast(payload, encoding, layout), batch)


# --- decode_canonical_batches -------------------------------------------------------------------
#
# Its contract: a payload is ok only if the positional parser accepts it, and then every value is
# bit for bit what ``decode_samples_fast`` returns (itself checked against the model above); the
# payloads it leaves are the caller's. Our own encoder's batches of one size are all decoded.


def block_rows(result: codec.CanonicalBatches, payloads: list[Any],
               layout: SampleLayout) -> None:
    """Every claim of the contract, block by block and row by row."""
    assert result.ok.shape == (len(payloads),)
    assert result.ok.dtype == np.bool_
    seen = np.concatenate([b.rows for b in result.blocks]) if result.blocks else np.empty(0)
    assert sorted(seen.tolist()) == np.flatnonzero(result.ok).tolist()  # each ok row once
    for block in result.blocks:
        G = block.rows.shape[0]
        assert (np.diff(block.rows) > 0).all()
        K = block.seq.shape[1]
        assert block.seq.shape == (G, K)
        assert block.seq.dtype == np.int64
        assert block.t.shape == (G, K)
        assert block.y.shape == (G, K, layout.n)
        assert block.u is None or block.u.shape == (G, K, layout.m)
        assert block.psi is None or block.psi.shape == (G, K, layout.n, layout.p)
        for array in block[1:]:
            if array is not None:
                assert array.flags.c_contiguous
                assert array.flags.aligned
        for g, row in enumerate(block.rows.tolist()):
            assert canonical_batch(payloads[row], layout), row
            fast = codec.decode_samples_fast(payloads[row], MSGPACK, layout)
            assert block.seq[g].tolist() == fast.seq.tolist()
            for name in ("t", "y", "u", "psi"):
                mine = getattr(block, name)
                assert same(None if mine is None else mine[g], getattr(fast, name)), name


def test_our_own_batches_of_one_size_decode_as_one_block() -> None:
    rng = np.random.default_rng(21)
    for layout in BATCH_LAYOUTS:
        for K in (1, 15, 16, 100):
            for start in (0, 1000, 70_000, 2**40):  # fixints, uint 16, uint 32, uint 64
                with_u = layout.inputs_required or layout.m > 0
                payloads = []
                for i in range(5):
                    t, y, u, psi = columns(layout, K, rng)
                    base = start + i * K if start else (i * K) % (129 - K)  # (fixints)
                    seq = list(range(base, base + K))
                    payloads.append(encode(SampleBatch(
                        seq=seq, t=t, y=y, u=u if with_u else None,
                        psi=None if layout.library else psi)))
                assert len({len(x) for x in payloads}) == 1
                result = codec.decode_canonical_batches(payloads, layout)
                block_rows(result, payloads, layout)
                assert result.ok.all(), (layout, K, start)
                assert len(result.blocks) == 1
    assert codec.decode_canonical_batches([], LAYOUTS["psi (2, 6)"]).blocks == []


def test_other_sizes_mixed_widths_bad_values_and_non_bytes_are_left_to_the_caller() -> None:
    layout = LAYOUTS["psi (2, 6)"]
    rng = np.random.default_rng(22)

    def batch(seq: list[int]) -> bytes:
        K = len(seq)
        _, y, _, psi = columns(layout, K, rng)
        return encode(SampleBatch(seq=seq, t=np.arange(K) * 0.01, y=y, psi=psi))

    good = [batch(list(range(1000 + 10 * i, 1010 + 10 * i))) for i in range(6)]
    crossing = batch(list(range(60_000 + 65_530 - 60_000, 65_540)))  # uint 16 then uint 32
    widths = batch(list(range(250, 260)))  # uint 8 then uint 16, one byte shorter than good
    nan = bytearray(good[0])
    nan[-2:] = b"\xf8\x7f"  # the last Ψ value NaN
    short = batch(list(range(7)))
    lone = batch(list(range(5000, 5008)))
    payloads: list[Any] = [*good[:3], bytes(nan), crossing, widths, bytearray(good[3]), short,
                           *good[3:], lone, None]
    result = codec.decode_canonical_batches(payloads, layout)
    block_rows(result, payloads, layout)
    assert np.flatnonzero(result.ok).tolist() == [0, 1, 2, 8, 9, 10]
    assert not canonical_batch(bytes(nan), layout)
    assert canonical_batch(crossing, layout)  # (valid, and positional: but not uniform)
    # A bad first payload of a size is not the reference: its peers are still decoded.
    bad_first = bytearray(good[0])
    bad_first[1] ^= 0x01  # "v" → "w": a fixed byte
    result = codec.decode_canonical_batches([bytes(bad_first), *good[1:]], layout)
    assert result.ok.tolist() == [False] + [True] * 5
    block_rows(result, [bytes(bad_first), *good[1:]], layout)


@pytest.mark.parametrize("name", ["psi+u (1, 3)", "lib (1, 2)", "psi (2, 6)"])
def test_every_byte_of_a_batch_mutated_among_its_peers(name: str) -> None:
    """Each byte of one batch changed in turn, the batch placed among unchanged peers of its
    size: a fixed byte changed is never decoded here, a value changed (finite) always is, and
    whatever is decoded is what the positional parser gives."""
    layout = LAYOUTS[name]
    t, y, u, psi = mutation_columns(layout, seed=23)
    payload = encode(SampleBatch(seq=[300, 301, 302, 400, 9000], t=t, y=y, u=u, psi=psi))
    peer = encode(SampleBatch(seq=[1000, 1001, 1002, 1003, 1004], t=t, y=y, u=u, psi=psi))
    assert len(peer) == len(payload)
    seq_bytes, value_bytes = _value_ranges(payload, layout)
    for at in range(len(payload)):
        for change in (0x01, 0x10, 0x80):
            changed = payload[:at] + bytes((payload[at] ^ change,)) + payload[at + 1 :]
            batch = [peer, changed, peer]
            result = codec.decode_canonical_batches(batch, layout)
            assert result.ok[0]
            assert result.ok[2]
            block_rows(result, batch, layout)
            if at in value_bytes:
                assert result.ok[1], (at, change)
            elif at not in seq_bytes:
                assert not result.ok[1], (at, change)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=batch_cases())
def test_random_batches_and_their_mutations_decode_as_the_positional_parser(
    case: tuple[bytes, SampleLayout, bool],
) -> None:
    payload, layout, untouched = case
    payloads = [payload, payload, payload]
    result = codec.decode_canonical_batches(payloads, layout)
    block_rows(result, payloads, layout)
    assert len(set(result.ok.tolist())) == 1  # copies: one verdict
    if untouched and canonical_batch(payload, layout):
        seq = codec.decode_samples_fast(payload, MSGPACK, layout).seq
        marker = {codec._SEQ_WIDTHS[payload[11 if payload[8] == 0xDC else 9]]}
        widths = {0 if x < 128 else 1 if x < 256 else 2 if x < 2**16 else 4 if x < 2**32
                  else 8 for x in seq.tolist()}
        assert result.ok.all() == (widths == marker)  # one seq width: decoded here


def test_a_blocks_arrays_are_the_callers_own() -> None:
    """The byte matrix lives in a buffer reused by the next call (and another thread has its
    own): what a call returned is unchanged by later calls, in this thread and another."""
    layout = LAYOUTS["psi (2, 6)"]
    rng = np.random.default_rng(24)

    def batches(first: int) -> list[bytes]:
        out = []
        for i in range(4):
            _, y, _, psi = columns(layout, 10, rng)
            out.append(encode(SampleBatch(seq=list(range(first + 10 * i, first + 10 * i + 10)),
                                          t=np.arange(10.0), y=y, psi=psi)))
        return out

    a = batches(1000)
    first = codec.decode_canonical_batches(a, layout).blocks[0]
    kept = [None if x is None else x.copy() for x in first]
    other = threading.Thread(target=codec.decode_canonical_batches, args=(batches(2000), layout))
    other.start()
    other.join()
    codec.decode_canonical_batches(batches(3000), layout)
    for before, now in zip(kept, first, strict=True):
        assert (before is None) == (now is None)
        if before is not None:
            assert before.tobytes() == now.tobytes()
    block_rows(codec.decode_canonical_batches(a, layout), a, layout)
