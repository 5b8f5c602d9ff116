"""Scene layouts with poses: the simulator's ECD layout, and the same recording written as an
MVSEC pair (the HDF5 layout of a downloaded MVSEC sequence) reads back the same."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.errors import EvtoolError
from runtime.geometry import quat_to_rotmat
from runtime.io import read_events
from runtime.io.scene import load_scene

h5py = pytest.importorskip("h5py")


def _as_mvsec(ecd: Path, out: Path) -> Path:
    """Write the ECD scene as MVSEC writes its sequences (times in seconds, 4x4 poses)."""
    sc = load_scene(ecd)
    rec = read_events(ecd)
    ev = rec.events
    out.mkdir()
    with h5py.File(out / "room_data.hdf5", "w") as f:
        f["davis/left/events"] = np.stack([ev["x"], ev["y"], ev["t"] / 1e6, ev["p"]], 1).astype(np.float64)
        f["davis/left/image_raw"] = np.stack([sc.frame(i) for i in range(len(sc.frame_paths))])
        f["davis/left/image_raw_ts"] = sc.frame_times_us / 1e6
    pose = np.tile(np.eye(4), (len(sc.pose_times_us), 1, 1))
    pose[:, :3, :3] = quat_to_rotmat(sc.quats)
    pose[:, :3, 3] = sc.positions
    with h5py.File(out / "room_gt.hdf5", "w") as g:
        g["davis/left/pose"] = pose
        g["davis/left/pose_ts"] = sc.pose_times_us / 1e6
    k = sc.k
    (out / "calib.txt").write_text(f"{k[0, 0]} {k[1, 1]} {k[0, 2]} {k[1, 2]}\n")
    return out


def test_mvsec_pair_reads_like_the_ecd_scene(tmp_path: Path) -> None:
    from toolkit.simulator import preset_config, simulate_scene

    ecd = simulate_scene(tmp_path / "ecd", preset_config("room", duration_s=0.6, width=64, height=48, seed=5),
                         txt=False)
    mvsec = _as_mvsec(ecd, tmp_path / "mvsec")
    a, b = load_scene(ecd), load_scene(mvsec)
    assert (b.width, b.height) == (a.width, a.height) and b.meta["layout"] == "mvsec"
    np.testing.assert_allclose(b.k, a.k)
    np.testing.assert_array_equal(b.frame_times_us, a.frame_times_us)
    np.testing.assert_array_equal(b.frame(3), a.frame(3))
    for t in (a.pose_times_us[0], a.pose_times_us[len(a.pose_times_us) // 2]):
        ra, ca = a.pose_at(t)
        rb, cb = b.pose_at(t)
        np.testing.assert_allclose(rb, ra, atol=1e-9)
        np.testing.assert_allclose(cb, ca)
    np.testing.assert_array_equal(read_events(mvsec, width=64, height=48).events, read_events(ecd).events)
    load_scene(mvsec)  # the frames are extracted once and reused
    assert len(list((mvsec / "mvsec-frames-left").glob("*.png"))) == len(a.frame_paths)
    assert cv2.imread(str(b.frame_paths[0]), 0) is not None
    (mvsec / "calib.txt").unlink()
    with pytest.raises(EvtoolError, match="calib.txt"):
        load_scene(mvsec)
