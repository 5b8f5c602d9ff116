"""A face detector trained on real faces, on the device: MTCNN's cascade on onnxruntime.

The sensor filter's default mask (``mask="detector"``) is the boxes this detector finds in an
image of the block (docs/privacy.md says which image and why). The three networks are MTCNN's
(Zhang et al. 2016) with facenet-pytorch's weights, exported to grey ONNX graphs by
:mod:`toolkit.models.mtcnn` (``models/face-detector/``; models/README.md has their provenance).
Nothing here imports torch.

The cascade, as the MTCNN paper and facenet-pytorch run it:

1. **P-Net** on an image pyramid (scales ``12/min_face · factor^k`` down to 12 pixels): every
   12×12 cell with a face probability ≥ ``thresholds[0]`` proposes a box (stride 2), non-maximum
   suppression (NMS) at IoU 0.5 per scale and 0.7 over all, box regression, squared;
2. **R-Net** on 24×24 crops of the proposals (zero outside the image): probability ≥
   ``thresholds[1]``, NMS 0.7, regression, squared;
3. **O-Net** on 48×48 crops: probability ≥ ``thresholds[2]``, regression, NMS 0.7 on the
   intersection over the smaller box.

Input: a grey ``[H, W]`` image in [0, 1] (a reconstruction's range); output: ``[K, 5]`` float32
boxes ``x1, y1, x2, y2, probability`` in pixels, ``x2``/``y2`` inclusive.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import cv2
import numba
import numpy as np

from runtime.errors import EvtoolError

DEFAULT_DIR = Path(__file__).resolve().parents[2] / "models" / "face-detector"
DETECTOR_DIR = "face_detector"  # its folder in a device bundle
NETS = ("pnet", "rnet", "onet")
THRESHOLDS = (0.6, 0.7, 0.7)  # MTCNN's
FACTOR = 0.709
MIN_FACE = 20


def graphs_dir(detect_model: str | Path) -> Path:
    """The detector's folder a filter setting names (``""``: the shipped models/face-detector)."""
    return Path(detect_model) if str(detect_model) else DEFAULT_DIR


def _session(path: Path, threads: int):  # noqa: ANN202 (onnxruntime's type)
    from runtime.onnx_session import open_session

    return open_session(path, threads, what="face detector graph", inputs=["image"],
                        outputs=["offsets", "prob"],
                        fix="models/face-detector/ holds the shipped ones (`python -m "
                            "toolkit.models.mtcnn` exports them); re-export the bundle")


def nms(boxes: np.ndarray, thr: float, mode: str = "union") -> np.ndarray:
    """Greedy non-maximum suppression of ``[K, >=5]`` boxes (score in column 4): the indices
    kept, best first. ``mode`` "union" (IoU) or "min" (intersection over the smaller box).

    A numba loop over the boxes in score order (a box is dropped by the first kept one it
    overlaps beyond ``thr``), in the boxes' own float type with the same operations as the
    vectorised form it replaced (``toolkit.reference.nms_greedy_numpy``: the same indices; its
    Python loop over the kept boxes was a fifth of the cascade: 28.1 against 22.7 ms per block
    in one run of ``bench/sensor_filter.py``)."""
    if not len(boxes):
        return np.zeros(0, np.int64)
    b = np.ascontiguousarray(boxes[:, :5])
    x1, y1, x2, y2 = (np.ascontiguousarray(b[:, i]) for i in range(4))
    area = (x2 - x1 + 1) * (y2 - y1 + 1)
    order = np.argsort(-b[:, 4], kind="stable")
    return _nms_kernel(x1, y1, x2, y2, area, order, b.dtype.type(thr), mode == "min")


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nms_kernel(x1: np.ndarray, y1: np.ndarray, x2: np.ndarray, y2: np.ndarray, area: np.ndarray,
                order: np.ndarray, thr: float, smaller: bool) -> np.ndarray:
    n = order.shape[0]
    alive = np.ones(n, np.bool_)
    keep = np.empty(n, np.int64)
    k = 0
    zero, one = x1.dtype.type(0), x1.dtype.type(1)
    for a in range(n):
        if not alive[a]:
            continue
        i = order[a]
        keep[k] = i
        k += 1
        for c in range(a + 1, n):
            if not alive[c]:
                continue
            j = order[c]
            iw = max(zero, min(x2[i], x2[j]) - max(x1[i], x1[j]) + one)
            ih = max(zero, min(y2[i], y2[j]) - max(y1[i], y1[j]) + one)
            inter = iw * ih
            den = min(area[i], area[j]) if smaller else area[i] + area[j] - inter
            if not inter / den <= thr:
                alive[c] = False
    return keep[:k]


