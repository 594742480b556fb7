"""The key space (schemas.keys): every key builds and parses back; bad ids and keys are refused."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from schemas import limits
from schemas.errors import InvalidArgumentError
from schemas.keys import (
    CONTROL_VERBS,
    PLANT_ID_PATTERN,
    PREFIX,
    KeyKind,
    ParsedKey,
    PlantTopic,
    control_key,
    liveliness_key,
    parse_key,
    plant_key,
    plant_wildcard,
    service_wildcard,
    stats_key,
    validate_plant_id,
)

ZID = "a1b2c3d4e5f60718293a4b5c6d7e8f90"
GOOD_IDS = ["m", "motor-7", "plant_01.a", "A" * limits.MAX_PLANT_ID_LENGTH, "...", "-", "0"]
BAD_IDS: list[object] = [
    "",
    "a" * (limits.MAX_PLANT_ID_LENGTH + 1),
    "a/b",
    "/",
    "*",
    "motor-*",
    "**",
    "$*",
    "a$b",
    "@v1",
    "a@b",
    "a?b",
    "a#b",
    "a b",
    " a",
    "a\n",
    "\t",
    "motör",
    "θ",
    "🚀",
    "ａ",  # full-width a
    None,
    7,
    b"motor",
    ["motor"],
]


# --- the prefix ----------------------------------------------------------------------------------


def test_version_chunk_is_verbatim_v1() -> None:
    assert PREFIX == "wynda/@v1"
    root, version = PREFIX.split("/")
    assert root == "wynda"
    assert version == "@v1"  # a verbatim chunk: no `*` or `**` ever matches it
    for topic in PlantTopic:
        assert plant_key("m", topic).split("/")[1] == "@v1"
    assert stats_key(ZID).split("/")[1] == "@v1"
    assert liveliness_key(ZID).split("/")[1] == "@v1"


# --- plant ids -----------------------------------------------------------------------------------


@pytest.mark.parametrize("plant_id", GOOD_IDS)
def test_valid_plant_ids_are_returned_unchanged(plant_id: str) -> None:
    assert validate_plant_id(plant_id) == plant_id


@pytest.mark.parametrize("plant_id", BAD_IDS, ids=repr)
def test_invalid_plant_ids_are_refused(plant_id: object) -> None:
    with pytest.raises(InvalidArgumentError) as info:
        validate_plant_id(plant_id)
    assert info.value.argument == "plant_id"
    assert "[A-Za-z0-9_.-]" in info.value.expected
    assert info.value.received  # says what came


@pytest.mark.parametrize("plant_id", BAD_IDS, ids=repr)
def test_builders_refuse_invalid_plant_ids(plant_id: object) -> None:
    with pytest.raises(InvalidArgumentError) as info:
        plant_key(plant_id, PlantTopic.SAMPLE)  # type: ignore[arg-type]
    assert info.value.argument == "plant_id"
    with pytest.raises(InvalidArgumentError) as info:
        control_key(plant_id, "reset")  # type: ignore[arg-type]
    assert info.value.argument == "plant_id"


def test_invalid_plant_id_error_is_a_value_error_with_a_bounded_message() -> None:
    with pytest.raises(ValueError, match="plant_id") as info:
        validate_plant_id("x/" * 1000)
    assert len(info.value.received) <= 80  # type: ignore[attr-defined]


def test_plant_id_pattern_matches_the_limit() -> None:
    assert PLANT_ID_PATTERN.fullmatch("a" * limits.MAX_PLANT_ID_LENGTH)
    assert not PLANT_ID_PATTERN.fullmatch("a" * (limits.MAX_PLANT_ID_LENGTH + 1))


# --- building and parsing ------------------------------------------------------------------------


@pytest.mark.parametrize("topic", list(PlantTopic))
@pytest.mark.parametrize("plant_id", GOOD_IDS)
def test_plant_keys_build_and_parse_back(plant_id: str, topic: PlantTopic) -> None:
    key = plant_key(plant_id, topic)
    assert key == f"wynda/@v1/{topic.value}/plant/{plant_id}"
    assert parse_key(key) == ParsedKey(KeyKind.PLANT, plant_id=plant_id, topic=topic)
    assert plant_key(plant_id, topic.value) == key  # the plain string works too


def test_plant_key_spellings() -> None:
    assert plant_key("m", "sample") == "wynda/@v1/sample/plant/m"
    assert plant_key("m", "register") == "wynda/@v1/register/plant/m"
    assert plant_key("m", "params") == "wynda/@v1/params/plant/m"
    assert plant_key("m", "alert") == "wynda/@v1/alert/plant/m"
    assert plant_key("m", "error") == "wynda/@v1/error/plant/m"
    assert plant_key("m", "model") == "wynda/@v1/model/plant/m"
    assert {t.value for t in PlantTopic} == {
        "sample", "register", "params", "alert", "error", "model"
    }


@pytest.mark.parametrize("topic", ["samples", "Sample", "control", "", "*", "sample/x", 3])
def test_plant_key_refuses_unknown_topics(topic: object) -> None:
    with pytest.raises(InvalidArgumentError) as info:
        plant_key("m", topic)  # type: ignore[arg-type]
    assert info.value.argument == "topic"


@pytest.mark.parametrize("verb", CONTROL_VERBS)
def test_control_keys_build_and_parse_back(verb: str) -> None:
    key = control_key("motor-7", verb)
    assert key == f"wynda/@v1/control/{verb}/motor-7"
    assert parse_key(key) == ParsedKey(KeyKind.CONTROL, plant_id="motor-7", verb=verb)


def test_control_verbs() -> None:
    assert set(CONTROL_VERBS) == {"reset", "unregister"}


@pytest.mark.parametrize("verb", ["restart", "", "*", "reset/now", "RESET"])
def test_control_key_refuses_unknown_verbs(verb: str) -> None:
    with pytest.raises(InvalidArgumentError) as info:
        control_key("m", verb)
    assert info.value.argument == "verb"


def test_stats_and_liveliness_keys_build_and_parse_back() -> None:
    assert stats_key(ZID) == f"wynda/@v1/service/{ZID}/stats"
    assert parse_key(stats_key(ZID)) == ParsedKey(KeyKind.STATS, zid=ZID)
    assert liveliness_key(ZID) == f"wynda/@v1/live/service/{ZID}"
    assert parse_key(liveliness_key(ZID)) == ParsedKey(KeyKind.LIVELINESS, zid=ZID)
    assert service_wildcard() == "wynda/@v1/service/*/stats"


@pytest.mark.parametrize("zid", ["", "A1B2", "xyz", "a" * 33, "a/b", "*", 12])
def test_zid_builders_refuse_bad_zids(zid: object) -> None:
    for build in (stats_key, liveliness_key):
        with pytest.raises(InvalidArgumentError) as info:
            build(zid)  # type: ignore[arg-type]
        assert info.value.argument == "zid"


# --- wildcards -----------------------------------------------------------------------------------


def test_plant_wildcard_patterns() -> None:
    assert plant_wildcard(PlantTopic.SAMPLE) == "wynda/@v1/sample/plant/*"
    assert plant_wildcard("model") == "wynda/@v1/model/plant/*"
    assert plant_wildcard("params", "motor-*") == "wynda/@v1/params/plant/motor-$*"
    assert plant_wildcard("alert", "*-eu.1") == "wynda/@v1/alert/plant/$*-eu.1"
    assert plant_wildcard("sample", "motor-7") == plant_key("motor-7", "sample")
    for topic in PlantTopic:
        assert plant_wildcard(topic) == f"wynda/@v1/{topic.value}/plant/*"


@pytest.mark.parametrize("pattern", ["*", "motor-*", "*-eu.1", "a*b*c", "motor-7"])
def test_plant_wildcards_are_zenoh_key_expressions_matching_their_plants(pattern: str) -> None:
    import zenoh

    expr = zenoh.KeyExpr(plant_wildcard("params", pattern))
    plant = pattern.replace("*", "x")
    assert expr.intersects(zenoh.KeyExpr(plant_key(plant, "params")))
    assert not expr.intersects(zenoh.KeyExpr(plant_key(plant, "alert")))


@pytest.mark.parametrize(
    "pattern", ["**", "motor-**", "a/b", "*/*", "", "a b", "$*", "a?", "motör", None, 1]
)
def test_plant_wildcard_refuses_patterns_that_escape_one_chunk(pattern: object) -> None:
    with pytest.raises(InvalidArgumentError) as info:
        plant_wildcard("sample", pattern)  # type: ignore[arg-type]
    assert info.value.argument == "pattern"


def test_plant_wildcard_refuses_unknown_topics() -> None:
    with pytest.raises(InvalidArgumentError) as info:
        plant_wildcard("samples")
    assert info.value.argument == "topic"


# --- the parser refuses everything else ---------------------------------------------------------


@pytest.mark.parametrize(
    "key",
    [
        "",
        "wynda",
        "wynda/@v1",
        "wynda/@v1/",
        "wynda/@v2/sample/m",  # another version
        "wynda/v1/sample/m",  # not verbatim
        "other/@v1/sample/plant/m",  # foreign
        "xwynda/@v1/sample/plant/m",
        "/wynda/@v1/sample/plant/m",
        "wynda/@v1/sample",  # no plant id
        "wynda/@v1/samples/m",  # unknown topic
        "wynda/@v1/control/reset",  # control without a plant id
        "wynda/@v1/control/m",  # control without a verb
        "wynda/@v1/control/restart/m",  # unknown verb
        "wynda/@v1/sample/plant/m/extra",  # extra chunk
        "wynda/@v1/sample/plant/m/",  # empty extra chunk
        "wynda/@v1/control/reset/m/extra",
        "wynda/@v1/sample/plant/",  # empty id
        "wynda/@v1/sample/plant/*",  # wildcard, not a concrete key
        "wynda/@v1/sample/plant/**",
        "wynda/@v1/sample/plant/m$*",
        "wynda/@v1/sample/plant/mot or",
        "wynda/@v1/plant/m/sample",  # the plant-first layout of earlier drafts
        "wynda/@v1/sample/m",  # the <topic>/<id> layout of an earlier draft
        "wynda/@v1/sample/plants/m",  # not the plant chunk
        "wynda/@v1/sample/m/plant",
        "wynda/@v1/m/sample",  # id and topic swapped
        "wynda/@v1/service/" + ZID,  # no stats
        "wynda/@v1/service/" + ZID + "/stats/extra",
        "wynda/@v1/service/ZZ/stats",  # not hex
        "wynda/@v1/service/*/stats",
        "wynda/@v1/live/service",
        "wynda/@v1/live/service/" + ZID + "/x",
        "wynda/@v1/live/plant/" + ZID,
    ],
)
def test_parse_key_refuses_other_keys(key: str) -> None:
    with pytest.raises(InvalidArgumentError) as info:
        parse_key(key)
    assert info.value.argument == "key"


@pytest.mark.parametrize("key", [None, 3, b"wynda/@v1/sample/plant/m"])
def test_parse_key_refuses_non_strings(key: object) -> None:
    with pytest.raises(InvalidArgumentError) as info:
        parse_key(key)  # type: ignore[arg-type]
    assert info.value.argument == "key"


# --- properties ----------------------------------------------------------------------------------

plant_ids = st.from_regex(PLANT_ID_PATTERN, fullmatch=True)


@given(plant_id=plant_ids, topic=st.sampled_from(list(PlantTopic)))
def test_any_valid_id_round_trips_through_plant_key(plant_id: str, topic: PlantTopic) -> None:
    parsed = parse_key(plant_key(plant_id, topic))
    assert parsed.kind is KeyKind.PLANT
    assert parsed.plant_id == plant_id
    assert parsed.topic is topic


@given(plant_id=plant_ids, verb=st.sampled_from(CONTROL_VERBS))
def test_any_valid_id_round_trips_through_control_key(plant_id: str, verb: str) -> None:
    assert parse_key(control_key(plant_id, verb)) == ParsedKey(
        KeyKind.CONTROL, plant_id=plant_id, verb=verb
    )


@given(text=st.text(max_size=140))
def test_validate_plant_id_agrees_with_the_pattern(text: str) -> None:
    if PLANT_ID_PATTERN.fullmatch(text):
        assert validate_plant_id(text) == text
    else:
        with pytest.raises(InvalidArgumentError):
            validate_plant_id(text)
