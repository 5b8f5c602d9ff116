"""ROS bags (via ``rosbags``, Apache-2.0, pure Python, no ROS install): ROS1 ``.bag`` files and
ROS2 recordings (a rosbag2 directory with ``metadata.yaml``, or one of its ``.mcap`` / ``.db3``
storage files on its own), the first topic of ``dvs_msgs/EventArray`` or
``event_camera_msgs/EventPacket`` (``evt3`` payloads, as the Metavision and libcaer ROS drivers
and ``event_camera_py`` write them).

Message types come from the bag's own definitions where it embeds them (ROS1, MCAP), as
``ros2msg`` (``.msg`` text) or ``ros2idl`` (the IDL rosidl generates, which ROS2's recorder
stores for some types: each definition after a ``====...`` / ``IDL: pkg/msg/Type`` line, with
``#include`` lines that rosbags' IDL parser refuses, so they are dropped first: the included
types are defined in the same record); where a bag carries none (a ``.db3`` from older
rosbag2), or misses a type it uses, from ROS's standard types and the two packages' ``.msg``
definitions below. A rosbag2 ``metadata.yaml`` whose ``storage_identifier`` is empty (some
recorders leave it so) is read through its storage files directly.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import EventFileError
from runtime.io.core import EventSource, EventValidator, check_sensor_size, need_module

BAG_EVENT_TYPES = ("dvs_msgs/msg/EventArray", "event_camera_msgs/msg/EventPacket")
ROS2_STORAGE = (".mcap", ".db3")
ROS2_METADATA = "metadata.yaml"

# the packages' message definitions (rpg_dvs_ros dvs_msgs; ros-event-camera event_camera_msgs),
# for bags that carry none
_MSG_DEFINITIONS = {
    "dvs_msgs/msg/Event": "uint16 x\nuint16 y\nbuiltin_interfaces/Time ts\nbool polarity\n",
    "dvs_msgs/msg/EventArray": "std_msgs/Header header\nuint32 height\nuint32 width\n"
                               "dvs_msgs/Event[] events\n",
    "event_camera_msgs/msg/EventPacket": "std_msgs/Header header\nuint32 height\nuint32 width\n"
                                         "uint64 seq\nuint64 time_base\nstring encoding\n"
                                         "bool is_bigendian\nuint8[] events\n",
}


def is_rosbag2_dir(path: Path) -> bool:
    return path.is_dir() and (path / ROS2_METADATA).is_file()


def _typestore(ros2: bool) -> Any:
    """ROS's standard types plus the two event message types."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    types: dict[str, Any] = {}
    for name, text in _MSG_DEFINITIONS.items():
        types.update(get_types_from_msg(text if ros2 else text.replace("builtin_interfaces/Time", "time"),
                                        name))
    store.register(types)
    return store


def _bag_paths(path: Path) -> list[Path]:
    """What to hand ``AnyReader``: the file, the rosbag2 directory, or, where its metadata names
    no storage plugin, the directory's storage files."""
    if not path.is_dir():
        return [path]
    import yaml

    try:
        meta = yaml.safe_load((path / ROS2_METADATA).read_text()) or {}
        info = meta["rosbag2_bagfile_information"]
        storage = info.get("storage_identifier")
        files = [path / Path(f).name for f in info.get("relative_file_paths") or []]
    except (yaml.YAMLError, OSError, UnicodeDecodeError, KeyError, TypeError, AttributeError) as e:
        raise EventFileError(path / ROS2_METADATA, f"not a rosbag2 metadata file ({str(e)[:200]})") from None
    if storage:
        return [path]
    files = [f for f in files if f.is_file()] or sorted(p for p in path.iterdir() if p.suffix in ROS2_STORAGE)
    if not files:
        raise EventFileError(path, f"rosbag2 directory without storage files ({', '.join(ROS2_STORAGE)})")
    return files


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


IDL_SEPARATOR = "=" * 80 + "\n"


def definition_types(msgtype: str, msgdef: Any) -> dict[str, Any]:
    """The types one connection's embedded definition defines (rosbags' type dictionary):
    ``.msg`` text, or IDL text (one definition, or several after ``IDL:`` separator lines),
    its preprocessor lines (``#include``) dropped."""
    import re

    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    if msgdef.format == MessageDefinitionFormat.MSG:
        return dict(get_types_from_msg(msgdef.data, msgtype))
    chunks = [msgdef.data]
    if msgdef.data.startswith(IDL_SEPARATOR + "IDL: "):
        chunks = [c.split("\n", 1)[1] if "\n" in c else "" for c in msgdef.data.split(IDL_SEPARATOR)[1:]]
    types: dict[str, Any] = {}
    for idl in chunks:
        types.update(get_types_from_idl(re.sub(r"(?m)^[ \t]*#.*$", "", idl)))
    return types


