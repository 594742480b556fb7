"""docs/PROTOCOL.md is true: its examples are valid messages, its msgpack bytes are what the codec
produces, its tables list exactly the models' fields, defaults, error codes and limits.

Conventions in PROTOCOL.md (an HTML comment on the line before a fenced block):

- ``<!-- example: Name -->`` before a ```json block: an example of message ``Name``;
- ``<!-- msgpack: Name -->`` before a ```text block: the same message as msgpack, in hex (spaces
  and line breaks ignored), twin of the nearest preceding example;
- ``<!-- annotated: Name -->`` before a ```text block: hex in the first 26 columns, comments
  after; the bytes must be the codec's encoding of the first example of ``Name``;
- ``<!-- check: reference-encoder -->`` before a ```python block: executed; its ``payload``
  must decode to the first Sample example.

After changing an example or the codec, refresh the hex blocks with
``.venv/bin/python tests/test_protocol_doc.py --write``.
"""

from __future__ import annotations

import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_args

import numpy as np
import pytest
from jsonschema import Draft202012Validator  # type: ignore[import-untyped]
from pydantic import BaseModel

from schemas import codec, keys, limits
from schemas.keys import CONTROL_VERBS, PlantTopic
from schemas.library import CandidateLibrary
from schemas.messages import (
    MESSAGE_TYPES,
    DriftSettings,
    ErrorCode,
    HealthSummary,
    Message,
    ModelSnapshot,
    PlantSpec,
    PublishSettings,
    Sample,
    TermChange,
)

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "PROTOCOL.md"
JSON_DIR = ROOT / "schemas" / "json"
JSON_ENCODING = "application/json"
MSGPACK_ENCODING = "application/msgpack"

_BLOCK = re.compile(
    r"^<!-- (?P<kind>example|msgpack|annotated|check): (?P<name>[A-Za-z-]+) -->\n"
    r"```(?P<lang>[a-z]*)\n(?P<body>.*?)^```",
    re.M | re.S,
)


@dataclass(frozen=True)
class Block:
    kind: str
    name: str
    lang: str
    body: str
    line: int
    start: int  # offsets of the body in the document
    end: int

    @property
    def where(self) -> str:
        return f"PROTOCOL.md:{self.line} ({self.kind}: {self.name})"


def parse_blocks(text: str) -> list[Block]:
    return [
        Block(m["kind"], m["name"], m["lang"], m["body"], text.count("\n", 0, m.start()) + 1,
              m.start("body"), m.end("body"))
        for m in _BLOCK.finditer(text)
    ]


def twins(blocks: list[Block]) -> list[tuple[Block, Block]]:
    """(JSON example, msgpack block) pairs: each msgpack block twins the example before it."""
    pairs = []
    last: Block | None = None
    for block in blocks:
        if block.kind == "example":
            last = block
        elif block.kind == "msgpack":
            assert last is not None, f"{block.where}: no JSON example before it"
            pairs.append((last, block))
            last = None
    return pairs


def _no_constants(name: str) -> Any:
    raise ValueError(f"non-standard JSON constant {name}")


def example_data(block: Block) -> dict[str, Any]:
    data = json.loads(block.body, parse_constant=_no_constants)
    assert isinstance(data, dict), block.where
    return data


def decode_example(block: Block) -> Message:
    return codec.decode(block.body.encode("utf-8"), JSON_ENCODING, MESSAGE_TYPES[block.name])


def hex_bytes(block: Block) -> bytes:
    return bytes.fromhex("".join(block.body.split()))


def format_hex(data: bytes, per_line: int = 24) -> str:
    return "".join(
        data[i : i + per_line].hex(" ") + "\n" for i in range(0, len(data), per_line)
    )


def _dump(message: BaseModel) -> Any:
    return message.model_dump(mode="json")


TEXT = DOC.read_text(encoding="utf-8")
BLOCKS = parse_blocks(TEXT)
EXAMPLES = [b for b in BLOCKS if b.kind == "example"]
TWINS = twins(BLOCKS)


# --- the examples --------------------------------------------------------------------------------


def test_the_document_has_the_conventions_this_test_relies_on() -> None:
    assert len(EXAMPLES) >= len(MESSAGE_TYPES)
    assert all(b.kind != "example" or b.lang == "json" for b in BLOCKS)
    assert all(b.kind != "msgpack" or b.lang == "text" for b in BLOCKS)
    # a tag that does not reach a block (a typo, a blank line) would silently skip the check
    assert TEXT.count("<!-- example:") == len(EXAMPLES)
    assert TEXT.count("<!-- msgpack:") == len(TWINS)
    assert TEXT.count("<!-- check:") == sum(b.kind == "check" for b in BLOCKS)
    assert TEXT.count("<!-- annotated:") == sum(b.kind == "annotated" for b in BLOCKS) == 1


def test_every_message_type_has_an_example() -> None:
    assert {b.name for b in EXAMPLES} == set(MESSAGE_TYPES)


def test_every_example_has_a_msgpack_twin_of_the_same_message() -> None:
    assert [json_block for json_block, _ in TWINS] == EXAMPLES
    for json_block, hex_block in TWINS:
        assert hex_block.name == json_block.name, hex_block.where