def _square(b: np.ndarray) -> np.ndarray:
    """Boxes grown to squares about their centres (MTCNN's ``rerec``)."""
    b = b.copy()
    w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    side = np.maximum(w, h)
    b[:, 0] += 0.5 * (w - side)
    b[:, 1] += 0.5 * (h - side)
    b[:, 2:4] = b[:, :2] + side[:, None]
    return b


def _regress(b: np.ndarray, off: np.ndarray, plus_one: bool = True) -> np.ndarray:
    b = b.copy()
    w = b[:, 2] - b[:, 0] + (1 if plus_one else 0)
    h = b[:, 3] - b[:, 1] + (1 if plus_one else 0)
    b[:, :4] += off * np.stack([w, h, w, h], 1)
    return b


def crops(image: np.ndarray, boxes: np.ndarray, size: int) -> np.ndarray:
    """``[K, 1, size, size]`` float32 crops of integer-rounded boxes, zero outside the image."""
    h, w = image.shape
    out = np.zeros((len(boxes), 1, size, size), np.float32)
    for k, (x1, y1, x2, y2) in enumerate(np.trunc(boxes[:, :4]).astype(np.int64)):
        bw, bh = x2 - x1 + 1, y2 - y1 + 1
        if bw < 1 or bh < 1:
            continue
        tile = np.zeros((bh, bw), np.float32)
        sx0, sy0, sx1, sy1 = max(x1, 0), max(y1, 0), min(x2 + 1, w), min(y2 + 1, h)
        if sx1 > sx0 and sy1 > sy0:
            tile[sy0 - y1:sy1 - y1, sx0 - x1:sx1 - x1] = image[sy0:sy1, sx0:sx1]
        out[k, 0] = cv2.resize(tile, (size, size), interpolation=cv2.INTER_AREA)
    return out


class FaceDetector:
    """MTCNN on onnxruntime: ``detector(image)`` -> ``[K, 5]`` boxes (module docstring)."""

    def __init__(self, folder: str | Path = "", min_face: int = MIN_FACE,
                 thresholds: tuple[float, float, float] = THRESHOLDS, factor: float = FACTOR,
                 threads: int = 1) -> None:
        folder = graphs_dir(folder)
        if min_face < 12:
            raise EvtoolError(f"the face detector's smallest face is 12 pixels, got min_face={min_face}")
        if not all(0.0 < t < 1.0 for t in thresholds) or not 0.0 < factor < 1.0:
            raise EvtoolError(f"face detector thresholds {thresholds} and factor {factor} must be in (0, 1)")
        self.sessions = [_session(folder / f"{n}.onnx", threads) for n in NETS]
        self.min_face, self.thresholds, self.factor = min_face, thresholds, factor

    def _run(self, k: int, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        off, prob = self.sessions[k].run(None, {"image": x})
        return off, prob

    def proposals(self, image: np.ndarray) -> np.ndarray:
        """Stage 1: P-Net's boxes ``[K, 9]`` (box, score, offsets) over the pyramid, merged."""
        h, w = image.shape
        scale = 12.0 / self.min_face
        found = []
        while min(h, w) * scale >= 12:
            sh, sw = int(h * scale + 1), int(w * scale + 1)
            x = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA)[None, None]
            off, prob = self._run(0, np.ascontiguousarray(x, np.float32))
            ys, xs = np.nonzero(prob[0, 0] >= self.thresholds[0])
            if len(ys):
                cells = np.stack([xs, ys], 1).astype(np.float32)
                b = np.concatenate([np.floor((2 * cells + 1) / scale), np.floor((2 * cells + 12) / scale),
                                    prob[0, 0, ys, xs, None], off[0][:, ys, xs].T], 1)
                found.append(b[nms(b, 0.5)])
            scale *= self.factor
        if not found:
            return np.zeros((0, 9), np.float32)
        b = np.concatenate(found)
        return b[nms(b, 0.7)]

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if image.ndim != 2:
            raise EvtoolError(f"the face detector takes a grey [H, W] image, got shape {image.shape}")
        image = np.ascontiguousarray(np.clip(image, 0.0, 1.0), np.float32)
        b = self.proposals(image)
        if not len(b):
            return np.zeros((0, 5), np.float32)
        b = _square(np.concatenate([_regress(b[:, :4], b[:, 5:9], plus_one=False), b[:, 4:5]], 1))
        for k, size in ((1, 24), (2, 48)):
            off, prob = self._run(k, crops(image, b, size))
            keep = prob >= self.thresholds[k]
            b = np.concatenate([b[keep, :4], prob[keep, None]], 1)
            off = off[keep]
            if k == 1:
                pick = nms(b, 0.7)
                b = _square(_regress(b[pick], off[pick]))
            else:
                b = _regress(b, off)
                b = b[nms(b, 0.7, "min")]
            if not len(b):
                return np.zeros((0, 5), np.float32)
        return b.astype(np.float32)