class BagReader:
    """ROS1 bags (several files: one recording) or a rosbag2 recording (a directory or its
    storage files), their messages deserialised with the types the bag defines, completed by
    ``fallback`` (a typestore) for what it does not define. Raises ``BagError``."""

    def __init__(self, paths: list[Path], fallback: Any) -> None:
        from rosbags.rosbag1 import Reader as Reader1
        from rosbags.rosbag2 import Reader as Reader2

        self.ros2 = paths[0].suffix != ".bag"
        self.readers = [(Reader2 if self.ros2 else Reader1)(p) for p in paths]
        self.fallback = fallback
        self.typestore: Any = None

    def __enter__(self) -> BagReader:
        from rosbags.interfaces import MessageDefinitionFormat
        from rosbags.typesys import Stores, get_typestore

        for i, r in enumerate(self.readers):
            try:
                r.open()
            except BaseException:
                for done in self.readers[:i]:
                    done.close()
                raise
        types: dict[str, Any] = {}
        for c in self.connections:
            if c.msgdef.format != MessageDefinitionFormat.NONE:
                types.update(definition_types(c.msgtype, c.msgdef))
        store = get_typestore(Stores.EMPTY)
        store.register({**{k: v for k, v in self.fallback.fielddefs.items() if k not in types},
                        **types})
        self.typestore = store
        return self

    def __exit__(self, *exc: object) -> None:
        for r in self.readers:
            r.close()

    @property
    def connections(self) -> list[Any]:
        return [c for r in self.readers for c in r.connections]

    def messages(self, connections: list[Any]) -> Iterator[tuple[Any, int, bytes]]:
        for r in self.readers:  # one recording's files, in their order
            mine = [c for c in connections if c in r.connections]
            if mine:
                yield from r.messages(connections=mine)

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return (self.typestore.deserialize_cdr(raw, msgtype) if self.ros2
                else self.typestore.deserialize_ros1(raw, msgtype))


def _bag_errors() -> tuple[type[BaseException], ...]:
    """What rosbags raises on a bag it cannot read (file formats, type definitions, CDR)."""
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    return Reader1Error, Reader2Error, SerdeError, TypesysError, KeyError, ValueError


def open_bag(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    need_module("rosbags.rosbag2", path, "ROS bags")
    paths = _bag_paths(path)
    store = _typestore(ros2=paths[0].suffix != ".bag")

    def reader() -> BagReader:
        return BagReader(paths, store)

    def events_topic(r: Any) -> list[Any]:
        conns = [c for c in r.connections if c.msgtype in BAG_EVENT_TYPES]
        if not conns:
            types = sorted({c.msgtype for c in r.connections})
            raise EventFileError(path, f"bag has no events topic ({' or '.join(BAG_EVENT_TYPES)}); "
                                 f"it has {', '.join(types) or 'no topics'}")
        return [c for c in conns if c.topic == conns[0].topic]

    bad_bag = _bag_errors()
    try:
        with reader() as r:
            conns = events_topic(r)
            topic, msgtype = conns[0].topic, conns[0].msgtype
            first = next(r.messages(conns), None)
            if first is None:
                raise EventFileError(path, f"topic {topic} holds no messages")
            msg = r.deserialize(first[2], msgtype)
            stored = (int(msg.width), int(msg.height))
    except EventFileError:
        raise
    except bad_bag as e:
        problem = " ".join(str(e).split())[:300]
        raise EventFileError(path, f"not a readable ROS bag ({type(e).__name__}: {problem})") from None
    w, h = size or stored
    check_sensor_size(path, w, h)

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=1.0)
        decoder = (need_module("evt3", path, "EVT3 event packets").Decoder() if "EventPacket" in msgtype
                   else None)
        pending: list[np.ndarray] = []
        count = 0
        try:
            with reader() as r:
                for conn, _, raw in r.messages(events_topic(r)):
                    cols = _bag_columns(r.deserialize(raw, conn.msgtype), decoder, msgtype, path)
                    if len(cols[0]):
                        pending.append(v(*cols))
                        count += len(cols[0])
                    if count >= chunk_size:
                        yield np.concatenate(pending)
                        pending, count = [], 0
        except EventFileError:
            raise
        except bad_bag as e:
            raise EventFileError(path, f"corrupt or truncated ROS bag ({e})", row=v.next_row) from None
        if pending:
            yield np.concatenate(pending)

    return EventSource(path, "bag", w, h, chunker)
