"""A small Foxglove WebSocket (ws-protocol v1) client for the view tests, on the `websockets` package.

It speaks the shared framing of ``foxglove.websocket.v1`` and ``foxglove.sdk.v1``: JSON text ops
(``serverInfo``, ``advertise``, ``status``; ``subscribe`` sent), binary message data (opcode 1, uint32
subscription id, uint64 log time, payload). Protobuf payloads are decoded with the FileDescriptorSet each
channel advertises. Every wait is bounded; nothing here asserts on timing.
"""

from __future__ import annotations

import base64
import json
import re
import struct
import time
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

#: Opcode of a server's binary message data frame.
MESSAGE_DATA = 1


def message_class(schema_name: str, descriptor_set: bytes) -> Any:
    """The protobuf message class ``schema_name`` of a serialized FileDescriptorSet."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    pending = list(fds.file)
    while pending:  # add files after their dependencies
        added = [f for f in pending if all(_has_file(pool, d) for d in f.dependency)]
        assert added, "unresolvable protobuf schema"
        for f in added:
            pool.Add(f)
            pending.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def _has_file(pool: Any, name: str) -> bool:
    try:
        pool.FindFileByName(name)
        return True
    except KeyError:
        return False


def decode(channel: dict, payload: bytes) -> Any:
    """A message of an advertised channel: protobuf decoded with its schema, JSON parsed."""
    if channel["encoding"] == "protobuf":
        return message_class(channel["schemaName"], base64.b64decode(channel["schema"])).FromString(payload)
    assert channel["encoding"] == "json", channel["encoding"]
    return json.loads(payload)


def first_messages(ws: Any, topics: set[str], timeout_s: float) -> tuple[dict[str, dict], dict[str, bytes]]:
    """Subscribe to each of ``topics`` once it is advertised and return (channels, first payload per topic).

    Channels appear when their first message reaches the view, so advertisements may come at any time. A
    subscription the server answers with "unknown channel" (foxglove-sdk 0.30.3 advertises a channel a
    moment before it files it for the client) is sent again 0.2 s later, a bounded number of times. Fails naming what
    was advertised and what arrived when ``timeout_s`` passes first.
    """
    channels: dict[str, dict] = {}  # topic -> advertised channel
    by_id: dict[int, str] = {}  # channel id -> topic
    subscribed: dict[int, str] = {}  # subscription id -> topic
    again: dict[int, float] = {}  # subscription id -> when to send it again (after "unknown channel")
    got: dict[str, bytes] = {}
    retries = 0
    deadline = time.monotonic() + timeout_s
    while not topics <= got.keys():
        now = time.monotonic()
        left = deadline - now
        assert left > 0, (
            f"within {timeout_s} s: advertised {sorted(channels)}, messages on {sorted(got)}, "
            f"wanted {sorted(topics)} ({retries} re-subscriptions)"
        )
        due = [i for i, when in again.items() if when <= now]
        if due:
            request = [{"id": i, "channelId": channels[subscribed[i]]["id"]} for i in due]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": request}))
            for i in due:
                del again[i]
        try:
            msg = ws.recv(timeout=min(left, 0.1 if again else 1.0))
        except TimeoutError:
            continue
        if isinstance(msg, bytes):
            if msg[0] == MESSAGE_DATA:
                (sub_id,) = struct.unpack_from("<I", msg, 1)
                if sub_id in subscribed:
                    got.setdefault(subscribed[sub_id], msg[1 + 4 + 8 :])
            continue
        doc = json.loads(msg)
        if doc["op"] == "advertise":
            request = []
            for channel in doc["channels"]:
                channels[channel["topic"]] = channel
                by_id[channel["id"]] = channel["topic"]
                if channel["topic"] in topics and channel["topic"] not in subscribed.values():
                    sub_id = len(subscribed) + 1
                    subscribed[sub_id] = channel["topic"]
                    request.append({"id": sub_id, "channelId": channel["id"]})
            if request:
                ws.send(json.dumps({"op": "subscribe", "subscriptions": request}))
        elif doc["op"] == "status" and "unknown channel" in doc.get("message", "").lower() and retries < 50:
            found = re.search(r"(\d+)\D*$", doc["message"])
            if found and int(found.group(1)) in by_id:
                topic = by_id[int(found.group(1))]
                sub_id = next(i for i, t in subscribed.items() if t == topic)
                again[sub_id] = time.monotonic() + 0.2  # once the server has filed the channel
                retries += 1
    return channels, got
