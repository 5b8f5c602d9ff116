"""The demo's report (``report.json``) as types: :mod:`toolkit.demo` builds a :class:`DemoReport`,
:mod:`toolkit.report` renders one read back with :meth:`DemoReport.load`, and their test builds
its own from the same classes, so a field renamed on one side fails on the other."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path

from toolkit.audit.results import ImageScores as Scores  # the three scores, one home (the audits')
from toolkit.records import from_json, to_json

LogValue = float | int | str | bool | None


@dataclass(frozen=True)
class Meta:
    """When and from what: the UTC date, evtool's version, the git commit."""

    date: str
    version: str
    commit: str


@dataclass(frozen=True)
class Simulate:
    room: str  # the scene directories
    people: str
    seconds: float = 0.0


@dataclass(frozen=True)
class Quality:
    ssim: float
    mae: float


@dataclass(frozen=True)
class ReconstructionQuality:
    """The public base against the frames, next to the classical integrations."""

    blocks: int
    network: Quality
    direct_integration: Quality
    leaky_integration: Quality | None = None
    seconds: float = 0.0

    def methods(self) -> list[tuple[str, Quality]]:
        return [(f.name, q) for f in fields(self) if isinstance(q := getattr(self, f.name), Quality)]


@dataclass(frozen=True)
class SplitInference:
    """Front and rear here, the middle in `evtool serve`, against torch."""

    blocks: int
    windows: int
    max_abs_diff_vs_torch: float
    bytes_up: int
    bytes_down: int
    images: str = ""
    seconds: float = 0.0


@dataclass(frozen=True)
class LinesQuery:
    num_localized: int
    accuracy: float | None
    t_err_median_m: float | None = None
    r_err_median_deg: float | None = None
    server_s_median: float | None = None


@dataclass(frozen=True)
class Localization:
    num_reference: int
    num_registered: int
    num_queries: int
    num_localized: int
    accuracy: float | None
    num_points3D: int = 0
    t_err_median_m: float | None = None
    r_err_median_deg: float | None = None
    map_t_err_median_m: float | None = None
    map_r_err_median_deg: float | None = None
    server_s_median: float | None = None
    lines_query: LinesQuery | None = None
    seconds: float = 0.0


@dataclass(frozen=True)
class SensorFilter:
    """The default filter on real face photographs in the simulator's room."""

    filter: str
    face_sharpness_ratio: float
    ssim_faces: float
    ssim_background: float
    ms_per_block: float
    face_blocks: int = 0
    first_block_ms: float = 0.0
    figures: str = ""
    seconds: float = 0.0


@dataclass(frozen=True)
class NetworkProtection:
    """The demo's own short retrain (the mechanics), its bundles and the secrets scan."""

    epochs: int
    last_epoch: dict[str, LogValue]  # the retrain log's last row (toolkit/train/retrain.py)
    server_bundle_holds_device_secrets: bool
    device_bundle: str = ""
    server_bundle: str = ""
    seconds: float = 0.0


@dataclass(frozen=True)
class Attack(Scores):
    """An attack's output scored as the others, and the audit's verdict on it."""

    recovers_view: bool
    cut: str = ""  # the weight swap's strongest cut
    decoder: str = ""  # the reverse-engineering attacker's best decoder


@dataclass(frozen=True)
class ShippedProtection:
    """The shipped private run of the demo room and its audit's attackers (``skipped``: why not)."""

    skipped: str | None = None
    run: str = ""
    same_room_as_trained: bool = True
    held_out_blocks: int = 0
    constant_image: Scores | None = None
    legitimate: Scores | None = None
    weight_swap: Attack | None = None
    reverse_engineering: Attack | None = None
    views: str = ""
    seconds: float = 0.0


@dataclass(frozen=True)
class RealRecording:
    file: str
    what: str
    blocks: int
    image: str
    face_sharpness_ratio: float | None = None
    rest_sharpness_ratio: float | None = None


@dataclass(frozen=True)
class RealRecordings:
    recordings: list[RealRecording] = field(default_factory=list)
    skipped: str | None = None
    seconds: float = 0.0


@dataclass(frozen=True)
class DemoReport:
    meta: Meta
    simulate: Simulate
    reconstruction_quality: ReconstructionQuality | None = None
    split_inference: SplitInference | None = None
    localization: Localization | None = None
    sensor_filter: SensorFilter | None = None
    network_protection: NetworkProtection | None = None
    shipped_protection: ShippedProtection | None = None
    real_recordings: RealRecordings | None = None

    def steps(self) -> list[tuple[str, float]]:
        """Each step that ran and its seconds, in order."""
        return [(f.name, float(s.seconds)) for f in fields(self)
                if (s := getattr(self, f.name)) is not None and hasattr(s, "seconds")]

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(to_json(self), indent=2))

    @classmethod
    def load(cls, path: Path) -> DemoReport:
        return from_json(cls, json.loads(path.read_text()), str(path))
