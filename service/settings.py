"""Service settings: environment (``FSD_...``), CLI flags and an optional zenoh JSON5 file, with safe defaults.

Precedence, highest first: CLI flags (passed as keyword arguments), environment variables, a zenoh JSON5
file for the session (``--zenoh-config`` / ``FSD_ZENOH_CONFIG`` / ``ZENOH_CONFIG``), then the defaults
below. The defaults work alone on one machine: peer mode, the worker listening on ``tcp/127.0.0.1:7447``
and the tools connecting there, multicast scouting off, the shipped ``cpu`` checkpoint, CPU.

Per-sensor settings say how each sensor's cloud reaches the model's canonical frame (ground at z = 0):
an optional 4 x 4 extrinsic ``canonical_from_sensor``, then a z offset (e.g. 1.73 m for KITTI's
Velodyne), and an intensity scale to [0, 1] (e.g. 1/255). They match a sensor by id or by key expression;
the first match wins. An unmatched sensor's mount is estimated from its own clouds (service.mount) unless
``calibrate`` is off, in which case it uses the identity.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import (
    AliasChoices,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.codec import CodecLimits

if TYPE_CHECKING:
    from service.ros2 import RmwTarget


class StartupError(RuntimeError):
    """The service cannot start: bad configuration, missing checkpoint, unreachable router. Says what to fix."""


def _split_list(value: Any) -> Any:
    """Accept a JSON list or a comma-separated string for list settings (env vars are strings)."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            return json.loads(text)
        return [part.strip() for part in text.split(",") if part.strip()]
    return value


