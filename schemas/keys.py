"""wynda's Zenoh key space: builders and a parser, so that no other module spells a key by hand.

Every key starts with ``wynda/@v1``. The version is a *verbatim* chunk (it begins with ``@``), so
a Zenoh wildcard such as ``wynda/*/sample/**`` never matches it and a future ``@v2`` service can
share a router without ever seeing v1 traffic.

==========================================  =====================  ==========================
key                                         who                    primitive
==========================================  =====================  ==========================
``wynda/@v1/sample/plant/<id>``             device → service       put: Sample or SampleBatch
``wynda/@v1/register/plant/<id>``           client → service       get with a PlantSpec
``wynda/@v1/params/plant/<id>``             service → anyone       put: ParamUpdate
``wynda/@v1/alert/plant/<id>``              service → anyone       put: DriftAlert
``wynda/@v1/error/plant/<id>``              service → device       put: ErrorReport
``wynda/@v1/model/plant/<id>``              anyone → service       get: ModelSnapshot
``wynda/@v1/control/<verb>/<id>``           operator → service     get: ControlReply
``wynda/@v1/service/<zid>/stats``           anyone → service       get: ServiceStats
``wynda/@v1/live/service/<zid>``            service                liveliness token
==========================================  =====================  ==========================

Topic first, then a constant chunk (``plant``, or the control verb), then the plant id — for
Zenoh's sake. A router keeps a node for every key a session declares (each device's
AdvancedPublisher declares its sample key, a cache queryable and a token), and routing a put or
get on a key that nobody declared (every ParamUpdate, alert, error report and query) walks the
key tree: at each level it descends through it visits every child node, and at a child that
does not match it still loops over that child's own children (zenoh 1.10,
``Resource::get_matches``). So the level holding ten thousand device keys must not be a direct
child of a level that other keys pass through:

* plant id first (``plant/<id>/params``): the device keys were siblings of every ParamUpdate's
  key; a ParamUpdate cost the router ≈ 2.2 ms (5,000 declared device publishers);
* topic, then id (``params/<id>``): the device keys were the children of ``sample``, a sibling
  visited on every service key; ≈ 30–40 µs per ParamUpdate at 10⁴ declared publishers, 64 µs
  with advanced publishers (measured with perf: two thirds of the router's CPU in
  ``get_matches``);
* topic, ``plant``, id: ``sample`` has one child; 7 µs (9 µs with advanced publishers).

(``python bench/routing.py`` measures the last two side by side.)

Declaring the service's keys instead would cost ≈ 1.3–2 kB each and did not make the route
cheaper (docs/ARCHITECTURE.md has the measurements).

A plant id is exactly one key chunk of 1–128 characters from ``[A-Za-z0-9_.-]``: no ``/``,
no Zenoh wildcard or verbatim characters (``*``, ``$``, ``@``, ``?``, ``#``), nothing that
needs escaping in any language.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import StrEnum
from typing import Final

from schemas.errors import InvalidArgumentError

__all__ = [
    "CONTROL_VERBS",
    "PLANT_CHUNK",
    "PLANT_ID_PATTERN",
    "PREFIX",
    "KeyKind",
    "ParsedKey",
    "PlantTopic",
    "control_key",
    "control_wildcard",
    "liveliness_key",
    "parse_key",
    "plant_key",
    "plant_key_head",
    "plant_wildcard",
    "service_wildcard",
    "stats_key",
    "validate_plant_id",
]

PREFIX: Final = "wynda/@v1"
#: The constant chunk between a per-plant key's topic and its plant id (see the module docstring).
PLANT_CHUNK: Final = "plant"
PLANT_ID_PATTERN: Final = re.compile(r"[A-Za-z0-9_.-]{1,128}")
# A Zenoh id printed as hex (1–32 hex digits, as zenoh-python's str(ZenohId) gives).
_ZID_PATTERN: Final = re.compile(r"[0-9a-f]{1,32}")
_PLANT_ID_EXPECTED: Final = "a plant id of 1-128 characters from [A-Za-z0-9_.-]"


class PlantTopic(StrEnum):
    """What a per-plant key carries: its chunk after the prefix."""

    SAMPLE = "sample"
    REGISTER = "register"
    PARAMS = "params"
    ALERT = "alert"
    ERROR = "error"
    MODEL = "model"


CONTROL_VERBS: Final = ("reset", "unregister")
_TOPICS: Final = frozenset(t.value for t in PlantTopic)


class KeyKind(StrEnum):
    PLANT = "plant"
    CONTROL = "control"
    STATS = "stats"
    LIVELINESS = "liveliness"


@dataclass(frozen=True, slots=True)
class ParsedKey:
    """What a concrete (wildcard-free) wynda key names."""

    kind: KeyKind
    plant_id: str | None = None
    topic: PlantTopic | None = None
    verb: str | None = None
    zid: str | None = None


def validate_plant_id(plant_id: object) -> str:
    """Return `plant_id` if it is one valid key chunk, else raise InvalidArgumentError."""
    if not isinstance(plant_id, str) or PLANT_ID_PATTERN.fullmatch(plant_id) is None:
        received = repr(plant_id) if len(repr(plant_id)) <= 80 else repr(plant_id)[:77] + "..."
        raise InvalidArgumentError("plant_id", _PLANT_ID_EXPECTED, received)
    return plant_id


def _validate_zid(zid: object) -> str:
    if not isinstance(zid, str) or _ZID_PATTERN.fullmatch(zid) is None:
        raise InvalidArgumentError("zid", "a Zenoh id in lower-case hex", repr(zid)[:80])
    return zid


def _as_topic(topic: PlantTopic | str) -> PlantTopic:
    try:
        return PlantTopic(topic)
    except ValueError:
        raise InvalidArgumentError(
            "topic", f"one of {[t.value for t in PlantTopic]}", repr(topic)
        ) from None


def plant_key(plant_id: str, topic: PlantTopic | str) -> str:
    """``wynda/@v1/<topic>/plant/<id>``."""
    return plant_key_head(topic) + validate_plant_id(plant_id)


def plant_key_head(topic: PlantTopic | str) -> str:
    """``wynda/@v1/<topic>/plant/``: every key of the topic is this followed by a plant id (for
    slicing the id off a concrete key without parsing it)."""
    return f"{PREFIX}/{_as_topic(topic).value}/{PLANT_CHUNK}/"


def control_key(plant_id: str, verb: str) -> str:
    """``wynda/@v1/control/<verb>/<id>``."""
    if verb not in CONTROL_VERBS:
        raise InvalidArgumentError("verb", f"one of {list(CONTROL_VERBS)}", repr(verb))
    return f"{PREFIX}/control/{verb}/{validate_plant_id(plant_id)}"


def control_wildcard() -> str:
    """Every control key: ``wynda/@v1/control/*/*`` (what the service answers)."""
    return f"{PREFIX}/control/*/*"


