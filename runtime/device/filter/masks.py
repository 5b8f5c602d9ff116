"""Where the filter acts: one mask maker per :class:`~runtime.choices.FilterMask`, all with the
same signature (:data:`MaskMaker`), chosen in :func:`block_mask`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from runtime.choices import FilterMask, FilterVariant
from runtime.device.face_detect import DetectionMemory, boxes_mask, detector_boxes
from runtime.device.face_mask import face_masker
from runtime.device.filter.config import FilterConfig


def density_threshold(es: np.ndarray) -> np.ndarray:
    return es > es.mean() + es.std()


def blend_mask(volume: np.ndarray) -> np.ndarray:
    """U [H, W] bool: temporal sum of |E| above its mean + one standard deviation."""
    es = np.abs(volume).sum(axis=0, dtype=np.float64)
    return density_threshold(es)


def mad_mask(es: np.ndarray, k: float, dilate: int) -> np.ndarray:
    """The published code's mask from E_s [H, W]: above median + k·MAD of the *nonzero* E_s,
    dilated by a ``dilate`` x ``dilate`` square (outside the sensor counts as unset)."""
    nz = es[es != 0]
    if not len(nz):
        return np.zeros(es.shape, bool)
    med = np.median(nz)
    mad = np.median(np.abs(nz - med))
    u = (es > med + k * mad).astype(np.uint8)
    if dilate > 1:
        u = cv2.dilate(u, np.ones((dilate, dilate), np.uint8), borderType=cv2.BORDER_CONSTANT,
                       borderValue=0)
    return u.astype(bool)


STILL_GRID = (16, 12)  # the cells (across, down) over which still_camera_movers judges the spread


def event_spread(es: np.ndarray) -> float:
    """How evenly a block's events cover the sensor, from E_s [H, W]: the share of the cells of
    a 16×12 grid whose share of pixels with an event is at least half the whole image's (0 when
    there is no event). A moving camera makes events wherever there is texture: 0.86–1.0 in the
    simulator's rooms, 0.66–0.70 on the real Prophesee street from a moving car; before a still
    camera only the movers do: 0.33–0.40 on the real recordings of a person and of a figure
    (docs/notebook/privacy-sensor.md)."""
    active = (es != 0).astype(np.float32)
    share = float(active.mean())
    if share == 0.0:
        return 0.0
    cells = cv2.resize(active, STILL_GRID, interpolation=cv2.INTER_AREA)
    return float((cells >= 0.5 * share).mean())


def still_camera_movers(es: np.ndarray, cfg: FilterConfig) -> np.ndarray:
    """The ``people`` mask's second half, from E_s [H, W]: when the events cover less than
    ``cfg.still_share`` of the sensor (:func:`event_spread`), the camera is still and what makes
    events is what moves (people): the published density mask (median + ``mad_k``·MAD), dilated
    by ``cfg.mover_dilate`` (a face's cheeks make few events; its outline and features many).
    Under a moving camera this is empty: the density mask would select the room's texture."""
    if event_spread(es) >= cfg.still_share:
        return np.zeros(es.shape, bool)
    return mad_mask(es, cfg.mad_k, cfg.mover_dilate)


@dataclass(frozen=True)
class MaskInput:
    """What a mask maker may look at: the block ``volume`` [T, H, W] (float32), ``es`` [H, W]
    (the temporal sum of its |E|), the bins per window, and, for a stream, the detector's
    memory of its recent blocks with this block's span (first and last event time, µs)."""

    volume: np.ndarray
    es: np.ndarray
    num_bins: int
    memory: DetectionMemory | None = None
    span: tuple[int, int] | None = None


MaskMaker = Callable[[MaskInput, FilterConfig], np.ndarray]  # -> [H, W] bool


def density_mask(x: MaskInput, cfg: FilterConfig) -> np.ndarray:
    """``events``: the variant's own mask from event density (the paper's mean + std, the
    published code's median + MAD dilated, or every pixel for ``no-blend``)."""
    if cfg.variant == FilterVariant.REFERENCE_CODE:
        return mad_mask(x.es, cfg.mad_k, cfg.dilate)
    if cfg.variant == FilterVariant.NO_BLEND:
        return np.ones(x.es.shape, bool)
    return density_threshold(x.es)


def learned_face_mask(x: MaskInput, cfg: FilterConfig) -> np.ndarray:
    """``faces``: the learned face mask (runtime/device/face_mask.py), thresholded and dilated."""
    return face_masker(cfg.mask_model, cfg.mask_threshold, cfg.mask_dilate)(x.volume, x.num_bins)


def detector_mask(x: MaskInput, cfg: FilterConfig) -> np.ndarray:
    """``detector``: MTCNN's boxes on the block's integrated events, grown by ``detect_grow``;
    with a stream's memory, also the sure boxes of its recent blocks."""
    h, w = x.es.shape
    boxes = detector_boxes(x.volume, cfg.detect_min_face, cfg.detect_threshold, cfg.detect_model,
                           cfg.detect_mirror, cfg.detect_sure)
    if x.memory is not None and x.span is not None:
        return x.memory.mask(boxes, x.span, (h, w), cfg.detect_grow)
    return boxes_mask(boxes, (h, w), cfg.detect_grow)


def people_mask(x: MaskInput, cfg: FilterConfig) -> np.ndarray:
    """``people``: the detector's boxes and, under a still camera, whatever moves."""
    return detector_mask(x, cfg) | still_camera_movers(x.es, cfg)


MASK_MAKERS: dict[FilterMask, MaskMaker] = {
    FilterMask.EVENTS: density_mask, FilterMask.FACES: learned_face_mask,
    FilterMask.DETECTOR: detector_mask, FilterMask.PEOPLE: people_mask}


def block_mask(x: MaskInput, cfg: FilterConfig) -> np.ndarray:
    """The configured mask of one block: [H, W] bool."""
    return MASK_MAKERS[FilterMask(cfg.mask)](x, cfg)
