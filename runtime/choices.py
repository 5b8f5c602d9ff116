"""The names a user chooses from (CLI choices, config values), one enum each, in a module light
enough for the command line to import before any heavy library: numbers and names only.

The modules that implement them take the ``.value`` strings; where a table is keyed by them
(filter variants), a test checks that both agree.
"""

from __future__ import annotations

from enum import Enum


class FilterVariant(str, Enum):
    PAPER = "paper"
    NO_BLEND = "no-blend"
    NO_MEDIAN = "no-median"
    NO_REFLECT = "no-reflect"
    GAUSSIAN = "gaussian"
    MEAN = "mean"
    REFERENCE_CODE = "reference-code"


class FilterMask(str, Enum):
    """Where the sensor filter acts: its variant's event-density mask, the learned face mask, the
    boxes of a face detector trained on real faces, or ``people`` (the default: the detector's
    boxes and, under a still camera, whatever moves)."""

    EVENTS = "events"
    FACES = "faces"
    DETECTOR = "detector"
    PEOPLE = "people"


class FilterFill(str, Enum):
    """What goes inside the sensor filter's mask: the variant's ``filter``, or what carries no
    identity: each region's own ``mean`` per bin, or nothing (``drop``)."""

    FILTER = "filter"
    MEAN = "mean"
    DROP = "drop"


class MiddlePrecision(str, Enum):
    """The server's middle graph: fp32, or int8 QDQ calibrated on the room (export/quantize.py)."""

    FP32 = "fp32"
    INT8 = "int8"


class WireCodec(str, Enum):
    """How the wire tensors travel (DESIGN §5): fp16 by default, int8 with per-channel scales."""

    FP32 = "fp32"
    FP16 = "fp16"
    INT8 = "int8"


class Transport(str, Enum):
    """How the device reaches the middle: one request per ``block`` (stateless server), one per
    window in a ``stream`` (server-side sequence state), or ``local`` (in-process middle)."""

    BLOCK = "block"
    STREAM = "stream"
    LOCAL = "local"


class ProtectionMode(str, Enum):
    """Paper Table loc_eval (c): what protects the device's view (DESIGN §1)."""

    NONE = "none"
    SENSOR = "sensor"
    NETWORK = "network"
    JOINT = "joint"


class QueryKind(str, Enum):
    """What a localization query sends the server (runtime/device/query_lines.py)."""

    POINTS = "points"  # SIFT keypoints and descriptors (the paper's)
    LINES = "lines"  # a random line through each keypoint, and the descriptors (Speciale et al.)
