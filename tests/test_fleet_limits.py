"""The Fleet's limits against hostile input, without Zenoh: the registration rate, the
observer-state budget, the shared budget of reports for unknown plants, and memory that must go
when the plants that used it go. Every refusal changes nothing and says which limit."""

from __future__ import annotations

import numpy as np
import pytest

from client.systems import get_system
from schemas import codec, limits
from schemas.codec import MSGPACK_ENCODING
from schemas.errors import InvalidArgumentError
from schemas.messages import PlantSpec, Sample, SampleBatch
from service._fleet import (
    Fleet,
    FleetFullError,
    IngestResult,
    RegistrationRateError,
    _seq_hint,
    plant_state_bytes,
    report_for,
)


def spec(p: int = 3, n: int = 2, **kw: object) -> PlantSpec:
    return PlantSpec(n_states=n, n_params=p, dt=0.01, **kw)  # type: ignore[arg-type]


def lib_spec(system: str, dt: float = 0.01) -> PlantSpec:
    return PlantSpec(library=get_system(system).library, dt=dt)


def codes(result: IngestResult) -> list[str]:
    return [report.code for _, _, report in result.out.errors]


def sample(plant_id: str, seq: int, n: int = 2, p: int = 3) -> tuple[str, bytes, str]:
    rng = np.random.default_rng(seq)
    msg = Sample(seq=seq, t=0.01 * seq, y=rng.normal(size=n), psi=rng.normal(size=(n, p)))
    return plant_id, codec.encode(msg), MSGPACK_ENCODING


# --- registration rate ---------------------------------------------------------------------------


def test_registration_rate_is_a_token_bucket_on_creations() -> None:
    fleet = Fleet(register_rate_per_s=10.0, register_burst=5)
    for i in range(5):
        assert fleet.register(f"p{i}", spec(), now=100.0).created
    with pytest.raises(RegistrationRateError) as refused:
        fleet.register("p5", spec(), now=100.0)
    report = report_for(refused.value, "p5")
    assert report.code == "rate_limited"
    assert report.field == "<payload>"
    assert report.expected is not None
    assert report.expected.startswith(
        "at most 10 new plants/s (bursts of 5); retry in 0.1 s")
    assert report.received == "a new plant while that budget is spent"
    assert "p5" not in fleet
    assert len(fleet) == 5

    # idempotent re-registrations are free, even with the bucket empty
    assert not fleet.register("p0", spec(), now=100.0).created
    # time refills at the rate: 0.25 s → 2 tokens
    assert fleet.register("p5", spec(), now=100.25).created
    assert fleet.register("p6", spec(), now=100.25).created
    with pytest.raises(RegistrationRateError):
        fleet.register("p7", spec(), now=100.25)
    # a replacement creates an observer: it costs a token too, and a refused one keeps the plant
    with pytest.raises(RegistrationRateError):
        fleet.register("p0", spec(p=4), replace=True, now=100.25)
    assert fleet.get("p0").spec.p == 3
    assert fleet.get("p0").epoch == 0
    assert fleet.register("p0", spec(p=4), replace=True, now=101.0).replaced
    # without `now` (restores, old callers) no rate applies
    for i in range(20):
        assert fleet.register(f"free{i}", spec()).created


def test_defaults_let_a_whole_fleet_register_at_start() -> None:
    fleet = Fleet()
    assert (fleet.register_rate, fleet.register_burst) == (1000.0, 10_000.0)
    one = spec()
    for i in range(10_000):
        fleet.register(f"dev-{i}", one, now=5.0)
    with pytest.raises(RegistrationRateError):
        fleet.register("dev-10000", one, now=5.0)
    assert fleet.register("dev-10000", one, now=5.001).created  # 1 more per ms


def test_refusals_do_not_spend_registration_tokens() -> None:
    fleet = Fleet(max_plants=1, register_rate_per_s=1.0, register_burst=2)
    fleet.register("a", spec(), now=0.0)
    for _ in range(5):
        with pytest.raises(FleetFullError):
            fleet.register("b", spec(), now=0.0)
    fleet.unregister("a")
    fleet.register("b", spec(), now=0.0)  # the second token is still there


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), float("inf")])
def test_limits_must_be_positive(bad: float) -> None:
    with pytest.raises(InvalidArgumentError, match="register_rate_per_s"):
        Fleet(register_rate_per_s=bad)


