"""The service end to end: a real `WyndaService` (Zenoh router session on a free loopback port,
SQLite file in a temporary directory) and real Zenoh client sessions.

One service and one client session are shared by the module (sessions take ~0.5 s to open);
every test uses its own plant ids, so tests stay independent.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from _live import (
    client_config,
    free_port,
    model,
    offline_observer,
    query,
    register,
    relative_error,
    wait_for_seq,
    wait_until,
)

from client.systems import get_system
from schemas import codec, keys
from schemas.messages import (
    ControlReply,
    ErrorReport,
    ModelSnapshot,
    ParamUpdate,
    PlantSpec,
    PublishSettings,
    Sample,
    SampleBatch,
    ServiceStats,
)
from service import ServiceSettings, WyndaService
from service._app import _outbound_config
from service._settings import LINK_BATCH_BYTES, LINK_DATA_QUEUE_BATCHES, zenoh_config

N_SAMPLES = 600


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[WyndaService, str]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    data_dir = tmp_path_factory.mktemp("wynda-data")
    settings = ServiceSettings(listen=[endpoint], data_dir=data_dir, error_reports_per_s=1000.0,
                               error_burst=1000)
    service = WyndaService(settings)
    service.start()
    try:
        yield service, endpoint
    finally:
        service.stop()


@pytest.fixture(scope="module")
def session(live: tuple[WyndaService, str]) -> Iterator[zenoh.Session]:
    with zenoh.open(client_config(live[1])) as s:
        yield s


class Collector:
    """Subscribes to a key expression and keeps every payload (the callback only appends)."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def decoded(self, type_: type[Any]) -> list[tuple[str, Any]]:
        with self._lock:
            items = list(self.items)
        return [(k, codec.decode(p, codec.MSGPACK_ENCODING, type_)) for k, p in items]

    def close(self) -> None:
        self._sub.undeclare()


def publisher(session: zenoh.Session, plant_id: str) -> zenoh.Publisher:
    return session.declare_publisher(keys.plant_key(plant_id, "sample"),
                                     encoding=codec.MSGPACK_ENCODING,
                                     congestion_control=zenoh.CongestionControl.BLOCK)


# --- a fleet of 20 plants, three shapes ---------------------------------------------------------


def _fleet_plan() -> list[dict[str, Any]]:
    """20 plants: MSD (2, 10) and Lorenz (3, 30) with the library on the service, DC motors
    (2, 14, one input) with the library, Lotka–Volterra (2, 14) sending Ψ themselves; some
    stream single Samples, some SampleBatches."""
    plan = []
    kinds = [("msd", 6, True), ("lorenz", 5, True), ("dc_motor", 5, True),
             ("lotka_volterra", 4, False)]
    for system, count, library in kinds:
        for i in range(count):
            traj = get_system(system).simulate(n_steps=N_SAMPLES, seed=100 + i)
            plan.append({"id": f"fleet-{system}-{i}", "traj": traj, "library": library,
                         "batch": i % 2 == 1})
    return plan


def _samples_of(traj: Any, library: bool) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    U = traj.u if traj.u.shape[1] else None
    Psi = traj.library.psi_batch(traj.y, U, dt=traj.dt)
    return traj.y, U, Psi


