from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

pytest.importorskip("pycolmap")

from runtime.errors import EvtoolError  # noqa: E402
from runtime.geometry import (  # noqa: E402
    align_sim3_with_rotations,
    invert_pose,
    pose_errors,
    quat_to_rotmat,
    qvec_wxyz_to_rotmat,
    rotation_angle_deg,
    rotmat_to_quat,
    umeyama_sim3,
)
from runtime.server.localizer import mutual_ratio_matches  # noqa: E402
from runtime.server.mapping import vlad  # noqa: E402

if TYPE_CHECKING:
    from toolkit.eval.results import LocalizeResult


def _rand_rot(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return quat_to_rotmat(q / np.linalg.norm(q))


def test_sim3_alignment_recovers_a_known_transform() -> None:
    rng = np.random.default_rng(0)
    r, s, t = _rand_rot(rng), 2.5, np.array([1.0, -2.0, 0.5])
    src = rng.normal(size=(20, 3))
    dst = s * src @ r.T + t
    s2, r2, t2 = umeyama_sim3(src, dst)
    assert abs(s2 - s) < 1e-9 and rotation_angle_deg(r2, r) < 1e-6 and np.allclose(t2, t)
    # cameras on an almost flat arc: the rotation-aware fit still recovers the tilt
    ang = np.linspace(-0.05, 0.05, 30)  # nearly collinear centres
    c_src = np.stack([np.cos(ang), np.sin(ang), 0.001 * rng.normal(size=30)], 1)
    r_src = np.stack([_rand_rot(rng) for _ in range(30)])
    c_dst = s * c_src @ r.T + t + 0.002 * rng.normal(size=(30, 3))
    r_dst = np.einsum("ij,njk->nik", r, r_src)
    s3, r3, t3 = align_sim3_with_rotations(c_src, r_src, c_dst, r_dst)
    assert rotation_angle_deg(r3, r) < 1e-6 and abs(s3 - s) < 0.05
    _, r4, _ = umeyama_sim3(c_src, c_dst)
    assert rotation_angle_deg(r4, r) > 1.0  # positions alone cannot pin the roll about the line


def test_pose_conventions_and_metrics() -> None:
    rng = np.random.default_rng(1)
    r_wc, c = _rand_rot(rng), np.array([1.0, 2.0, 3.0])
    r_cw, t_cw = invert_pose(r_wc, c)
    assert np.allclose(r_cw @ c + t_cw, 0)  # the centre maps to the camera origin
    q = rotmat_to_quat(r_wc)  # (x, y, z, w)
    assert np.allclose(qvec_wxyz_to_rotmat(np.array([q[3], q[0], q[1], q[2]])), r_wc)
    rz = quat_to_rotmat(np.array([0, 0, np.sin(np.radians(5)), np.cos(np.radians(5))]))  # 10°
    te, re = pose_errors(r_wc @ rz, c + [0.03, 0.04, 0], r_wc, c)
    assert abs(te - 0.05) < 1e-12 and abs(re - 10) < 1e-9


def test_mutual_ratio_matches_against_brute_force() -> None:
    rng = np.random.default_rng(2)
    q = rng.integers(0, 255, (60, 128)).astype(np.uint8)
    r = np.concatenate([q[:30] + rng.integers(0, 3, (30, 128)).astype(np.uint8),
                        rng.integers(0, 255, (40, 128)).astype(np.uint8)])
    got = {tuple(x) for x in mutual_ratio_matches(q, r, 0.8)}
    d = np.linalg.norm(q[:, None].astype(float) - r[None].astype(float), axis=2)
    want = set()
    for i in range(len(q)):
        j = int(np.argmin(d[i]))
        second = np.sort(d[i])[1]
        if d[i, j] < 0.8 * second and int(np.argmin(d[:, j])) == i:
            want.add((i, j))
    assert got == want and len(got) >= 25
    g = vlad(q, q[:8].astype(np.float32))
    assert abs(np.linalg.norm(g) - 1) < 1e-6


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from toolkit.simulator import preset_config, simulate_scene

    return simulate_scene(tmp_path_factory.mktemp("loc") / "room",
                          preset_config("room", duration_s=8.0, seed=0), txt=False)


@pytest.fixture(scope="module")
def room_eval(room: Path) -> LocalizeResult:
    """The room's map from its frames and its queries scored (the map: ``room_map``)."""
    from toolkit.eval.localize import evaluate

    return evaluate(room, baseline="intensity", out=room.parent / "eval", max_reference=40)


@pytest.fixture(scope="module")
def room_map(room: Path, room_eval: LocalizeResult) -> Path:
    return room.parent / "eval" / "map"


def test_room_mapped_from_frames_localizes_accurately(room_eval: LocalizeResult) -> None:
    res = room_eval
    assert res.num_registered >= 0.9 * res.num_reference
    assert res.num_queries >= 20
    # not a broken map: at COLMAP's default registration threshold (30 inliers) one map of this
    # scene had its cameras 0.26 m (median) off; bent ones (up to 14 cm max, even at 60) stay
    # within 2.1 cm median (runtime/server/mapping.py)
    assert res.map_t_err_median_m < 0.05, res
    assert res.accuracy >= 0.9, res
    assert res.t_err_median_m < 0.1 and res.r_err_median_deg < 3.0


def test_the_query_audit_scores_its_attacks_on_a_real_map(room: Path, room_map: Path, tmp_path: Path) -> None:
    """``evtool audit query``'s step end to end on the room's map: every attack trained (a few
    steps) and scored on its held-out queries against the device's images, the references, the
    verdicts judged against the constant image, the JSON read back, and the figure's tiles."""
    from toolkit.audit.network import image_scores
    from toolkit.audit.query import HeldOut, audit_query, constant_reference, figure
    from toolkit.audit.results import QueryAuditResult
    from toolkit.eval.reference_map import Images, frame_images

    def unit(x: Images, step: int = 1) -> Images:  # images in [0, 1], as the device's reconstructions
        return Images(x.names[::step], x.times_us[::step],
                      [i.astype(np.float32) / 255 for i in x.images[::step]])

    frames = frame_images(room, 0.7)
    ref, few = unit(frames[0]), unit(frames[1], 6)
    res, outs = audit_query(ref.images[::4], [HeldOut(room_map, ref, few)], steps=2, seed=1)
    assert res.queries == len(few.images) >= 3 and res.train_images == len(ref.images[::4])
    assert set(res.attacks) == {"points", "lines", "lines+pose"}
    assert set(res.reference) == {"retrieved map image", "constant image", "map at the solved pose"}
    assert res.reference["constant image"] == constant_reference(few.images)
    # every reference and attack score is its images against the device's: the retrieved map
    # image is one of the map's reference images, the device's images are the queries
    assert all(any(r is m for m in ref.images) for r in outs["retrieved map image"])
    assert all(a is b for a, b in zip(outs["device image"], few.images, strict=True))
    assert res.reference["retrieved map image"] == image_scores(outs["retrieved map image"], few.images)
    assert res.attacks["lines"].mae == image_scores(outs["lines"], few.images).mae
    assert 0 < res.pinned_share_median <= 1  # the solved poses pin some of each line query down
    # the verdicts follow the rules against the constant image (two steps of training: most
    # likely "not validated", which the verdict then says with its reason)
    const, pts = res.reference["constant image"], res.attacks["points"]
    assert res.verdicts["points"].startswith("validated") is (pts.corr >= 0.5 and pts.mae < const.mae)
    for name in ("lines", "lines+pose"):
        a = res.attacks[name]
        assert res.verdicts[name].startswith("holds") is (a.corr <= 0.2 and a.mae >= const.mae)
    path = tmp_path / "audit.json"
    path.write_text(json.dumps(res.to_json()))
    assert QueryAuditResult.read(path) == res
    assert [r[0] for r in res.table()] == [*res.attacks, *res.reference]
    tiles = figure(res, outs, rows=2)
    h, w = few.images[0].shape
    assert tiles.shape == (2 * (h + 4), 6 * (w + 4))  # device, 3 attacks, map at pose, retrieved


def test_line_queries_localize_nearly_as_points_do(room: Path, room_map: Path) -> None:
    """The same map and query frames, keypoints vs a random line through each."""
    from runtime.server.mapping import MapInfo
    from toolkit.eval.localize import AlignedMap, align_map, score_queries
    from toolkit.eval.reference_map import frame_images

    ref, qry = frame_images(room, 0.7)
    mdir = room_map
    amap = AlignedMap(mdir, MapInfo.read(mdir), *align_map(mdir, ref, room))
    pts = score_queries(amap, room, qry, "points")
    lines = score_queries(amap, room, qry, "lines")
    assert lines["num_queries"] == pts["num_queries"] >= 20
    assert lines["accuracy"] >= pts["accuracy"] - 0.15, (lines["accuracy"], pts["accuracy"])  # bench: 0.05
    assert lines["t_err_median_m"] < 0.1 and lines["r_err_median_deg"] < 3.0
    assert lines["server_s_median"] < 0.5  # bench/query_privacy.py times it properly


def test_fragmented_map_is_retried_and_keeps_the_largest_model(room: Path, tmp_path: Path
                                                               ) -> None:
    import yaml

    from runtime.io.scene import load_scene
    from runtime.server.mapping import build_map

    sc = load_scene(room)
    # mirrored frames cannot match the originals (SIFT is not mirror-invariant), so no model
    # holds all 20 images
    plain = [(f"a{i:03d}.png", sc.frame(i)) for i in range(0, 36, 3)]
    mirrored = [(f"b{i:03d}.png", np.ascontiguousarray(sc.frame(i)[:, ::-1]))
                for i in range(60, 84, 3)]
    info = build_map(plain + mirrored, sc.k, tmp_path / "map", matcher="exhaustive",
                     mapping_retries=1)
    meta = yaml.safe_load((tmp_path / "map" / "map.yaml").read_text())
    assert meta["mapping_attempts"] == 2  # never all 20 images: retried once
    assert 5 <= info.num_registered <= len(plain)
    assert all(n.startswith("a") for n in info.registered) or all(
        n.startswith("b") for n in info.registered)


def test_too_strict_a_registration_threshold_falls_back_to_colmaps(room: Path, tmp_path: Path
                                                                   ) -> None:
    import yaml

    from runtime.io.scene import load_scene
    from runtime.server.mapping import COLMAP_MIN_INLIERS, build_map

    sc = load_scene(room)
    frames = [(f"a{i:03d}.png", sc.frame(i)) for i in range(0, 36, 3)]
    # no image can register on 10**6 inliers beyond the initial pair: the first attempt finds
    # no model of 5 images, the retry at COLMAP's threshold registers them all
    info = build_map(frames, sc.k, tmp_path / "map", matcher="exhaustive", min_inliers=10**6,
                     mapping_retries=1)
    meta = yaml.safe_load((tmp_path / "map" / "map.yaml").read_text())
    assert meta["mapping_attempts"] == 2 and meta["min_inliers"] == COLMAP_MIN_INLIERS
    assert info.num_registered == len(frames)


def test_localizer_served_over_http(room: Path, room_map: Path, tmp_path: Path) -> None:
    pytest.importorskip("torch")
    import shutil

    from export.bundle import ExportSettings, export_bundles
    from runtime.device.client import KServeClient, ServerError
    from runtime.device.localize_client import localize_stream, write_poses
    from runtime.device.reconstructor import BlockImage
    from runtime.io.scene import load_scene
    from runtime.server.localizer import Localizer
    from tests.test_serve import TOKEN, _free_port, _start
    from toolkit.models.e2vid import PRESETS, E2VIDRecurrent

    _, srv = export_bundles(E2VIDRecurrent(PRESETS["tiny"]), tmp_path / "dev", tmp_path / "srv",
                            ExportSettings(width=240, height=180))
    shutil.copytree(room_map, srv / "map")
    port = _free_port()
    proc = _start(srv, port)
    try:
        sc = load_scene(room)
        frames = [BlockImage(i, int(t), int(t), sc.frame(i).astype(np.float32) / 255)
                  for i, t in enumerate(sc.frame_times_us) if i % 10 == 5][:6]
        with KServeClient(f"http://127.0.0.1:{port}", TOKEN) as client:
            rows = list(localize_stream(frames, client))
            assert sum(r["status"] == "ok" for r in rows) >= 5
            local = Localizer(srv / "map")
            from runtime.features import extract_sift

            ref = local.localize(*extract_sift(frames[0].image))
            assert np.allclose(rows[0]["qvec_cam_from_world"], ref.qvec)
            write_poses(rows, tmp_path / "poses")
            assert len((tmp_path / "poses/poses.txt").read_text().splitlines()) == sum(
                r["status"] == "ok" for r in rows)
            with pytest.raises(ServerError) as e:
                client.infer("localizer", {"keypoints": np.zeros((5, 2), np.float64),
                                           "descriptors": np.zeros((5, 128), np.uint8)})
            assert e.value.status == 400
            out, _ = client.infer("localizer", {"keypoints": np.zeros((2, 2), np.float32),
                                                "descriptors": np.zeros((2, 128), np.uint8)})
            assert int(out["status"][0]) == 1  # not localizable: a status, not an error
            # line queries: the same frames, no keypoint position on the wire (issue 43)
            line_rows = list(localize_stream(frames, client, query="lines"))  # fresh random lines
            assert sum(r["status"] == "ok" for r in line_rows) >= 4
            both = [(a, b) for a, b in zip(rows, line_rows, strict=True)
                    if a["status"] == b["status"] == "ok"]
            for a, b in both:  # about the same pose (lines constrain it less: up to ~0.1 here)
                angle = rotation_angle_deg(qvec_wxyz_to_rotmat(np.asarray(a["qvec_cam_from_world"])),
                                           qvec_wxyz_to_rotmat(np.asarray(b["qvec_cam_from_world"])))
                assert float(angle) < 5.0
            gaps = [np.linalg.norm(np.subtract(a["tvec_cam_from_world"], b["tvec_cam_from_world"]))
                    for a, b in both]
            assert float(np.median(gaps)) < 0.1, gaps
            with pytest.raises(ServerError) as e:  # lines must have unit normals
                client.infer("localizer", {"lines": np.ones((20, 3), np.float32),
                                           "descriptors": np.zeros((20, 128), np.uint8)})
            assert e.value.status == 400 and "a^2 + b^2" in e.value.message
    finally:
        proc.terminate()
        proc.wait(10)


def test_degenerate_queries_are_refused_not_answered(room: Path, room_map: Path) -> None:
    """Queries that fit a camera at infinity (every keypoint on one pixel, one line
    repeated, every line parallel) and lines far outside the image get a status or a 400,
    never "ok" with t ~ 1e15 nor a 500; a real frame still localizes."""
    from runtime.features import extract_sift
    from runtime.io.scene import load_scene
    from runtime.kserve import ProtocolError
    from runtime.localize_protocol import LocalizeStatus
    from runtime.server.localizer import LocalizerModel

    model = LocalizerModel(room_map)
    loc = model.localizer
    sc = load_scene(room)
    kp, desc = extract_sift(sc.frame(len(sc.frame_times_us) - 5).astype(np.float32) / 255)
    real = loc.localize(kp, desc)
    assert real.ok, real.message  # the check can fail
    one_pixel = loc.localize(np.tile(kp[:1], (len(kp), 1)), desc)
    assert not one_pixel.ok and np.allclose(one_pixel.tvec, 0), (one_pixel.message, one_pixel.tvec)
    rng = np.random.default_rng(0)
    ang = rng.uniform(0, np.pi, len(kp))
    normals = np.stack([np.cos(ang), np.sin(ang)], 1)
    lines = np.column_stack([normals, -(normals * kp).sum(1)]).astype(np.float32)
    assert loc.localize_lines(lines, desc).ok  # the real frame's lines
    same = np.tile(lines[:1], (len(kp), 1))
    parallel = np.column_stack([np.tile(normals[:1], (len(kp), 1)), -(normals[:1] * kp).sum(1)]
                               ).astype(np.float32)
    for q in (same, parallel):
        r = loc.localize_lines(q, desc)
        assert not r.ok and r.status in (LocalizeStatus.IMPLAUSIBLE_POSE, LocalizeStatus.PNP_FAILED,
                                         LocalizeStatus.TOO_FEW_MATCHES), (r.message, r.tvec)
    for c in (1e20, 3e38, -3e38):
        far = lines.copy()
        far[:, 2] = c
        with pytest.raises(ProtocolError, match="pass through"):
            model.infer({"lines": far, "descriptors": desc}, {}, "t")
    with pytest.raises(ProtocolError, match="far outside"):
        model.infer({"keypoints": kp * 1e6, "descriptors": desc}, {}, "t")


@pytest.mark.parametrize("tamper", ["index", "global", "nan", "names", "offsets", "yaml"])
def test_a_corrupt_map_is_refused_at_load(room_map: Path, tmp_path: Path, tamper: str) -> None:
    import shutil

    import yaml

    from runtime.server.localizer import Localizer

    mdir = tmp_path / "map"
    shutil.copytree(room_map, mdir)
    Localizer(mdir)  # the untouched copy loads
    with np.load(mdir / "localizer.npz") as z:
        data = {k: z[k] for k in z.files}
    if tamper == "index":
        data["point3D_index"][3] = len(data["points3D"]) + 7
    elif tamper == "global":
        data["global_descriptors"] = data["global_descriptors"][:, :100]
    elif tamper == "nan":
        data["points3D"][0, 1] = np.nan
    elif tamper == "names":
        data["names"] = data["names"][:-2]
    elif tamper == "offsets":
        data["offsets"][1] = data["offsets"][-1] + 5
    else:
        meta = yaml.safe_load((mdir / "map.yaml").read_text())
        meta["width"] = -3
        (mdir / "map.yaml").write_text(yaml.safe_dump(meta))
    np.savez(mdir / "localizer.npz", **data)
    with pytest.raises(EvtoolError, match="not a readable map"):
        Localizer(mdir)
