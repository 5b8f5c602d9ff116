"""Server side: a COLMAP map from reference images, and what the localizer needs (pycolmap).

``build_map`` writes the images, lets COLMAP create its database entries (one PINHOLE camera
with the known intrinsics), replaces COLMAP's features with the device's OpenCV SIFT features
(so query features from the device match the map's), matches (sequential or exhaustive, with
geometric verification), and runs incremental mapping with the intrinsics held fixed
(``ba_refine_*`` off). The largest model is kept. Outputs in the map directory::

    sparse/          the COLMAP model (cameras, images, points3D)
    localizer.npz    per registered image: keypoints, descriptors, 3D point index per
                     keypoint; the 3D points; the VLAD vocabulary and global descriptors
    map.yaml         intrinsics, counts, settings

Conventions: OpenCV keypoints + 0.5 = COLMAP keypoints (pixel centres).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from runtime.errors import EvtoolError
from runtime.features import extract_sift
from runtime.outputs import replace_on_success
from runtime.progress import progress
from runtime.server.retrieval import vlad, vlad_vocabulary

DEFAULT_MATCHER = "exhaustive"  # with at most DEFAULT_MAX_REFERENCE images (quadratic cost)
DEFAULT_MAX_REFERENCE = 80
# inliers an image needs to register, first try: at COLMAP's own default (30), 5 of 12 maps of
# an 8 s room bent by up to 12 cm (a few frames posed off, the sweep's start following); at 60
# none of 13 did, a later one bent to 14 cm: rarer, not ruled out (docs/localization.md,
# "Registration threshold"; bench/event_maps.py). Maps with fewer features (160x120, 20
# images) leave images out at 60: the retries use COLMAP's.
DEFAULT_MIN_INLIERS = 60
COLMAP_MIN_INLIERS = 30
MAP_KIND = "map"  # the kind in a map's output marker (runtime.outputs): build_map may replace it
FRAME_ARBITRARY = "arbitrary"  # the map's frame and scale are COLMAP's (first views, unit-free)
FRAME_METRIC = "metric"  # scaled to metres (a known distance), orientation still arbitrary


def colmap_logs(log_dir: Path | None) -> None:
    """Where COLMAP's glog lines go: files ``log_dir/colmap.*`` with only errors on stderr, or
    (``None``, the ``--verbose`` choice) everything on stderr as pycolmap does by default."""
    import pycolmap

    logging = pycolmap.logging
    if log_dir is None:
        logging.alsologtostderr = True
        return
    Path(log_dir).mkdir(parents=True, exist_ok=True)
    logging.alsologtostderr = False
    logging.logtostderr = False
    logging.stderrthreshold = 2  # glog ERROR
    logging.set_log_destination(logging.INFO, str(Path(log_dir) / "colmap.INFO."))


@dataclass(frozen=True)
class MapInfo:
    root: Path
    num_images: int
    num_registered: int
    num_points3D: int
    registered: list[str]

    @classmethod
    def read(cls, root: str | Path) -> MapInfo:
        """The counts of a map written by :func:`build_map` (its ``map.yaml``)."""
        meta = yaml.safe_load((Path(root) / "map.yaml").read_text())
        return cls(Path(root), int(meta["num_images"]), int(meta["num_registered"]),
                   int(meta["num_points3D"]), list(meta["registered"]))


def build_map(images: list[tuple[str, np.ndarray]], k: np.ndarray, out: str | Path, *,
              matcher: str = DEFAULT_MATCHER, overlap: int = 10, max_features: int = 2000,
              min_model_size: int = 5, threads: int = -1, guided: bool = True,
              min_inliers: int = DEFAULT_MIN_INLIERS, mapping_retries: int = 2,
              overwrite: bool = False, seed: int | None = None, refine_intrinsics: bool = False,
              scale_between: tuple[int, int, float] | None = None,
              reference_times_us: dict[str, int] | None = None,
              extra_meta: dict[str, Any] | None = None, logs_in_map: bool = False,
              show_progress: bool | None = False,
              features: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
              inputs: list[Path] | tuple[Path, ...] = ()) -> MapInfo:
    """Map ``images`` ([(name, [H, W] uint8 or float in [0, 1])]) with intrinsics ``k`` (OpenCV).

    ``guided``: COLMAP's guided matching (after a pair's two-view geometry is verified, its
    features are matched again inside the epipolar constraint). On event reconstructions it
    is what keeps maps straight: three held-out rooms, two maps each (bench/event_maps.py),
    reference cameras 1.1-1.6 cm (median) from the ground truth after the Sim3 and query
    accuracy 0.875-1.0, against 2.8-16 cm and 0.0-1.0 without. With several threads COLMAP is
    not deterministic, so maps still differ a little from run to run.

    ``min_inliers``: the 2D-3D inliers an image needs to register in the first mapping attempt
    (COLMAP's ``abs_pose_min_num_inliers``). An image registered on few inliers can take a
    wrong pose that later bundle adjustment does not undo: the map bends
    (:data:`DEFAULT_MIN_INLIERS`).

    ``mapping_retries``: when the largest model leaves images out, incremental mapping runs
    again (new seed, same matches, at most :data:`COLMAP_MIN_INLIERS` inliers) up to this many
    times; the model with the most images wins, the earlier on a tie. ``map.yaml`` records
    the attempts and the winner's threshold.

    ``seed``: one draw of the map: the pairs' RANSAC and incremental mapping (single-threaded)
    seeded with it, so several seeds sample the map's own spread (``evtool eval table
    --map-draws``). COLMAP is still not bitwise deterministic: measured on a 20-image map, the
    same seed rebuilt gave the same cameras in some runs and cameras up to 5 cm apart in others
    (some source of randomness in pycolmap 4.2 is not seeded by these options), so a draw is a
    sample, and the table's cache, not the seed, makes a table reproducible. None: mapping on
    ``threads`` threads, seeds 0.. per attempt, as before draws existed.

    ``refine_intrinsics``: bundle adjustment refines the focal lengths and principal point
    (map.yaml records the refined ones, which the localizer then uses); default: held fixed.

    ``scale_between`` (t_a µs, t_b µs, metres): scale the map so that the camera at the two
    instants (interpolated between the images on either side, ``reference_times_us`` giving
    each image's instant) is that far apart; its frame is then ``metric``, else
    ``arbitrary`` (COLMAP's own scale). ``extra_meta``: more entries for map.yaml.
    ``logs_in_map``: COLMAP's log lines go to ``out/logs/`` (only its errors to stderr) instead
    of where :func:`colmap_logs` last sent them. ``show_progress``: a bar over the matching
    and mapping (None: on a terminal). ``features``: each image's SIFT (keypoints, descriptors)
    where the caller has it already (else extracted here, ``max_features`` each).

    The map is built in a temporary directory beside ``out`` and takes its place only when it
    succeeds: a failed map leaves ``out`` as it was. ``out`` is replaced when it is an earlier
    map (its output marker says so); another non-empty directory is refused unless
    ``overwrite``, and one that is or holds one of ``inputs`` (the files the images came from)
    always."""
    if len(images) < 3:
        raise EvtoolError(f"mapping needs at least 3 images, got {len(images)}")
    with replace_on_success(out, MAP_KIND, command="evtool map", what="map", overwrite=overwrite,
                            inputs=inputs) as tmp:
        if logs_in_map:
            colmap_logs(tmp / "logs")
        info = _build_map(images, k, tmp, matcher=matcher, overlap=overlap,
                          max_features=max_features, min_model_size=min_model_size,
                          threads=threads, guided=guided, min_inliers=min_inliers,
                          mapping_retries=mapping_retries, seed=seed,
                          refine_intrinsics=refine_intrinsics, scale_between=scale_between,
                          reference_times_us=reference_times_us or {},
                          extra_meta=extra_meta or {}, show_progress=show_progress,
                          features=features or {})
    return dataclasses.replace(info, root=Path(out))


def _build_map(images: list[tuple[str, np.ndarray]], k: np.ndarray, out: Path, *, matcher: str,
               overlap: int, max_features: int, min_model_size: int, threads: int, guided: bool,
               min_inliers: int, mapping_retries: int, seed: int | None, refine_intrinsics: bool,
               scale_between: tuple[int, int, float] | None,
               reference_times_us: dict[str, int], extra_meta: dict[str, Any],
               show_progress: bool | None,
               features: dict[str, tuple[np.ndarray, np.ndarray]]) -> MapInfo:
    import pycolmap

    img_dir = out / "images"
    img_dir.mkdir()
    feats: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, img in images:
        u8 = img if img.dtype == np.uint8 else np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)
        cv2.imwrite(str(img_dir / name), u8)
        feats[name] = features[name] if name in features else extract_sift(img, max_features)
    h, w = images[0][1].shape
    db_path = out / "database.db"
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5  # COLMAP pixel centres
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = f"{fx},{fy},{cx},{cy}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = 16  # only to create the entries; replaced below
    extraction.num_threads = threads
    pycolmap.extract_features(db_path, img_dir, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)
    db = pycolmap.Database.open(db_path)
    try:
        db.clear_keypoints()
        db.clear_descriptors()
        for image in db.read_all_images():
            xy, desc = feats[image.name]
            db.write_keypoints(image.image_id, (xy + 0.5).astype(np.float32))
            db.write_descriptors(image.image_id, pycolmap.FeatureDescriptors(
                pycolmap.FeatureExtractorType.SIFT, np.ascontiguousarray(desc)))
    finally:
        db.close()
    with progress(f"map: COLMAP on {len(images)} images (matching, then mapping)",
                  total=2 + mapping_retries, unit="steps", enabled=show_progress) as bar:
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = threads
        verification = pycolmap.TwoViewGeometryOptions()
        if seed is not None:  # RANSAC seeded per pair: the same verified matches on any threads
            verification.ransac.random_seed = seed + 1  # COLMAP: 0 is not a fixed seed everywhere
        matching.guided_matching = guided
        if matcher == "exhaustive":
            pycolmap.match_exhaustive(db_path, matching_options=matching,
                                      verification_options=verification, device=pycolmap.Device.cpu)
        elif matcher == "sequential":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = overlap
            pairing.quadratic_overlap = True
            pycolmap.match_sequential(db_path, matching_options=matching, pairing_options=pairing,
                                      verification_options=verification, device=pycolmap.Device.cpu)
        else:
            raise EvtoolError(f"matcher must be sequential or exhaustive, got {matcher!r}")
        bar.advance(1)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.ba_refine_focal_length = refine_intrinsics
        opts.ba_refine_principal_point = refine_intrinsics
        opts.ba_refine_extra_params = False
        opts.min_model_size = min_model_size
        opts.num_threads = threads if seed is None else 1
        sparse = out / "sparse"
        best, n_models, attempts, best_inliers = None, 0, 0, min_inliers
        retry_inliers = min(min_inliers, COLMAP_MIN_INLIERS)
        for attempt, inliers in enumerate([min_inliers] + [retry_inliers] * mapping_retries):
            # a map that leaves images out (COLMAP started a second model, or the threshold was
            # too strict for these features) is mapped again with another seed (it happened in one
            # of seven runs on the same 80 frames here at 30 inliers)
            opts.random_seed = attempt if seed is None else (mapping_retries + 1) * seed + attempt + 1
            opts.mapper.random_seed = opts.random_seed
            opts.mapper.abs_pose_min_num_inliers = inliers
            attempts += 1
            (sparse / str(attempt)).mkdir(parents=True)
            models = pycolmap.incremental_mapping(db_path, img_dir, sparse / str(attempt), opts)
            bar.advance(1)
            if not models:
                continue
            cand = max(models.values(), key=lambda r: r.num_reg_images())
            if best is None or cand.num_reg_images() > best.num_reg_images():
                best, n_models, best_inliers = cand, len(models), inliers
            if best.num_reg_images() == len(images):
                break
    if best is None:
        raise EvtoolError(f"COLMAP registered no model from {len(images)} images (too few "
                          "matches: more texture, more overlap or a better reconstruction needed)")
    frame = {"kind": FRAME_ARBITRARY, "note": "COLMAP's frame and scale: the first views' "
             "camera at the origin, distances in an arbitrary unit"}
    if scale_between is not None:
        frame = _scale_to_metres(best, *scale_between, reference_times_us)
    final = out / "model"
    final.mkdir()
    best.write(final)
    _write_localizer_data(best, feats, out)
    registered = sorted(img.name for img in best.images.values() if img.has_pose)
    info = MapInfo(out, len(images), len(registered), best.num_points3D(), registered)
    cam = next(iter(best.cameras.values()))
    pfx, pfy, pcx, pcy = (float(v) for v in cam.params[:4])  # PINHOLE: fx fy cx cy (+0.5)
    (out / "map.yaml").write_text(yaml.safe_dump({
        "width": int(w), "height": int(h),
        "intrinsics_opencv": [pfx, pfy, pcx - 0.5, pcy - 0.5],
        "intrinsics_refined": refine_intrinsics,
        "frame": frame,
        "num_images": len(images), "num_registered": info.num_registered,
        "num_points3D": info.num_points3D, **map_quality(best), "models_found": n_models,
        "mapping_attempts": attempts, "matcher": matcher, "guided_matching": guided,
        "min_inliers": best_inliers, "seed": seed, **extra_meta,
        "registered": registered}, sort_keys=False))
    return info


def _centres(rec: Any) -> dict[str, np.ndarray]:
    return {img.name: np.asarray(img.projection_center(), np.float64)
            for img in rec.images.values() if img.has_pose}


def _scale_to_metres(rec: Any, t_a_us: int, t_b_us: int, metres: float,
                     times_us: dict[str, int]) -> dict[str, Any]:
    """Scale ``rec`` (in place) so that the camera at ``t_a_us`` and at ``t_b_us`` is ``metres``
    apart; each position interpolated linearly in time between the registered images on either
    side (``times_us``: each image's instant)."""
    import pycolmap

    centres = _centres(rec)
    known = sorted((times_us[n], n) for n in centres if n in times_us)
    ts = np.array([t for t, _ in known], np.float64)
    xyz = np.array([centres[n] for _, n in known]).reshape(-1, 3)
    if len(ts) < 2:
        raise EvtoolError("too few registered views to place the --scale-distance instants")
    at = []
    for t in (t_a_us, t_b_us):
        if not ts[0] <= t <= ts[-1]:
            raise EvtoolError(f"the --scale-distance instant {t / 1e6:.2f} s lies outside the "
                              "registered views' span; choose instants inside the map's part")
        at.append(np.array([np.interp(t, ts, xyz[:, i]) for i in range(3)]))
    d = float(np.linalg.norm(at[0] - at[1]))
    if not d > 1e-9 or not metres > 0:
        raise EvtoolError("the camera did not move between the two --scale-distance instants; "
                          "choose two instants it was apart")
    s = metres / d
    rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(), np.zeros(3)))
    return {"kind": FRAME_METRIC, "note": f"metres: the camera moved {metres:g} m between "
            f"{t_a_us} and {t_b_us} us (--scale-distance); the orientation and origin are COLMAP's",
            "scale_from_us": [int(t_a_us), int(t_b_us), float(metres)], "scale_factor": s}


def map_quality(rec: Any) -> dict[str, Any]:
    """What says a map is sound: mean reprojection error (px), mean track length (views per 3D
    point), and its extent (the camera centres' bounding box and the 5-95th percentile box of
    its points, in the map's unit)."""
    centres = np.array(list(_centres(rec).values())).reshape(-1, 3)
    pts = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    ext_c = (centres.max(0) - centres.min(0)) if len(centres) else np.zeros(3)
    ext_p = (np.percentile(pts, 95, 0) - np.percentile(pts, 5, 0)) if len(pts) else np.zeros(3)
    return {"mean_reprojection_error_px": round(float(rec.compute_mean_reprojection_error()), 4),
            "mean_track_length": round(float(rec.compute_mean_track_length()), 3),
            "extent_cameras": [round(float(v), 4) for v in ext_c],
            "extent_points_5_95": [round(float(v), 4) for v in ext_p]}


def _write_localizer_data(rec: Any, feats: dict[str, tuple[np.ndarray, np.ndarray]], out: Path
                          ) -> None:
    pids = sorted(rec.point3D_ids())
    index = {pid: i for i, pid in enumerate(pids)}
    xyz = np.array([rec.points3D[p].xyz for p in pids], np.float64).reshape(-1, 3)
    names, kp_all, desc_all, p3d_all, offsets, poses = [], [], [], [], [0], []
    for img in sorted(rec.images.values(), key=lambda i: i.name):
        if not img.has_pose:
            continue
        xy, desc = feats[img.name]
        p3d = np.full(len(xy), -1, np.int64)
        for i, p2 in enumerate(img.points2D):
            if i < len(xy) and p2.has_point3D():
                p3d[i] = index[p2.point3D_id]
        names.append(img.name)
        kp_all.append(xy)
        desc_all.append(desc)
        p3d_all.append(p3d)
        offsets.append(offsets[-1] + len(xy))
        cfw = img.cam_from_world()
        poses.append(np.concatenate([cfw.rotation.quat, cfw.translation]))  # (x, y, z, w), t
    desc = np.concatenate(desc_all)
    vocab = vlad_vocabulary(desc)
    glob = np.stack([vlad(d, vocab) for d in desc_all])
    np.savez(out / "localizer.npz", names=np.array(names), keypoints=np.concatenate(kp_all),
             descriptors=desc, point3D_index=np.concatenate(p3d_all),
             offsets=np.asarray(offsets, np.int64), points3D=xyz, vocabulary=vocab,
             global_descriptors=glob, cam_from_world=np.asarray(poses))