def test_fleet_of_20_plants_matches_offline_observers(session: zenoh.Session) -> None:
    plan = _fleet_plan()
    every = 50
    params = Collector(session, "wynda/@v1/params/plant/*")
    try:
        for entry in plan:
            traj = entry["traj"]
            spec = PlantSpec(library=traj.library, dt=traj.dt,
                             publish=PublishSettings(every=every, max_rate_hz=None)) \
                if entry["library"] else PlantSpec(
                    n_states=traj.y.shape[1], n_params=traj.library.n_params, dt=traj.dt,
                    publish=PublishSettings(every=every, max_rate_hz=None))
            entry["spec"] = spec
            reply = register(session, entry["id"], spec)
            snapshot = reply.message(ModelSnapshot)
            assert snapshot.last_seq is None
            assert snapshot.samples_applied == 0
        for entry in plan:
            traj, pub = entry["traj"], publisher(session, entry["id"])
            Y, U, Psi = _samples_of(traj, entry["library"])
            send_psi = not entry["library"]
            if entry["batch"]:
                for start in range(0, N_SAMPLES, 100):
                    rows = slice(start, start + 100)
                    pub.put(codec.encode(SampleBatch(
                        seq=list(range(start, min(start + 100, N_SAMPLES))), t=traj.t[rows],
                        y=Y[rows], u=None if U is None else U[rows],
                        psi=Psi[rows] if send_psi else None)))
            else:
                for k in range(N_SAMPLES):
                    pub.put(codec.encode(Sample(
                        seq=k, t=float(traj.t[k]), y=Y[k], u=None if U is None else U[k],
                        psi=Psi[k] if send_psi else None)))
            pub.undeclare()
        for entry in plan:
            snapshot = wait_for_seq(session, entry["id"], N_SAMPLES - 1)
            Y, _, Psi = _samples_of(entry["traj"], entry["library"])
            offline = offline_observer(entry["spec"], Y[0])
            history = offline.run(Y, Psi)
            assert relative_error(snapshot.theta, history.theta_hat[-1]) <= 1e-9, entry["id"]
            assert snapshot.samples_applied == N_SAMPLES
            assert snapshot.duplicates == 0
            assert snapshot.gaps == 0
            assert snapshot.rejected == 0
            entry["history"] = history

        # ParamUpdates: exactly one after every 50th applied sample, describing that sample.
        expected_seqs = list(range(every - 1, N_SAMPLES, every))
        wait_until(lambda: len(params.items) >= len(plan) * len(expected_seqs),
                   "all ParamUpdates")
        updates = params.decoded(ParamUpdate)
        for entry in plan:
            mine = [u for k, u in updates if k == keys.plant_key(entry["id"], "params")]
            assert [u.seq for u in mine] == expected_seqs, entry["id"]
            for update in mine:
                assert update.plant_id == entry["id"]
                assert update.epoch == 0
                np.testing.assert_allclose(update.theta, entry["history"].theta_hat[update.seq],
                                           rtol=1e-9, atol=1e-12)
                assert update.t == pytest.approx(float(entry["traj"].t[update.seq]))
    finally:
        params.close()

    # The wildcard listing returns every plant, each on its own key.
    listing = query(session, keys.plant_wildcard("model", "fleet-*"))
    assert sorted(r.key for r in listing) == sorted(
        keys.plant_key(e["id"], "model") for e in plan)
    assert all(r.message(ModelSnapshot).plant_id in r.key for r in listing)

    # JSON replies parse with the standard library.
    entry = plan[0]
    (reply,) = query(session, keys.plant_key(entry["id"], "model") + "?format=json")
    assert reply.encoding.startswith("application/json")
    as_json = json.loads(reply.payload)
    np.testing.assert_array_equal(np.array(as_json["theta"]), model(session, entry["id"]).theta)
    assert as_json["term_names"][0].startswith("x1'")
    assert len(as_json["equations"]) == 2


def test_a_batch_larger_than_a_zenoh_batch_is_applied(session: zenoh.Session) -> None:
    """The service negotiates 16 kB Zenoh batches (LINK_BATCH_BYTES): a SampleBatch of 400
    (2, 6) samples with Ψ (≈ 49 kB) travels in fragments and is applied whole, in order."""
    plant_id = "big-batch-0"
    spec = PlantSpec(n_states=2, n_params=6, dt=0.01)
    register(session, plant_id, spec)
    rng = np.random.default_rng(21)
    K = 400
    Y, Psi = rng.normal(size=(K, 2)), 0.3 * rng.normal(size=(K, 2, 6))
    payload = codec.encode(SampleBatch(seq=list(range(K)), t=0.01 * np.arange(K), y=Y, psi=Psi))
    assert len(payload) > 2 * LINK_BATCH_BYTES  # at least three fragments
    pub = publisher(session, plant_id)
    pub.put(payload)
    pub.undeclare()
    snapshot = wait_for_seq(session, plant_id, K - 1)
    assert snapshot.samples_applied == K
    assert snapshot.gaps == 0
    offline = offline_observer(spec, Y[0]).run(Y, Psi)
    assert relative_error(snapshot.theta, offline.theta_hat[-1]) <= 1e-12


