#!/usr/bin/env python3
"""Print the Zenoh ``access_control`` block for wynda: one subject and policy per device.

    python3 deploy/make_acl.py motor-7 pump-3 > acl.json5
    python3 deploy/make_acl.py --devices-file devices.txt --full > zenohd-acl.json5

Every device id is a plant id (1-128 characters of ``[A-Za-z0-9_.-]``) and also the device's
Zenoh username in ``users.txt``. The service logs in as ``wynda-service`` and operators as
``wynda-operator`` (change both with ``--service-user`` / ``--operator-user``).

The rules are written from the router's side of each connection: *ingress* is what a client
sends into the router, *egress* is what the router forwards out to that client. A message
crosses two transports — the sender's (ingress) and each receiver's (egress) — and must be
allowed on both, so every rule comes as a pair: a device's ``put`` on its sample key is an
ingress rule of the device and an egress rule of the service; a ``query`` on ``register`` is
ingress for the device and egress for the service, and the ``reply`` the other way round.
A rule's key expression must *include* the message's key expression (a rule on
``wynda/@v1/sample/plant/*`` covers the service subscribing to ``wynda/@v1/sample/plant/*``
and any one plant's samples; a rule on one plant's key does not cover a wildcard).

``@adv`` keys: devices publish through Zenoh's advanced publisher (a sample cache, sequence
numbers, heartbeats, a liveliness token). Its entities live under ``<sample key>/@adv/**``;
the device may declare and answer there, and the service may query and watch there, so that
recovery of missed samples works through the router.

Standard library only, so that it runs on the router host with any Python >= 3.9.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Iterable, Sequence
from typing import Any

PREFIX = "wynda/@v1"
PLANT = "plant"  # the chunk between a per-plant key's topic and its plant id
SERVICE_USER = "wynda-service"
OPERATOR_USER = "wynda-operator"
_PLANT_ID = re.compile(r"[A-Za-z0-9_.-]{1,128}")

Rule = dict[str, Any]


def _rule(rule_id: str, messages: Sequence[str], flow: str, key_exprs: Sequence[str]) -> Rule:
    return {"id": rule_id, "messages": list(messages), "flows": [flow],
            "permission": "allow", "key_exprs": list(key_exprs)}


def _plant(plant: str, *topics: str) -> list[str]:
    """One plant's keys (or every plant's, with ``*``): ``<topic>/plant/<id>``, with the
    control verb in place of ``plant`` (``control/<verb>/<id>``) and the advanced publisher's
    entities after the id (``sample/plant/<id>/@adv/**``)."""
    out = []
    for topic in topics:
        head, _, rest = topic.partition("/")
        if head == "control":
            out.append(f"{PREFIX}/control/{rest}/{plant}")
        elif rest:
            out.append(f"{PREFIX}/{head}/{PLANT}/{plant}/{rest}")
        else:
            out.append(f"{PREFIX}/{head}/{PLANT}/{plant}")
    return out


_LIVE = [f"{PREFIX}/live/service/*"]
_STATS = [f"{PREFIX}/service/*/stats"]
_SERVICE_QUERIES = [*_plant("*", "register", "model", "control/*"), *_STATS]
_OUTPUTS = ("params", "alert", "error")


def device_rules(device: str) -> list[Rule]:
    """What one device may do: its own sample key in, its own answers and outputs out."""
    sample = _plant(device, "sample")
    adv = _plant(device, "sample/@adv/**")
    asks = _plant(device, "register", "model")
    outputs = _plant(device, *_OUTPUTS)
    rid = f"device-{device}"
    return [
        # publish its samples; the advanced publisher's cache queryable, liveliness token,
        # heartbeats and history replies
        _rule(f"{rid}-publish", ["put"], "ingress", sample + adv),
        _rule(f"{rid}-cache", ["declare_queryable", "liveliness_token", "reply"],
              "ingress", adv),
        _rule(f"{rid}-cache-queries", ["query"], "egress", adv),
        # register itself and read its own model: query in, reply out
        _rule(f"{rid}-ask", ["query"], "ingress", asks),
        _rule(f"{rid}-answers", ["reply"], "egress", asks),
        # receive its own params, alerts and error reports
        _rule(f"{rid}-listen", ["declare_subscriber"], "ingress", outputs),
        _rule(f"{rid}-outputs", ["put"], "egress", outputs),
    ]


def device_readiness_rules() -> list[Rule]:
    """Shared by all devices: see that a service is alive (``WyndaClient.wait_for_service``
    looks for the liveliness token, then asks for the stats). Read-only; drop this rule and
    devices must simply retry ``register`` until it answers."""
    return [
        _rule("devices-ready", ["liveliness_query", "declare_liveliness_subscriber", "query"],
              "ingress", _LIVE + _STATS),
        _rule("devices-ready-answers", ["liveliness_token", "reply"], "egress", _LIVE + _STATS),
    ]


def device_shared_rules() -> list[Rule]:
    """Shared by all devices and required: the router tells a device's session which
    subscribers match its publisher (the service's ``wynda/@v1/sample/plant/*``), and a
    client session drops a declared publisher's puts while it knows of no matching
    subscriber. Without this egress rule a device's ``session.put`` still arrives, but every
    put through ``declare_publisher`` / an advanced publisher (what ``WyndaClient`` uses) is
    silently dropped in the device itself."""
    return [
        _rule("devices-see-ingest", ["declare_subscriber"], "egress",
              _plant("*", "sample", "sample/@adv/**")),
    ]


def service_rules() -> list[Rule]:
    """The wynda service: ingest every plant's samples, answer, publish, announce itself."""
    samples = _plant("*", "sample")
    adv = _plant("*", "sample/@adv/**")
    outputs = _plant("*", *_OUTPUTS)
    return [
        _rule("service-ingest", ["declare_subscriber"], "ingress", samples + adv),
        _rule("service-samples", ["put"], "egress", samples + adv),
        _rule("service-answer", ["declare_queryable", "reply"], "ingress", _SERVICE_QUERIES),
        _rule("service-queries", ["query"], "egress", _SERVICE_QUERIES),
        _rule("service-publish", ["put"], "ingress", outputs),
        _rule("service-live", ["liveliness_token"], "ingress", _LIVE),
        # recovery of missed samples from the devices' caches (advanced subscriber)
        _rule("service-history", ["query", "liveliness_query", "declare_liveliness_subscriber"],
              "ingress", adv),
        _rule("service-history-answers", ["reply", "liveliness_token"], "egress", adv),
    ]


def operator_rules() -> list[Rule]:
    """Operators and dashboards: control verbs, models, stats, params/alerts/errors, liveness."""
    reads = [*_plant("*", "control/*", "model"), *_STATS]
    outputs = _plant("*", *_OUTPUTS)
    return [
        _rule("operator-ask", ["query"], "ingress", reads),
        _rule("operator-answers", ["reply"], "egress", reads),
        _rule("operator-watch", ["declare_subscriber"], "ingress", outputs),
        _rule("operator-outputs", ["put"], "egress", outputs),
        _rule("operator-live", ["liveliness_query", "declare_liveliness_subscriber"],
              "ingress", _LIVE),
        _rule("operator-live-tokens", ["liveliness_token"], "egress", _LIVE),
    ]


_SHARED_DEVICE_RULES = [r["id"] for r in device_shared_rules() + device_readiness_rules()]


def access_control(devices: Iterable[str], *, service_user: str = SERVICE_USER,
                   operator_user: str = OPERATOR_USER) -> dict[str, Any]:
    """The ``access_control`` object: default deny, one subject and policy per device.

    Raises:
        ValueError: a device id is not a plant id, is listed twice, or is one of the
            service's or operator's usernames.
    """
    devices = list(devices)
    seen: set[str] = set()
    for device in devices:
        if not _PLANT_ID.fullmatch(device):
            raise ValueError(f"{device!r} is not a plant id (1-128 of [A-Za-z0-9_.-])")
        if device in seen:
            raise ValueError(f"device {device!r} is listed twice")
        if device in (service_user, operator_user):
            raise ValueError(f"device {device!r} has the service's or operator's username")
        seen.add(device)
    rules = service_rules() + operator_rules()
    subjects: list[dict[str, Any]] = [
        {"id": "service", "usernames": [service_user]},
        {"id": "operator", "usernames": [operator_user]},
    ]
    policies: list[dict[str, Any]] = [
        {"id": "service", "rules": [r["id"] for r in service_rules()], "subjects": ["service"]},
        {"id": "operator", "rules": [r["id"] for r in operator_rules()],
         "subjects": ["operator"]},
    ]
    if devices:
        rules += device_shared_rules() + device_readiness_rules()
    for device in devices:
        own = device_rules(device)
        rules += own
        subjects.append({"id": f"device-{device}", "usernames": [device]})
        policies.append({"id": f"device-{device}", "subjects": [f"device-{device}"],
                         "rules": [r["id"] for r in own] + _SHARED_DEVICE_RULES})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("devices", nargs="*", help="device ids (= plant ids = usernames)")
    parser.add_argument("--devices-file", help="a file with one device id per line "
                        "(blank lines and # comments ignored)")
    parser.add_argument("--service-user", default=SERVICE_USER)
    parser.add_argument("--operator-user", default=OPERATOR_USER)
    parser.add_argument("--full", action="store_true",
                        help='print {"access_control": …} rather than the bare block')
    args = parser.parse_args(argv)
    devices = list(args.devices)
    if args.devices_file:
        with open(args.devices_file, encoding="utf-8") as handle:
            for line in handle:
                line = line.split("#", 1)[0].strip()
                if line:
                    devices.append(line)
    try:
        block = access_control(devices, service_user=args.service_user,
                               operator_user=args.operator_user)
    except ValueError as exc:
        print(f"make_acl: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"access_control": block} if args.full else block, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
