"""Wire models: committed JSON Schemas match the models; every model frozen, versioned and documented."""

from __future__ import annotations

import json
import typing

import pytest
from pydantic import BaseModel, Field, ValidationError

import schemas
from schemas import (
    WIRE_MODELS,
    BoxV1,
    DetectionsV1,
    DiagnosticV1,
    ErrorV1,
    FrameTimingV1,
    HealthV1,
    LatencyV1,
    ModelInfoV1,
    MountV1,
    PointCloudV1,
    SensorStatsV1,
    export,
)
from schemas.export import JSONSCHEMA_DIR, export_json_schemas, schema_drift

ALL_MODELS = [*WIRE_MODELS, BoxV1, ModelInfoV1, FrameTimingV1, SensorStatsV1, DiagnosticV1, MountV1]


def test_committed_json_schemas_match_the_models() -> None:
    assert schema_drift() == [], "run `python -m schemas.export` and commit schemas/jsonschema"


def test_drift_check_reports_an_edited_file(tmp_path) -> None:
    export_json_schemas(tmp_path)
    assert schema_drift(tmp_path) == []
    path = tmp_path / "PointCloudV1.json"
    schema = json.loads(path.read_text())
    schema["properties"]["seq"]["description"] = "edited"
    path.write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n")
    assert schema_drift(tmp_path) == ["PointCloudV1.json: drifted from PointCloudV1"]
    assert export.main(["--check", "--out", str(tmp_path)]) == 1
    export_json_schemas(tmp_path)  # regenerating repairs it
    assert schema_drift(tmp_path) == [] and export.main(["--check", "--out", str(tmp_path)]) == 0


def test_drift_check_reports_missing_and_extra_files(tmp_path) -> None:
    export_json_schemas(tmp_path)
    (tmp_path / "ErrorV1.json").unlink()
    (tmp_path / "OldV0.json").write_text("{}\n")
    assert schema_drift(tmp_path) == ["ErrorV1.json: missing", "OldV0.json: no wire model writes it"]


def test_drift_check_reports_a_model_edited_without_export() -> None:
    """A field changed in the model but not exported: the committed files no longer match."""

    class PointCloudV1(schemas.PointCloudV1):  # same name, so the same file
        seq: int = Field(ge=0, description="Edited without running the export.")

    models = [PointCloudV1 if m is schemas.PointCloudV1 else m for m in WIRE_MODELS]
    assert schema_drift(JSONSCHEMA_DIR, models) == ["PointCloudV1.json: drifted from PointCloudV1"]


@pytest.mark.parametrize("model", ALL_MODELS, ids=lambda m: m.__name__)
def test_every_field_is_documented(model: type[BaseModel]) -> None:
    assert model.__doc__ and model.__doc__.strip()
    for name, info in model.model_fields.items():
        assert info.description, f"{model.__name__}.{name} has no description"


@pytest.mark.parametrize("model", WIRE_MODELS, ids=lambda m: m.__name__)
def test_top_level_models_carry_schema_version_one(model: type[BaseModel]) -> None:
    field = model.model_fields["schema_version"]
    assert typing.get_args(field.annotation) == (1,)
    schema = model.model_json_schema()
    assert schema["properties"]["schema_version"]["const"] == 1


def _cloud() -> PointCloudV1:
    return PointCloudV1(
        sensor_id="front", frame_id="velodyne", stamp_ns=5, seq=2, num_points=1, points=b"\0" * 16
    )


def _error() -> ErrorV1:
    return ErrorV1(
        worker_id="w", stamp_ns=1, key="lidar/a/points", code="limit", field="num_points", reason="r"
    )


def _health() -> HealthV1:
    diag = DiagnosticV1(level="ok", message="m", warn_threshold_ms=200, error_after_ms=1000)
    stats = SensorStatsV1(
        sensor_id="a",
        key="lidar/a/points",
        received=3,
        processed=1,
        dropped=1,
        rejected=1,
        queue_depth=0,
        in_flight=0,
        mount=MountV1(
            source="estimated",
            status="ok",
            reason="",
            applied=True,
            height_m=1.73,
            roll_deg=-0.6,
            pitch_deg=0.8,
            intensity_scale=255.0,
            confidence=0.6,
            num_clouds=3,
            num_ground_points=30000,
        ),
    )
    return HealthV1(
        worker_id="w",
        stamp_ns=1,
        state="ready",
        diagnostic=diag,
        uptime_s=1.0,
        max_batch=4,
        max_wait_ms=5,
        sensors=(stats,),
        last_error=_error(),
    )


def _detections() -> DetectionsV1:
    box = BoxV1(label="car", label_id=0, score=0.5, x=1, y=2, z=0.8, l=4, w=2, h=1.6, yaw=0.1)
    return DetectionsV1(
        sensor_id="front",
        frame_id="velodyne",
        stamp_ns=5,
        seq=2,
        worker_id="w",
        model=ModelInfoV1(name="fsd", version="0", preset="cpu", device="cpu"),
        class_names=("car",),
        boxes=(box,),
        timing=FrameTimingV1(decode_ms=0.1, queue_ms=1, batch_size=1, infer_ms=3),
    )


def _latency() -> LatencyV1:
    return LatencyV1(
        worker_id="w", sensor_id="a", seq=1, stamp_ns=1, decode_ms=0.1, queue_ms=1, batch_size=2,
        infer_ms=3, publish_ms=0.1, service_ms=4, age_ms=5,
    )  # fmt: skip


@pytest.mark.parametrize("make", [_detections, _latency, _health, _error], ids=lambda f: f.__name__[1:])
def test_json_round_trip_is_exact(make) -> None:
    msg = make()
    again = type(msg).model_validate_json(msg.model_dump_json())
    assert again == msg


def test_models_are_frozen_and_strict() -> None:
    cloud = _cloud()
    with pytest.raises(ValidationError):
        cloud.seq = 3  # type: ignore[misc]
    with pytest.raises(ValidationError, match="extra"):
        PointCloudV1(**cloud.model_dump(), colour="red")
    with pytest.raises(ValidationError):
        PointCloudV1(**{**cloud.model_dump(), "seq": "3"})  # no string-to-int coercion
    with pytest.raises(ValidationError):
        PointCloudV1(**{**cloud.model_dump(), "dtype": "float64"})
    with pytest.raises(ValidationError):
        PointCloudV1(**{**cloud.model_dump(), "schema_version": 2})
    with pytest.raises(ValidationError):
        HealthV1(**{**_health().model_dump(), "state": "sleeping"})


def test_schemas_is_a_leaf_package() -> None:
    assert schemas.__all__ and "PointCloudV1" in schemas.__all__
