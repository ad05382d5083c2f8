"""The worker's ROS 2 node on rmw_zenoh: its graph tokens, its publishers, their GIDs and sequence numbers.

service.ros2 holds the pure layouts; this module owns the zenoh entities that the ROS 2 side sees:

- one node token (NN), one subscription token (MS) per ``--ros2-topic`` input (so ``ros2 topic info``
  counts a subscriber and drivers that publish only to subscribers start sending), and one publisher token
  (MP) per output: the Detection3DArray and, with ``--ros2-autoware-topic``, the DetectedObjects;
- one zenoh publisher per output on the concrete rmw_zenoh key, whose samples carry rmw_zenoh's attachment
  with that output's GID (XXH3-128 of its MP key) and its own sequence number from 1.

The liveliness keys hold the session's zenoh id and a random node id, so a restarted worker has new GIDs:
rmw_zenoh keys its lost-message count by GID, and a new GID starting at sequence 1 is a new publisher to it,
not a gap. Entity ids: the node's id n, then n+1.. for the subscriptions, then the publishers.
"""

from __future__ import annotations

import re
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from service.ros2 import (
    DETECTED_OBJECTS,
    DETECTION3D_ARRAY,
    ORIENTATION_AVAILABLE,
    ORIENTATION_SIGN_UNKNOWN,
    POINTCLOUD2,
    RmwTarget,
    encode_attachment,
    encode_detected_objects,
    encode_detection3d_array,
    entity_gid,
    new_node_id,
    node_liveliness_key,
    publication_key,
    publisher_liveliness_key,
    subscription_liveliness_key,
)

if TYPE_CHECKING:
    from schemas import DetectionsV1
    from service.settings import WorkerSettings


def node_name(worker_id: str) -> str:
    """ROS node name of a worker: ``fsd_<worker id>`` with every character outside [A-Za-z0-9_] as '_'."""
    return "fsd_" + re.sub(r"[^A-Za-z0-9_]", "_", worker_id)


def full_heading(detector: Any) -> bool:
    """Whether a detector's yaw is a full heading (a direction head), not an axis known only up to pi."""
    cfg = getattr(getattr(detector, "model", None), "cfg", None)
    return any(bool(getattr(getattr(cfg, part, None), "direction", False)) for part in ("sir", "correction"))


@dataclass
class RosOutput:
    """One output topic: its data key, its MP liveliness key and GID, its publisher and its sequence number."""

    topic: str
    msgtype: str
    data_key: str
    liveliness_key: str
    gid: bytes
    publisher: zenoh.Publisher | None = None
    sequence_number: int = 0  # of the last sample sent; rmw_zenoh's start at 1


@dataclass
class RosNode:
    """The graph entities and outputs of one worker, for one zenoh id (``plan``, then ``declare_*``)."""

    target: RmwTarget
    domain: int
    node: str
    node_id: int
    node_key: str
    subscriptions: dict[str, str]  # input topic -> MS liveliness key
    outputs: list[RosOutput]
    #: DetectedObjects' orientation_availability: SIGN_UNKNOWN unless the model gives a full heading
    orientation_availability: int = ORIENTATION_SIGN_UNKNOWN
    _tokens: list[zenoh.LivelinessToken] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @classmethod
    def plan(cls, settings: WorkerSettings, zid: str, node_id: int | None = None) -> RosNode:
        """Keys and GIDs of a worker's node for a session's zenoh id (no zenoh call); node_id random by default."""
        target = settings.ros2_target()
        nid = new_node_id() if node_id is None else node_id
        node = node_name(settings.worker_id)
        domain, distro = settings.ros2_domain, target.distro
        eid = nid
        subscriptions = {}
        for topic in settings.ros2_topics:
            eid += 1
            subscriptions[topic] = subscription_liveliness_key(
                zid, node, topic, POINTCLOUD2, domain=domain, node_id=nid, entity_id=eid, distro=distro
            )
        wanted = [(settings.ros2_output_topic, DETECTION3D_ARRAY)]
        if settings.ros2_autoware_topic is not None:
            wanted.append((settings.ros2_autoware_topic, DETECTED_OBJECTS))
        outputs = []
        for topic, msgtype in wanted:
            eid += 1
            key = publisher_liveliness_key(
                zid, node, topic, msgtype, domain=domain, node_id=nid, entity_id=eid, distro=distro
            )
            data_key = publication_key(topic, msgtype, domain=domain, distro=distro)
            outputs.append(RosOutput(topic, msgtype, data_key, key, entity_gid(key)))
        return cls(
            target,
            settings.ros2_domain,
            node,
            nid,
            node_liveliness_key(zid, node, domain=settings.ros2_domain, node_id=nid),
            subscriptions,
            outputs,
        )

    def declare_publishers(self, session: zenoh.Session) -> None:
        """One zenoh publisher per output, on its concrete rmw_zenoh key (BLOCK, real-time priority, express)."""
        for out in self.outputs:
            out.publisher = session.declare_publisher(
                out.data_key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.REAL_TIME,
                express=True,
            )

    def declare_graph(self, session: zenoh.Session) -> None:
        """The NN, MS and MP liveliness tokens (what rmw_zenoh's graph cache, and so ``ros2 topic``, reads)."""
        liveliness = session.liveliness()
        keys = [self.node_key, *self.subscriptions.values(), *(o.liveliness_key for o in self.outputs)]
        with self._lock:
            for key in keys:
                self._tokens.append(liveliness.declare_token(key))

    def set_model(self, detector: Any) -> None:
        """Take what the outputs need from the loaded model (whether its yaw is a full heading)."""
        self.orientation_availability = (
            ORIENTATION_AVAILABLE if full_heading(detector) else ORIENTATION_SIGN_UNKNOWN
        )

    def publish(self, msg: DetectionsV1) -> None:
        """Every output's message for one ROS 2 input's detections (same boxes, same order), attachment on.

        Raises ValueError (nothing sent) when a message cannot hold the detections (a stamp past 2038).
        Called from the predictor thread only.
        """
        boxes = np.array([[b.x, b.y, b.z, b.l, b.w, b.h, b.yaw] for b in msg.boxes], dtype=np.float64)
        args = (
            boxes.reshape(-1, 7),
            np.array([b.score for b in msg.boxes], dtype=np.float64),
            np.array([b.label_id for b in msg.boxes], dtype=np.int64),
            msg.class_names,
            msg.frame_id,
            msg.stamp_ns,
        )
        payloads = []
        for out in self.outputs:
            if out.msgtype == DETECTED_OBJECTS:
                payloads.append(encode_detected_objects(*args, self.orientation_availability))
            else:
                payloads.append(encode_detection3d_array(*args))
        for out, payload in zip(self.outputs, payloads, strict=True):
            if out.publisher is None:
                continue
            out.sequence_number += 1
            attachment = encode_attachment(
                out.sequence_number, time.time_ns(), out.gid, self.target.attachment
            )
            out.publisher.put(payload, attachment=attachment)

    def undeclare_graph(self) -> None:
        """Drop the liveliness tokens (``ros2 topic`` stops listing us); the publishers go with the session."""
        with self._lock:
            tokens, self._tokens = self._tokens, []
        for token in tokens:
            token.undeclare()

    def describe(self) -> str:
        """One line for the worker's ready message."""
        outs = ", ".join(f"{o.msgtype.rsplit('/', 1)[-1]} on {o.topic!r}" for o in self.outputs)
        return f"node {self.node!r}, {self.target.describe()}: {outs}"