# --- bad input ----------------------------------------------------------------------------------


def test_bad_input_is_reported_and_changes_nothing(session: zenoh.Session) -> None:
    traj = get_system("msd").simulate(n_steps=400, seed=7)
    Y, _, Psi = traj.y, None, traj.library.psi_batch(traj.y, dt=traj.dt)
    n, p = 2, traj.library.n_params
    spec = PlantSpec(n_states=n, n_params=p, dt=traj.dt)
    ids = ["bad-victim", "bad-bystander"]
    for plant_id in ids:
        register(session, plant_id, spec).message(ModelSnapshot)
    errors = Collector(session, "wynda/@v1/error/plant/*")
    pubs = {plant_id: publisher(session, plant_id) for plant_id in ids}
    unknown = publisher(session, "bad-nobody")

    def good(k: int) -> bytes:
        return codec.encode(Sample(seq=k, t=float(traj.t[k]), y=Y[k], psi=Psi[k]))

    half = 200
    try:
        for k in range(half):
            for plant_id in ids:
                pubs[plant_id].put(good(k))
        wait_for_seq(session, "bad-victim", half - 1)
        victim = pubs["bad-victim"]
        nan_y = Y[half].copy()
        nan_y[0] = np.nan
        bad_payloads = {
            "bad_payload": b"\x93not a message",
            "bad_shape": codec.encode(Sample(seq=half, t=0.0, y=Y[half], psi=Psi[half][:, :4])),
            "not_finite": codec.encode(Sample(seq=half, t=0.0, y=np.array([1.0, 2.0]),
                                              psi=Psi[half])).replace(
                                                  np.array([1.0]).tobytes(),
                                                  nan_y[:1].tobytes()),
        }
        for payload in bad_payloads.values():
            victim.put(payload)
        victim.put(good(half - 5))  # a duplicate (already applied)
        unknown.put(good(0))
        for k in range(half, 400):
            for plant_id in ids:
                pubs[plant_id].put(good(k))
        victim.put(good(350))  # out of order: after 399
        wait_for_seq(session, "bad-victim", 399)
        wait_for_seq(session, "bad-bystander", 399)
        wait_until(lambda: len(errors.items) >= 4, "the error reports")
        reports = errors.decoded(ErrorReport)
    finally:
        errors.close()
        for pub in [*pubs.values(), unknown]:
            pub.undeclare()

    victim_codes = [r.code for k, r in reports if k == keys.plant_key("bad-victim", "error")]
    assert sorted(victim_codes) == ["bad_payload", "bad_shape", "not_finite"]
    shape_report = next(r for _, r in reports if r.code == "bad_shape")
    assert shape_report.field == "psi"
    assert shape_report.expected == "shape (2, 10)"
    assert shape_report.received == "shape (2, 4)"
    assert shape_report.seq == half  # the refused sample's own seq
    assert [r.code for k, r in reports if k == keys.plant_key("bad-nobody", "error")] == [
        "unknown_plant"]

    offline = offline_observer(spec, Y[0])
    clean = offline.run(Y, Psi).theta_hat[-1]
    for plant_id in ids:
        snapshot = model(session, plant_id)
        np.testing.assert_array_equal(snapshot.theta, clean)  # bit-identical
        assert snapshot.last_seq == 399
        assert snapshot.samples_applied == 400
    victim_model = model(session, "bad-victim")
    assert victim_model.rejected == 3
    assert victim_model.duplicates == 2
    assert model(session, "bad-bystander").rejected == 0


