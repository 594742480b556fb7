"""`WyndaClient` against a live service: a real `WyndaService` (Zenoh router on a free loopback
port, SQLite in a temporary directory) and real client sessions. Every test uses its own plant
ids; the service and one client are shared by the module (a router takes ~0.5 s to open)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh
import zenoh.ext as zenoh_ext
from _live import client_config, free_port, offline_observer, relative_error, wait_until

from client import (
    ClientClosedError,
    RateLimitedError,
    RemoteError,
    ServiceUnavailableError,
    SpecConflictError,
    UnknownPlantError,
    WyndaClient,
)
from client.systems import get_system
from schemas import codec, keys
from schemas.errors import InvalidArgumentError, SchemaError
from schemas.messages import ErrorReport, ParamUpdate, PlantSpec, PublishSettings, Sample
from service import ServiceSettings, WyndaService


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ServiceSettings(listen=[endpoint], data_dir=tmp_path_factory.mktemp("data"),
                               error_reports_per_s=1000.0, error_burst=1000)
    with WyndaService(settings):
        yield endpoint


@pytest.fixture(scope="module")
def client(endpoint: str) -> Iterator[WyndaClient]:
    with WyndaClient(endpoint, timeout=10.0) as c:
        c.wait_for_service()
        yield c


def lorenz_spec(every: int = 100) -> tuple[PlantSpec, object]:
    traj = get_system("lorenz").simulate(n_steps=2000, seed=3)
    spec = PlantSpec(library=traj.library, dt=traj.dt,
                     publish=PublishSettings(every=every, max_rate_hz=None))
    return spec, traj


def wait_applied(client: WyndaClient, plant_id: str, last_seq: int) -> None:
    def reached() -> bool:
        seq = client.model(plant_id).last_seq
        return seq is not None and seq >= last_seq

    wait_until(reached,
               f"{plant_id} to apply seq {last_seq}")


def test_register_stream_and_the_model_equals_an_offline_observer(client: WyndaClient) -> None:
    spec, traj = lorenz_spec()
    snapshot = client.register("cl-lorenz", spec)
    assert snapshot.last_seq is None
    assert snapshot.epoch == 0
    updates: list[ParamUpdate] = []
    got = threading.Event()

    def on_update(update: ParamUpdate) -> None:
        updates.append(update)
        if update.seq == 1999:
            got.set()

    with client.subscribe_params("cl-lorenz", on_update) as sub:
        seqs = client.publish_batch("cl-lorenz", traj.y[:1000])  # type: ignore[attr-defined]
        assert seqs == range(0, 1000)
        for k in range(1000, 2000):
            assert client.publish("cl-lorenz", traj.y[k]) == k  # type: ignore[attr-defined]
        assert got.wait(20.0), "the params callback never saw seq 1999"
        assert sub.received >= 20
        assert sub.invalid == 0
    assert [u.seq for u in updates][:3] == [99, 199, 299]  # every 100th sample, that sample
    model = client.model("cl-lorenz")
    assert model.last_seq == 1999
    assert model.samples_applied == 2000
    offline = offline_observer(spec, traj.y[0])  # type: ignore[attr-defined]
    Psi = spec.library.psi_batch(traj.y, dt=spec.dt)  # type: ignore[union-attr, attr-defined]
    history = offline.run(traj.y, Psi)  # type: ignore[attr-defined]
    assert relative_error(model.theta, history.theta_hat[-1]) < 1e-12
    assert relative_error(updates[-1].theta, model.theta) < 1e-12


def test_seq_continues_across_clients_and_the_same_spec_is_idempotent(
        client: WyndaClient, endpoint: str) -> None:
    spec = PlantSpec(n_states=1, n_params=1, dt=0.1)
    client.register("cl-seq", spec)
    for _ in range(5):
        client.publish("cl-seq", [1.0], psi=[[0.1]])
    wait_applied(client, "cl-seq", 4)
    with WyndaClient(endpoint) as device:  # the device restarted
        again = device.register("cl-seq", spec)
        assert again.last_seq == 4
        assert again.samples_applied == 5
        assert device.next_seq("cl-seq") == 5
        assert device.publish("cl-seq", [2.0], psi=[[0.1]]) == 5
    # A client that never registered learns the plant's seq from its model.
    with WyndaClient(endpoint) as other:
        wait_applied(other, "cl-seq", 5)
        assert other.publish("cl-seq", [3.0], psi=[[0.1]]) == 6
    wait_applied(client, "cl-seq", 6)
    assert client.model("cl-seq").duplicates == 0


def test_models_by_pattern_and_stats(client: WyndaClient) -> None:
    spec = PlantSpec(n_states=1, n_params=2, dt=0.5)
    for i in range(3):
        client.register(f"cl-pat-{i}", spec)
    client.register("cl-other", spec)
    found = client.models("cl-pat-*")
    assert list(found) == ["cl-pat-0", "cl-pat-1", "cl-pat-2"]
    assert all(m.spec == spec for m in found.values())
    assert "cl-other" in client.models()
    stats = client.stats()
    assert len(stats) == 1
    assert stats[0].plants >= 4
    assert client.services() == [stats[0].zid]


def test_service_refusals_are_typed_errors(client: WyndaClient) -> None:
    with pytest.raises(UnknownPlantError) as unknown:
        client.model("cl-nobody")
    assert unknown.value.code == "unknown_plant"
    assert unknown.value.report.plant_id == "cl-nobody"
    with pytest.raises(UnknownPlantError):
        client.publish("cl-nobody", [1.0])
    with pytest.raises(UnknownPlantError):
        client.reset("cl-nobody")
    spec = PlantSpec(n_states=1, n_params=1, dt=0.1)
    client.register("cl-conflict", spec)
    with pytest.raises(SpecConflictError) as conflict:
        client.register("cl-conflict", PlantSpec(n_states=1, n_params=1, dt=0.2))
    assert conflict.value.field == "spec" or conflict.value.code == "spec_conflict"
    replaced = client.register("cl-conflict", PlantSpec(n_states=1, n_params=1, dt=0.2),
                               replace=True)
    assert replaced.epoch == 1
    assert replaced.spec.dt == 0.2


def test_bad_samples_raise_before_sending_and_consume_no_seq(client: WyndaClient) -> None:
    spec, traj = lorenz_spec()
    client.register("cl-bad", spec)
    cases = [
        ((np.zeros(2),), {}, "y", "shape (3,)"),
        (([1.0, float("nan"), 2.0],), {}, "y", "finite"),
        ((np.zeros(3),), {"psi": np.zeros((3, 2))}, "psi", "shape (3, 30)"),
        (("abc",), {}, "y", "numbers"),
    ]
    errors = client.subscribe_errors("cl-bad")
    for args, kwargs, field, expected in cases:
        with pytest.raises(InvalidArgumentError) as info:
            client.publish("cl-bad", *args, **kwargs)
        assert info.value.argument == field, (info.value, field)
        assert expected in info.value.expected or expected in str(info.value)
    with pytest.raises(SchemaError, match="y"):
        client.publish_batch("cl-bad", np.zeros((4, 2)))
    assert client.next_seq("cl-bad") == 0
    client.publish("cl-bad", traj.y[0])  # type: ignore[attr-defined]
    model = client.wait_applied("cl-bad")
    assert model.last_seq == 0
    assert model.rejected == 0
    assert model.samples_applied == 1
    assert errors.recv(timeout=0.3) is None  # nothing bad ever reached the service
    errors.close()


def test_errors_and_invalid_messages_reach_subscribers(client: WyndaClient,
                                                       endpoint: str) -> None:
    """A raw device that bypasses the client's checks gets an ErrorReport; a forged put on a
    params key is skipped by subscribers, not delivered."""
    spec = PlantSpec(n_states=2, n_params=1, dt=0.1)
    client.register("cl-raw", spec)
    errors = client.subscribe_errors("cl-raw")
    params = client.subscribe_params("cl-raw")
    with zenoh.open(client_config(endpoint)) as raw:
        time.sleep(0.2)  # let the subscriptions propagate
        raw.put(keys.plant_key("cl-raw", "sample"),
                codec.encode(Sample(seq=0, t=0.0, y=np.zeros(3), psi=np.zeros((3, 1)))))
        raw.put(keys.plant_key("cl-raw", "params"), b"\xc1 not msgpack")
        report = errors.recv(timeout=10.0)
        assert isinstance(report, ErrorReport)
        assert report.code == "bad_shape"
        assert report.field == "y"
        assert report.seq == 0
        assert params.recv(timeout=2.0) is None  # decoded on the consumer's side: skipped
    assert params.invalid == 1
    errors.close()
    params.close()


def test_the_sample_cache_serves_history_to_a_late_subscriber(client: WyndaClient,
                                                              endpoint: str) -> None:
    """Samples go through an AdvancedPublisher with a cache: a subscriber that joins later
    (a restarted service) can fetch what was published before it existed."""
    spec = PlantSpec(n_states=1, n_params=1, dt=0.1)
    client.register("cl-cache", spec)
    for k in range(10):
        client.publish("cl-cache", [float(k)], psi=[[0.1]])
    seen: list[int] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            seen.append(codec.decode(sample.payload.to_bytes(), str(sample.encoding),
                                     Sample).seq)

    with zenoh.open(client_config(endpoint)) as late:
        sub = zenoh_ext.declare_advanced_subscriber(
            late, keys.plant_key("cl-cache", "sample"), on_sample,
            history=zenoh_ext.HistoryConfig(detect_late_publishers=True, max_samples=100))
        wait_until(lambda: len(seen) >= 10, "the cached samples")
        sub.undeclare()
    assert sorted(seen) == list(range(10))


def test_iterating_a_subscription(client: WyndaClient) -> None:
    spec = PlantSpec(n_states=1, n_params=1, dt=0.1,
                     publish=PublishSettings(every=1, max_rate_hz=None))
    client.register("cl-iter", spec)
    sub = client.subscribe_params("cl-iter")
    time.sleep(0.2)
    for k in range(3):
        client.publish("cl-iter", [float(k)], psi=[[0.1]])
    got = []
    for update in sub:
        got.append(update.seq)
        if len(got) == 3:
            sub.close()
    assert got == [0, 1, 2]
    assert list(sub) == []  # a closed subscription iterates nothing


def test_control_reset_and_unregister(client: WyndaClient) -> None:
    spec = PlantSpec(n_states=1, n_params=1, dt=0.1)
    client.register("cl-ctl", spec)
    assert client.reset("cl-ctl").epoch == 1
    reply = client.unregister("cl-ctl")
    assert reply.verb == "unregister"
    assert reply.ok
    with pytest.raises(UnknownPlantError):
        client.model("cl-ctl")


def test_a_closed_client_cannot_be_reused(endpoint: str) -> None:
    c = WyndaClient(endpoint)
    sub = c.subscribe_params()
    c.close()
    c.close()  # idempotent
    assert c.closed
    assert sub.closed
    spec = PlantSpec(n_states=1, n_params=1, dt=0.1)
    calls = [lambda: c.register("x", spec), lambda: c.model("x"), lambda: c.models(),
             lambda: c.publish("x", [1.0]), lambda: c.stats(), lambda: c.subscribe_alerts(),
             lambda: c.reset("x"), lambda: c.__enter__()]
    for call in calls:
        with pytest.raises(ClientClosedError):
            call()


def test_no_service_is_a_clear_error() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.Config()
    router.insert_json5("mode", '"router"')
    router.insert_json5("listen/endpoints", f'["{endpoint}"]')
    router.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(router), WyndaClient(endpoint, timeout=0.5) as c:
        with pytest.raises(ServiceUnavailableError, match="no wynda service"):
            c.model("anything")
        assert c.models() == {}
        assert c.stats() == []
        assert c.services() == []
        with pytest.raises(ServiceUnavailableError):
            c.wait_for_service(timeout=0.5)


def test_constructor_arguments_are_checked() -> None:
    for kwargs, field in [({"timeout": 0}, "timeout"), ({"format": "xml"}, "format"),
                          ({"cache_size": -1}, "cache_size"),
                          ({"zenoh_config": "/nonexistent.json5"}, "zenoh_config")]:
        with pytest.raises(InvalidArgumentError) as info:
            WyndaClient("tcp/127.0.0.1:1", **kwargs)  # type: ignore[arg-type]
        assert info.value.argument == field
    assert issubclass(UnknownPlantError, RemoteError)



def test_a_registration_flood_is_rate_limited(tmp_path_factory: pytest.TempPathFactory) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ServiceSettings(listen=[endpoint], data_dir=tmp_path_factory.mktemp("flood"),
                               register_rate_per_s=0.01, register_burst=3)
    spec = PlantSpec(n_states=1, n_params=1, dt=0.1)
    with WyndaService(settings), WyndaClient(endpoint, timeout=10.0) as c:
        c.wait_for_service()
        for i in range(3):
            c.register(f"flood-{i}", spec)
        with pytest.raises(RateLimitedError) as info:
            c.register("flood-3", spec)
        assert info.value.code == "rate_limited"
        assert "retry" in (info.value.expected or "")
        c.register("flood-0", spec)  # re-registering an existing plant is free
        assert sorted(c.models("flood-*")) == ["flood-0", "flood-1", "flood-2"]