@pytest.mark.parametrize("block", EXAMPLES, ids=lambda b: f"{b.name}@{b.line}")
def test_json_example_validates_against_the_json_schema(block: Block) -> None:
    schema = json.loads((JSON_DIR / f"{block.name}.json").read_text(encoding="utf-8"))
    errors = sorted(Draft202012Validator(schema).iter_errors(example_data(block)), key=str)
    assert not errors, f"{block.where}: {errors[0].message}"


@pytest.mark.parametrize("block", EXAMPLES, ids=lambda b: f"{b.name}@{b.line}")
def test_json_example_decodes_with_the_codec(block: Block) -> None:
    message = decode_example(block)
    assert type(message) is MESSAGE_TYPES[block.name]
    # the codec reads exactly what the model reads
    direct = MESSAGE_TYPES[block.name].model_validate(example_data(block))
    assert _dump(message) == _dump(direct)
    # what the example spells out is what the message holds (no silent coercion)
    dumped = _dump(message)
    for field, value in example_data(block).items():
        assert _same(dumped[field], value), f"{block.where}: field {field}"


def _same(a: Any, b: Any) -> bool:
    """Equal as JSON data, where an int and the equal float are the same number."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    return bool(a == b)


@pytest.mark.parametrize(("json_block", "hex_block"), TWINS,
                         ids=[f"{h.name}@{h.line}" for _, h in TWINS])
def test_msgpack_example_decodes_to_its_json_twin(json_block: Block, hex_block: Block) -> None:
    data = hex_bytes(hex_block)
    message = codec.decode(data, MSGPACK_ENCODING, MESSAGE_TYPES[hex_block.name])
    assert _dump(message) == _dump(decode_example(json_block)), hex_block.where


@pytest.mark.parametrize(("json_block", "hex_block"), TWINS,
                         ids=[f"{h.name}@{h.line}" for _, h in TWINS])
def test_msgpack_example_is_what_the_codec_produces(json_block: Block, hex_block: Block) -> None:
    expected = codec.encode(decode_example(json_block), format="msgpack")
    assert hex_bytes(hex_block) == expected, (
        f"{hex_block.where} is stale: run `.venv/bin/python tests/test_protocol_doc.py --write`"
    )
    assert hex_block.body == format_hex(expected), f"{hex_block.where}: not in canonical layout"


def test_reference_encoder_produces_what_the_service_decodes() -> None:
    (block,) = [b for b in BLOCKS if b.kind == "check" and b.name == "reference-encoder"]
    namespace: dict[str, Any] = {}
    exec(compile(block.body, block.where, "exec"), namespace)  # our own document
    payload = namespace["payload"]
    assert isinstance(payload, bytes)
    first_sample = next(b for b in EXAMPLES if b.name == "Sample")
    decoded = codec.decode(payload, MSGPACK_ENCODING, MESSAGE_TYPES["Sample"])
    assert _dump(decoded) == _dump(decode_example(first_sample))


def test_annotated_bytes_are_what_the_codec_produces_for_the_first_example() -> None:
    """The byte-by-byte walk through: hex in the first 26 columns, a comment after it."""
    (block,) = [b for b in BLOCKS if b.kind == "annotated"]
    assert block.lang == "text"
    lines = block.body.splitlines()
    assert all(line[:26].strip() and (len(line) <= 26 or line[24:26] == "  ") for line in lines)
    data = bytes.fromhex(" ".join(line[:26] for line in lines))
    first = next(b for b in EXAMPLES if b.name == block.name)
    assert data == codec.encode(decode_example(first), format="msgpack"), block.where
    # the ext worked through is the one in the prose
    assert bytes.fromhex("c7 15 01 01 02000000 b81e85eb51b8be3f 000000000000e0bf") in data


def test_examples_agree_with_the_running_example_plant() -> None:
    """The library-free Sample's Ψ is the library's, bit for bit; the registration reply's
    names, equations and σθ are what the library and the spec's defaults give."""
    spec_block = next(b for b in EXAMPLES if b.name == "PlantSpec")
    spec = decode_example(spec_block)
    assert isinstance(spec, PlantSpec)
    assert spec.library is not None
    library = spec.library
    with_psi = [m for m in map(decode_example, EXAMPLES)
                if isinstance(m, Sample) and m.psi is not None]
    assert with_psi
    for sample in with_psi:
        expected = library.psi(sample.y, sample.u, dt=spec.dt)
        assert sample.psi is not None
        assert sample.psi.tobytes() == expected.tobytes()
    (snapshot,) = [m for m in map(decode_example, EXAMPLES) if isinstance(m, ModelSnapshot)]
    assert snapshot.spec == spec
    assert snapshot.term_names == list(library.qualified_names)
    assert snapshot.equations == list(library.equations_text(snapshot.theta))
    assert snapshot.theta_std.tolist() == np.sqrt(np.diag(spec.matrix("P_theta0"))).tolist()


# --- the tables ----------------------------------------------------------------------------------

