"""The sensor filter's settings (:class:`FilterConfig`), checked once when made, and the
defaults evtool applies (:func:`default_filter`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.choices import FilterFill, FilterMask, FilterVariant
from runtime.errors import EvtoolError

VARIANTS = tuple(v.value for v in FilterVariant)
MASKS = tuple(m.value for m in FilterMask)
FILLS = tuple(f.value for f in FilterFill)


# the paper's Table A.3 sizes; the published code's EvHumans settings (DESIGN §3)
_DEFAULT_MEDIAN = {FilterVariant.REFERENCE_CODE.value: 5}
DEFAULT_MEDIAN, DEFAULT_REFLECT = 13, 23

# a detector box is "sure" at this probability: only a sure box may cross the left or right
# border of the image (a face entering or leaving the view, found on the mirrored image:
# detect_mirror) or be remembered for the next blocks (detect_memory). Weaker boxes are mostly
# the detector's false alarms (on real photographs under a panning camera its boxes on faces have
# median probability 0.85-0.90, those on the room 0.54; docs/notebook/privacy-sensor.md)
SURE = 0.6


@dataclass(frozen=True)
class FilterConfig:
    """One filter's settings. ``median`` left out (None) takes the variant's default: 13 bins
    (paper) or 5 (``reference-code``, the published code). ``FilterConfig()`` is the paper's
    formula with its Table A.3 sizes; what evtool applies when nothing is configured is
    :func:`default_filter`."""

    variant: str = "paper"
    median: int | None = None  # full temporal window (bins)
    reflect: int = DEFAULT_REFLECT  # full spatial window (pixels)
    smooth: int = 5  # gaussian / mean kernel size (Table A.2: 5x5x5)
    sparse: bool = True  # filter only where the blend mask is set (exact for blended variants)
    # reference-code variant (the published apply_voxel_weight, EvHumans settings)
    prefilter: int = 5  # mean pre-filter, spatial size
    mad_k: float = 1.0  # mask: E_s > median + mad_k * MAD (over the nonzero E_s)
    dilate: int = 3  # mask dilation, square size
    # where the filter acts: "events" (the variant's own mask) or "faces" (runtime/device/face_mask.py)
    mask: str = "events"
    mask_model: str = ""  # the face mask's ONNX file ("": the shipped models/face-mask.onnx)
    mask_threshold: float = 0.5
    mask_dilate: int = 7
    # mask "detector" (runtime/device/face_detect.py): MTCNN on the block's integrated image
    detect_min_face: int = 20  # pixels
    detect_threshold: float = 0.4  # every stage's face probability
    detect_grow: float = 0.3  # each box grown by this share of its width on every side
    detect_model: str = ""  # folder of the detector's three graphs ("": models/face-detector)
    # the image mirrored by this many pixels at its left and right borders, so half a face at
    # the border shows as a whole one (0: off); boxes crossing the border must be sure
    detect_mirror: int = 0
    # sure boxes also mask the next detect_memory blocks of the same stream, and a box the detector
    # found in two blocks the next detect_track blocks after it was last seen
    # (runtime/device/face_detect.py: DetectionMemory)
    detect_memory: int = 0
    detect_track: int = 0
    detect_sure: float = SURE  # a box's probability from which it is sure (SURE)
    # mask "people": the detector's boxes and, where the events cover less than still_share of
    # the sensor (event_spread; a still camera: what makes events is what moves), the published
    # density mask dilated by mover_dilate (still_camera_movers)
    still_share: float = 0.5
    mover_dilate: int = 9
    # what goes inside the mask: the variant's filter, or (FILLS) what carries no identity: each
    # connected region's own mean per bin ("mean": the events spread evenly over the region),
    # or nothing ("drop": no events there)
    fill: str = "filter"

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise EvtoolError(f"unknown filter variant {self.variant!r} "
                              f"(expected one of {', '.join(VARIANTS)})")
        if self.median is None:
            object.__setattr__(self, "median", _DEFAULT_MEDIAN.get(self.variant, DEFAULT_MEDIAN))
        if self.mask not in MASKS:
            raise EvtoolError(f"unknown filter mask {self.mask!r} (expected one of {', '.join(MASKS)})")
        if self.mask != FilterMask.EVENTS and self.variant == FilterVariant.NO_BLEND:
            raise EvtoolError("the no-blend variant filters every pixel: it takes no mask")
        if not 0.0 < self.mask_threshold < 1.0:
            raise EvtoolError(f"mask_threshold must be in (0, 1), got {self.mask_threshold}")
        if not 0.0 < self.detect_threshold < 1.0 or self.detect_min_face < 12 or self.detect_grow < 0:
            raise EvtoolError(f"detector settings: threshold {self.detect_threshold} must be in (0, 1), "
                              f"min_face {self.detect_min_face} >= 12 pixels, grow {self.detect_grow} >= 0")
        if min(self.detect_memory, self.detect_track, self.detect_mirror) < 0 or \
                not 0.0 < self.detect_sure < 1.0:
            raise EvtoolError(f"detector memory {self.detect_memory} / {self.detect_track} (blocks) and "
                              f"mirror {self.detect_mirror} (pixels) must be >= 0, detect_sure "
                              f"{self.detect_sure} in (0, 1)")
        if self.fill not in FILLS:
            raise EvtoolError(f"unknown filter fill {self.fill!r} (expected one of {', '.join(FILLS)})")
        if self.fill != FilterFill.FILTER and self.variant == FilterVariant.NO_BLEND:
            raise EvtoolError("the no-blend variant filters every pixel: a fill would erase the room")
        if not 0.0 <= self.still_share <= 1.0:
            raise EvtoolError(f"still_share must be in [0, 1], got {self.still_share}")
        for name in ("median", "reflect", "smooth", "prefilter", "dilate", "mask_dilate", "mover_dilate"):
            v = getattr(self, name)
            if v < 1 or v % 2 == 0:
                raise EvtoolError(f"filter window {name}={v} must be a positive odd number")

    @classmethod
    def for_variant(cls, variant: str, **kw: object) -> FilterConfig:
        return cls(variant=variant, **kw)  # type: ignore[arg-type]

    @property
    def uses_detector(self) -> bool:
        """Whether the mask is (or holds) the face detector's boxes."""
        return self.mask in (FilterMask.DETECTOR, FilterMask.PEOPLE)

    @property
    def median_window(self) -> int:
        assert self.median is not None  # set in __post_init__
        return self.median


