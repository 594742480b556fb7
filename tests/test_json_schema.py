"""The JSON Schema files in schemas/json agree with the models, are valid Draft 2020-12, accept
what the models produce and refuse what they refuse."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from jsonschema import Draft202012Validator  # type: ignore[import-untyped]
from jsonschema.exceptions import ValidationError  # type: ignore[import-untyped]
from pydantic import ValidationError as ModelValidationError

from schemas import export
from schemas.library import CandidateLibrary
from schemas.messages import (
    MESSAGE_TYPES,
    ControlReply,
    DriftAlert,
    DriftSettings,
    ErrorReport,
    HealthSummary,
    Message,
    ModelSnapshot,
    ParamUpdate,
    PlantSpec,
    PublishSettings,
    Sample,
    SampleBatch,
    ServiceStats,
    TermChange,
)

ROOT = Path(__file__).resolve().parents[1]
JSON_DIR = ROOT / "schemas" / "json"

LIBRARY = CandidateLibrary.from_spec(
    {"states": ["x1", "x2"], "inputs": ["u"], "equations": [["x2"], ["x1", "x2", "u"]]}
)
SPEC = PlantSpec(library=LIBRARY, dt=0.01)
ALERT = DriftAlert(
    alert_id="motor-7/3/120500",
    plant_id="motor-7",
    epoch=3,
    seq=120500,
    t=1205.0,
    change_seq=120310,
    change_t=1203.1,
    detector="cusum",
    statistic=9.4,
    threshold=8.0,
    theta_before=[1.0, -84.0, -0.5, 1.0],
    theta_now=[1.0, -96.2, -0.5, 1.0],
    changes=[TermChange(term="x2':x1", index=1, before=-84.0, now=-96.2, delta_sigma=-14.1)],
    action="alert",
)

#: At least one real instance of every message type (several where the shape of data varies).
INSTANCES: list[Message] = [
    SPEC,
    PlantSpec(n_states=2, n_params=3, dt=0.001),
    PlantSpec(
        n_states=2,
        n_params=2,
        n_inputs=1,
        dt=0.5,
        lambda_x=0.99,
        lambda_theta=1.0,
        P_x0=np.eye(2) * 0.2,
        P_theta0=[[2.0, 0.1], [0.1, 3.0]],
        R_x=2.0,
        R_theta=np.eye(2),
        x0=[0.0, 1.0],
        theta0=[0.5, -0.5],
        variant="matlab",
        safeguards=False,
        P_theta_trace_cap=10.0,
        publish=PublishSettings(every=1, max_rate_hz=None),
        drift=DriftSettings(enabled=False, detector="page_hinkley", action="inflate"),
    ),
    Sample(seq=0, t=0.0, y=[0.12, -0.5], u=[1.0]),
    Sample(seq=17, t=0.17, y=[1.0, 2.0], psi=[[0.01, 0.0, 0.0], [0.0, 0.02, 0.03]]),
    SampleBatch(seq=[5, 6, 9], t=[0.05, 0.06, 0.09], y=np.ones((3, 2)), u=np.zeros((3, 1))),
    SampleBatch(seq=[1], t=[0.0], y=[[1.0]], psi=[[[0.1, 0.2]]]),
    ParamUpdate(
        plant_id="motor-7", epoch=0, seq=1000, t=10.0, theta=[1.0, -84.0, -0.5, 1.0],
        theta_std=[0.01, 0.9, 0.05, 0.02], x_hat=[0.1, -0.4], innovation=[0.001, -0.02],
        nis=1.3,
    ),
    ALERT,
    ALERT.model_copy(update={"cleared": True, "changes": [], "change_seq": None}),
    ModelSnapshot(
        plant_id="motor-7",
        epoch=3,
        spec=SPEC,
        theta=[1.0, -84.0, -0.5, 1.0],
        theta_std=[0.01, 0.9, 0.05, 0.02],
        x_hat=[0.1, -0.4],
        term_names=list(LIBRARY.qualified_names),
        equations=["x1' = 1.000 x2", "x2' = -84.000 x1 - 0.500 x2 + 1.000 u"],
        last_seq=120500,
        samples_applied=120400,
        duplicates=12,
        gaps=2,
        unrecovered=1,
        rejected=3,
        health=HealthSummary(ok=False, problems=["P_theta trace at its cap"]),
        alerts=[ALERT],
    ),
    ModelSnapshot(
        plant_id="fresh", epoch=0, spec=PlantSpec(n_states=1, n_params=1, dt=1.0),
        theta=[0.0], theta_std=[0.3], x_hat=[0.0], term_names=["theta1"],
    ),
    ErrorReport(code="bad_shape", message="y: expected shape (2,), got shape (3,)",
                plant_id="motor-7", field="y", expected="shape (2,)", received="shape (3,)",
                seq=42),
    ErrorReport(code="internal", message="oops"),
    ControlReply(plant_id="motor-7", verb="reset", epoch=4),
    ServiceStats(
        zid="a1b2c3", uptime_s=3600.5, plants=1000, samples_received=10, samples_applied=9,
        samples_rejected=1, duplicates=0, gaps=0, unrecovered=0, queue_depth=3,
        queue_capacity=65536, queue_dropped=0, params_published=1, alerts_published=0,
        errors_published=1, samples_held=2,
    ),
]


def _schema(name: str) -> dict[str, Any]:
    schema: dict[str, Any] = json.loads((JSON_DIR / f"{name}.json").read_text(encoding="utf-8"))
    return schema


def _validator(name: str) -> Draft202012Validator:
    return Draft202012Validator(_schema(name))


# --- the files are the models' -------------------------------------------------------------------


def test_there_is_one_file_per_message_type_and_no_other() -> None:
    assert sorted(p.name for p in JSON_DIR.glob("*.json")) == sorted(
        f"{name}.json" for name in MESSAGE_TYPES
    )


def test_files_equal_the_regenerated_schemas() -> None:
    """Fails when a model changed and `python -m schemas.export` was not run."""
    rendered = export.render()
    differ = [name for name, text in rendered.items()
              if (JSON_DIR / name).read_text(encoding="utf-8") != text]
    assert not differ, f"out of date: {differ}; run `python -m schemas.export`"
    assert export.check(JSON_DIR) == []


def test_check_mode_of_the_command_passes_on_the_repository() -> None:
    done = subprocess.run([sys.executable, "-m", "schemas.export", "--check"], cwd=ROOT,
                          capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr


def test_check_mode_lists_changed_missing_and_stale_files(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    assert export.main(["--dir", str(tmp_path)]) == 0
    assert export.main(["--check", "--dir", str(tmp_path)]) == 0
    (tmp_path / "Sample.json").write_text("{}\n", encoding="utf-8")
    (tmp_path / "ErrorReport.json").unlink()
    (tmp_path / "Old.json").write_text("{}\n", encoding="utf-8")
    capsys.readouterr()
    assert export.main(["--check", "--dir", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    for name in ("Sample.json", "ErrorReport.json", "Old.json"):
        assert name in err
    assert "SampleBatch.json" not in err
    assert export.main(["--dir", str(tmp_path)]) == 0  # repairs all three
    assert export.check(tmp_path) == []
    assert not (tmp_path / "Old.json").exists()


def test_output_is_deterministic_and_diff_friendly() -> None:
    assert export.render() == export.render()
    for name, text in export.render().items():
        assert text.endswith("}\n")
        assert not text.endswith("\n\n")
        assert "\r" not in text
        data = json.loads(text)
        assert list(data)[:3] == ["$schema", "$id", "title"], name
        assert data["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        assert data["$id"] == f"https://wynda.dev/schemas/v1/{name}"
        assert data["title"] == name.removesuffix(".json")
        model = MESSAGE_TYPES[data["title"]]
        assert list(data["properties"]) == list(model.model_fields), "declaration order"


# --- the files are good schemas -----------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_file_is_a_valid_draft_2020_12_schema(name: str) -> None:
    schema = _schema(name)
    Draft202012Validator.check_schema(schema)
    assert schema["type"] == "object"
    assert schema["additionalProperties"] is False
    assert schema["properties"]["v"]["const"] == 1


def test_every_message_type_has_an_instance_here() -> None:
    assert {type(m).__name__ for m in INSTANCES} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("message", INSTANCES, ids=lambda m: type(m).__name__)
def test_real_instances_validate(message: Message) -> None:
    name = type(message).__name__
    instance = message.model_dump(mode="json")
    _validator(name).validate(instance)
    # and the short form (unset optional fields left out) too
    _validator(name).validate(message.model_dump(mode="json", exclude_none=True))
    # the same data through JSON text, back into the model, is the same message
    again = type(message).model_validate_json(json.dumps(instance))
    assert again.model_dump(mode="json") == instance


# --- invalid instances are refused by the schema (as by the model) ------------------------------


def _sample() -> dict[str, Any]:
    return {"v": 1, "seq": 3, "t": 0.03, "y": [1.0, 2.0], "u": [0.5]}


INVALID: list[tuple[str, str, dict[str, Any]]] = [
    ("missing required seq", "Sample", {k: v for k, v in _sample().items() if k != "seq"}),
    ("missing required y", "Sample", {k: v for k, v in _sample().items() if k != "y"}),
    ("seq is a string", "Sample", {**_sample(), "seq": "3"}),
    ("seq is a fraction", "Sample", {**_sample(), "seq": 3.5}),
    ("seq is negative", "Sample", {**_sample(), "seq": -1}),
    ("y is a number", "Sample", {**_sample(), "y": 1.0}),
    ("y holds a string", "Sample", {**_sample(), "y": [1.0, "2"]}),
    ("psi is 1-D", "Sample", {**_sample(), "psi": [1.0, 2.0]}),
    ("unknown field", "Sample", {**_sample(), "plant": "m"}),
    ("version 2", "Sample", {**_sample(), "v": 2}),
    ("batch seq empty", "SampleBatch", {"seq": [], "t": [], "y": []}),
    ("batch y 1-D", "SampleBatch", {"seq": [1], "t": [0.0], "y": [1.0]}),
    ("spec without dt", "PlantSpec", {"n_states": 2, "n_params": 6}),
    ("dt is a string", "PlantSpec", {"n_states": 2, "n_params": 6, "dt": "0.1"}),
    ("lambda_x is a boolean", "PlantSpec", {"n_states": 2, "n_params": 6, "dt": 1.0,
                                            "lambda_x": True}),
    ("safeguards is a string", "PlantSpec", {"n_states": 2, "n_params": 6, "dt": 1.0,
                                             "safeguards": "yes"}),
    ("every is a fraction", "PlantSpec", {"n_states": 2, "n_params": 6, "dt": 1.0,
                                          "publish": {"every": 2.5}}),
    ("dt zero", "PlantSpec", {"n_states": 2, "n_params": 6, "dt": 0.0}),
    ("lambda_x above 1", "PlantSpec", {"n_states": 2, "n_params": 6, "dt": 1.0,
                                       "lambda_x": 1.5}),
    ("variant unknown", "PlantSpec", {"n_states": 2, "n_params": 6, "dt": 1.0,
                                      "variant": "fast"}),
    ("n_states over limit", "PlantSpec", {"n_states": 33, "n_params": 6, "dt": 1.0}),
    ("library without equations", "PlantSpec", {"dt": 1.0, "library": {"states": ["x1"]}}),
    ("error code unknown", "ErrorReport", {"code": "oops", "message": "x"}),
    ("error without message", "ErrorReport", {"code": "internal"}),
    ("plant id with a slash", "ErrorReport", {"code": "internal", "message": "x",
                                              "plant_id": "a/b"}),
    ("plant id with a wildcard", "ParamUpdate", {
        "plant_id": "motor-*", "epoch": 0, "seq": 1, "t": 0.0, "theta": [1.0],
        "theta_std": [1.0], "x_hat": [1.0], "innovation": [0.0], "nis": 0.0}),
    ("nis negative", "ParamUpdate", {
        "plant_id": "m", "epoch": 0, "seq": 1, "t": 0.0, "theta": [1.0],
        "theta_std": [1.0], "x_hat": [1.0], "innovation": [0.0], "nis": -1.0}),
    ("control verb unknown", "ControlReply", {"plant_id": "m", "verb": "restart", "epoch": 0}),
    ("control ok false", "ControlReply", {"plant_id": "m", "verb": "reset", "epoch": 0,
                                          "ok": False}),
    ("term change without index", "DriftAlert", {
        "alert_id": "a", "plant_id": "m", "epoch": 0, "seq": 1, "t": 0.0, "detector": "cusum",
        "statistic": 1.0, "threshold": 1.0, "theta_before": [1.0], "theta_now": [1.0],
        "action": "alert", "changes": [{"term": "x", "before": 1.0, "now": 2.0,
                                        "delta_sigma": 1.0}]}),
    ("stats missing counters", "ServiceStats", {"zid": "a1", "uptime_s": 1.0}),
    ("snapshot spec wrong type", "ModelSnapshot", {
        "plant_id": "m", "epoch": 0, "spec": "none", "theta": [0.0], "theta_std": [1.0],
        "x_hat": [0.0], "term_names": ["a"]}),
]


@pytest.mark.parametrize(("why", "name", "instance"), INVALID, ids=[w for w, _, _ in INVALID])
def test_invalid_instances_are_rejected_by_the_schema(
    why: str, name: str, instance: dict[str, Any]
) -> None:
    with pytest.raises(ValidationError):
        _validator(name).validate(instance)


@pytest.mark.parametrize(("why", "name", "instance"), INVALID, ids=[w for w, _, _ in INVALID])
def test_invalid_instances_are_rejected_by_the_model_too(
    why: str, name: str, instance: dict[str, Any]
) -> None:
    with pytest.raises(ModelValidationError):
        MESSAGE_TYPES[name].model_validate_json(json.dumps(instance))