@lru_cache(maxsize=4)
def face_detector(folder: str = "", min_face: int = MIN_FACE, threshold: float | None = None
                  ) -> FaceDetector:
    """One detector per (graphs, smallest face, threshold of every stage; None: MTCNN's) in a
    process."""
    th = THRESHOLDS if threshold is None else (threshold,) * 3
    return FaceDetector(folder, min_face, th)


# ---- the sensor filter's detector mask ------------------------------------------------------

DECAY = 0.95  # per bin, of the integrated image (a memory of ~20 bins: two windows)


def integrated_image(volume: np.ndarray, decay: float = DECAY) -> np.ndarray:
    """A cheap intensity estimate of a ``[T, H, W]`` block volume for the detector: the voxels
    summed over the bins with a leaky memory (``decay`` per bin: the log-brightness change of
    the last ~1/(1-decay) bins, a high-pass integration), mapped to [0, 1] about 0.5 by 4
    standard deviations and smoothed 3×3."""
    acc = np.zeros(volume.shape[1:], np.float32)
    for e in volume:
        acc *= np.float32(decay)
        acc += e
    img = np.clip(0.5 + acc / (4 * float(acc.std()) + 1e-6), 0.0, 1.0).astype(np.float32)
    return cv2.GaussianBlur(img, (3, 3), 0)


def boxes_mask(boxes: np.ndarray, shape: tuple[int, int], grow: float = 0.3) -> np.ndarray:
    """``[H, W]`` bool: the union of the boxes, each grown by ``grow`` of its width on every side
    (the filter has to cover the face's motion during the block and its edges)."""
    h, w = shape
    out = np.zeros(shape, bool)
    for x1, y1, x2, y2 in boxes[:, :4]:
        g = grow * (x2 - x1)
        out[max(0, int(y1 - g)):min(h, int(y2 + g) + 1), max(0, int(x1 - g)):min(w, int(x2 + g) + 1)] = True
    return out


def detector_boxes(volume: np.ndarray, min_face: int = MIN_FACE, threshold: float = 0.4,
                   folder: str = "", mirror: int = 0, sure: float = 0.6) -> np.ndarray:
    """The ``[K, 5]`` boxes MTCNN finds (every stage at ``threshold``) in
    :func:`integrated_image` of a ``[T, H, W]`` block volume.

    ``mirror`` > 0: the image is first mirrored by that many pixels at its left and right
    borders (``BORDER_REFLECT``). A face entering or leaving the view is cut by the border, and
    the detector, trained on whole faces, misses most of them (on real photographs under a
    panning camera 4 of 31 against 85 of 117 inside); a face is nearly symmetric, so half a face
    and its mirror image look like a whole one (12 of 31; ``bench/face_misses.py --detector``).
    A box that crosses the border must
    have probability ``sure`` (mirrored texture can look like a face too); it is clipped to the
    image when it becomes a mask."""
    det = face_detector(folder, min_face, threshold)
    img = integrated_image(volume)
    if mirror <= 0:
        return det(img)
    w = img.shape[1]
    m = min(mirror, w - 1)
    boxes = det(cv2.copyMakeBorder(img, 0, 0, m, m, cv2.BORDER_REFLECT))
    boxes[:, [0, 2]] -= m
    cross = (boxes[:, 0] < 0) | (boxes[:, 2] > w - 1)
    return boxes[~cross | (boxes[:, 4] >= sure)]