def plant_wildcard(topic: PlantTopic | str, pattern: str = "*") -> str:
    """A key expression over plants: ``wynda/@v1/<topic>/plant/<pattern>``.

    `pattern` is ``*`` (every plant), a plant id, or one chunk mixing id characters with ``*``
    (``motor-*``, written ``motor-$*`` in the key expression, Zenoh's spelling of a wildcard
    inside a chunk) — never ``**`` or ``/``, so it cannot escape the topic.
    """
    if not isinstance(pattern, str) or re.fullmatch(r"[A-Za-z0-9_.*-]{1,128}", pattern) is None \
            or "**" in pattern:
        raise InvalidArgumentError(
            "pattern", "'*', a plant id, or one chunk of id characters and '*'", repr(pattern)
        )
    if pattern != "*":
        # Zenoh spells a wildcard inside a chunk `$*` (a bare `*` must be the whole chunk).
        pattern = pattern.replace("*", "$*")
    return plant_key_head(topic) + pattern


def stats_key(zid: str) -> str:
    """``wynda/@v1/service/<zid>/stats``."""
    return f"{PREFIX}/service/{_validate_zid(zid)}/stats"


def service_wildcard() -> str:
    """Every service's stats: ``wynda/@v1/service/*/stats``."""
    return f"{PREFIX}/service/*/stats"


def liveliness_key(zid: str) -> str:
    """``wynda/@v1/live/service/<zid>`` (a liveliness token)."""
    return f"{PREFIX}/live/service/{_validate_zid(zid)}"


def parse_key(key: str) -> ParsedKey:
    """Parse a concrete wynda key; InvalidArgumentError("key", …) for anything else."""
    if not isinstance(key, str) or not key.startswith(PREFIX + "/"):
        raise InvalidArgumentError("key", f"a key under {PREFIX}/", repr(key)[:120])
    chunks = key[len(PREFIX) + 1 :].split("/")
    try:
        if len(chunks) == 3 and chunks[0] in _TOPICS and chunks[1] == PLANT_CHUNK:
            return ParsedKey(KeyKind.PLANT, validate_plant_id(chunks[2]), PlantTopic(chunks[0]))
        if chunks[0] == "control" and len(chunks) == 3:
            if chunks[1] not in CONTROL_VERBS:
                raise ValueError(chunks[1])
            return ParsedKey(KeyKind.CONTROL, validate_plant_id(chunks[2]), verb=chunks[1])
        if chunks[0] == "service" and len(chunks) == 3 and chunks[2] == "stats":
            return ParsedKey(KeyKind.STATS, zid=_validate_zid(chunks[1]))
        if chunks[:2] == ["live", "service"] and len(chunks) == 3:
            return ParsedKey(KeyKind.LIVELINESS, zid=_validate_zid(chunks[2]))
    except (ValueError, InvalidArgumentError):
        pass
    raise InvalidArgumentError(
        "key", "a wynda key (see schemas.keys: <topic>/plant/<id>, control/<verb>/<id>, "
        "service/<zid>/stats, live/service/<zid>)", repr(key)[:120]
    )
