"""The sensor audit's results as types, light to import (no torch, no dlib): what
``evtool audit sensor`` returns and writes (``audit_sensor.json``, ``--json``), and what the
command line, the demo and the benches read. A row's JSON has only the columns it measured (a
row without localization has no ``accuracy`` key), as the audit always wrote it."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.device.filter.config import FilterConfig
from toolkit.eval.results import MapSummary
from toolkit.records import from_json, to_json


@dataclass(frozen=True)
class IdentityScores:
    """A face recogniser's verdicts over face boxes (:mod:`toolkit.audit.identity`): the share
    within the same-person distance of the unfiltered face and the median distance, and with a
    gallery the share re-identified against its photographs, filtered and unfiltered. ``faces``
    0: no face box, no shares."""

    faces: int
    same_share: float | None = None
    distance_median: float | None = None
    reid_share: float | None = None
    reid_share_unfiltered: float | None = None

    def text(self) -> str:
        """'S% of N (d D)' [and '; re-id R% (unfilt. U%)']; '-' without faces."""
        if not self.faces or self.same_share is None or self.distance_median is None:
            return "-"
        out = f"{100 * self.same_share:.0f}% of {self.faces} (d {self.distance_median:.2f})"
        if self.reid_share is not None and self.reid_share_unfiltered is not None:
            out += f"; re-id {100 * self.reid_share:.0f}% (unfilt. {100 * self.reid_share_unfiltered:.0f}%)"
        return out


@dataclass(frozen=True)
class StrangerBaseline:
    """Pairs of photographs of different people that the recogniser calls the same."""

    pairs: int
    same_share: float
    distance_median: float
    people: int


@dataclass(frozen=True)
class Gallery:
    folder: str
    photos: int


@dataclass(frozen=True)
class IdentitySettings:
    """The recogniser the rows' identity scores come from, and its two floors: strangers
    (different people called the same) and the unfiltered faces filled flat."""

    recogniser: str
    same_person_below: float
    strangers: StrangerBaseline
    faceless: IdentityScores
    gallery: Gallery | None = None


@dataclass(frozen=True)
class SensorRow:
    """One filter variant's row: face scores (means over the blocks with a face; absent without
    one), what the filter changed in every block, and localization with the filtered queries
    (absent when the audit does not localize)."""

    variant: str
    filter: FilterConfig | None  # None: the unfiltered reference row
    sharp_face_unfiltered: float | None = None
    sharp_face_filtered: float | None = None
    sharp_bg_unfiltered: float | None = None
    sharp_bg_filtered: float | None = None
    psnr_face: float | None = None
    psnr_bg: float | None = None
    ssim_face: float | None = None
    ssim_bg: float | None = None
    mae_face: float | None = None
    mae_bg: float | None = None
    sharp_det_unfiltered: float | None = None
    sharp_det_filtered: float | None = None
    faces_detected: float | None = None  # dlib's detections in the filtered blocks, summed
    faces_detected_on_mask: float | None = None
    detection_sharpness_ratio: float | None = None
    face_blocks: int = 0
    sharpness_ratio: float | None = None
    bg_sharpness_ratio: float | None = None
    ssim_gap: float | None = None
    identity: IdentityScores | None = None
    ssim_image: float = 1.0  # the whole image against the unfiltered, every block
    mask_cover: float = 0.0  # the share of the image the filter acted on, every block
    mask_face_cover: float | None = None
    mask_bg_cover: float | None = None
    num_queries: int | None = None
    num_localized: int | None = None
    t_err_median_m: float | None = None
    r_err_median_deg: float | None = None
    accuracy: float | None = None
    blend_mask_coverage: float | None = None
    accuracy_features_outside_mask: float | None = None

    def cells(self) -> list[str]:
        """This row of :data:`ROW_HEADER`."""
        loc = (f"{self.accuracy:.2f} ({self.num_localized}/{self.num_queries})"
               if self.accuracy is not None else "-")
        errs = (f"{self.t_err_median_m:.3f} / {self.r_err_median_deg:.2f}"
                if self.t_err_median_m is not None and self.r_err_median_deg is not None else "-")
        if self.face_blocks:
            faces = [f"{self.sharpness_ratio:.2f}", f"{self.ssim_face:.2f} / {self.ssim_bg:.2f}",
                     f"{self.psnr_face:.1f} / {self.psnr_bg:.1f}"]
        else:
            faces = ["-", "-", "-"]
        if self.faces_detected is not None:
            ratio = self.detection_sharpness_ratio
            faces.append(f"{self.faces_detected:.0f} ({self.faces_detected_on_mask or 0:.0f}), "
                         f"{float('nan') if ratio is None else ratio:.2f}")
        elif self.face_blocks:  # faces to detect, and no detector installed
            faces.append("- (pip install '.[audit]')")
        else:
            faces.append("-")
        faces.append(self.identity.text() if self.identity is not None else "-")
        return [self.variant, loc, errs, *faces]


ROW_HEADER = ("variant", "accuracy (localized)", "t / R error", "face sharpness filt/unfilt",
              "SSIM face / bg", "PSNR face / bg", "faces detected (on a face), sharpness",
              "same person as unfiltered (median distance)")


@dataclass(frozen=True)
class SensorAuditResult:
    """``evtool audit sensor``'s result: the settings it ran with, the map its localization
    used, and one row per variant (the first is the reference its measures compare against)."""

    scene: str
    map_scene: str | None
    labels: str | None
    unroll: int
    window_events: int | None
    blocks: int
    face_blocks: int
    min_face_pixels: int
    face_detector: str | None
    identity: IdentitySettings | None
    map: MapSummary | None
    rows: list[SensorRow] = field(default_factory=list)
    seconds: float = 0.0

    def to_json(self) -> Any:
        return to_json(self, omit_none=True)

    @classmethod
    def from_json(cls, data: Any, where: str = "") -> SensorAuditResult:
        return from_json(cls, data, where)

    @classmethod
    def read(cls, path: str | Path) -> SensorAuditResult:
        """A result the audit wrote (``audit_sensor.json`` or ``--json``)."""
        import json

        from runtime.errors import EvtoolError
        from toolkit.records import RecordError

        path = Path(path)
        try:
            return cls.from_json(json.loads(path.read_text()), path.name)
        except (OSError, ValueError) as e:
            reason = str(e) if isinstance(e, RecordError) else f"not a sensor audit's JSON ({e})"
            raise EvtoolError(f"{path}: {reason}") from None

    def row(self, variant: str) -> SensorRow:
        """The row of the variant labelled ``variant``."""
        for r in self.rows:
            if r.variant == variant:
                return r
        raise KeyError(variant)

    def table(self) -> list[list[str]]:
        """Every row as :data:`ROW_HEADER`'s cells, for printing."""
        return [r.cells() for r in self.rows]

    def identity_text(self) -> str | None:
        """The recogniser's two floors in words (None without identity scores)."""
        ident = self.identity
        if ident is None:
            return None
        s, f = ident.strangers, ident.faceless
        text = (f"identity: dlib's recogniser calls two faces one person below distance "
                f"{ident.same_person_below}; {s.pairs} pairs of different people: "
                f"{100 * s.same_share:.0f}% 'the same' (median {s.distance_median:.2f}), the floor a "
                f"filter cannot go under")
        if f.same_share is not None:
            text += (f"; the unfiltered faces filled flat: {100 * f.same_share:.0f}% still 'the same "
                     f"person' (below that, 'same person' cannot be read)")
        return text
