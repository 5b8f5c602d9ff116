"""Event I/O (both sides read files): one in-memory form, one validator, a reader per format
family, and the scene loader (:mod:`runtime.io.scene`).

Every reader converts its format to :data:`EVENT_DTYPE` through :class:`EventValidator`
(:mod:`runtime.io.core`), which rejects bad input with an :class:`~runtime.errors.EventFileError`
naming the file, the row and the problem. Readers stream in chunks so a multi-GB file never
needs to be in memory at once (:meth:`EventSource.chunks`); a decoder's own exception on a
corrupt container becomes an :class:`EventFileError` too.

Formats (``format=`` name, detected from the extension or the file's magic bytes; module):

Formats (``format=`` name, detected from the extension or the file's magic bytes):

==========  ========================================================  =====================
name        layout                                                     time unit
==========  ========================================================  =====================
``ecd``     ECD / DAVIS240C text ``t x y p`` (``.txt``, ``.txt.gz``,   seconds
            ``.zip`` holding one ``.txt``); polarity 0/1 or ±1
``dat``     the paper's ``events.dat``: raw little-endian float64     seconds (``time_unit``)
            rows ``x y t p``; polarity 0/1 or ±1
``h5``      HDF5 ``events/{x,y,t,p}`` (DSEC: + ``t_offset``,           float: s, integer: µs
            ``ms_to_idx``, 640x480, filters via ``hdf5plugin``),
            ``xs/ys/ts/ps``, or MVSEC ``davis/left/events`` N x 4
            ``[x, y, t_s, p]`` (346x260)
``aedat4``  iniVation AEDAT4 container (first event stream)            µs
``npz``     numpy ``.npz`` with ``t x y p`` (+ ``width``, ``height``)  µs (int64)
``raw``     Prophesee RAW, EVT 3.0 (``% evt 3.0`` header; via          µs
            ``evt3``) or EVT 2.0 (ours, vectorised); sensor size from
            ``% geometry`` / ``% format``, else the ``% plugin_name``'s
            sensor (OpenEB's table: Gen3 640x480, Gen4.1 1280x720)
``dat``     also Prophesee's older DAT (``% `` header, CD events)     µs
``bag``     ROS1 ``.bag``, ROS2 rosbag2 directory (``metadata.yaml``)   µs
            or its ``.mcap`` / ``.db3`` alone (via ``rosbags``): the
            first topic of ``dvs_msgs/EventArray`` or
            ``event_camera_msgs/EventPacket`` (``evt3`` payloads);
            sensor size from the messages
==========  ========================================================  =====================

``raw`` and ``bag`` need the ``io`` extra (``evt3``: MIT, Rust, a streaming decoder that
matches Prophesee's C++ reference; ``rosbags``: Apache-2.0, pure Python, ROS1 and ROS2, no ROS
install). Both are checked against :func:`toolkit.reference.evt3_reference` in the tests.

Modules: :mod:`~runtime.io.text` (``ecd``, ``dat``), :mod:`~runtime.io.hdf5`,
:mod:`~runtime.io.aedat`, :mod:`~runtime.io.npz`, :mod:`~runtime.io.prophesee` (``raw``,
Prophesee ``dat``), :mod:`~runtime.io.rosbag`; :mod:`~runtime.io.formats` detects and opens.

A directory is read as a ROS2 recording when it holds a ``metadata.yaml``, else as a scene: its
``events.npz``, else ``events.txt`` / ``events.zip``, with the sensor size from its
``scene.yaml`` when present.
"""

from runtime.io.core import (
    DAVIS240C_SIZE,
    DEFAULT_CHUNK,
    EVENT_DTYPE,
    MAX_SENSOR_SIDE,
    MAX_TIME_US,
    EventSource,
    EventValidator,
    Recording,
    check_sensor_size,
    random_recording,
    summarize,
)
from runtime.io.formats import FORMATS, detect_format, open_events, read_events, write_events

__all__ = ["DAVIS240C_SIZE", "DEFAULT_CHUNK", "EVENT_DTYPE", "FORMATS", "MAX_SENSOR_SIDE",
           "MAX_TIME_US", "EventSource", "EventValidator", "Recording", "check_sensor_size",
           "detect_format", "open_events", "random_recording", "read_events", "summarize",
           "write_events"]