def detector_mask(volume: np.ndarray, min_face: int = MIN_FACE, threshold: float = 0.4,
                  grow: float = 0.3, folder: str = "") -> np.ndarray:
    """Where the sensor filter acts with ``mask="detector"``: the boxes of :func:`detector_boxes`,
    grown (:func:`boxes_mask`)."""
    return boxes_mask(detector_boxes(volume, min_face, threshold, folder), volume.shape[1:], grow)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[len(a), len(b)]`` intersection over union of two sets of ``x1, y1, x2, y2`` boxes."""
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = lambda z: (z[:, 2] - z[:, 0]) * (z[:, 3] - z[:, 1])  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None, :] - inter, 1e-9)


SAME_FACE_IOU = 0.2  # a sure box this close to a remembered one is the same face seen again


class DetectionMemory:
    """The detector's sure boxes of a stream's recent blocks, which also mask the next ones.

    Under a moving camera the detector finds a face in some blocks and misses it in the next
    (its angle to the motion, its size, a face that hardly moves in the image and so makes few
    events): on real photographs under a panning camera the boxes of one block cover 61% of the
    faces, with the sure ones (≥ 0.6) of the block before 71-73% (``bench/face_misses.py
    --detector``).
    A face moves little from one block to the next, so a sure box keeps masking for the next
    ``blocks`` blocks, and a box seen in two blocks (a sure box overlapping a remembered one by
    IoU ≥ :data:`SAME_FACE_IOU`: a face the detector keeps finding) for ``tracked`` blocks after
    it was last seen. The detector's false alarms are mostly weak and rarely found twice in one
    place, so they do not last: in rooms without people a tracked box never formed.

    ``mask(boxes, span, shape, grow)``: the union of this block's boxes and the remembered ones
    (each from a block that ended within its number of block durations before this block's start,
    ``span`` being its first and last event time in µs, and not after its end); then remembers
    this block's sure boxes. A stream's consumer holds one memory per stream
    (:class:`runtime.device.blocks.BlockStep`)."""

    def __init__(self, blocks: int, threshold: float, tracked: int = 0) -> None:
        if blocks < 0 or tracked < 0 or not 0.0 < threshold < 1.0:
            raise EvtoolError(f"detection memory: {blocks} and {tracked} blocks must be >= 0 and the "
                              f"threshold {threshold} in (0, 1)")
        self.blocks, self.threshold, self.tracked = blocks, threshold, max(tracked, blocks)
        self.reset()

    def reset(self) -> None:
        """Forget every box (a new stream)."""
        # the remembered boxes [K, 5], the end (µs) of the block each was last seen in, how many
        # blocks since, and whether it was seen twice
        self._boxes = np.zeros((0, 5), np.float32)
        self._end = np.zeros(0, np.int64)
        self._age = np.zeros(0, np.int64)
        self._twice = np.zeros(0, bool)

    def mask(self, boxes: np.ndarray, span: tuple[int, int], shape: tuple[int, int],
             grow: float = 0.3) -> np.ndarray:
        t0, t1 = span
        dur = max(t1 - t0, 1)
        keep = np.where(self._twice, self.tracked, self.blocks)
        live = (self._age < keep) & (self._end >= t0 - keep * dur) & (self._end <= t1)
        old = self._boxes[live]
        out = boxes_mask(np.concatenate([boxes[:, :5], old]) if len(old) else boxes, shape, grow)
        if self.tracked:
            sure = boxes[boxes[:, 4] >= self.threshold, :5].astype(np.float32)
            near = (box_iou(sure, old) >= SAME_FACE_IOU) if len(sure) and len(old) else \
                np.zeros((len(sure), len(old)), bool)
            seen_again = near.any(0)  # remembered boxes found again: the new box replaces them
            stay = ~seen_again
            self._boxes = np.concatenate([old[stay], sure])
            self._end = np.concatenate([self._end[live][stay], np.full(len(sure), t1)])
            self._age = np.concatenate([self._age[live][stay] + 1, np.zeros(len(sure), np.int64)])
            self._twice = np.concatenate([self._twice[live][stay], near.any(1)])
        return out