# --- observer-state budget -----------------------------------------------------------------------


def test_state_bytes_budget_refuses_big_plants_and_counts_what_goes() -> None:
    small, big = plant_state_bytes(2, 3), plant_state_bytes(32, 1024)
    assert big > 8_000_000 > 100_000 > plant_state_bytes(3, 30) > small
    budget = big + 2 * small - 1
    fleet = Fleet(max_state_bytes=budget)
    fleet.register("a", spec())
    fleet.register("b", spec())
    with pytest.raises(FleetFullError) as refused:
        fleet.register("huge", spec(n=32, p=1024))
    report = report_for(refused.value, "huge")
    assert (report.code, report.field) == ("over_limit", "plants")
    assert report.expected == f"at most {budget} bytes of observer state in all"
    assert report.received == (f"{2 * small} bytes held, {big} more for an "
                               "(n, p) = (32, 1024) plant")
    assert "huge" not in fleet
    assert fleet.state_bytes == 2 * small
    fleet.unregister("b")
    fleet.register("huge", spec(n=32, p=1024))
    assert fleet.state_bytes == small + big
    # a replacement is judged on what it frees
    with pytest.raises(FleetFullError):
        fleet.register("a", spec(n=32, p=1024), replace=True)
    fleet.unregister("huge")
    fleet.register("a", spec(n=32, p=1024), replace=True)
    assert fleet.state_bytes == big


# --- memory goes with the plants -----------------------------------------------------------------


def test_shape_groups_and_psi_groups_go_with_their_last_plant() -> None:
    """One id cycled through shapes and libraries (replace), then unregistered: no group,
    no Ψ group, no shared spec and no state bytes are left behind."""
    fleet = Fleet()
    libraries = ["lorenz", "msd", "lotka_volterra", "dc_motor"]
    for i in range(40):
        one = lib_spec(libraries[i % 4], dt=0.01 * (1 + i)) if i % 2 else spec(p=1 + i)
        fleet.register("churn", one, replace=True)
        assert len(fleet.groups) == 1
        assert len(fleet._psi_libs) == (i % 2)
        assert len(fleet._psi_groups) == len(fleet._psi_users) == (i % 2)
    fleet.register("keep-1", lib_spec("lorenz"))
    fleet.register("keep-2", lib_spec("lorenz"))
    assert len(fleet._psi_libs) == 1 + (39 % 2)
    fleet.unregister("churn")
    fleet.unregister("keep-1")
    assert len(fleet._psi_libs) == 1  # keep-2 still uses lorenz's
    fleet.unregister("keep-2")
    assert (fleet.groups, fleet._psi_libs, fleet._psi_groups, fleet._psi_users,
            fleet._specs, fleet.state_bytes) == ({}, {}, {}, {}, {}, 0)


def test_a_plant_in_a_recreated_group_and_psi_group_is_served() -> None:
    traj = get_system("lorenz").simulate(n_steps=50, seed=1)
    s = PlantSpec(library=traj.library, dt=traj.dt)
    fleet = Fleet()
    fleet.register("x", s)
    fleet.register("y", spec(n=3, p=30))  # same (n, p) group, no library
    fleet.unregister("x")
    fleet.unregister("y")
    fleet.register("x", s)  # a new group and a new Ψ group id
    batch = SampleBatch(seq=list(range(50)), t=traj.t, y=traj.y)
    result = fleet.ingest([("x", codec.encode(batch), MSGPACK_ENCODING)], now=0.0)
    assert (result.applied, result.rejected) == (50, 0)


# --- unknown plants ------------------------------------------------------------------------------