#: Section title → the model its first table describes.
TABLE_MODELS: dict[str, type[BaseModel]] = {
    **MESSAGE_TYPES,
    "PublishSettings": PublishSettings,
    "DriftSettings": DriftSettings,
    "TermChange": TermChange,
    "HealthSummary": HealthSummary,
    "CandidateLibrary": CandidateLibrary,
}


def _table_after(offset: int) -> list[dict[str, str]]:
    """The rows of the first table at or after `offset` in the document, as dicts."""
    lines = TEXT[offset:].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    table = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        table.append([cell.strip() for cell in line.strip().strip("|").split(" | ")])
    header, _, *rows = table
    return [dict(zip(header, row, strict=True)) for row in rows]


def _first_table(title: str) -> list[dict[str, str]]:
    """The rows of the first table after the first heading `title` (any level)."""
    match = re.search(rf"^#{{2,4}} {re.escape(title)}\n", TEXT, re.M)
    assert match, f"no section {title!r}"
    return _table_after(match.end())


@pytest.mark.parametrize("title", sorted(TABLE_MODELS))
def test_field_table_lists_every_field_in_order(title: str) -> None:
    model = TABLE_MODELS[title]
    rows = _first_table(title)
    names = [re.fullmatch(r"`(\w+)`", row.get("field", "")) for row in rows]
    assert all(names), f"{title}: a row's field is not a `name`"
    documented = [m[1] for m in names if m is not None]
    assert documented == [f for f in model.model_fields if f != "v"], title


@pytest.mark.parametrize("title", sorted(TABLE_MODELS))
def test_field_table_defaults_are_the_models(title: str) -> None:
    model = TABLE_MODELS[title]
    for row in _first_table(title):
        name = row["field"].strip("`")
        info = model.model_fields[name]
        cell = row.get("default")
        if cell is None:  # a table without a default column: every field is required
            assert info.is_required(), f"{title}.{name}"
            continue
        if cell == "**required**":
            assert info.is_required(), f"{title}.{name} has a default"
            continue
        assert not info.is_required(), f"{title}.{name} is required"
        literal = re.match(r"`([^`]*)`", cell)
        if literal is None:  # prose ("see below")
            continue
        default = info.get_default(call_default_factory=True)
        if isinstance(default, BaseModel):
            default = default.model_dump(mode="json")
        assert json.loads(literal[1]) == json.loads(json.dumps(default)), f"{title}.{name}"


def test_error_code_table_lists_every_code() -> None:
    codes = [row["code"].strip("`") for row in _first_table("Error codes")]
    assert codes == list(get_args(ErrorCode))


def test_limits_table_gives_every_limit_and_its_value() -> None:
    values = {row["limit"].strip("`"): int(re.sub(r"[^\d]", "", row["value"].split("(")[0]))
              for row in _first_table("Limits")}
    assert values == {name: getattr(limits, name) for name in limits.__all__}


def test_decoder_limits_table_gives_the_codecs_values() -> None:
    rows = _table_after(TEXT.index("| decoder limit |"))
    values = {row["decoder limit"].strip("`"): int(row["value"]) for row in rows}
    assert values == {name: getattr(codec, name) for name in values}
    assert set(values) == {"MAX_DEPTH", "MAX_ARRAY_LEN", "MAX_MAP_LEN", "MAX_STR_BYTES",
                           "MAX_NDIM", "MAX_DIM"}


def test_key_table_has_every_key() -> None:
    section = TEXT[TEXT.index("\n## Key space\n"): TEXT.index("\n## Encodings\n")]
    for topic in PlantTopic:
        assert f"`{keys.plant_key_head(topic)}<id>`" in section, topic
    for verb in CONTROL_VERBS:
        assert f"`wynda/@v1/control/{verb}/<id>`" in section, verb
    assert "`wynda/@v1/service/<zid>/stats`" in section
    assert "`wynda/@v1/live/service/<zid>`" in section
    assert keys.PREFIX == "wynda/@v1"
    for name in MESSAGE_TYPES:
        assert f"[{name}](#{name.lower()})" in TEXT, f"the key table never links {name}"


def test_documented_encodings_are_the_codecs() -> None:
    assert f"`{JSON_ENCODING}`" in TEXT
    assert f"`{MSGPACK_ENCODING}`" in TEXT
    data = codec.encode(MESSAGE_TYPES["ControlReply"].model_validate(
        {"plant_id": "m", "verb": "reset", "epoch": 1}), format="json")
    assert json.loads(data)["verb"] == "reset"


# --- refreshing the document --------------------------------------------------------------------


def refresh(text: str) -> str:
    """`text` with every msgpack block rewritten from its JSON twin by the real codec."""
    out, pos = [], 0
    for json_block, hex_block in twins(parse_blocks(text)):
        message = decode_example(json_block)
        out += [text[pos:hex_block.start], format_hex(codec.encode(message, format="msgpack"))]
        pos = hex_block.end
    return "".join([*out, text[pos:]])


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_protocol_doc.py --write")
    new = refresh(TEXT)
    DOC.write_text(new, encoding="utf-8")
    print("PROTOCOL.md: msgpack examples " + ("refreshed" if new != TEXT else "already current"))
