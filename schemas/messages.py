"""Wire messages of the FSD detection service, version 1: clouds in; detections, latency, health, errors out.

Conventions (docs/ARCHITECTURE.md §3): right-handed frame, x forward, y left, z up; metres, radians, nanoseconds.
Boxes are ``(x, y, z, l, w, h, yaw)`` with ``(x, y, z)`` the gravity centre, ``l`` along the heading and yaw
counter-clockwise from +x in [-pi, pi). Every output echoes the header of the cloud it came from
(``sensor_id``, ``frame_id``, ``stamp_ns``, ``seq``) and reports boxes in that cloud's own frame.

Every model is frozen, rejects unknown fields and carries a ``schema_version`` literal: a change that is not
backwards compatible gets a new class (``...V2``), never an edit of this one.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

#: Characters of a sensor id: one zenoh key chunk without wildcards or separators (no '/', '*', '$', '?').
SENSOR_ID_PATTERN = r"^[A-Za-z0-9_.\-]+$"

#: Largest stamp_ns: int64 nanoseconds since the epoch (the year 2262), what ROS 2 and most clocks can hold.
MAX_STAMP_NS = 2**63 - 1

#: Lifecycle of a worker (docs/ARCHITECTURE.md §4.4).
WorkerState = Literal["starting", "ready", "draining", "stopped"]

#: How a worker decides which sensors it serves: shared among live workers, or a fixed list / key.
Sharding = Literal["dynamic", "static"]

#: Autoware-style diagnostic level: ok; warn when processing exceeds a threshold; error when it stays over.
DiagnosticLevel = Literal["ok", "warn", "error"]

#: ``frame_id`` of a cloud already in the canonical frame (ground at z = 0, level, intensity in [0, 1]), as
#: ``fsd-service publish`` sends simulated clouds and, by default, files: the worker estimates no mount for
#: such a cloud and applies the identity (MountV1 ``source`` and ``status`` "off", ``applied`` True).
CANONICAL_FRAME_ID = "canonical"

#: Where a sensor's transform into the canonical frame comes from: an explicit per-sensor entry
#: (``settings``, always wins), an estimate from the sensor's own clouds (``estimated``), or neither
#: (``off``: estimation turned off, or the clouds are canonical (CANONICAL_FRAME_ID); the clouds are taken as
#: canonical).
MountSource = Literal["settings", "estimated", "off"]

#: State of a sensor's mount: ``ok`` (the transform is applied), ``pending`` (too few clouds yet),
#: ``unstable`` (the ground plane moves between clouds), ``no_ground`` (too few ground points),
#: ``above_sensor`` (the lowest plane is above the sensor, e.g. clouds already canonical), ``tilt_limit``
#: (tilted beyond the limit), ``off`` (estimation turned off). Only ``ok`` is applied; on the rest a sensor
#: keeps its last ok estimate applied (``MountV1.held``), or the identity before its first.
MountStatus = Literal["ok", "pending", "unstable", "no_ground", "above_sensor", "tilt_limit", "off"]

#: Why a message was rejected. ``decode``: not a msgpack map; ``schema``: a field is missing, mistyped or
#: unknown; ``limit``: a size limit was exceeded; ``dtype``: unsupported dtype; ``nonfinite``: NaN or Inf
#: under the reject policy; ``sensor``: the payload's sensor_id is not the key's sensor (the key is the
#: authority), or too many sensors; ``inference``: the model raised on this cloud.
ErrorCode = Literal["decode", "schema", "limit", "dtype", "nonfinite", "sensor", "inference"]


class _Wire(BaseModel):
    """Common configuration of every wire model: frozen, strict types, no unknown fields."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)