class SensorSettings(BaseModel):
    """How one sensor's clouds are brought into the canonical frame; matched by sensor_id or key pattern."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sensor_id: str | None = Field(None, description="Exact sensor id this entry applies to, e.g. 'front'.")
    key: str | None = Field(
        None, description="zenoh key expression this entry applies to, e.g. 'lidar/kitti*/**'."
    )
    z_offset: float = Field(
        0.0, description="Metres added to z (after the extrinsic): sensor height for KITTI."
    )
    canonical_from_sensor: tuple[tuple[float, float, float, float], ...] | None = Field(
        None,
        description="Optional 4 x 4 rigid transform, row-major, from the sensor frame to the canonical one.",
    )
    intensity_scale: float = Field(
        1.0, gt=0.0, description="Factor mapping the sensor's intensity to [0, 1]."
    )

    @field_validator("key")
    @classmethod
    def _valid_key(cls, value: str | None) -> str | None:
        if value is not None:
            import zenoh

            try:
                zenoh.KeyExpr(value)
            except zenoh.ZError as exc:
                raise ValueError(
                    f"{value!r} is not a zenoh key expression (use '$*' inside a chunk): {exc}"
                ) from None
        return value

    @model_validator(mode="after")
    def _check(self) -> SensorSettings:
        if (self.sensor_id is None) == (self.key is None):
            raise ValueError("a sensor entry needs exactly one of 'sensor_id' or 'key'")
        if self.canonical_from_sensor is not None:
            mat = np.asarray(self.canonical_from_sensor, dtype=np.float64)
            if mat.shape != (4, 4) or not np.allclose(mat[3], [0, 0, 0, 1]):
                raise ValueError("canonical_from_sensor must be a 4 x 4 matrix whose last row is 0 0 0 1")
            if not np.allclose(mat[:3, :3] @ mat[:3, :3].T, np.eye(3), atol=1e-4):
                raise ValueError("canonical_from_sensor must have an orthonormal rotation block")
        return self

    def matches(self, sensor_id: str, key: str) -> bool:
        """Whether this entry applies to a cloud from sensor_id that arrived on key."""
        if self.sensor_id is not None:
            return self.sensor_id == sensor_id
        if self.key is None:  # never: _check requires exactly one of sensor_id and key
            raise ValueError("a sensor entry needs exactly one of 'sensor_id' or 'key'")
        import zenoh

        return zenoh.KeyExpr(self.key).intersects(zenoh.KeyExpr(key))

    def transform(self) -> np.ndarray:
        """[4, 4] float64 canonical_from_sensor including the z offset."""
        mat = np.eye(4) if self.canonical_from_sensor is None else np.asarray(self.canonical_from_sensor)
        out = mat.astype(np.float64).copy()
        out[2, 3] += self.z_offset
        return out


class ZenohSettings(BaseSettings):
    """How a process joins the zenoh bus: mode, endpoints, scouting and an optional JSON5 config file."""

    model_config = SettingsConfigDict(env_prefix="FSD_", extra="forbid", frozen=True)

    mode: Literal["peer", "client", "router"] = Field("peer", description="zenoh session mode.")
    listen: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"], description="Endpoints to listen on."
    )
    connect: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="Endpoints to connect to."
    )
    multicast_scouting: bool = Field(
        False, description="Enable UDP multicast scouting (off unless asked for)."
    )
    zenoh_config: Path | None = Field(
        None,
        validation_alias=AliasChoices("zenoh_config", "FSD_ZENOH_CONFIG", "ZENOH_CONFIG"),
        description="zenoh JSON5 config file used as the base; explicit settings override its keys.",
    )
    lease_ms: int | None = Field(
        2000, gt=0, description="zenoh transport lease, ms: a hung process disappears after about this long."
    )

    @field_validator("listen", "connect", mode="before")
    @classmethod
    def _lists(cls, value: Any) -> Any:
        return _split_list(value)

    @model_validator(mode="after")
    def _clients_listen_only_when_asked(self) -> ZenohSettings:
        # zenoh clients do bind their listen endpoints: several client workers on one host (scale-out)
        # would all fight for the peer default tcp/127.0.0.1:7447. A client listens only when told to.
        if self.mode == "client" and "listen" not in self.model_fields_set:
            object.__setattr__(self, "listen", [])
        return self

    @field_validator("zenoh_config")
    @classmethod
    def _config_exists(cls, value: Path | None) -> Path | None:
        if value is not None and not value.is_file():
            raise ValueError(f"zenoh config file {value} does not exist")
        return value


class WorkerSettings(ZenohSettings):
    """Everything ``fsd-service run`` needs: bus, keys, model, batching, limits, diagnostics, sensors."""

    worker_id: str = Field(
        default_factory=lambda: f"{socket.gethostname()}-{os.getpid()}",
        pattern=r"^[A-Za-z0-9_.\-]+$",
        description="Id of this worker in health keys; no '/', '*', '$' or '?'.",
    )
    input_key: str = Field(
        "lidar/*/points",
        description="Key expression the clouds arrive on; exactly one chunk holds a wildcard ('*' or 'x$*'): "
        "the sensor id, which must equal each payload's sensor_id.",
    )
    detections_key: str = Field("fsd/detections", description="Where DetectionsV1 are published.")
    latency_key: str = Field("fsd/latency", description="Where LatencyV1 are published.")
    health_key: str = Field("fsd/health", description="Where HealthV1 is published; queryable at <key>/<id>.")
    errors_key: str = Field("fsd/errors", description="Where ErrorV1 are published.")
    checkpoint: str = Field(
        "cpu", description="Checkpoint path (*.pt) or preset name ('cpu', 'paper', 'tiny')."
    )
    device: str = Field("cpu", description="Torch device: 'cpu', 'cuda', 'cuda:1', ...")
    max_batch: int = Field(4, ge=1, le=64, description="Largest number of clouds inferred together.")
    max_wait_ms: float = Field(5.0, ge=0.0, le=10_000.0, description="Longest wait to fill a batch, ms.")
    inbox_depth: int = Field(1, ge=1, le=64, description="Clouds kept per sensor; older ones are dropped.")
    max_sensors: int = Field(64, ge=1, description="Distinct sensors accepted; more are rejected.")
    max_points: int = Field(2_000_000, ge=1, description="Most points accepted in one cloud.")
    max_bytes: int = Field(128 * 1024 * 1024, ge=1024, description="Largest accepted payload, bytes.")
    nonfinite: Literal["reject", "drop"] = Field("reject", description="NaN/Inf policy: reject or drop rows.")
    health_period_s: float = Field(1.0, gt=0.0, description="Period of HealthV1 publication, s.")
    warn_processing_ms: float = Field(
        200.0, gt=0.0, description="Processing time over which health warns, ms."
    )
    error_after_ms: float = Field(
        1000.0, gt=0.0, description="How long processing must stay over the threshold before error, ms."
    )
    drain_timeout_s: float = Field(10.0, gt=0.0, description="Longest SIGTERM waits for in-flight work, s.")
    warmup_points: int = Field(20_000, ge=0, description="Points in the synthetic warm-up cloud (0: skip).")
    debug_extra_latency_ms: float = Field(
        0.0, ge=0.0, description="Testing aid: sleep this long after each batch to emulate a slow model, ms."
    )
    sensors: tuple[SensorSettings, ...] = Field((), description="Per-sensor transforms, first match wins.")
    calibrate: bool = Field(
        True,
        description="Estimate the mount (ground plane: height, roll, pitch; intensity scale) of every sensor no "
        "sensors entry matches, from its own clouds, and apply it once ok (False: take its clouds as canonical).",
    )
    calibrate_max_points: int = Field(
        30_000,
        ge=1_000,
        description="Clouds are decimated to at most this many points for the mount estimate.",
    )
    calibrate_period_s: float = Field(
        1.0,
        gt=0.0,
        description="Once a sensor's estimate is ok (or its window is full), it is refined from one cloud per "
        "this many seconds (to notice a moved sensor), s.",
    )
    heap_trim_period_s: float = Field(
        1.0,
        ge=0.0,
        description="Return freed heap memory to the OS (glibc malloc_trim) at most once per this many seconds "
        "while no cloud waits (and under continuous load at most every 30 s, or this period if longer), so RSS "
        "follows live memory; 0 turns it off, s.",
    )
    sharding: Literal["dynamic", "static"] = Field(
        "dynamic",
        description="Sensor ownership: 'dynamic' shares sensors among live workers (liveliness membership, "
        "rendezvous hashing); 'static' takes every sensor of input_key, or exactly static_sensors.",
    )
    static_sensors: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Static sharding: the sensor ids this worker serves (comma list); implies sharding=static.",
    )
    membership_key: str = Field(
        "fsd/workers", description="Liveliness prefix of the dynamic pool: tokens <key>/<worker_id>."
    )
    ros2_topics: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="ROS 2 sensor_msgs/msg/PointCloud2 topics taken over rmw_zenoh (comma list), e.g. "
        "'/lidar/top'; the sensor id is the topic without its leading '/', '/' -> '.' ('lidar.top').",
    )
    ros2_domain: int = Field(
        0,
        ge=0,
        le=232,
        validation_alias=AliasChoices("ros2_domain", "FSD_ROS2_DOMAIN", "ROS_DOMAIN_ID"),
        description="ROS domain id of the ROS 2 topics (default: ROS_DOMAIN_ID, else 0).",
    )
    ros2_output_topic: str = Field(
        "/fsd/detections",
        description="ROS 2 topic of the vision_msgs/msg/Detection3DArray published for each ROS 2 input.",
    )
    ros2_autoware_topic: str | None = Field(
        None,
        description="ROS 2 topic of an autoware_perception_msgs/msg/DetectedObjects published for each ROS 2 "
        "input as well, e.g. '/perception/object_recognition/detection/objects'; None: not published.",
    )
    ros2_distro: str = Field(
        "jazzy",
        validation_alias=AliasChoices("ros2_distro", "FSD_ROS2_DISTRO", "ROS_DISTRO"),
        description="ROS 2 distro of the rmw_zenoh side: humble (keys with TypeHashNotSupported), jazzy, "
        "kilted or rolling (RIHS01 type hashes) (default: ROS_DISTRO, else jazzy).",
    )
    ros2_rmw_zenoh: str | None = Field(
        None,
        description="rmw_zenoh_cpp version of the ROS 2 side, e.g. '0.2.3'; only needed before Humble 0.1.2, "
        "Jazzy 0.2.4 and Rolling 0.6.0, whose attachment is the keyed layout; None: a current release.",
    )
    score_thresh: Annotated[str | None, NoDecode] = Field(
        None,
        description="Per-class minimum score of the published boxes, on top of the checkpoint's own: one value "
        "('0.3'), one per class in the model's class order ('0.4,0.3,0.3,0.3,0.3', Autoware style), or "
        "class:value pairs with an optional bare default ('0.2,car:0.4'); None: the checkpoint's thresholds.",
    )

    @field_validator("static_sensors", mode="before")
    @classmethod
    def _sensor_list(cls, value: Any) -> Any:
        return _split_list(value)

    @field_validator("ros2_topics", mode="before")
    @classmethod
    def _topic_list(cls, value: Any) -> Any:
        return _split_list(value)

    @field_validator("ros2_topics")
    @classmethod
    def _ros2_topics(cls, value: list[str]) -> list[str]:
        from service.ros2 import sensor_id_from_topic

        seen: dict[str, str] = {}
        for topic in value:
            sensor_id = sensor_id_from_topic(topic)  # ValueError naming the ROS 2 name rule broken
            if sensor_id in seen:
                raise ValueError(f"ROS 2 topics {seen[sensor_id]!r} and {topic!r} are the same topic")
            seen[sensor_id] = topic
        return value

    @field_validator("score_thresh", mode="before")
    @classmethod
    def _score_thresh_text(cls, value: Any) -> Any:
        """A number, a list in class order or a class -> value map become the one text form."""
        if isinstance(value, bool):
            raise ValueError("score_thresh must be a number, a list or class:value pairs, not a boolean")
        if isinstance(value, (int, float)):
            return str(value)
        if isinstance(value, dict):
            return ",".join(f"{c}:{v}" for c, v in value.items())
        if isinstance(value, (list, tuple)):
            return ",".join(str(v) for v in value)
        return value

    @field_validator("score_thresh")
    @classmethod
    def _score_thresh(cls, value: str | None) -> str | None:
        """Every value must be a number in [0, 1]; class names and counts are checked against the model's."""
        if value is None:
            return None
        from fsd.structures import score_thresholds

        parts = [p.strip() for p in value.replace(";", ",").split(",") if p.strip()]
        names = [c.strip() for c, sep, _ in (p.partition(":") for p in parts) if sep]
        if names:  # a class:value map: its own class names, so only the values are checked here
            score_thresholds(value, tuple(dict.fromkeys(names)))
        else:  # one value, or one per class: any count is checked once the model's classes are known
            score_thresholds(value, ("class",) * max(1, len(parts)))
        return value

    def score_thresholds(self, class_names: tuple[str, ...]) -> tuple[float, ...] | None:
        """Per-class thresholds [K] for a model's class names, or None when unset; ValueError names the entry."""
        if self.score_thresh is None:
            return None
        from fsd.structures import score_thresholds

        return score_thresholds(self.score_thresh, class_names)

    @field_validator("ros2_output_topic", "ros2_autoware_topic")
    @classmethod
    def _ros2_output_topic(cls, value: str | None) -> str | None:
        from service.ros2 import sensor_id_from_topic

        if value is not None:
            sensor_id_from_topic(value)  # the same name rules
        return value

    @model_validator(mode="after")
    def _ros2_target(self) -> WorkerSettings:
        """The distro and rmw_zenoh version must name a supported rmw_zenoh (checked only with ROS 2 topics, so
        an unrelated ROS_DISTRO in the environment does not stop a worker without them)."""
        if self.ros2_topics:
            self.ros2_target()  # ValueError in one line
            autoware = (self.ros2_autoware_topic or "").strip("/")
            if autoware == self.ros2_output_topic.strip("/"):
                raise ValueError(
                    f"ros2_autoware_topic {self.ros2_autoware_topic!r} is the Detection3DArray topic too: "
                    "give the two outputs different topics"
                )
        return self

    def ros2_target(self) -> RmwTarget:
        """What the ROS 2 side's rmw_zenoh expects (type hashes, attachment layout); ValueError if unsupported."""
        from service.ros2 import rmw_target

        return rmw_target(self.ros2_distro.strip().lower(), self.ros2_rmw_zenoh)

    @field_validator("input_key")
    @classmethod
    def _input_key(cls, value: str) -> str:
        import zenoh

        try:
            zenoh.KeyExpr(value)
        except zenoh.ZError as exc:
            raise ValueError(f"input_key {value!r} is not a zenoh key expression: {exc}") from None
        chunks = value.split("/")
        wild = [c for c in chunks if "*" in c]
        if "**" in chunks or len(wild) != 1:
            raise ValueError(
                f"input_key {value!r} must have exactly one wildcard chunk (and no '**'): it names the sensor, "
                "e.g. 'lidar/*/points' or 'lidar/hd$*/points'"
            )
        return value

    @field_validator("membership_key")
    @classmethod
    def _membership_key(cls, value: str) -> str:
        import zenoh

        value = value.rstrip("/")
        if not value or any(c in value for c in "*$?#"):
            raise ValueError(
                f"membership_key {value!r} must be a concrete key (no wildcards), e.g. 'fsd/workers'"
            )
        try:
            zenoh.KeyExpr(value)
        except zenoh.ZError as exc:
            raise ValueError(f"membership_key {value!r} is not a zenoh key: {exc}") from None
        return value

    @model_validator(mode="after")
    def _static_implies_sharding(self) -> WorkerSettings:
        if self.static_sensors and self.sharding != "static":
            if "sharding" in self.model_fields_set:
                raise ValueError("static_sensors needs sharding='static' (or leave sharding unset)")
            object.__setattr__(self, "sharding", "static")
        return self

    @field_validator("checkpoint")
    @classmethod
    def _checkpoint_exists(cls, value: str) -> str:
        looks_like_path = "/" in value or "." in value or "\\" in value
        if looks_like_path and not Path(value).expanduser().is_file():
            raise ValueError(
                f"checkpoint file {value!r} does not exist (or pass a preset name such as 'cpu')"
            )
        return value

    @field_validator("device")
    @classmethod
    def _device_name(cls, value: str) -> str:
        if value != "cpu" and not value.startswith("cuda"):
            raise ValueError(f"device {value!r} must be 'cpu' or 'cuda[:N]'")
        return value

    def codec_limits(self) -> CodecLimits:
        """The decode limits these settings ask for."""
        return CodecLimits(max_points=self.max_points, max_bytes=self.max_bytes, nonfinite=self.nonfinite)

    def ros2_sensors(self) -> dict[str, str]:
        """ROS 2 topic -> sensor id of every ros2_topics entry ('/lidar/top' -> 'lidar.top')."""
        from service.ros2 import sensor_id_from_topic

        return {topic: sensor_id_from_topic(topic) for topic in self.ros2_topics}

    def sensor_for(self, sensor_id: str, key: str) -> SensorSettings | None:
        """The first per-sensor entry matching a cloud, or None (identity transform, scale 1)."""
        return next((s for s in self.sensors if s.matches(sensor_id, key)), None)


