"""The front door of the readers: format detection, :func:`open_events` (a file or a scene
directory), :func:`read_events` and :func:`write_events`."""

from __future__ import annotations

import io
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import EventFileError
from runtime.io.core import DEFAULT_CHUNK, TIME_SCALE, UNREADABLE, EventSource, Recording, check_sensor_size
from runtime.io.rosbag import is_rosbag2_dir

FORMATS = ("ecd", "dat", "h5", "aedat4", "npz", "raw", "bag")


def _opener(fmt: str) -> Callable[[Path, tuple[int, int] | None, str | None], EventSource]:
    """The reader of one format (imported on use: each needs only its own decoder)."""
    if fmt == "ecd":
        from runtime.io.text import open_ecd as f
    elif fmt == "dat":
        from runtime.io.text import open_dat as f
    elif fmt == "h5":
        from runtime.io.hdf5 import open_h5 as f
    elif fmt == "aedat4":
        from runtime.io.aedat import open_aedat4 as f
    elif fmt == "npz":
        from runtime.io.npz import open_npz as f
    elif fmt == "raw":
        from runtime.io.prophesee import open_raw as f
    else:
        from runtime.io.rosbag import open_bag as f
    return f


def detect_format(path: Path) -> str:
    """Format name from the extension, else from the file's first bytes."""
    name = path.name.lower()
    if name.endswith((".txt", ".txt.gz", ".csv")):
        return "ecd"
    by_ext = {".dat": "dat", ".h5": "h5", ".hdf5": "h5", ".hdf": "h5", ".aedat4": "aedat4",
              ".raw": "raw", ".bag": "bag", ".mcap": "bag", ".db3": "bag",
              ".npz": "npz", ".zip": "ecd"}
    for ext, fmt in by_ext.items():
        if name.endswith(ext):
            if fmt == "ecd" and ext == ".zip" and _is_npz(path):
                return "npz"
            return fmt
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith((b"#ROSBAG", b"\x89MCAP")):  # ROS1, and a ROS2 recording's MCAP storage
        return "bag"
    if head.startswith(b"% "):
        return "raw"
    if head.startswith(b"#!AER-DAT4"):
        return "aedat4"
    if head.startswith(b"\x89HDF"):
        return "h5"
    if head.startswith(b"PK"):
        return "npz" if _is_npz(path) else "ecd"
    raise EventFileError(path, f"unknown event file format (expected one of {', '.join(FORMATS)}"
                         " by extension)")


def _is_npz(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as z:
            return any(n.endswith(".npy") for n in z.namelist())
    except zipfile.BadZipFile:
        return False


def _scene_file(directory: Path) -> tuple[Path, tuple[int, int] | None]:
    size = None
    meta = directory / "scene.yaml"
    if meta.is_file():
        import yaml

        try:
            info = yaml.safe_load(meta.read_text()) or {}
            if not isinstance(info, dict):
                raise ValueError("not a mapping")
            if "width" in info and "height" in info:
                if not all(type(info[k]) is int for k in ("width", "height")):
                    raise ValueError("width and height must be integers")
                size = (info["width"], info["height"])
        except (yaml.YAMLError, ValueError, UnicodeDecodeError) as e:
            raise EventFileError(meta, f"unreadable scene.yaml ({str(e)[:200]})") from None
    for candidate in ("events.npz", "events.txt", "events.zip", "events.txt.gz", "events.h5",
                      "events.aedat4", "events.dat"):
        if (directory / candidate).is_file():
            return directory / candidate, size
    mvsec = sorted(directory.glob("*_data.hdf5"))  # an MVSEC sequence (runtime.io.scene.load_mvsec)
    if mvsec:
        return mvsec[0], size
    # a folder holding one recording under its own name (a camera's `recording_2026-12-24.raw`)
    own = sorted(p for p in directory.iterdir() if p.is_file() and p.name.lower().endswith(
        (".raw", ".aedat4", ".bag", ".mcap", ".h5", ".hdf5", ".npz", ".dat")))
    if len(own) == 1:
        return own[0], size
    if len(own) > 1:
        raise EventFileError(directory, f"directory holds {len(own)} event files "
                             f"({', '.join(p.name for p in own[:4])}); name the one to read")
    raise EventFileError(directory, "directory holds no events file (events.npz, events.txt, "
                         "events.zip, events.h5, events.aedat4, events.dat, or one .raw / .aedat4 / "
                         ".bag / .h5 / .npz recording) and is not a rosbag2 recording (metadata.yaml)")


def open_events(
    path: str | Path,
    *,
    width: int | None = None,
    height: int | None = None,
    format: str | None = None,
    time_unit: str | None = None,
) -> EventSource:
    """Open an event file (or scene directory) for streaming.

    ``width``/``height`` override the sensor size stored in the file; formats that store none
    (ECD text: DAVIS240C 240x180; ``events.dat``: scanned from the file) fall back as noted.
    ``time_unit`` ("s", "ms", "us") overrides the format's time unit where it is a float.
    """
    path = Path(path)
    if not path.exists():
        raise EventFileError(path, "no such file")
    if path.is_dir() and is_rosbag2_dir(path):  # a ROS2 recording: metadata.yaml + storage files
        format = format or "bag"
    elif path.is_dir():
        path, scene_size = _scene_file(path)
        if scene_size is not None and width is None and height is None:
            width, height = scene_size
    if (width is None) != (height is None):
        raise EventFileError(path, "give both width and height, or neither")
    if width is not None and height is not None:
        check_sensor_size(path, width, height)
    fmt = format or detect_format(path)
    if fmt not in FORMATS:
        raise EventFileError(path, f"unknown format {fmt!r} (expected one of {', '.join(FORMATS)})")
    if time_unit is not None and time_unit not in TIME_SCALE:
        raise EventFileError(path, f"unknown time unit {time_unit!r} (s, ms or us)")
    size = (width, height) if width is not None and height is not None else None
    try:
        return _opener(fmt)(path, size, time_unit)
    except EventFileError:
        raise
    except UNREADABLE as e:
        raise EventFileError(path, f"not a readable {fmt} file ({type(e).__name__}: "
                             f"{str(e)[:200]})") from None


def read_events(path: str | Path, **kwargs: Any) -> Recording:
    """Read a whole event file: ``open_events(path, **kwargs).read()``."""
    return open_events(path, **kwargs).read()


def write_events(path: str | Path, recording: Recording) -> Path:
    """Write ``recording`` as ECD text (``.txt``: ``t x y p``, seconds, polarity 0/1) or ``.npz``.

    Returns the path written.
    """
    path = Path(path)
    ev = recording.events
    if path.suffix == ".npz":
        np.savez(path, t=ev["t"], x=ev["x"], y=ev["y"], p=ev["p"],
                 width=np.int64(recording.width), height=np.int64(recording.height))
        return path
    if path.suffix != ".txt":
        raise EventFileError(path, "can write only .txt (ECD text) or .npz")
    with open(path, "w") as f:
        for i in range(0, len(ev), DEFAULT_CHUNK):
            c = ev[i: i + DEFAULT_CHUNK]
            sec, us = np.divmod(c["t"], 1_000_000)
            pol = (c["p"] > 0).astype(np.int64)
            table = np.stack([sec, us, c["x"].astype(np.int64), c["y"].astype(np.int64), pol], 1)
            buf = io.StringIO()
            # exact decimal seconds: integer part and 6-digit microseconds, no float rounding
            np.savetxt(buf, table, fmt="%d.%06d %d %d %d")
            f.write(buf.getvalue())
    return path