class PointCloudV1(_Wire):
    """One LiDAR sweep on ``lidar/<sensor_id>/points``: a small header plus raw little-endian float32 points.

    Encoded as one msgpack map of these fields (at most 64 entries, no extension types); ``points`` must be
    a msgpack ``bin`` (a ``str`` is rejected). ``sensor_id`` must equal the key's sensor chunk.
    ``points`` holds ``num_points`` rows of ``len(fields)`` float32 values each, row-major, little-endian:
    exactly ``num_points * len(fields) * 4`` bytes; big-endian bytes are not detected (they decode to wrong
    values, caught only when they happen to be NaN or Inf). Columns are named by ``fields``; the detector reads
    ``x, y, z`` (metres, in the sensor frame ``frame_id``) and ``intensity`` (any scale; the worker's
    per-sensor ``intensity_scale`` maps it to [0, 1]); extra columns are carried but ignored.
    """

    schema_version: Literal[1] = Field(1, description="Version of this message layout; always 1.")
    sensor_id: str = Field(
        min_length=1,
        max_length=128,
        pattern=SENSOR_ID_PATTERN,
        description="Stable id of the sensor, e.g. 'front': letters, digits, '_', '.', '-'; equal to the "
        "sensor chunk of the key the cloud is published on.",
    )
    frame_id: str = Field(
        min_length=1,
        max_length=128,
        description="Coordinate frame of the points, e.g. 'velodyne' or 'lidar_top'; not empty.",
    )
    stamp_ns: int = Field(
        ge=0,
        le=MAX_STAMP_NS,
        description="Acquisition time of the sweep, nanoseconds since the Unix epoch (UTC), < 2**63.",
    )
    seq: int = Field(ge=0, description="Sequence number of the sweep from this sensor, counting from 0.")
    fields: tuple[str, ...] = Field(
        ("x", "y", "z", "intensity"),
        min_length=3,
        max_length=16,
        description="Column names in order; must include 'x', 'y', 'z'; 'intensity' is optional.",
    )
    dtype: Literal["float32"] = Field("float32", description="Element type of every column; only 'float32'.")
    num_points: int = Field(ge=0, description="Number of rows N in points.")
    points: bytes = Field(
        description="N x len(fields) little-endian float32 values, row-major; N * len(fields) * 4 bytes."
    )


class BoxV1(_Wire):
    """One detected object: class, confidence and a 7-DoF gravity-centre box in the cloud's own frame."""

    label: str = Field(description="Class name, e.g. 'car' (one of DetectionsV1.class_names).")
    label_id: int = Field(ge=0, description="Index of label in DetectionsV1.class_names.")
    score: float = Field(description="Detection confidence in [0, 1].")
    x: float = Field(description="Box gravity centre x, metres, in frame_id.")
    y: float = Field(description="Box gravity centre y, metres, in frame_id.")
    z: float = Field(description="Box gravity centre z, metres, in frame_id.")
    l: float = Field(description="Length along the heading, metres.")  # noqa: E741
    w: float = Field(description="Width, metres.")
    h: float = Field(description="Height, metres.")
    yaw: float = Field(description="Heading, radians, counter-clockwise from +x of frame_id, in [-pi, pi).")


class ModelInfoV1(_Wire):
    """Which model produced an output and where it ran."""

    name: str = Field(description="Model name, e.g. 'FSD'.")
    version: str = Field(description="Model or checkpoint version string.")
    preset: str = Field(description="Config preset or checkpoint the model was built from, e.g. 'cpu'.")
    device: str = Field(description="Torch device the model runs on, e.g. 'cpu' or 'cuda:0'.")


class FrameTimingV1(_Wire):
    """Worker-side timing of one cloud up to the moment its detections were ready (all milliseconds)."""

    decode_ms: float = Field(ge=0.0, description="msgpack decode and validation, ms.")
    queue_ms: float = Field(
        ge=0.0, description="Wait from receipt until the batch containing it started, ms."
    )
    batch_size: int = Field(ge=1, description="Number of clouds inferred together with this one.")
    infer_ms: float = Field(
        ge=0.0, description="Model time of the whole batch (pre- and post-processing), ms."
    )


class DetectionsV1(_Wire):
    """Detections for one input cloud on ``fsd/detections``; exactly one per processed cloud."""

    schema_version: Literal[1] = Field(1, description="Version of this message layout; always 1.")
    sensor_id: str = Field(description="Echoed from the input cloud.")
    frame_id: str = Field(description="Echoed from the input cloud; the frame the boxes are expressed in.")
    stamp_ns: int = Field(ge=0, description="Echoed from the input cloud: acquisition time, ns since epoch.")
    seq: int = Field(ge=0, description="Echoed from the input cloud.")
    worker_id: str = Field(description="Id of the worker that produced this message.")
    model: ModelInfoV1 = Field(description="Model that produced the boxes.")
    class_names: tuple[str, ...] = Field(description="Class names in label_id order.")
    boxes: tuple[BoxV1, ...] = Field(description="Detected objects, highest score first.")
    timing: FrameTimingV1 = Field(description="Worker-side timing of this cloud.")