class ClientSettings(ZenohSettings):
    """Bus settings of the tools (publish, echo, health): connect to a local worker by default."""

    model_config = SettingsConfigDict(env_prefix="FSD_CLIENT_", extra="forbid", frozen=True)

    listen: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="Endpoints to listen on."
    )
    connect: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"], description="Endpoints to connect to."
    )


def _explain(exc: ValidationError, what: str) -> StartupError:
    lines = [f"invalid {what}:"]
    for err in exc.errors(include_url=False):
        loc = ".".join(str(p) for p in err["loc"]) or "(settings)"
        lines.append(f"  {loc}: {err['msg']} (got {err.get('input')!r})")
    return StartupError("\n".join(lines))


def _load(cls: type[BaseSettings], label: str, overrides: dict[str, Any]):
    """cls from env + overrides (CLI flags; None values are ignored); StartupError naming `label` when invalid."""
    given = {k: v for k, v in overrides.items() if v is not None}
    try:
        return cls(**given)
    except ValidationError as exc:
        raise _explain(exc, label) from None
    except (ValueError, json.JSONDecodeError) as exc:
        raise StartupError(f"invalid {label}: {exc}") from None


def load_worker_settings(**overrides: Any) -> WorkerSettings:
    """WorkerSettings from env + overrides (CLI flags; None values are ignored); StartupError when invalid."""
    return _load(WorkerSettings, "worker settings", overrides)


def load_client_settings(**overrides: Any) -> ClientSettings:
    """ClientSettings from env + overrides (CLI flags; None values are ignored); StartupError when invalid."""
    return _load(ClientSettings, "client settings", overrides)
