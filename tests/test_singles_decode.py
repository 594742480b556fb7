"""`service._singles.decode_samples`, the compiled decoder of a micro-batch of single Samples
of one byte length, gives `codec.decode_canonical_samples`' verdict and values: the same rows
ok, bit for bit the same seq, t, y, u and Ψ in them, the same u / Ψ presence (the uniformity
rule included); anything else (several lengths, objects that are not bytes) is the codec's
own answer."""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_codec_hotpath import LAYOUTS, canonical, check_rows, mutated, sample_payloads

from schemas.codec import CanonicalSamples, SampleLayout, canonical_plans, decode_canonical_samples
from service._singles import decode_samples


def assert_same_verdict(payloads: list[Any], layout: SampleLayout) -> CanonicalSamples:
    got, want = decode_samples(payloads, layout), decode_canonical_samples(payloads, layout)
    assert got.ok.tolist() == want.ok.tolist()
    assert got.has_u.tolist() == want.has_u.tolist()
    assert got.has_psi.tolist() == want.has_psi.tolist()
    assert (got.u is None) == (want.u is None)
    assert (got.psi is None) == (want.psi is None)
    rows = np.flatnonzero(want.ok)
    for name in ("seq", "t", "y", "u", "psi"):
        a, b = getattr(got, name), getattr(want, name)
        if a is not None:
            assert a.dtype == b.dtype
            assert a.shape == b.shape
            assert a[rows].tobytes() == b[rows].tobytes(), name
    check_rows(payloads, layout, got, uniform=True)
    return got


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_one_length_agrees_with_the_codec(data: st.DataObject) -> None:
    """Payloads of one length (canonical, or broken in place: flipped or set bytes, a NaN, a
    seq head byte that is no uint), so that the compiled pass decides every row."""
    layout = LAYOUTS[data.draw(st.sampled_from(sorted(LAYOUTS)))]
    base = data.draw(st.lists(sample_payloads(layout), min_size=1, max_size=12))
    payloads = [data.draw(mutated(x, base)) for x in base]
    payloads = [x for x in payloads if type(x) is bytes and len(x) == len(payloads[0] or b"")]
    if not payloads or canonical_plans(layout, len(payloads[0])) is None:
        return
    assert_same_verdict(payloads, layout)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_any_mix_agrees_with_the_codec(data: st.DataObject) -> None:
    layout = LAYOUTS[data.draw(st.sampled_from(sorted(LAYOUTS)))]
    base = data.draw(st.lists(sample_payloads(layout), min_size=1, max_size=12))
    assert_same_verdict([data.draw(mutated(x, base)) for x in base], layout)


def test_uniformity_ties_and_seq_forms_in_one_length() -> None:
    """u present in some rows and nil in as many others (the rows with it fail: a tie), and
    every seq form whose payloads share a length; a seq of 2⁶³ in the u64 form is refused."""
    layout = LAYOUTS["psi+u (1, 3)"]
    rng = np.random.default_rng(4)
    rows = [canonical(int(seq), float(rng.normal()), rng.normal(size=1), u, rng.normal(
        size=(1, 3))) for seq, u in [(2**40, rng.normal(size=1)), (2**41, None),
                                     (2**42 + 1, rng.normal(size=1)), (2**43, None)]]
    got = assert_same_verdict(rows, layout)
    assert got.ok.tolist() == [False, True, False, True]
    wide = [canonical(2**63 - 1, 0.5, np.ones(1), None, np.ones((1, 3))),
            canonical(2**62, 0.5, np.ones(1), None, np.ones((1, 3)))]
    too_big = wide[0][:9] + (2**63).to_bytes(8, "big") + wide[0][17:]
    got = assert_same_verdict([*wide, too_big], layout)
    assert got.ok.tolist() == [True, True, False]
    assert got.seq[:2].tolist() == [2**63 - 1, 2**62]


def test_a_value_that_is_not_finite_fails_its_row_wherever_it_is() -> None:
    """NaN and ±inf in t, in y, in u and in each element of Ψ, each in a row of its own among
    good rows of the same length: those rows, and only those, are not ok."""
    layout = LAYOUTS["psi+u (1, 3)"]
    good = canonical(7, 0.25, np.array([1.5]), np.array([-2.0]), np.array([[0.5, 1.0, 2.0]]))
    values = [good.rindex(struct.pack("<d", v)) for v in (1.5, -2.0, 0.5, 1.0, 2.0)]
    rows = [good]
    for bad in (np.nan, np.inf, -np.inf):
        t_at = good.index(struct.pack(">d", 0.25))
        rows.append(good[:t_at] + struct.pack(">d", bad) + good[t_at + 8:])
        rows += [good[:at] + struct.pack("<d", bad) + good[at + 8:] for at in values]
    rows.append(good)
    got = assert_same_verdict(rows, layout)
    assert got.ok.tolist() == [True] + [False] * 18 + [True]
