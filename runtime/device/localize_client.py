"""Device side of localization: SIFT on each reconstructed block, keypoints + descriptors (or,
with ``query="lines"``, a random line through each keypoint and the descriptors,
:mod:`runtime.device.query_lines`) to the server's ``localizer`` model, poses back (TUM file +
JSON). The image never leaves the device, but its features do: a point query can be inverted
to an image of the view (``evtool audit query``, docs/privacy.md measures it); a line query
hides the keypoints' positions."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from runtime.device.client import KServeClient
from runtime.device.query_lines import QUERIES, line_query
from runtime.device.reconstructor import BlockImage
from runtime.errors import EvtoolError
from runtime.features import extract_sift
from runtime.geometry import invert_pose, qvec_wxyz_to_rotmat, rotmat_to_quat
from runtime.localize_protocol import LOCALIZER_MODEL, LocalizeStatus

QUERY_UNROLL = 2
"""Windows per localization query the network reconstructs (a block from fresh state, the
paper's protocol). Two windows localize within 0.02 of ten (bench/query.py, held-out scenes:
room 0.97 vs 0.95 of 65 queries, fast 0.98 vs 1.00 of 165) at a fifth of the compute on both
sides. With the sensor filter on, the filter still runs over the bundle's whole block (its
temporal median needs the length: faces at 0.80 of their unfiltered sharpness when it sees only
the query's 2 windows, 0.59 with 10) and the network reconstructs the block's last 2 windows
(0.50; ``bench/filtered_query.py``). A map's reference blocks keep their ten windows."""


def query_windows(manifest: dict[str, Any], filtered: bool = False, unroll: int | None = None
                  ) -> tuple[int, int | None]:
    """(windows per query block, windows of it the network reconstructs; None: all) for a
    device bundle: the bundle's ``query.unroll`` without the filter; with it, the bundle's block
    for the filter and its query windows for the network; ``unroll`` (the user's) overrides
    both. Bundles exported before ``query.unroll`` existed query their whole block."""
    if unroll is not None:
        return unroll, None
    block = int(manifest["unroll"])
    saved = (manifest.get("query") or {}).get("unroll")
    if not saved:
        return block, None
    if filtered:
        return block, min(int(saved), block)
    return int(saved), None


def localize_stream(images: Iterable[BlockImage], client: KServeClient, model: str = LOCALIZER_MODEL,
                    *, exclude_filtered: bool = False, query: str = "points"
                    ) -> Iterator[dict[str, Any]]:
    """Per block: SIFT on the device, the pose from the server. ``exclude_filtered`` keeps the
    features out of the sensor filter's blend mask (docs/notebook/privacy-sensor.md: it leaves too few
    on textured scenes, so it is off by default). ``query``: ``points`` or ``lines``."""
    if query not in QUERIES:
        raise EvtoolError(f"unknown query {query!r} (expected one of {', '.join(QUERIES)})")
    for b in images:
        kp, desc = extract_sift(b.image, exclude=b.filtered if exclude_filtered else None)
        row: dict[str, Any] = {"block": b.index, "t_us": b.t_end_us, "num_keypoints": len(kp)}
        if len(kp) < 4:
            row.update(status=LocalizeStatus.NO_FEATURES.message)
            yield row
            continue
        if query == "lines":
            lines, ldesc = line_query(kp, desc)  # fresh random lines from the OS, per query
            out, params = client.infer(model, {"lines": lines, "descriptors": ldesc})
        else:
            out, params = client.infer(model, {"keypoints": kp.astype(np.float32), "descriptors": desc})
        status = LocalizeStatus(int(out["status"][0]))
        row.update(status=status.message, inliers=int(out["inliers"][0]))
        if "frame" in params:  # the map's frame: "metric" or "arbitrary" (COLMAP's scale)
            row["frame"] = params["frame"]
        if status == LocalizeStatus.OK:
            row.update(qvec_cam_from_world=out["qvec"].tolist(),
                       tvec_cam_from_world=out["tvec"].tolist())
        yield row


POSES_KIND = "poses"  # the kind in a poses folder's output marker (runtime.outputs)


def write_poses(rows: list[dict[str, Any]], out: str | Path, *,
                inputs: list[Path] | tuple[Path, ...] = ()) -> None:
    """``poses.txt``: TUM ``t tx ty tz qx qy qz qw`` (world_from_cam, map frame) for the
    localized blocks; ``poses.json``: every block with its status. ``out`` is replaced when it
    is an earlier poses folder of evtool's, else it must be empty (and never one of ``inputs``
    or a folder holding one)."""
    from runtime.outputs import replace_on_success

    with replace_on_success(out, POSES_KIND, command="evtool client localize", what="poses folder",
                            inputs=inputs) as tmp:
        _write_poses(rows, tmp)


def _write_poses(rows: list[dict[str, Any]], out: Path) -> None:
    lines = []
    for r in rows:
        if r["status"] != "ok":
            continue
        r_cw = qvec_wxyz_to_rotmat(np.asarray(r["qvec_cam_from_world"]))
        r_wc, c = invert_pose(r_cw, np.asarray(r["tvec_cam_from_world"]))
        q = rotmat_to_quat(r_wc)
        lines.append(f"{r['t_us'] / 1e6:.6f} " + " ".join(f"{v:.6f}" for v in [*c, *q]))
    (out / "poses.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
    (out / "poses.json").write_text(json.dumps(rows, indent=2))
