"""The identity audit: dlib's face recogniser (the ``audit`` extra) knows a face photograph
through mild degradation, not through a flat fill, and calls different people different; the
sensor audit reports who the filtered faces still are."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.errors import EvtoolError
from toolkit.audit import identity as idt
from toolkit.audit.results import IdentityScores

pytestmark = pytest.mark.skipif(idt.weights_folder() is None,
                                reason="the audit extra (dlib, face-recognition-models)")


@pytest.fixture(scope="module")
def rec() -> idt.Recogniser:
    return idt.Recogniser.load()


def _room_with(photo: np.ndarray, at: tuple[int, int], shape: tuple[int, int] = (180, 240)) -> np.ndarray:
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 3)
    y, x = at
    h, w = photo.shape
    img[y:y + h, x:x + w] = photo.astype(np.float32) / 255
    return img


def test_strangers_are_strangers_and_a_face_stays_itself(rec: idt.Recogniser) -> None:
    base = idt.stranger_baseline(rec)
    assert base.people == 7 and base.pairs == 21
    assert base.same_share <= 0.1 and base.distance_median > idt.SAME_PERSON
    photos = idt.load_photos(idt.STRANGERS)
    me = rec.describe_photo(photos[0])
    small = cv2.resize(cv2.resize(photos[0], (32, 42), interpolation=cv2.INTER_AREA), (96, 126))
    assert idt.distance(me, rec.describe_photo(small)) < idt.SAME_PERSON  # a 32 px face is still me
    flat = np.full_like(photos[0], int(photos[0].mean()))
    assert idt.distance(me, rec.describe_photo(flat)) > idt.SAME_PERSON


def test_identity_scores_tell_a_kept_face_from_a_removed_one(rec: idt.Recogniser) -> None:
    photos = idt.load_photos(idt.STRANGERS)
    face = cv2.resize(photos[6], (48, 63), interpolation=cv2.INTER_AREA)
    img = _room_with(face, (40, 90))
    mask = np.zeros(img.shape, bool)
    mask[40:103, 90:138] = True
    mask[5:8, 5:8] = True  # a speck: no face
    boxes = [idt.face_boxes(mask, 150)]
    assert boxes == [[(90, 40, 138, 103)]]
    removed = img.copy()
    removed[mask] = img[mask].mean()
    plain = idt.describe_faces(rec, [img], boxes)
    gallery = [rec.describe_photo(photos[6])]
    kept = idt.identity_scores(plain, idt.describe_faces(rec, [img], boxes), gallery)
    gone = idt.identity_scores(plain, idt.describe_faces(rec, [removed], boxes), gallery)
    assert kept == IdentityScores(faces=1, same_share=1.0, distance_median=0.0, reid_share=1.0,
                                  reid_share_unfiltered=1.0)
    assert gone.same_share == 0.0 and gone.reid_share == 0.0 and gone.reid_share_unfiltered == 1.0
    assert idt.identity_scores([[]], [[]]) == IdentityScores(faces=0)
    floor = idt.faceless_floor(rec, [img], boxes, plain)
    assert floor.faces == 1 and floor.same_share == 0.0  # a sharp face: its flat box is no one


def test_a_bad_gallery_is_refused(tmp_path: Path) -> None:
    with pytest.raises(EvtoolError, match="not a folder"):
        idt.load_photos(tmp_path / "none")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(EvtoolError, match="no PNG"):
        idt.load_photos(tmp_path)


def test_the_sensor_audit_reports_identity(tmp_path: Path) -> None:
    """A short scene with real face photographs: the unfiltered row is the person by
    construction; every row carries the recogniser's scores and the stranger floor."""
    from toolkit.audit.sensor import SensorAuditConfig, Variant, run
    from toolkit.models.checkpoint import SHIPPED_BASE, load_checkpoint
    from toolkit.simulator import preset_config, simulate_scene

    scene = simulate_scene(tmp_path / "p", preset_config("people-real", duration_s=1.0, seed=9511),
                           txt=False)
    model, _ = load_checkpoint(SHIPPED_BASE)
    from runtime.device.filter import FilterConfig

    every_pixel = Variant("no-blend", FilterConfig.for_variant("no-blend"))  # acts on every face
    cfg = SensorAuditConfig(variants=(Variant("no filter", None), every_pixel), localize=False,
                            unroll=2, max_blocks=6, gallery=idt.STRANGERS)
    res = run(scene, model, cfg, work=tmp_path / "w")
    ident = res.identity
    assert ident is not None and ident.gallery is not None
    assert ident.strangers.pairs == 21 and ident.gallery.photos == 7
    assert ident.faceless.faces > 0 and 0 <= (ident.faceless.same_share or 0) <= 1
    plain, filt = (r.identity for r in res.rows)
    assert plain is not None and filt is not None
    assert plain.faces == filt.faces > 0
    assert plain.same_share == 1.0 and plain.distance_median == 0.0
    assert plain.reid_share == plain.reid_share_unfiltered
    assert (filt.distance_median or 0) > 0.05  # the filter changed the faces the recogniser sees