def test_absurd_or_invalid_specs_are_refused(session: zenoh.Session) -> None:
    absurd = codec.encode(PlantSpec(n_states=2, n_params=6, dt=0.01)).replace(
        b"\xa8n_states\x02", b"\xa8n_states\xcd\x27\x10")  # n_states = 10000
    (reply,) = query(session, keys.plant_key("absurd", "register"), absurd)
    report = reply.error()
    assert report.code == "over_limit"
    assert report.field == "n_states"
    (reply,) = query(session, keys.plant_key("absurd", "register"), b"\xc1")
    assert reply.error().code == "bad_payload"
    (reply,) = query(session, keys.plant_key("absurd", "register"))
    assert reply.error().code == "bad_payload"
    (reply,) = query(session, keys.plant_key("absurd", "model"))
    assert reply.error().code == "unknown_plant"


# --- registration and control -------------------------------------------------------------------


def test_register_is_idempotent_conflicts_are_refused_and_replace_starts_an_epoch(
        session: zenoh.Session) -> None:
    spec = PlantSpec(n_states=1, n_params=1, dt=0.1)
    first = register(session, "reg-1", spec).message(ModelSnapshot)
    assert first.epoch == 0
    pub = publisher(session, "reg-1")
    for k in range(10):
        pub.put(codec.encode(Sample(seq=k, t=0.1 * k, y=np.array([0.5 * k]),
                                    psi=np.array([[0.1]]))))
    pub.undeclare()
    before = wait_for_seq(session, "reg-1", 9)
    again = register(session, "reg-1", spec).message(ModelSnapshot)
    assert again.last_seq == 9
    np.testing.assert_array_equal(again.theta, before.theta)

    other = PlantSpec(n_states=1, n_params=1, dt=0.2)
    report = register(session, "reg-1", other).error()
    assert report.code == "spec_conflict"
    assert report.plant_id == "reg-1"
    assert model(session, "reg-1").spec.dt == 0.1

    replaced = register(session, "reg-1", other, "?replace=true").message(ModelSnapshot)
    assert replaced.epoch == 1
    assert replaced.spec.dt == 0.2
    assert replaced.last_seq == 9  # the seq watermark survives a new epoch
    np.testing.assert_array_equal(replaced.theta, np.zeros(1))


def test_reset_and_unregister(session: zenoh.Session) -> None:
    spec = PlantSpec(n_states=1, n_params=1, dt=0.1, theta0=np.array([3.0]))
    register(session, "ctl-1", spec).message(ModelSnapshot)
    (reply,) = query(session, keys.control_key("ctl-1", "reset"))
    ack = reply.message(ControlReply)
    assert ack.verb == "reset"
    assert ack.epoch == 1
    assert model(session, "ctl-1").epoch == 1
    (reply,) = query(session, keys.control_key("ctl-1", "unregister"))
    assert reply.message(ControlReply).verb == "unregister"
    (reply,) = query(session, keys.plant_key("ctl-1", "model"))
    assert reply.error().code == "unknown_plant"
    (reply,) = query(session, keys.control_key("ctl-1", "reset"))
    assert reply.error().code == "unknown_plant"


def test_stats_and_liveliness(session: zenoh.Session, live: tuple[WyndaService, str]) -> None:
    service, _ = live
    (reply,) = query(session, keys.service_wildcard())
    stats = reply.message(ServiceStats)
    assert stats.zid == service.zid
    assert stats.plants == len(service.fleet)
    assert stats.queue_capacity == service.settings.queue_size
    assert stats.samples_received >= stats.samples_applied
    tokens = list(session.liveliness().get(keys.liveliness_key(service.zid), timeout=5))
    assert [str(t.ok.key_expr) for t in tokens if t.ok is not None] == [
        keys.liveliness_key(service.zid)]


