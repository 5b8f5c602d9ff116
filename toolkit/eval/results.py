"""The evaluation steps' results as types, light to import (no torch, no COLMAP): what
``evtool eval localize`` writes (``result.json``) and what the report and the command line read."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from toolkit.records import Record


@dataclass(frozen=True)
class QueryScore:
    """One query: the localizer's status, its errors after the Sim3 (inf when it failed), the
    estimated and true camera centres in the ground truth's frame."""

    name: str
    t_us: int
    status: str
    inliers: int
    server_s: float
    t_err_m: float
    r_err_deg: float
    center_gt: list[float]
    center_est: list[float] | None = None


@dataclass(frozen=True)
class QueriesSummary:
    """One query kind's summary (failed queries count as misses)."""

    scene: str
    num_queries: int
    num_localized: int
    t_err_median_m: float
    r_err_median_deg: float
    accuracy: float
    query: str
    server_s_median: float


@dataclass(frozen=True)
class MapSummary:
    """A map built from reference images, aligned to the ground truth by a Sim3: how many
    references it registered, and its reference cameras' errors after the Sim3 (how straight
    the map is)."""

    num_reference: int
    num_registered: int
    num_points3D: int
    sim3_scale: float
    sim3_cameras: int
    map_t_err_median_m: float
    map_t_err_max_m: float
    map_r_err_median_deg: float
    map_r_err_max_deg: float
    reference_centers: list[list[float]]


@dataclass(frozen=True)
class LocalizeResult(MapSummary, Record):
    """``evtool eval localize``'s result for one scene (``result.json``): how straight the map
    is (:class:`MapSummary`'s fields, its reference cameras after the Sim3), the queries'
    summary, each query, and the other query kinds scored on the same map."""

    scene: str
    mode: str
    query: str
    num_queries: int
    num_localized: int
    t_err_median_m: float
    r_err_median_deg: float
    accuracy: float
    server_s_median: float
    queries: list[QueryScore]
    points_query: QueriesSummary | None = None
    lines_query: QueriesSummary | None = None
    seconds_images: float = 0.0
    seconds_total: float = 0.0

    def row(self) -> list[str]:
        """The row of ``evtool eval localize``'s table (:data:`ROW_HEADER`)."""
        return [Path(self.scene).name, self.mode, f"{self.t_err_median_m:.3f}",
                f"{self.r_err_median_deg:.2f}", f"{self.accuracy:.2f}", str(self.num_queries),
                f"{self.num_registered}/{self.num_reference}",
                f"{self.map_t_err_median_m:.3f} / {self.map_r_err_median_deg:.2f}"]


ROW_HEADER = ("scene", "mode", "t-err (m)", "R-err (°)", "acc", "queries", "registered/ref",
              "map err (m / °)")
