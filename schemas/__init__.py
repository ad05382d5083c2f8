"""Pydantic v2 wire models of the FSD service (a leaf: imports nothing from the project)."""

from schemas.messages import (
    MAX_STAMP_NS,
    SENSOR_ID_PATTERN,
    WIRE_MODELS,
    BoxV1,
    DetectionsV1,
    DiagnosticLevel,
    DiagnosticV1,
    ErrorCode,
    ErrorV1,
    FrameTimingV1,
    HealthV1,
    LatencyV1,
    ModelInfoV1,
    PointCloudV1,
    SensorStatsV1,
    WorkerState,
)

__all__ = [
    "MAX_STAMP_NS",
    "SENSOR_ID_PATTERN",
    "WIRE_MODELS",
    "BoxV1",
    "DetectionsV1",
    "DiagnosticLevel",
    "DiagnosticV1",
    "ErrorCode",
    "ErrorV1",
    "FrameTimingV1",
    "HealthV1",
    "LatencyV1",
    "ModelInfoV1",
    "PointCloudV1",
    "SensorStatsV1",
    "WorkerState",
]