def test_unknown_plants_share_one_report_budget_and_a_bounded_limiter() -> None:
    fleet = Fleet(unknown_reports_per_s=10.0, unknown_burst=20)
    messages = [sample(f"ghost-{i}", 0) for i in range(10_000)]
    result = fleet.ingest(messages, now=1.0)
    assert (result.received, result.rejected) == (10_000, 10_000)
    assert codes(result) == ["unknown_plant"] * 20
    assert len(fleet._unknown) == 4096  # the LRU's bound
    later = fleet.ingest(messages[:100], now=2.0)  # 1 s later: 10 more
    assert codes(later) == ["unknown_plant"] * 10


def test_a_key_chunk_that_is_no_plant_id_costs_one_limiter_and_no_report() -> None:
    fleet = Fleet()
    ids = ["x" * 100_000 + str(i) for i in range(50)] + ["bad id", "a*b", "é"]
    result = fleet.ingest([(pid, b"\x80", MSGPACK_ENCODING) for pid in ids], now=0.0)
    assert result.rejected == len(ids)
    assert not result.out.errors
    assert list(fleet._unknown) == ["<not a plant id>"]


def test_an_unknown_plant_still_gets_its_own_rate_limited_notice() -> None:
    fleet = Fleet(error_reports_per_s=1.0, error_burst=2)
    result = fleet.ingest([sample("ghost", k) for k in range(10)], now=0.0)
    assert codes(result) == ["unknown_plant", "unknown_plant", "rate_limited"]


# --- decode limits on the ingest path ------------------------------------------------------------


def _ext_header(*dims: int) -> bytes:
    body = bytes([len(dims)]) + b"".join(d.to_bytes(4, "little") for d in dims)
    return b"\xc7" + len(body).to_bytes(1, "big") + b"\x01" + body


@pytest.mark.parametrize("kind", ["oversized", "absurd-dims", "huge-batch", "deep", "psi-ext"])
def test_limits_are_enforced_on_the_ingest_path(kind: str) -> None:
    fleet = Fleet()
    fleet.register("dev", spec())
    if kind == "oversized":
        payload = b"\x81\xa3seq" + b"\x00" * (limits.MAX_PAYLOAD_BYTES - 4)
    elif kind == "absurd-dims":  # an ext claiming 2^31 elements, with 8 bytes behind it
        payload = (b"\x84\xa3seq\x01\xa1t\xcb" + b"\x00" * 8 + b"\xa1y" + _ext_header(2**31)
                   + b"\x00" * 8 + b"\xa3psi\xc0")
    elif kind == "huge-batch":  # an array header declaring 2^32 - 1 seqs
        payload = b"\x83\xa3seq\xdd\xff\xff\xff\xff" + b"\x00" * 64
    elif kind == "deep":
        payload = b"\x81\xa3seq" + b"\x91" * 5000 + b"\x00"
    else:  # Ψ of (2, 4096, 4096) declared, a few bytes sent
        payload = (b"\x84\xa3seq\x01\xa1t\xcb" + b"\x00" * 8 + b"\xa1y\x92\x00\x00\xa3psi"
                   + _ext_header(2, 4096, 4096) + b"\x00" * 16)
    before = fleet.model("dev")
    result = fleet.ingest([("dev", payload, MSGPACK_ENCODING)], now=0.0)
    assert (result.received, result.rejected, result.applied) == (1, 1, 0)
    [(_, _, report)] = result.out.errors
    assert report.code in ("over_limit", "bad_payload", "bad_shape")
    assert report.field
    assert report.expected
    assert report.received
    if kind == "oversized":
        assert report.code == "over_limit"
        assert report.expected == f"at most {limits.MAX_PAYLOAD_BYTES} bytes"
    after = fleet.model("dev")
    assert (after.last_seq, after.samples_applied, after.rejected) == (before.last_seq, 0, 1)


def test_seq_hint_never_unpacks_big_declared_containers() -> None:
    nested = b"\x81\xa3seq" + b"\xdc\x10\x00" * 1300  # 1300 arrays each declaring 4096
    assert _seq_hint(nested, MSGPACK_ENCODING) is None
    assert _seq_hint(codec.encode(Sample(seq=7, t=0.0, y=np.zeros(2))), MSGPACK_ENCODING) == 7
