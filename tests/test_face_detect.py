"""The device's face detector (MTCNN on onnxruntime) and the sensor filter's detector mask."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.device.face_detect import FaceDetector, boxes_mask, crops, detector_mask, integrated_image, nms
from runtime.device.filter import FilterConfig, filter_block
from runtime.errors import EvtoolError

FACES = Path(__file__).resolve().parents[1] / "toolkit" / "simulator" / "faces"


def _nms_reference(boxes: np.ndarray, thr: float, mode: str) -> list[int]:
    """Greedy NMS, one pair at a time."""
    order = sorted(range(len(boxes)), key=lambda i: -boxes[i, 4])
    keep: list[int] = []
    for i in order:
        ok = True
        for j in keep:
            a, b = boxes[i], boxes[j]
            iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]) + 1)
            ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]) + 1)
            area_a = (a[2] - a[0] + 1) * (a[3] - a[1] + 1)
            area_b = (b[2] - b[0] + 1) * (b[3] - b[1] + 1)
            den = min(area_a, area_b) if mode == "min" else area_a + area_b - iw * ih
            if iw * ih / den > thr:
                ok = False
                break
        if ok:
            keep.append(i)
    return keep


@pytest.mark.parametrize("mode", ["union", "min"])
def test_nms_matches_a_pairwise_reference(mode: str) -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (200, 2))
    wh = rng.uniform(5, 40, (200, 2))
    boxes = np.concatenate([xy, xy + wh, rng.uniform(0, 1, (200, 1))], 1)
    for thr in (0.3, 0.5, 0.7):
        assert nms(boxes, thr, mode).tolist() == _nms_reference(boxes, thr, mode)
    assert nms(np.zeros((0, 5)), 0.5).tolist() == []


def test_nms_keeps_what_the_vectorised_numpy_form_kept() -> None:
    """The numba loop against the numpy form it replaced, on P-Net-like float32 boxes (many
    duplicates and near-duplicates on a grid, tied scores) and float64 ones, both modes."""
    from toolkit.reference import nms_greedy_numpy

    rng = np.random.default_rng(5)
    for trial in range(60):
        n = int(rng.integers(1, 400))
        dtype = np.float32 if trial % 3 else np.float64
        xy = np.floor(rng.uniform(0, 120, (n, 2)) / 2) * 2  # a stride-2 grid: exact overlaps
        side = np.floor(rng.uniform(12, 40, (n, 1)))
        score = np.round(rng.uniform(0.4, 1.0, (n, 1)), 1)  # ties
        boxes = np.concatenate([xy, xy + side, score, rng.normal(0, 0.1, (n, 4))], 1).astype(dtype)
        for mode in ("union", "min"):
            for thr in (0.5, 0.7):
                got = nms(boxes, thr, mode)
                assert got.dtype == np.int64
                assert got.tolist() == nms_greedy_numpy(boxes, thr, mode).tolist(), (trial, mode, thr)


def test_grey_folding_is_exact() -> None:
    torch = pytest.importorskip("torch")
    from toolkit.models.mtcnn import SCALE, SHIFT, fold_grey_input

    conv = torch.nn.Conv2d(3, 10, 3)
    x = torch.rand(2, 1, 20, 24)
    ref = conv((SCALE * x + SHIFT).repeat(1, 3, 1, 1))
    assert torch.allclose(fold_grey_input(conv)(x), ref, atol=1e-5)


def test_the_prelu_rewrite_gives_the_same_outputs_bit_for_bit() -> None:
    """``split_prelu`` on a graph of per-channel PReLUs (slopes of both signs, as MTCNN's) and on
    a torch export of PReLU layers: the same values, every bit but an exact zero's sign (-0 for
    0); the shipped graphs hold none."""
    pytest.importorskip("torch")
    import onnx
    import onnxruntime as ort
    import torch
    from onnx import helper, numpy_helper

    from runtime.device.face_detect import DEFAULT_DIR
    from toolkit.models.mtcnn import split_prelu

    rng = np.random.default_rng(0)
    slope = rng.uniform(-1.3, 1.3, (6, 1, 1)).astype(np.float32)
    graph = helper.make_graph(
        [helper.make_node("PRelu", ["x", "a"], ["h"]), helper.make_node("PRelu", ["h", "a"], ["y"])], "g",
        [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [None, 6, 9, 11])],
        [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [None, 6, 9, 11])],
        [numpy_helper.from_array(slope, "a")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    x = rng.normal(0, 3, (4, 6, 9, 11)).astype(np.float32)
    x[0, 0, 0, :3] = [0.0, -0.0, 1e-38]  # zeros and a denormal
    runs = []
    for m in (model, split_prelu(onnx.load_from_string(model.SerializeToString()))):
        onnx.checker.check_model(m)
        runs.append(ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
                    .run(None, {"x": x})[0])
    assert [n.op_type for n in split_prelu(model).graph.node].count("PRelu") == 0
    np.testing.assert_array_equal(runs[0], runs[1])  # -0.0 == 0.0
    nonzero = runs[0] != 0
    assert runs[0][nonzero].tobytes() == runs[1][nonzero].tobytes() and nonzero.sum() > 0.9 * x.size
    net = torch.nn.Sequential(torch.nn.Conv2d(1, 5, 3), torch.nn.PReLU(5)).eval()
    with torch.no_grad():
        net[1].weight.copy_(torch.tensor([-0.6, 1.2, 0.3, 0.0, -1.1]))
    from export.onnx_export import module_to_onnx

    exported = module_to_onnx(net, (torch.rand(1, 1, 12, 12),), ["image"], ["out"]).SerializeToString()
    img = rng.random((1, 1, 12, 12)).astype(np.float32)
    a, b = (ort.InferenceSession(g.SerializeToString(), providers=["CPUExecutionProvider"])
            .run(None, {"image": img})[0] for g in (onnx.load_from_string(exported),
                                                     split_prelu(onnx.load_from_string(exported))))
    np.testing.assert_array_equal(a, b)
    assert a[a != 0].tobytes() == b[a != 0].tobytes()
    for name in ("pnet", "rnet", "onet"):
        assert all(n.op_type != "PRelu" for n in onnx.load(str(DEFAULT_DIR / f"{name}.onnx")).graph.node)


def test_crops_pad_with_zero_outside_the_image() -> None:
    img = np.arange(100, dtype=np.float32).reshape(10, 10) / 100
    c = crops(img, np.array([[-5, -5, 4, 4, 1.0], [2, 3, 5, 6, 1.0]]), 10)
    assert c.shape == (2, 1, 10, 10)
    assert (c[0, 0, :5, :5] == 0).all() and np.allclose(c[0, 0, 5:, 5:], img[:5, :5])
    assert c[1, 0].max() <= img[3:7, 2:6].max() + 1e-6


def _photo_on_canvas(name: str, at: tuple[int, int], size: int = 60
                     ) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    face = cv2.imread(str(FACES / name), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255
    face = cv2.resize(face, (size, round(size * face.shape[0] / face.shape[1])), interpolation=cv2.INTER_AREA)
    canvas = np.full((180, 240), 0.45, np.float32)
    x, y = at
    canvas[y:y + face.shape[0], x:x + face.shape[1]] = face
    return canvas, (x, y, x + face.shape[1], y + face.shape[0])


@pytest.mark.parametrize("name", sorted(p.name for p in FACES.glob("*.png")))
def test_detector_finds_each_real_face_photograph(name: str) -> None:
    img, (x0, y0, x1, y1) = _photo_on_canvas(name, (90, 30))
    boxes = FaceDetector()(img)
    assert len(boxes) == 1, boxes
    cx, cy = (boxes[0, 0] + boxes[0, 2]) / 2, (boxes[0, 1] + boxes[0, 3]) / 2
    assert x0 <= cx <= x1 and y0 <= cy <= y1
    assert 0.5 * (x1 - x0) < boxes[0, 2] - boxes[0, 0] < 1.5 * (x1 - x0)


def test_detector_finds_nothing_without_a_face() -> None:
    det = FaceDetector()
    assert len(det(np.full((180, 240), 0.5, np.float32))) == 0
    rng = np.random.default_rng(1)
    assert len(det(rng.uniform(0, 1, (180, 240)).astype(np.float32))) == 0
    img, _ = _photo_on_canvas("tom-6.png", (90, 30))
    assert len(det(cv2.GaussianBlur(img, (0, 0), 8.0))) == 0  # blurred past recognition


def test_detector_refuses_bad_input_and_settings() -> None:
    with pytest.raises(EvtoolError, match="grey"):
        FaceDetector()(np.zeros((3, 20, 20), np.float32))
    with pytest.raises(EvtoolError, match="12 pixels"):
        FaceDetector(min_face=8)
    with pytest.raises(EvtoolError, match="not found"):
        FaceDetector(folder="/nonexistent")
    with pytest.raises(EvtoolError, match="detector settings"):
        FilterConfig(mask="detector", detect_threshold=1.5)


def test_integrated_image_and_boxes_mask() -> None:
    vol = np.zeros((10, 20, 30), np.float32)
    vol[:, 5, 5] = 1.0
    img = integrated_image(vol)
    assert img.shape == (20, 30) and img.dtype == np.float32
    assert img[5, 5] > 0.5 and abs(float(img[15, 20]) - 0.5) < 1e-3
    m = boxes_mask(np.array([[10, 5, 19, 14, 0.9]]), (20, 30), grow=0.0)
    assert m.sum() == 100 and m[5, 10] and not m[4, 10]
    assert boxes_mask(np.array([[10, 5, 19, 14, 0.9]]), (20, 30), grow=0.5).sum() > 100


def test_detector_mask_drives_the_filter() -> None:
    # a block whose integrated image is a real face: its events are the face's brightness
    img, (x0, y0, x1, y1) = _photo_on_canvas("t1-1.png", (100, 40))
    vol = np.stack([img - 0.45] * 10).astype(np.float32) * 0.2
    mask = detector_mask(vol)
    assert mask[(y0 + y1) // 2, (x0 + x1) // 2] and mask.mean() < 0.4
    res = filter_block(vol, FilterConfig(variant="reference-code", mask="detector"), 5)
    assert np.array_equal(res.mask, mask)
    assert np.array_equal(res.voxels[:, ~mask], vol[:, ~mask])  # untouched outside the boxes
    assert not np.allclose(res.voxels[:, mask], vol[:, mask])
    empty = np.zeros((10, 180, 240), np.float32)
    assert not detector_mask(empty).any()


def test_people_mask_adds_the_movers_only_under_a_still_camera() -> None:
    from runtime.device.filter import default_filter, still_camera_movers

    rng = np.random.default_rng(3)
    cfg = default_filter()
    assert cfg.mask == "people"
    # a still camera: events only where something moves (a blob on 5% of the pixels)
    still = np.zeros((10, 90, 120), np.float32)
    still[:, 30:50, 40:70] = rng.normal(0, 1, (10, 20, 30))
    es = np.abs(still).sum(0)
    movers = still_camera_movers(es, cfg)
    assert movers[40, 55] and not movers[5, 5] and movers.mean() < 0.2
    # a moving camera: events nearly everywhere; the density mask would pick texture, so nothing
    moving = rng.normal(0, 1, (10, 90, 120)).astype(np.float32)
    assert not still_camera_movers(np.abs(moving).sum(0), cfg).any()
    res = filter_block(still, cfg, 5)
    assert res.mask[40, 55] and np.array_equal(res.voxels[:, ~res.mask], still[:, ~res.mask])
    assert not filter_block(moving, cfg, 5).mask.any()  # no face in noise, camera moving


def test_detection_memory_keeps_confident_boxes_for_the_next_blocks_of_a_stream() -> None:
    from runtime.device.face_detect import DetectionMemory

    shape = (40, 60)
    strong = np.array([[10, 5, 19, 14, 0.9]], np.float32)
    weak = np.array([[40, 20, 49, 29, 0.5]], np.float32)
    none = np.zeros((0, 5), np.float32)
    mem = DetectionMemory(blocks=2, threshold=0.7)
    first = mem.mask(np.concatenate([strong, weak]), (0, 100), shape, grow=0.0)
    assert first.sum() == 200  # both boxes mask their own block
    # the next two blocks: only the confident box is remembered
    for span in ((101, 200), (201, 300)):
        m = mem.mask(none, span, shape, grow=0.0)
        assert np.array_equal(m, boxes_mask(strong, shape, grow=0.0))
    # three blocks on, it has gone (two remembered blocks, both empty)
    assert not mem.mask(none, (301, 400), shape, grow=0.0).any()
    # a block far later in time (a gap in the stream) recalls nothing
    mem.mask(strong, (401, 500), shape, grow=0.0)
    assert not mem.mask(none, (10_000, 10_100), shape, grow=0.0).any()
    # nor does a block before the remembered one (another stream from t = 0), nor after reset
    mem.mask(strong, (20_000, 20_100), shape, grow=0.0)
    assert not mem.mask(none, (0, 100), shape, grow=0.0).any()
    mem.mask(strong, (200, 300), shape, grow=0.0)
    mem.reset()
    assert not mem.mask(none, (301, 400), shape, grow=0.0).any()
    # a box found again (overlapping a remembered one) is tracked: it lasts `tracked` blocks after
    # it was last seen; one seen once still lasts `blocks`
    track = DetectionMemory(blocks=1, threshold=0.7, tracked=3)
    moved = strong + np.array([[2, 1, 2, 1, 0]], np.float32)  # the same face, a little further
    track.mask(strong, (0, 100), shape, grow=0.0)
    track.mask(moved, (101, 200), shape, grow=0.0)
    for span in ((201, 300), (301, 400), (401, 500)):
        assert np.array_equal(track.mask(none, span, shape, grow=0.0), boxes_mask(moved, shape, grow=0.0))
    assert not track.mask(none, (501, 600), shape, grow=0.0).any()
    once = DetectionMemory(blocks=1, threshold=0.7, tracked=3)
    once.mask(strong, (0, 100), shape, grow=0.0)
    once.mask(np.array([[40, 20, 49, 29, 0.9]], np.float32), (101, 200), shape, grow=0.0)  # elsewhere
    assert np.array_equal(once.mask(none, (201, 300), shape, grow=0.0)[20:30, 40:50],
                          np.ones((10, 10), bool))  # the second box, seen once: one block
    assert not once.mask(none, (301, 400), shape, grow=0.0).any()
    # no memory: each block alone
    alone = DetectionMemory(blocks=0, threshold=0.7)
    alone.mask(strong, (0, 100), shape)
    assert not alone.mask(none, (101, 200), shape).any()
    with pytest.raises(EvtoolError, match="memory"):
        DetectionMemory(blocks=-1, threshold=0.7)
    with pytest.raises(EvtoolError, match="detect_sure"):
        FilterConfig(mask="detector", variant="reference-code", detect_sure=1.5)
    with pytest.raises(EvtoolError, match="mirror"):
        FilterConfig(mask="detector", variant="reference-code", detect_mirror=-1)


def test_a_stream_masks_a_face_the_detector_misses_in_the_next_block() -> None:
    """BlockStep over a stream: a face found in block 0 and gone from block 1's integrated image
    (no events there) is still masked in block 1 with the memory, not without; a bare volume (no
    span) stands alone."""
    from dataclasses import replace

    from runtime.device.blocks import BlockSpec, BlockStep
    from runtime.device.filter import default_filter

    img, (x0, y0, x1, y1) = _photo_on_canvas("t1-1.png", (100, 40))
    face = np.stack([img - 0.45] * 5).astype(np.float32) * 0.2
    blank = np.zeros_like(face)
    blank[:, 150:170, 10:30] = 0.3  # events elsewhere, nothing on the face
    centre = ((y0 + y1) // 2, (x0 + x1) // 2)
    for blocks, masked in ((0, False), (2, True)):
        cfg = replace(default_filter(), detect_memory=blocks)
        step = BlockStep(BlockSpec(num_bins=5, unroll=1, sensor_filter=cfg), 240, 180)
        _, m0 = step.from_volume_and_mask(face, (0, 50_000))
        assert m0 is not None and m0[centre]
        _, m1 = step.from_volume_and_mask(blank, (50_001, 100_000))
        assert m1 is not None and bool(m1[centre]) is masked
        _, alone = step.from_volume_and_mask(blank)
        assert alone is not None and not alone[centre]


def test_the_mirrored_border_finds_faces_cut_by_it() -> None:
    """A face photograph 40% outside the left (or right) border: the detector misses nearly
    all; on the image mirrored at its borders it finds most, with sure boxes that cross the
    border."""
    from runtime.device.face_detect import detector_boxes

    plain = mirrored = 0
    for name in sorted(p.name for p in FACES.glob("*.png")):
        face = cv2.imread(str(FACES / name), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255
        face = cv2.resize(face, (60, round(60 * face.shape[0] / face.shape[1])), interpolation=cv2.INTER_AREA)
        canvas = np.full((180, 240), 0.45, np.float32)
        canvas[40:40 + face.shape[0], :36] = face[:, 24:]
        for img, side in ((canvas, "left"), (canvas[:, ::-1], "right")):
            vol = np.stack([img - 0.45] * 10).astype(np.float32) * 0.2
            plain += len(detector_boxes(vol, 16, 0.4)) > 0
            b = detector_boxes(vol, 16, 0.4, mirror=32, sure=0.6)
            if len(b):
                mirrored += 1
                crosses = b[:, 0] < 0 if side == "left" else b[:, 2] > 239
                assert crosses.all() and (b[:, 4] >= 0.6).all()
    assert plain <= 2 and mirrored >= 10, (plain, mirrored)  # of 14
    assert not len(detector_boxes(np.zeros((10, 180, 240), np.float32), 16, 0.4, mirror=32))
