"""The audits' results as types, light to import (no torch, no dlib): what ``evtool audit
sensor`` and ``evtool audit network`` return and write (``audit_sensor.json``,
``audit_network.json``, ``--json``), and what the command line, the demo and the benches read.
A row's JSON has only the columns it measured (a row without localization has no ``accuracy``
key, one without a watermark no ``wrong_key``), as the audits always wrote them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from runtime.device.filter.config import FilterConfig
from toolkit.audit.network_config import AttackConfig
from toolkit.eval.results import MapSummary
from toolkit.records import Record


@dataclass(frozen=True)
class IdentityScores:
    """A face recogniser's verdicts over face boxes (:mod:`toolkit.audit.identity`): the share
    within the same-person distance of the unfiltered face and the median distance, and with a
    gallery the share re-identified against its photographs, filtered and unfiltered. ``faces``
    0: no face box, no shares."""

    omit_none: ClassVar[bool] = True  # a column it did not measure is left out (records.to_json)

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

    omit_none: ClassVar[bool] = True  # a column it did not measure is left out (records.to_json)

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
class SensorAuditResult(Record):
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


# ---- evtool audit network ---------------------------------------------------------------------


@dataclass(frozen=True)
class ImageScores:
    """Images against the public network's output F_Θ(E) on the held-out blocks: mean MAE, SSIM
    and Pearson correlation."""

    mae: float
    ssim: float
    corr: float

    def text(self) -> str:
        """'MAE / corr', as the audit's table shows a cell."""
        return f"{self.mae:.3f} / {self.corr:.2f}"


@dataclass(frozen=True)
class StrongestAttack(ImageScores):
    """An attack's strongest try (the highest correlation): its scores, which try it was (a
    swap's cut, an attacker's seed and decoder) and, for the swap, the mean MAE over its cuts
    (the paper's average)."""

    omit_none: ClassVar[bool] = True  # a column it did not measure is left out (records.to_json)

    best: str = ""
    mean_mae: float | None = None


@dataclass(frozen=True)
class NetworkRow:
    """One network's row: the legitimate output, each attack's strongest try and every try
    (``details``), the legitimate network fed wrong keys (``wrong_key``: no watermark, a fresh
    draw, its own shifted; a grouped middle's wrong group order), and the audit's verdicts."""

    omit_none: ClassVar[bool] = True  # a column it did not measure is left out (records.to_json)

    row: str
    run: str | None  # None: the public base (the vanilla row)
    legitimate: ImageScores
    details: dict[str, ImageScores] = field(default_factory=dict)
    wrong_key: dict[str, ImageScores] | None = None
    inversion: StrongestAttack | None = None
    swap: StrongestAttack | None = None
    reverse: StrongestAttack | None = None
    attacker: str | None = None  # the saved reverse-engineering network (--save-attackers)
    validated: dict[str, bool] = field(default_factory=dict)  # each attack works on the vanilla row
    effective: bool = False
    why_not: list[str] = field(default_factory=list)
    needs_own_watermark: bool | None = None
    needs_own_order: bool | None = None

    def attacks(self) -> dict[str, StrongestAttack]:
        """The attacks that ran, by name."""
        return {a: s for a in ("inversion", "swap", "reverse") if (s := getattr(self, a)) is not None}

    def cells(self) -> list[str]:
        """This row of :data:`NETWORK_HEADER`."""
        def cell(x: ImageScores | None) -> str:
            return "not run" if x is None else x.text()

        fresh = (self.wrong_key or {}).get("fresh")
        return [self.row, cell(self.legitimate), "", "-" if fresh is None else cell(fresh),
                cell(self.inversion), cell(self.swap), cell(self.reverse),
                "yes" if self.effective else "no"]

    def notes(self) -> list[str]:
        """The verdicts in words: why the protection is not effective, and what the wrong keys
        tell."""
        out = [f"{self.row}: {why}" for why in self.why_not]
        keys = self.wrong_key or {}
        if "order" in keys:
            o = keys["order"]
            out.append(f"{self.row}: the private rear reading the groups in a wrong order scores MAE "
                       f"{o.mae:.3f} / corr {o.corr:.2f}: "
                       + ("it needs the device's order" if self.needs_own_order else
                          "it reads the view without the device's order"))
        if "fresh" in keys:
            f, z, m = keys["fresh"], keys["none"], keys["shifted"]
            verdict = ("it needs its own watermark" if self.needs_own_watermark else
                       "it works without its own watermark: the secret adds nothing an attacker "
                       "who knows the recipe lacks")
            out.append(f"{self.row}: the private network fed a fresh watermark draw scores MAE "
                       f"{f.mae:.3f} / corr {f.corr:.2f}, its own shifted {m.mae:.3f} / "
                       f"{m.corr:.2f}, none {z.mae:.3f} / {z.corr:.2f}: {verdict}")
        return out


NETWORK_HEADER = ("row", "legitimate", "", "legit., fresh watermark", "inversion", "swap (best cut)",
                  "reverse eng.", "effective")


@dataclass(frozen=True)
class References:
    constant: ImageScores  # the best constant image: an attacker who learned nothing


@dataclass(frozen=True)
class NetworkAuditResult(Record):
    """``evtool audit network``'s result (``audit_network.json``, ``--json``): the room, the
    base, the split, the attackers' settings, the constant-image reference and one row per
    network (the first the unprotected public base, which validates the attacks)."""

    scene: str
    base: str
    public_scenes: list[str]
    split: list[int]
    held_out_blocks: int
    reference: References
    attack: AttackConfig
    rows: list[NetworkRow] = field(default_factory=list)
    seconds: float = 0.0

    def table(self) -> list[list[str]]:
        """The constant image's row, then every network's (:data:`NETWORK_HEADER`)."""
        c = self.reference.constant
        return [["constant image", "-", c.text(), "-", "-", "-", "-", "-"]] + [r.cells() for r in self.rows]


@dataclass(frozen=True)
class LeakageRow:
    """What a server recovers at one split under one protection (a frontier cell or a network
    audit's row, :func:`toolkit.audit.frontier.leakage_rows`): the legitimate output, the
    strongest attack and its scores, the constant image; with the device's share of the compute
    at that split where a reader adds it."""

    split: tuple[int, int]
    protection: str
    legitimate: ImageScores
    attack: str
    scores: ImageScores
    constant: ImageScores
    device_share: float = float("nan")


# ---- evtool audit query -----------------------------------------------------------------------


@dataclass(frozen=True)
class InversionScores(ImageScores):
    """A feature-inversion attack's images against the device's, and how long it trained."""

    train_s: float = 0.0


@dataclass(frozen=True)
class QueryAuditResult(Record):
    """``evtool audit query``'s result (``--json``): each attack's scores on the held-out queries,
    the references (the constant image, the retrieved map image, the map seen at the solved
    pose), the share of a line query's features its pose pins down, and the verdicts in words."""

    train_images: int
    queries: int
    steps: int
    attacks: dict[str, InversionScores]
    reference: dict[str, ImageScores]
    pinned_share_median: float
    verdicts: dict[str, str]

    def table(self) -> list[list[str]]:
        """One row per attack, then per reference: name, MAE, SSIM, corr, verdict."""
        rows: list[tuple[str, ImageScores]] = [*self.attacks.items(), *self.reference.items()]
        return [[name, f"{s.mae:.3f}", f"{s.ssim:.3f}", f"{s.corr:.2f}", self.verdicts.get(name, "")]
                for name, s in rows]