class LatencyV1(_Wire):
    """Latency breakdown of one processed cloud on ``fsd/latency`` (all milliseconds)."""

    schema_version: Literal[1] = Field(1, description="Version of this message layout; always 1.")
    worker_id: str = Field(description="Id of the worker that processed the cloud.")
    sensor_id: str = Field(description="Echoed from the input cloud.")
    seq: int = Field(ge=0, description="Echoed from the input cloud.")
    stamp_ns: int = Field(ge=0, description="Echoed from the input cloud: acquisition time, ns since epoch.")
    decode_ms: float = Field(ge=0.0, description="msgpack decode and validation, ms.")
    queue_ms: float = Field(ge=0.0, description="Wait from receipt until its batch started, ms.")
    batch_size: int = Field(ge=1, description="Number of clouds inferred together with this one.")
    infer_ms: float = Field(ge=0.0, description="Model time of the whole batch, ms.")
    publish_ms: float = Field(ge=0.0, description="Encoding and zenoh put of the DetectionsV1, ms.")
    service_ms: float = Field(
        ge=0.0, description="Receipt of the cloud to its detections being published, ms."
    )
    age_ms: float = Field(
        description="End-to-end age: wall clock at publish minus the cloud's stamp_ns, ms (needs synced clocks)."
    )


class MountV1(_Wire):
    """How one sensor's clouds reach the canonical frame (ground at z = 0, level, intensity in [0, 1]).

    For ``source == "estimated"`` the values are the worker's estimate from the sensor's own clouds (a
    ground-plane fit over a window of clouds), applied when ``status == "ok"``. A later estimate that is not
    ok does not undo an ok one: ``held`` is True, ``status`` and ``reason`` say what the latest estimate
    found, and the values (height to ground points) are those of the last ok estimate, still applied. Before
    a sensor's first ok estimate the identity is used. For ``"settings"`` the values are read from the
    matching per-sensor entry; for ``"off"`` nothing is estimated (identity): ``applied`` is False when
    estimation is turned off, True when the sensor's clouds arrive in the canonical frame (``frame_id`` is
    CANONICAL_FRAME_ID), where the identity is the right transform.
    """

    source: MountSource = Field(description="settings (explicit entry), estimated (from the clouds) or off.")
    status: MountStatus = Field(
        description="ok (applied), or why the latest estimate is not applied (see held for what is used)."
    )
    reason: str = Field(description="Why the status is not ok, in words a user can act on; empty when ok.")
    applied: bool = Field(description="True when this transform moves the sensor's clouds into the model.")
    held: bool = Field(
        False,
        description="True when the latest estimate is not ok and the last ok estimate's transform is still "
        "applied (its values are reported); False otherwise.",
    )
    height_m: float | None = Field(
        None, description="Sensor height above the ground (the z lift), metres; None when no plane was found."
    )
    roll_deg: float | None = Field(
        None, description="Roll of the sensor (its y axis tilted up > 0), degrees; None without a plane."
    )
    pitch_deg: float | None = Field(
        None, description="Pitch of the sensor (its x axis tilted down > 0), degrees; None without a plane."
    )
    intensity_scale: float = Field(
        gt=0.0, description="Divisor bringing the sensor's intensity into [0, 1] (1, 255 or 65535)."
    )
    confidence: float = Field(
        ge=0.0,
        le=1.0,
        description="Confidence of the estimate in [0, 1]; 1 for settings, 0 when not applied.",
    )
    num_clouds: int = Field(ge=0, description="Clouds the estimate rests on (0 for settings or off).")
    num_ground_points: int = Field(
        ge=0, description="Ground points the estimate rests on, summed over clouds."
    )


