"""The ready-made deployment in ``deploy/``: every file loads, and the router config's access
control does what docs/OPERATIONS.md says, on loopback.

The router is a zenoh-python session in router mode built from ``deploy/zenohd.json5`` (zenohd
cannot be installed on the test machines), with its listen endpoint moved to a free loopback
port and its dictionary file / certificates pointed at copies in a temporary directory. The
service, device and operator sessions are built from ``deploy/service.json5`` (through
``wynda.toml`` and the settings loader, as ``wynda serve`` builds it), ``deploy/device.json5``
and ``deploy/operator.json5``, with only the connect endpoint rewritten: so the example
credentials, users.txt and the ACL are tested together.

"Never arrives" is shown by ordering, not by sleeping: a forbidden message is sent before an
allowed one on the same transport, and the allowed one is awaited; Zenoh delivers a
transport's messages in order, so had the router let the first through, it would have
arrived first.
"""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import zenoh

from client._transport import ZenohTransport
from service._settings import (
    LINK_BATCH_BYTES,
    LINK_DATA_QUEUE_BATCHES,
    load_settings,
    zenoh_config,
)
from tests._live import free_port, wait_until

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
DEVICES = ["motor-7", "pump-3"]  # the example devices of deploy/zenohd.json5 and users.txt
SAMPLE = "wynda/@v1/sample/plant/{}"
WAIT = 10.0  # seconds any single wait may take


def _make_acl() -> ModuleType:
    spec = importlib.util.spec_from_file_location("make_acl", DEPLOY / "make_acl.py")
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["make_acl"] = module
    spec.loader.exec_module(module)
    return module


make_acl = _make_acl()


def _json(config: zenoh.Config, key: str) -> Any:
    return json.loads(config.get_json(key))


