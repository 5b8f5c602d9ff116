"""``evtool audit sensor``'s settings (:class:`SensorAuditConfig`) and its rows' filters
(:class:`Variant`), light to import: the command line derives its options from the fields."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from runtime.device.filter.config import FilterConfig
from runtime.device.windows import DEFAULT_UNROLL
from runtime.errors import EvtoolError
from toolkit.config import cli_option
from toolkit.eval.protocol import PROTOCOL


@dataclass(frozen=True)
class Variant:
    label: str
    config: FilterConfig | None  # None: no filter (the reference row)
    # acts on the scene's true face masks (union over the block, dilated by the config's
    # mask_dilate) instead of its own mask: the bound a perfect face mask would reach
    true_masks: bool = False


@dataclass(frozen=True)
class SensorAuditConfig:
    """One sensor audit's settings (checked when made). A field with ``cli_option`` metadata is
    also an option of ``evtool audit sensor``; the variants are the command's own choice."""

    variants: tuple[Variant, ...] = ()  # the rows; empty: :func:`default_variants`
    map_scene: Path | None = field(default=None, metadata=cli_option(
        "Map from this recording of the room (e.g. without people)."))
    localize: bool = field(default=True, metadata=cli_option(
        "Score localization with each filter's queries (--no-localize: skip its cost).",
        flag="--localize/--no-localize"))
    fraction: float = PROTOCOL.reference_fraction  # the reference part of the scene
    max_blocks: int | None = None
    # also localize with the device's features kept out of the blend mask
    exclude_check: bool = False
    labels: Path | None = field(default=None, metadata=cli_option(
        "Face boxes of a real recording: lines 'x0 y0 x1 y1' or 't0 t1 x0 y0 x1 y1' (seconds "
        "after the first event); the faces to score instead of a scene's masks."))
    unroll: int = field(default=DEFAULT_UNROLL, metadata=cli_option(
        f"Windows per block ({DEFAULT_UNROLL}; fewer for short recordings).", min=1))
    window_events: int | None = field(default=None, metadata=cli_option(
        "Events per window (default: E2VID's 0.35·W·H).", min=1))
    gallery: Path | None = field(default=None, metadata=cli_option(
        "A folder of photographs of the people in view: how often a recogniser re-identifies "
        "them in the filtered and unfiltered reconstructions."))

    def __post_init__(self) -> None:
        if not 0.0 < self.fraction < 1.0:
            raise EvtoolError(f"the reference fraction must be in (0, 1), got {self.fraction}")
        for name in ("max_blocks", "window_events"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise EvtoolError(f"{name} must be >= 1, got {v}")
        if self.unroll < 1:
            raise EvtoolError(f"unroll must be >= 1 window per block, got {self.unroll}")
        for name in ("map_scene", "labels", "gallery"):  # paths as given, as Paths
            v = getattr(self, name)
            if v is not None and not isinstance(v, Path):
                object.__setattr__(self, name, Path(v))
        object.__setattr__(self, "variants", tuple(self.variants))