class SensorStatsV1(_Wire):
    """Counters of one sensor since the worker started.

    ``received == processed + dropped + rejected + not_owned + queue_depth + in_flight`` at every instant.
    """

    sensor_id: str = Field(description="Sensor id taken from the key expression, e.g. 'front'.")
    key: str = Field(description="Last zenoh key the sensor's clouds arrived on.")
    received: int = Field(ge=0, description="Messages that arrived on the sensor's key.")
    processed: int = Field(ge=0, description="Clouds whose DetectionsV1 was published.")
    dropped: int = Field(
        ge=0, description="Valid clouds replaced by a newer one before inference (latest-wins)."
    )
    rejected: int = Field(
        ge=0, description="Messages refused with an ErrorV1 (malformed, over a limit, ...)."
    )
    not_owned: int = Field(
        0,
        ge=0,
        description="Messages skipped undecoded because another worker owned the sensor then (scale-out).",
    )
    queue_depth: int = Field(ge=0, description="Clouds waiting in the sensor's inbox now.")
    in_flight: int = Field(ge=0, description="Clouds taken from the inbox whose detections are not out yet.")
    unconfigured: bool = Field(
        False,
        description="True when no per-sensor entry (--sensors / FSD_SENSORS) matches this sensor and no mount "
        "estimate is applied (estimation off, or its status not ok yet): its clouds are taken as already "
        "canonical (ground at z = 0, intensity in [0, 1]) and boxes may be wrong.",
    )
    mount: MountV1 | None = Field(
        None, description="How the sensor's clouds reach the canonical frame; None before its first cloud."
    )
    last_seq: int | None = Field(None, description="seq of the last processed cloud, None before the first.")
    last_stamp_ns: int | None = Field(
        None, description="stamp_ns of the last processed cloud, ns since epoch, None before the first."
    )


class ErrorV1(_Wire):
    """A rejected input on ``fsd/errors``: which message, and the field and limit it broke."""

    schema_version: Literal[1] = Field(1, description="Version of this message layout; always 1.")
    worker_id: str = Field(description="Id of the worker that rejected the message.")
    stamp_ns: int = Field(ge=0, description="Wall-clock time of the rejection, ns since epoch.")
    key: str = Field(description="zenoh key the message arrived on.")
    sensor_id: str | None = Field(None, description="Sensor id if it could be determined from the key.")
    seq: int | None = Field(None, description="seq of the message if its header could be read.")
    code: ErrorCode = Field(description="Category of the problem.")
    field: str | None = Field(None, description="Name of the offending field, e.g. 'points' or 'num_points'.")
    limit: str | None = Field(
        None, description="The limit or expectation broken, e.g. 'num_points <= 2000000'."
    )
    reason: str = Field(description="Human-readable explanation a user can act on.")


class DiagnosticV1(_Wire):
    """Autoware-style processing-time diagnostic of the worker."""

    level: DiagnosticLevel = Field(
        description="ok, warn (last processing over threshold) or error (sustained)."
    )
    message: str = Field(description="Why the level is what it is.")
    last_processing_ms: float | None = Field(None, description="Model time of the last batch, ms.")
    warn_threshold_ms: float = Field(gt=0.0, description="Processing time above which the level is warn, ms.")
    error_after_ms: float = Field(
        gt=0.0, description="How long processing must stay over the threshold before the level is error, ms."
    )


class HealthV1(_Wire):
    """Worker health on ``fsd/health`` (every second) and as the reply of ``fsd/health/<worker_id>``."""

    schema_version: Literal[1] = Field(1, description="Version of this message layout; always 1.")
    worker_id: str = Field(description="Id of the worker.")
    stamp_ns: int = Field(ge=0, description="Wall-clock time of this report, ns since epoch.")
    state: WorkerState = Field(description="Lifecycle state: starting, ready, draining or stopped.")
    diagnostic: DiagnosticV1 = Field(description="Processing-time diagnostic.")
    uptime_s: float = Field(ge=0.0, description="Seconds since the worker process started its session.")
    model: ModelInfoV1 | None = Field(None, description="The loaded model; None while it is still loading.")
    max_batch: int = Field(ge=1, description="Largest batch the worker forms.")
    max_wait_ms: float = Field(ge=0.0, description="Longest the batcher waits to fill a batch, ms.")
    sensors: tuple[SensorStatsV1, ...] = Field(description="Per-sensor counters, sorted by sensor_id.")
    sharding: Sharding = Field(
        "dynamic",
        description="dynamic: sensors shared among live workers by rendezvous hashing; static: a fixed set.",
    )
    owned_sensors: tuple[str, ...] = Field(
        (),
        description="Sensors this worker serves now, sorted: the seen ones it owns (dynamic) or its list (static).",
    )
    members: tuple[str, ...] = Field(
        (),
        description="Live worker ids of the dynamic pool as this worker sees them, itself included, sorted.",
    )
    errors_not_published: int = Field(
        0, ge=0, description="ErrorV1 messages dropped because the error outbox was full."
    )
    last_error: ErrorV1 | None = Field(None, description="The most recent rejection, if any.")


#: Every top-level message, for JSON Schema export.
WIRE_MODELS: tuple[type[BaseModel], ...] = (PointCloudV1, DetectionsV1, LatencyV1, HealthV1, ErrorV1)
