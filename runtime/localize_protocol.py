"""The localizer's wire contract (DESIGN §5), shared by the server's ``localizer`` model and
the device's client: the model name and the pose status codes.

The device sends keypoints ``[N, 2]`` FP32 and SIFT descriptors ``[N, 128]`` UINT8; the server
returns ``qvec`` (cam_from_world, w x y z) FP64 ``[4]``, ``tvec`` FP64 ``[3]``, ``inliers`` and
``status`` INT32 ``[1]``.
"""

from __future__ import annotations

from enum import IntEnum

LOCALIZER_MODEL = "localizer"


class LocalizeStatus(IntEnum):
    OK = 0
    NO_FEATURES = 1
    TOO_FEW_MATCHES = 2
    PNP_FAILED = 3
    IMPLAUSIBLE_POSE = 4  # a pose was found but no real view gives it (a degenerate query)

    @property
    def message(self) -> str:
        return self.name.lower().replace("_", " ")  # "ok", "no features", ...
