"""ROS bags (via ``rosbags``, Apache-2.0, pure Python, no ROS install): the first topic of
``dvs_msgs/EventArray`` or ``event_camera_msgs/EventPacket`` (``evt3`` payloads)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import EventFileError
from runtime.io.core import EventSource, EventValidator, check_sensor_size, need_module

BAG_EVENT_TYPES = ("dvs_msgs/msg/EventArray", "event_camera_msgs/msg/EventPacket")


def _bag_columns(msg: Any, decoder: Any, msgtype: str, path: Path) -> tuple[np.ndarray, ...]:
    """t (µs), x, y, p of one message."""
    if msgtype == "dvs_msgs/msg/EventArray":
        ev = msg.events
        t = np.fromiter((e.ts.sec * 1_000_000 + e.ts.nanosec // 1000 for e in ev), np.int64, len(ev))
        x = np.fromiter((e.x for e in ev), np.int64, len(ev))
        y = np.fromiter((e.y for e in ev), np.int64, len(ev))
        p = np.fromiter((bool(e.polarity) for e in ev), np.bool_, len(ev))
        return t, x, y, p
    if msg.encoding != "evt3":
        raise EventFileError(path, f"EventPacket encoding {msg.encoding!r} is not supported (evt3 is)")
    out = decoder.feed(np.asarray(msg.events, np.uint8).tobytes())
    if out is None or not len(out):
        return (np.zeros(0, np.int64),) * 4
    return out.t.astype(np.int64), out.x, out.y, out.p


def open_bag(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    highlevel = need_module("rosbags.highlevel", path, "ROS bags")

    def events_topic(reader: Any) -> list[Any]:
        conns = [c for c in reader.connections if c.msgtype in BAG_EVENT_TYPES]
        if not conns:
            types = sorted({c.msgtype for c in reader.connections})
            raise EventFileError(path, f"bag has no events topic ({' or '.join(BAG_EVENT_TYPES)}); "
                                 f"it has {', '.join(types) or 'no topics'}")
        return [c for c in conns if c.topic == conns[0].topic]

    bad_bag = highlevel.AnyReaderError
    try:
        with highlevel.AnyReader([path]) as reader:
            conns = events_topic(reader)
            topic, msgtype = conns[0].topic, conns[0].msgtype
            first = next(reader.messages(connections=conns), None)
            if first is None:
                raise EventFileError(path, f"topic {topic} holds no messages")
            msg = reader.deserialize(first[2], msgtype)
            stored = (int(msg.width), int(msg.height))
    except bad_bag as e:
        raise EventFileError(path, f"not a readable ROS bag ({e})") from None
    w, h = size or stored
    check_sensor_size(path, w, h)

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=1.0)
        decoder = (need_module("evt3", path, "EVT3 event packets").Decoder() if "EventPacket" in msgtype
                   else None)
        pending: list[np.ndarray] = []
        count = 0
        try:
            with highlevel.AnyReader([path]) as reader:
                for conn, _, raw in reader.messages(connections=events_topic(reader)):
                    cols = _bag_columns(reader.deserialize(raw, conn.msgtype), decoder, msgtype, path)
                    if len(cols[0]):
                        pending.append(v(*cols))
                        count += len(cols[0])
                    if count >= chunk_size:
                        yield np.concatenate(pending)
                        pending, count = [], 0
        except bad_bag as e:
            raise EventFileError(path, f"corrupt or truncated ROS bag ({e})", row=v.next_row) from None
        if pending:
            yield np.concatenate(pending)

    return EventSource(path, "bag", w, h, chunker)