# the default filter's mean pre-filter (the published code's is 5x5): on held-out `people`
# scenes the published sizes left faces at 0.60 / 0.65 of their sharpness, and so did the true
# face masks (0.60 / 0.63: the mask was not the limit); 9x9 gives 0.44 / 0.50 (docs/privacy.md)
FACE_PREFILTER = 9


# the default filter's smallest face for the detector (FilterConfig's own is 20): on real face
# photographs under a panning camera 16 px leaves 21% / 27% of the filtered faces the unfiltered
# person against 33% / 31% at 20 px, and touches less of a room without people (4.7% vs 7.0%);
# it costs ~9 ms more per block (bench/real_faces.py, docs/notebook/privacy-sensor.md)
DEFAULT_MIN_FACE = 16

# the default detector's border mirror (pixels) and memory (blocks for a box seen once, for one
# seen twice): on real photographs under a panning camera every face a recogniser still knew
# after the filter was one the mask had missed entirely (bench/face_misses.py): cut by the image
# border or missed for a block or two (these two help), or hardly moving in the image (never
# found: nothing here helps). With the mirror and both memories, 27% of 91
# filtered faces in four held-out scenes stay the unfiltered person against 41% without (12% /
# 12% / 26% / 64% against 21% / 27% / 58% / 64%), rooms without people at SSIM 0.966 / 0.984
# against 0.968 / 0.979 (bench/real_faces.py, docs/notebook/privacy-sensor.md)
DEFAULT_MIRROR, DEFAULT_MEMORY, DEFAULT_TRACK = 32, 1, 6


def default_filter() -> FilterConfig:
    """The filter evtool applies where none is configured (``--mode sensor|joint``, a device's
    ``--sensor-filter`` on a bundle exported without one, the demo): on the ``people`` mask,
    each region replaced by its own mean per bin (``fill="mean"``: no structure is left to
    recognise). The mask: the boxes of a face detector trained on real faces (MTCNN, every stage
    at 0.4, faces from 16 px, on the block's integrated events mirrored 32 px at its left and
    right borders so that faces cut by them are found; boxes grown 30%; the sure boxes of a
    stream's block also mask its next block, and those found in two blocks the next 6 after they
    were last seen) and, under a still camera (:func:`event_spread` < 0.5), whatever moves (the
    published density mask, dilated 9 px). Chosen on real faces by a face recogniser
    (docs/privacy.md, ``bench/real_faces.py``): on the true face masks the mean fill leaves 4-16%
    of faces the unfiltered person against 12-15% for the published filter; on the people mask
    27% of 91 in four scenes (41% without the border mirror and the memory), a room without
    people at SSIM 0.966-0.984. With ``fill="filter"`` it is the published filter with a 9x9
    pre-filter (:data:`FACE_PREFILTER`) on the same mask."""
    return FilterConfig(variant=FilterVariant.REFERENCE_CODE.value, mask=FilterMask.PEOPLE.value,
                        prefilter=FACE_PREFILTER, fill=FilterFill.MEAN.value,
                        detect_min_face=DEFAULT_MIN_FACE, detect_mirror=DEFAULT_MIRROR,
                        detect_memory=DEFAULT_MEMORY, detect_track=DEFAULT_TRACK)



def saved_filter(saved: Any, root: Path | None = None) -> FilterConfig:
    """The filter a bundle's manifest names (``sensor_filter``: a mapping of FilterConfig's
    fields). ``root``: the bundle's directory, against which its own face mask model
    (``mask_model``) or detector folder (``detect_model``) is found; a name outside it is
    refused. Raises TypeError for a malformed mapping (the caller says which file)."""
    if not isinstance(saved, dict):
        raise TypeError("sensor_filter is not a mapping")
    unknown = sorted(set(map(str, saved)) - {f.name for f in dataclasses.fields(FilterConfig)})
    if unknown:
        raise TypeError(f"sensor_filter has unknown settings {', '.join(unknown[:4])}")
    filt = FilterConfig(**saved)
    if root is None:
        return filt
    for key in ("mask_model", "detect_model"):  # a bundle's models are its own files
        name = getattr(filt, key)
        if name and (Path(name).is_absolute() or ".." in Path(name).parts):
            raise EvtoolError(f"{root}: the manifest's sensor_filter.{key} {name!r} is "
                              "not inside the bundle; re-export")
    if filt.mask == FilterMask.FACES and filt.mask_model:
        filt = dataclasses.replace(filt, mask_model=str(root / filt.mask_model))
    if filt.uses_detector and filt.detect_model:
        filt = dataclasses.replace(filt, detect_model=str(root / filt.detect_model))
    return filt
