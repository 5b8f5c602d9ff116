"""Issue 41: the sensor filter's masks side by side on real faces (docs/privacy.md's table).

    .venv/bin/python bench/real_faces.py --scenes SCENE... [--face-mask NEW.onnx] [--only LABELS]
                                         [--gallery DIR] [--no-real] [--json OUT]

Per test set: the real DVXplorer recording of ``../shared/data/real`` (a real person; its face
box as a label file, blocks of 2 windows: ``evtool audit sensor REC --labels``) and each
``SCENE`` (simulated rooms with real face photographs: ``evtool simulate --preset people-real``,
or with ``--face-set DIR`` for held-out faces; a scene without people gives the no-people rows),
the audit's measures for every candidate mask (the published density mask, the learned mask,
the detector, the true-mask bound): face sharpness filtered / unfiltered, SSIM face and
background, dlib's detections, the share of the room the filter touches, and who the faces still
are (dlib's recogniser: the filtered face against the unfiltered one and, with ``--gallery``,
against photographs of the people; next to the stranger floor). Prints the CPU.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from runtime.device.filter import FACE_PREFILTER, FilterConfig, default_filter
from toolkit.audit.results import SensorAuditResult
from toolkit.audit.sensor import MEAN_FILL_ROW, SensorAuditConfig, Variant, run, true_mask_bound
from toolkit.eval.real import SAMPLES, real_data_dir
from toolkit.models.checkpoint import SHIPPED_BASE, load_checkpoint


def candidates(face_mask: str | None) -> list[Variant]:
    fc = FilterConfig.for_variant
    rows = [Variant("no filter", None),
            Variant("published (density mask, pre-filter 5)", fc("reference-code")),
            Variant("published, pre-filter 9, density mask", fc("reference-code", prefilter=FACE_PREFILTER)),
            Variant("learned mask (shipped until issue 41)", fc("reference-code", mask="faces",
                                                                prefilter=FACE_PREFILTER))]
    if face_mask:
        rows.append(Variant("learned mask, retrained on real faces",
                            fc("reference-code", mask="faces", prefilter=FACE_PREFILTER,
                               mask_model=face_mask)))
    for th in (0.4, 0.5):
        rows.append(Variant(f"detector (MTCNN, threshold {th})",
                            fc("reference-code", mask="detector", prefilter=FACE_PREFILTER,
                               detect_threshold=th)))
    rows.append(Variant("published, pre-filter 9, density mask dilated 9 (the still-camera movers)",
                        fc("reference-code", prefilter=FACE_PREFILTER, dilate=9)))
    rows.append(Variant("default (people mask: detector, border mirror, memory 1 / 6 + still-camera movers)",
                        default_filter()))
    rows.append(Variant(MEAN_FILL_ROW, replace(default_filter(), detect_mirror=0, detect_memory=0,
                                               detect_track=0)))
    for fill in ("mean", "drop"):
        rows.append(Variant(f"people mask, {fill} fill", replace(default_filter(), fill=fill)))
    # a more eager detector: lower thresholds, smaller faces, larger boxes
    for th, least, grow in ((0.4, 16, 0.3), (0.35, 20, 0.3), (0.3, 16, 0.3), (0.3, 16, 0.6)):
        rows.append(Variant(f"people mask, mean fill, detector {th}, faces >= {least} px, boxes +{grow:.0%}",
                            replace(default_filter(), fill="mean", detect_threshold=th,
                                    detect_min_face=least, detect_grow=grow)))
    # faces cut by the border: the image mirrored at its left and right borders; the detector's
    # memory: sure boxes (>= gate) also mask the next blocks of the stream
    for mirror, blocks, gate, tracked in ((0, 1, 0.6, 0), (0, 2, 0.7, 0), (0, 1, 0.9, 0), (32, 0, 0.6, 0),
                                          (32, 1, 0.6, 0), (32, 2, 0.6, 0), (32, 1, 0.8, 0),
                                          (32, 1, 0.6, 3), (32, 1, 0.6, 6), (32, 1, 0.6, 12)):
        parts = [f"mirrored border {mirror} px"] if mirror else []
        parts.append(f"memory {blocks} blocks (boxes >= {gate})" if blocks else f"sure >= {gate}")
        if tracked:
            parts.append(f"seen twice {tracked} blocks")
        rows.append(Variant(f"people mask, mean fill, {', '.join(parts)}",
                            replace(default_filter(), fill="mean", detect_mirror=mirror,
                                    detect_memory=blocks, detect_sure=gate, detect_track=tracked)))
    b = true_mask_bound()
    rows.append(replace(b, config=replace(b.config, prefilter=FACE_PREFILTER)))  # type: ignore[arg-type]
    rows.append(replace(b, label="mean fill on the true face masks (bound)",
                        config=replace(b.config, fill="mean")))  # type: ignore[arg-type]
    return rows


def spreads(paths: list[tuple[str, Path, int, int | None]]) -> None:
    """The people mask's still-camera test per recording: :func:`event_spread` over its first
    8 blocks (min..max): < 0.5 means a still camera (the density mask joins the detector)."""
    import numpy as np

    from runtime.device.blocks import BlockSpec, BlockStep
    from runtime.device.filter import event_spread
    from runtime.device.windows import WindowSpec
    from runtime.io import open_events

    print("\n## event_spread (still camera below 0.5)")
    for name, path, unroll, window_events in paths:
        src = open_events(path)
        step = BlockStep(BlockSpec(unroll=unroll, window=WindowSpec(num_events=window_events)),
                         src.width, src.height)
        blocks = step.blocks(src.chunks())
        vals = [event_spread(np.abs(b.voxels).sum((0, 1))) for _, b in zip(range(8), blocks, strict=False)]
        print(f"| {name} | {min(vals):.2f}..{max(vals):.2f} |", flush=True)


def print_set(name: str, res: SensorAuditResult) -> None:
    print(f"\n## {name}: {res.face_blocks} of {res.blocks} blocks with a face")
    if res.identity is not None:
        st, fl = res.identity.strangers, res.identity.faceless
        print(f"(strangers: {st.pairs} pairs of different people, {100 * st.same_share:.0f}% 'the same', "
              f"median distance {st.distance_median:.2f}; the unfiltered face filled flat: "
              f"{100 * (fl.same_share or 0):.0f}% 'the same person', "
              f"median {fl.distance_median or float('nan'):.2f})")
    print("| mask | face sharpness filt/unfilt | SSIM face / bg | dlib faces (on a face) | room touched "
          "| SSIM image | same person as unfiltered (median d) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in res.rows:
        sharp = f"{r.sharpness_ratio:.2f}" if r.face_blocks else "-"
        ssim = f"{r.ssim_face:.2f} / {r.ssim_bg:.2f}" if r.face_blocks else "-"
        det = (f"{r.faces_detected:.0f} ({r.faces_detected_on_mask or 0:.0f})"
               if r.faces_detected is not None else "-")
        room = f"{r.mask_bg_cover:.3f}" if r.mask_bg_cover is not None else f"{r.mask_cover:.3f}"
        print(f"| {r.variant} | {sharp} | {ssim} | {det} | {room} | {r.ssim_image:.3f} | "
              f"{r.identity.text() if r.identity is not None else '-'} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=Path, nargs="*", default=[])
    ap.add_argument("--face-mask", default=None, help="a retrained face mask ONNX to compare")
    ap.add_argument("--model", type=Path, default=SHIPPED_BASE)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--max-blocks", type=int, default=None)
    ap.add_argument("--spread", action="store_true", help="only print each recording's event_spread")
    ap.add_argument("--only", default="", help="only the rows whose label holds one of these (a,b)")
    ap.add_argument("--gallery", type=Path, default=None,
                    help="photographs of the scenes' people: their re-identification (identity)")
    ap.add_argument("--no-real", action="store_true", help="skip ../shared's real person")
    args = ap.parse_args()
    torch.set_num_threads(2)
    model, _ = load_checkpoint(args.model)
    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}")
    if args.spread:
        real = real_data_dir()
        recs = [(s.file + (f", windows of {we}" if we else ""), real / s.file, s.unroll, we)
                for s in SAMPLES for we in {s.window_events, 8000 if s.face_box else s.window_events}
                if real is not None and (real / s.file).is_file()]
        spreads(recs + [(p.name, p, 10, None) for p in args.scenes])
        return
    variants = [v for v in candidates(args.face_mask)
                if v.config is None or not args.only or any(k in v.label for k in args.only.split(","))]
    sets: list[tuple[str, SensorAuditResult]] = []
    with tempfile.TemporaryDirectory() as tmp:
        real = None if args.no_real else real_data_dir()
        if real is not None:
            s = SAMPLES[0]
            labels = Path(tmp) / "faces.txt"
            assert s.face_box is not None
            labels.write_text("# the person's face, the whole recording\n"
                              + " ".join(map(str, s.face_box)) + "\n")
            # the gallery's blocks (2 windows of E2VID's size: 2 blocks), and smaller windows
            # (8,000 events: 7 blocks) for more looks at the same face
            for window_events in (s.window_events, 8000):
                t0 = time.perf_counter()
                cfg = SensorAuditConfig(variants=tuple(variants), labels=labels, unroll=s.unroll,
                                        window_events=window_events)
                res = run(real / s.file, model, cfg, work=Path(tmp) / "real", show_progress=False)
                sets.append((f"{s.file} (real person, windows of {window_events or '0.35·W·H'} events)", res))
                print(f"{s.file}: {time.perf_counter() - t0:.0f} s")
                print_set(*sets[-1])
        for scene in args.scenes:
            t0 = time.perf_counter()
            faces = (scene / "masks.txt").is_file()  # no faces: no true-mask bound
            cfg = SensorAuditConfig(variants=tuple(v for v in variants if faces or not v.true_masks),
                                    localize=False, max_blocks=args.max_blocks, gallery=args.gallery)
            res = run(scene, model, cfg, work=Path(tmp) / scene.name, show_progress=False)
            sets.append((scene.name, res))
            print(f"{scene.name}: {time.perf_counter() - t0:.0f} s")
            print_set(*sets[-1])
            if args.json:
                args.json.write_text(json.dumps({k: r.to_json() for k, r in sets}, indent=2, default=float))
    if args.json:
        args.json.write_text(json.dumps({k: r.to_json() for k, r in sets}, indent=2, default=float))


if __name__ == "__main__":
    main()