def _without_nulls(value: Any) -> Any:
    """Zenoh's get_json fills in every optional field as null; the files leave them out."""
    if isinstance(value, dict):
        return {k: _without_nulls(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_without_nulls(v) for v in value]
    return value


def _users() -> dict[str, str]:
    """deploy/users.txt as zenoh reads it: one ``user:password`` per non-blank line."""
    users = {}
    for line in (DEPLOY / "users.txt").read_text().splitlines():
        if line.strip():
            user, sep, password = line.partition(":")
            assert sep, f"no colon in dictionary line {line!r}"
            assert user.strip(), f"empty user in {line!r}"
            assert password.strip(), f"empty password in {line!r}"
            users[user.strip()] = password.strip()
    return users


# --- the files load -----------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(p.name for p in DEPLOY.glob("*.json5")))
def test_every_zenoh_config_loads(name: str) -> None:
    config = zenoh.Config.from_file(DEPLOY / name)
    assert _json(config, "scouting/multicast/enabled") is False
    if name.startswith("zenohd"):
        assert _json(config, "mode") == "router"
        assert _json(config, "transport/auth/usrpwd/dictionary_file") == "/etc/zenoh/users.txt"
        acl = _json(config, "access_control")
        assert acl["enabled"] is True
        assert acl["default_permission"] == "deny"
        (endpoint,) = _json(config, "listen/endpoints")
        assert endpoint == ("tls/0.0.0.0:7447" if "tls" in name else "tcp/0.0.0.0:7447")
    else:
        assert _json(config, "mode") == "client"
        user = _json(config, "transport/auth/usrpwd/user")
        assert _users()[user] == _json(config, "transport/auth/usrpwd/password")


def test_tls_variant_names_its_certificates() -> None:
    tls = _json(zenoh.Config.from_file(DEPLOY / "zenohd-tls.json5"), "transport/link/tls")
    assert tls["listen_private_key"] == "/etc/zenoh/tls/server.key"
    assert tls["listen_certificate"] == "/etc/zenoh/tls/server.pem"
    assert tls["root_ca_certificate"] == "/etc/zenoh/tls/ca.pem"


@pytest.mark.parametrize("name", ["zenohd.json5", "zenohd-tls.json5"])
def test_router_acl_is_what_make_acl_generates(name: str) -> None:
    """The files carry make_acl.py's output for the example devices, not a hand-edited copy."""
    acl = _without_nulls(_json(zenoh.Config.from_file(DEPLOY / name), "access_control"))
    assert acl == make_acl.access_control(DEVICES)


def test_users_file_has_every_identity_with_example_passwords() -> None:
    users = _users()
    acl = make_acl.access_control(DEVICES)
    usernames = {u for subject in acl["subjects"] for u in subject["usernames"]}
    assert usernames == set(users)
    assert all("CHANGE-ME" in password for password in users.values())


def test_service_toml_loads_and_builds_a_client_config(clean_env: None) -> None:
    settings = load_settings(DEPLOY / "wynda.toml")
    assert settings.zenoh_mode == "client"
    assert settings.listen == []
    assert settings.connect == ["tcp/127.0.0.1:7447"]
    assert settings.zenoh_config == Path("/etc/wynda/service.json5")
    assert settings.data_dir == Path("/var/lib/wynda")
    # with the Zenoh file where the test can read it: the credentials come from service.json5
    config = zenoh_config(load_settings(DEPLOY / "wynda.toml",
                                        zenoh_config=DEPLOY / "service.json5"))
    assert _json(config, "mode") == "client"
    assert _json(config, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _json(config, "transport/auth/usrpwd/user") == make_acl.SERVICE_USER
    assert _json(config, "transport/link/tx/batch_size") == LINK_BATCH_BYTES
    assert _json(config, "transport/link/tx/queue/size/data") == LINK_DATA_QUEUE_BATCHES


def _unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """A systemd unit file: section -> key -> values (keys may repeat, e.g. Environment=)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            assert line.endswith("]"), raw
            current = sections.setdefault(line[1:-1], {})
            continue
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}: not key=value: {raw!r}"
        assert current is not None, f"{path.name}: {raw!r} before any [section]"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


@pytest.mark.parametrize("name", ["zenohd.service", "wynda.service"])
def test_systemd_units(name: str) -> None:
    unit = _unit(DEPLOY / "systemd" / name)
    assert set(unit) == {"Unit", "Service", "Install"}
    service = unit["Service"]
    assert service["KillSignal"] == ["SIGINT"]
    assert service["Restart"] == ["on-failure"]
    assert service["User"]
    assert service["User"] != ["root"]
    assert service["ExecStart"]
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]
    if name == "wynda.service":
        assert service["StateDirectory"] == ["wynda"]
        assert "zenohd.service" in unit["Unit"]["After"][0].split()
        assert "zenohd.service" in unit["Unit"]["Wants"][0].split()
        assert "--config /etc/wynda/wynda.toml" in service["ExecStart"][0]


def test_compose_file_structure() -> None:
    """PyYAML is not installed here: check the structure by indentation."""
    text = (DEPLOY / "compose.yaml").read_text()
    lines = [line for line in text.splitlines() if line.strip() and not line.lstrip()
             .startswith("#")]
    assert all("\t" not in line for line in lines), "YAML forbids tabs for indentation"
    top = [line.rstrip(":") for line in lines if not line.startswith(" ")]
    assert top == ["services", "volumes"]
    services = [line.strip().rstrip(":") for line in lines
                if re.fullmatch(r"  [a-z]\S*:", line)]
    assert services[:2] == ["zenohd", "wynda"]
    assert re.search(r"^    image: eclipse/zenoh:\S+$", text, re.M)
    assert re.search(r"^      dockerfile: deploy/Dockerfile$", text, re.M)
    assert (DEPLOY / "Dockerfile").is_file()
    for mounted in re.findall(r"^      - \./([^:]+):", text, re.M):
        assert (DEPLOY / mounted).is_file(), f"compose mounts a missing file: {mounted}"


# --- make_acl.py --------------------------------------------------------------------------


def test_make_acl_command_line(tmp_path: Path) -> None:
    ids = tmp_path / "devices.txt"
    ids.write_text("# fleet A\nmotor-7\n\npump-3  # the pump\n")
    out = subprocess.run([sys.executable, str(DEPLOY / "make_acl.py"), "--devices-file",
                          str(ids), "--full"], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == {"access_control": make_acl.access_control(DEVICES)}
    bad = subprocess.run([sys.executable, str(DEPLOY / "make_acl.py"), "motor/7"],
                         capture_output=True, text=True)
    assert bad.returncode == 2
    assert "not a plant id" in bad.stderr


@pytest.mark.parametrize(("devices", "reason"), [
    (["a*"], "not a plant id"), ([""], "not a plant id"), (["x", "x"], "listed twice"),
    (["wynda-service"], "service's or operator's username")])
def test_make_acl_refuses(devices: list[str], reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        make_acl.access_control(devices)


def test_make_acl_references_are_consistent() -> None:
    acl = make_acl.access_control(["d1", "d2", "d3"])
    rules = [rule["id"] for rule in acl["rules"]]
    subjects = [subject["id"] for subject in acl["subjects"]]
    assert len(set(rules)) == len(rules)
    assert len(set(subjects)) == len(subjects)
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= set(rules)
        assert set(policy["subjects"]) <= set(subjects)
    # a device's own rules name only its own plant (the shared ones are wildcard reads)
    d2 = next(p for p in acl["policies"] if p["id"] == "device-d2")
    for rule in acl["rules"]:
        if rule["id"] in d2["rules"]:
            for key in rule["key_exprs"]:
                chunks = key.split("/")
                assert "d2" in chunks or "*" in chunks or "**" in chunks
                assert "d1" not in chunks
                assert "d3" not in chunks
    # the rules that let anyone but the service put params/alert/error: none
    for rule in acl["rules"]:
        if "put" in rule["messages"] and rule["flows"] == ["ingress"]:
            for key in rule["key_exprs"]:
                if key.endswith(("/params", "/alert", "/error")):
                    assert rule["id"] == "service-publish"


def test_a_comment_line_is_not_allowed_in_the_dictionary(tmp_path: Path) -> None:
    """Why users.txt has no comment: zenoh reads every non-blank line as user:password and
    refuses the file (so the router does not start) when one has no colon."""
    (tmp_path / "users.txt").write_text("# change these passwords\nmotor-7:pw\n")
    config = _router_config(tmp_path, f"tcp/127.0.0.1:{free_port()}", copy_users=False)
    with pytest.raises(zenoh.ZError, match="dictionary"):
        zenoh.open(config).close()  # type: ignore[no-untyped-call]


# --- access control on loopback -----------------------------------------------------------


def _router_config(tmp: Path, endpoint: str, source: str = "zenohd.json5",
                   tls: Path | None = None, copy_users: bool = True) -> zenoh.Config:
    config = zenoh.Config.from_file(DEPLOY / source)
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    if copy_users:
        shutil.copy(DEPLOY / "users.txt", tmp / "users.txt")
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(tmp / "users.txt")))
    if tls is not None:
        for key, file in (("listen_private_key", "server.key"),
                          ("listen_certificate", "server.pem"), ("root_ca_certificate", "ca.pem")):
            config.insert_json5(f"transport/link/tls/{key}", json.dumps(str(tls / file)))
    return config


def _identity(name: str, endpoint: str, password: str | None = None,
              ca: Path | None = None) -> zenoh.Config:
    """deploy/<name>.json5 pointed at `endpoint` (the service's through wynda.toml)."""
    if name == "service":
        config = zenoh_config(load_settings(DEPLOY / "wynda.toml", connect=[endpoint],
                                            zenoh_config=DEPLOY / "service.json5"))
    else:
        config = zenoh.Config.from_file(DEPLOY / f"{name}.json5")
        config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if password is not None:
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if ca is not None:
        config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
    return config


class Inbox:
    """Keys (and payloads) a subscriber received, safe to read from the test thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def keys(self) -> set[str]:
        with self._lock:
            return {key for key, _ in self._items}

    def has(self, key: str, payload: bytes | None = None) -> bool:
        with self._lock:
            return any(k == key and (payload is None or p == payload) for k, p in self._items)


def _replies(session: zenoh.Session, selector: str, timeout: float = 1.0) -> list[bytes]:
    return [reply.ok.payload.to_bytes() for reply in session.get(selector, timeout=timeout)
            if reply.ok is not None]


@pytest.fixture
def router(tmp_path: Path, clean_env: None) -> Iterator[tuple[str, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(_router_config(tmp_path, endpoint)) as session:
        yield endpoint, session


def test_device_publishes_only_its_own_samples(router: tuple[str, zenoh.Session]) -> None:
    """(a) motor-7's samples reach the service; its puts on pump-3's key are dropped at the
    router (neither the service nor a router-local subscriber sees them), whether put on the
    session or through the advanced publisher WyndaClient uses. A plain declared publisher
    delivers too: that needs the shared "devices-see-ingest" rule (without it the router
    hides the service's subscriber from the device, whose session then drops the puts)."""
    endpoint, local = router
    at_service, at_router = Inbox(), Inbox()
    with (local.declare_subscriber(SAMPLE.format("*"), at_router),
          zenoh.open(_identity("service", endpoint)) as service,
          service.declare_subscriber(SAMPLE.format("*"), at_service)):
        device_transport = ZenohTransport(_identity("device", endpoint))
        try:
            device = device_transport.session
            own = device_transport.publisher(SAMPLE.format("motor-7"), "application/msgpack", 4)
            other = device_transport.publisher(SAMPLE.format("pump-3"), "application/msgpack", 4)
            plain = device.declare_publisher(SAMPLE.format("motor-7"))
            # the router tells the device that the service subscribes to its samples
            # (the 1.10 stub types matching_status as bool; it is a MatchingStatus)
            status: Callable[[], Any] = lambda: plain.matching_status  # noqa: E731
            wait_until(lambda: status().matching, "the publisher to match", WAIT)

            def own_arrived() -> bool:
                device.put(SAMPLE.format("pump-3"), b"forbidden-put")
                other.put(b"forbidden-publisher")
                device.put(SAMPLE.format("motor-7"), b"own-put")
                own.put(b"own-publisher")
                plain.put(b"own-plain-publisher")
                return all(at_service.has(SAMPLE.format("motor-7"), payload) for payload in
                           (b"own-put", b"own-publisher", b"own-plain-publisher"))

            wait_until(own_arrived, "motor-7's own samples at the service", WAIT)
            wait_until(lambda: at_router.has(SAMPLE.format("motor-7"), b"own-publisher"),
                       "motor-7's samples at the router", WAIT)
        finally:
            device_transport.close()
    assert at_service.keys() == {SAMPLE.format("motor-7")}
    assert at_router.keys() == {SAMPLE.format("motor-7")}


def test_only_the_service_publishes_params_and_alerts(
        router: tuple[str, zenoh.Session]) -> None:
    """(b) a device's puts on params/alert/error — its own plant's or another's — never reach
    an operator or the router; the service's do, and a device hears only its own plant's."""
    endpoint, local = router
    at_operator, at_router, at_device = Inbox(), Inbox(), Inbox()
    outputs = [f"wynda/@v1/{topic}/plant/{plant}" for plant in DEVICES
               for topic in ("params", "alert", "error")]
    with (zenoh.open(_identity("service", endpoint)) as service,
          zenoh.open(_identity("operator", endpoint)) as operator,
          zenoh.open(_identity("device", endpoint)) as device):
        at_service = Inbox()
        subscribers = [
            service.declare_subscriber(SAMPLE.format("*"), at_service),
            *(operator.declare_subscriber(f"wynda/@v1/{topic}/plant/*", at_operator)
              for topic in ("params", "alert", "error")),
            *(local.declare_subscriber(f"wynda/@v1/{topic}/plant/*", at_router)
              for topic in ("params", "alert", "error")),
            device.declare_subscriber("wynda/@v1/params/plant/motor-7", at_device),
            device.declare_subscriber("wynda/@v1/params/plant/pump-3", at_device),
        ]

        def delivered(payload: bytes) -> Callable[[], bool]:
            def check() -> bool:
                service.put("wynda/@v1/params/plant/pump-3", payload)
                service.put("wynda/@v1/params/plant/motor-7", payload)
                return at_operator.has("wynda/@v1/params/plant/motor-7", payload) and \
                    at_device.has("wynda/@v1/params/plant/motor-7", payload) and \
                    at_router.has("wynda/@v1/params/plant/motor-7", payload)
            return check

        # every subscriber is in place: the service's params reach them all
        wait_until(delivered(b"before"), "the service's params at every subscriber", WAIT)
        # the forgeries, then a sample on the same transport; once the service has the sample,
        # the router has handled (and dropped) every forgery
        for key in outputs:
            device.put(key, b"forged")
        device.put(SAMPLE.format("motor-7"), b"after the forgeries")
        wait_until(lambda: at_service.has(SAMPLE.format("motor-7"), b"after the forgeries"),
                   "the device's sample after its forgeries", WAIT)
        # anything the router had forwarded would be ahead of these on each transport
        wait_until(delivered(b"after"), "the service's params after the forgeries", WAIT)
        for subscriber in subscribers:
            subscriber.undeclare()  # type: ignore[no-untyped-call]
    for inbox in (at_operator, at_router):
        assert inbox.keys() == {"wynda/@v1/params/plant/pump-3",
                                "wynda/@v1/params/plant/motor-7"}
        assert not inbox.has("wynda/@v1/params/plant/motor-7", b"forged")
    # the device's own session delivers its own put locally; the router never sends it
    # pump-3's params, although it declared a subscriber on them
    assert not at_device.has("wynda/@v1/params/plant/pump-3", b"service")


def test_queries_reach_the_service_only_where_allowed(
        router: tuple[str, zenoh.Session]) -> None:
    """A device registers and reads only its own plant; only the operator reaches control."""
    endpoint, _ = router
    asked: list[str] = []

    def answer(query: zenoh.Query) -> None:
        asked.append(str(query.key_expr))
        query.reply(query.key_expr, b"answer")

    with (zenoh.open(_identity("service", endpoint)) as service,
          zenoh.open(_identity("operator", endpoint)) as operator,
          zenoh.open(_identity("device", endpoint)) as device):
        queryables = [service.declare_queryable(key, answer) for key in (
            "wynda/@v1/register/plant/*", "wynda/@v1/model/plant/*", "wynda/@v1/control/*/*")]
        register = "wynda/@v1/register/plant/motor-7"
        wait_until(lambda: _replies(device, register) == [b"answer"], "register answered",
                   WAIT)
        assert _replies(device, "wynda/@v1/model/plant/motor-7") == [b"answer"]
        assert _replies(device, "wynda/@v1/register/plant/pump-3") == []
        assert _replies(device, "wynda/@v1/model/plant/pump-3") == []
        assert _replies(device, "wynda/@v1/control/reset/motor-7") == []
        assert _replies(operator, "wynda/@v1/control/reset/motor-7") == [b"answer"]
        assert _replies(operator, "wynda/@v1/model/plant/pump-3") == [b"answer"]
        assert _replies(operator, "wynda/@v1/register/plant/pump-3") == []
        for queryable in queryables:
            queryable.undeclare()  # type: ignore[no-untyped-call]
    assert "wynda/@v1/register/plant/pump-3" not in asked
    assert "wynda/@v1/control/reset/motor-7" in asked
    assert asked.count("wynda/@v1/control/reset/motor-7") == 1


@pytest.mark.parametrize("password", ["wrong-password", None])
def test_bad_credentials_cannot_connect(router: tuple[str, zenoh.Session],
                                        password: str | None) -> None:
    """(c) a wrong password, or no credentials at all, is refused at once."""
    endpoint, _ = router
    config = _identity("device", endpoint, password=password or "x")
    if password is None:
        config.insert_json5("transport/auth/usrpwd", '{"user": null, "password": null}')
    started = time.monotonic()
    with pytest.raises(zenoh.ZError):
        zenoh.open(config).close()  # type: ignore[no-untyped-call]
    assert time.monotonic() - started < 5.0
    with zenoh.open(_identity("device", endpoint)):  # the right one still gets in
        pass


def test_unknown_user_cannot_connect(router: tuple[str, zenoh.Session]) -> None:
    endpoint, _ = router
    config = _identity("device", endpoint)
    config.insert_json5("transport/auth/usrpwd/user", '"motor-8"')
    with pytest.raises(zenoh.ZError):
        zenoh.open(config).close()  # type: ignore[no-untyped-call]


# --- TLS ----------------------------------------------------------------------------------


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


@pytest.fixture(scope="module")
def certificates(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A test CA and a server certificate for 127.0.0.1 / localhost, made with openssl."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    tls = tmp_path_factory.mktemp("tls")
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key",
             "-out", "ca.pem", "-days", "2", "-subj", "/CN=wynda test CA", cwd=tls)
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key",
             "-out", "server.csr", "-subj", "/CN=localhost", cwd=tls)
    (tls / "san.cnf").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    _openssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
             "-CAcreateserial", "-out", "server.pem", "-days", "2", "-extfile", "san.cnf",
             cwd=tls)
    return tls


def test_tls_router(tmp_path: Path, certificates: Path, clean_env: None) -> None:
    """(d) deploy/zenohd-tls.json5 with a test certificate: a device that trusts the CA
    publishes to the service and registers over tls/127.0.0.1; one that does not trust it
    cannot connect, and the ACL still applies."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    ca = certificates / "ca.pem"
    received = Inbox()

    def answer(query: zenoh.Query) -> None:
        query.reply(query.key_expr, b"registered")

    with (zenoh.open(_router_config(tmp_path, endpoint, "zenohd-tls.json5",
                                    tls=certificates)),
          zenoh.open(_identity("service", endpoint, ca=ca)) as service,
          service.declare_subscriber(SAMPLE.format("*"), received),
          service.declare_queryable("wynda/@v1/register/plant/*", answer),
          zenoh.open(_identity("device", endpoint, ca=ca)) as device):

        def arrived() -> bool:
            device.put(SAMPLE.format("pump-3"), b"forbidden")
            device.put(SAMPLE.format("motor-7"), b"over-tls")
            return received.has(SAMPLE.format("motor-7"), b"over-tls")

        wait_until(arrived, "a sample over TLS", WAIT)
        assert _replies(device, "wynda/@v1/register/plant/motor-7", 5.0) == [b"registered"]
        assert received.keys() == {SAMPLE.format("motor-7")}
        with pytest.raises(zenoh.ZError):  # Zenoh's default roots do not know our test CA
            zenoh.open(_identity("device", endpoint)).close()  # type: ignore[no-untyped-call]