def test_store_holds_registered_plants(live: tuple[WyndaService, str],
                                       session: zenoh.Session) -> None:
    service, _ = live
    register(session, "stored-1", PlantSpec(n_states=1, n_params=2, dt=0.5))
    path = Path(service.settings.data_dir) / "wynda.sqlite3"
    import sqlite3

    def stored() -> bool:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as conn:
            rows = conn.execute("SELECT plant_id FROM plants WHERE plant_id = 'stored-1'")
            return bool(rows.fetchall())

    wait_until(stored, "the registration to reach SQLite")


def test_a_json_device_gets_json_back(session: zenoh.Session) -> None:
    spec = PlantSpec(n_states=1, n_params=1, dt=0.1, publish=PublishSettings(every=5,
                                                                            max_rate_hz=None))
    (reply,) = query(session, keys.plant_key("json-1", "register"), codec.encode(spec, "json"),
                     encoding=codec.JSON_ENCODING)
    assert reply.encoding.startswith("application/json")
    assert json.loads(reply.payload)["plant_id"] == "json-1"
    params = Collector(session, keys.plant_key("json-1", "params"))
    errors = Collector(session, keys.plant_key("json-1", "error"))
    try:
        pub = session.declare_publisher(keys.plant_key("json-1", "sample"),
                                        encoding=codec.JSON_ENCODING,
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        for k in range(10):
            pub.put(json.dumps({"seq": k, "t": 0.1 * k, "y": [0.1 * k], "psi": [[0.1]]}))
        pub.put(json.dumps({"seq": 10, "t": 1.0, "y": [1.0, 2.0], "psi": [[0.1], [0.1]]}))
        pub.undeclare()
        wait_until(lambda: len(params.items) == 2 and errors.items, "JSON params and error")
        updates = [json.loads(payload) for _, payload in params.items]
        assert [u["seq"] for u in updates] == [4, 9]
        (_, error_payload), = errors.items
        assert json.loads(error_payload)["field"] == "y"
    finally:
        params.close()
        errors.close()


@pytest.mark.parametrize(("mode", "endpoints"), [
    ("client", ["tcp/127.0.0.1:7447"]),  # a client's own session publishes cheaply
    ("peer", ["tcp/127.0.0.1:7447"]),
    ("router", ["tcp/127.0.0.1:0"]),  # no fixed port to connect back to
    ("router", []),
])
def test_the_main_session_publishes_unless_a_router_has_a_tcp_port(
        mode: str, endpoints: list[str]) -> None:
    config = zenoh.Config()
    config.insert_json5("listen/endpoints", json.dumps(endpoints))
    assert _outbound_config(config, mode) is None


def test_the_outbound_session_queues_as_the_listener_does() -> None:
    """The outbound session's link is the first hop of every ParamUpdate (sent with DROP): it
    gets the listener's batch size and data queue, and connects to the listener's port."""
    port = free_port()
    config = zenoh_config(ServiceSettings(listen=[f"tcp/0.0.0.0:{port}"]))
    outbound = _outbound_config(config, "router")
    assert outbound is not None
    assert json.loads(outbound.get_json("mode")) == "client"
    assert json.loads(outbound.get_json("connect/endpoints")) == [f"tcp/127.0.0.1:{port}"]
    assert json.loads(outbound.get_json("transport/link/tx/batch_size")) == LINK_BATCH_BYTES
    assert json.loads(outbound.get_json("transport/link/tx/queue/size/data")) \
        == LINK_DATA_QUEUE_BATCHES


def test_the_service_publishes_through_its_own_client_session(
        live: tuple[WyndaService, str]) -> None:
    service, _ = live
    outbound = service._outbound
    assert outbound is not None
    assert outbound is not service._session
    assert str(outbound.info.zid()) != service.zid
