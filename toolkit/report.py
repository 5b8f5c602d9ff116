"""``demo-out/report.html``: the demo's numbers and figures on one self-contained page.

Every figure is a PNG embedded as a data URI (the file can be mailed or opened offline); the
tables come from ``report.json`` as the demo wrote it, so the page never shows a number the
JSON does not hold. Figures (matplotlib, the ``report`` extra):

- an event frame (positive / negative counts of one window);
- reconstructions of one block: the public network, the private one, an attack (weight swap);
- face crops with and without the sensor filter (the sensor audit's figure);
- a top view of the map's reference cameras, the ground-truth query path and the estimates;
- the per-query error CDFs (translation, rotation) with the accuracy thresholds.
"""

from __future__ import annotations

import base64
import html
import io
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import EvtoolError

T_LIMIT_M, R_LIMIT_DEG = 0.1, 5.0  # the paper's accuracy thresholds


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _png_file(path: Path) -> str:
    return base64.b64encode(path.read_bytes()).decode()


def _plt() -> Any:
    try:
        import matplotlib
    except ImportError:  # pragma: no cover - depends on the install
        raise EvtoolError("the HTML report needs matplotlib: pip install 'evtool-privloc[report]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def event_frame_figure(events: np.ndarray, width: int, height: int) -> str:
    """Positive events red, negative blue, of one window."""
    plt = _plt()
    img = np.ones((height, width, 3), np.float32)
    pos, neg = events[events["p"] > 0], events[events["p"] < 0]
    for ev, colour in ((pos, (0.85, 0.1, 0.1)), (neg, (0.1, 0.25, 0.85))):
        img[ev["y"], ev["x"]] = colour
    fig, ax = plt.subplots(figsize=(4, 3.2))
    ax.imshow(img)
    ax.set_title(f"{len(events):,} events, one window")
    ax.axis("off")
    return _png(fig)


def image_row_figure(images: list[tuple[str, np.ndarray]]) -> str:
    plt = _plt()
    fig, axes = plt.subplots(1, len(images), figsize=(3.2 * len(images), 2.8))
    for ax, (title, img) in zip(np.atleast_1d(axes), images, strict=True):
        ax.imshow(np.clip(img, 0, 1), cmap="gray", vmin=0, vmax=1)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    return _png(fig)


def _top_axes(points: np.ndarray) -> tuple[int, int]:
    """The two world axes with the largest spread (a top view whatever the scene's up axis)."""
    order = np.argsort(points.std(axis=0))[::-1]
    a, b = sorted(order[:2].tolist())
    return a, b


def trajectory_figure(reference: np.ndarray, queries: list[dict[str, Any]]) -> str:
    plt = _plt()
    gt = np.array([q["center_gt"] for q in queries if q.get("center_gt") is not None]).reshape(-1, 3)
    est = np.array([q["center_est"] for q in queries if q.get("center_est") is not None]).reshape(-1, 3)
    a, b = _top_axes(np.concatenate([reference.reshape(-1, 3), gt, est]))
    names = "xyz"
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.scatter(reference[:, a], reference[:, b], s=10, c="0.6", label="map cameras (aligned)")
    if len(gt):
        ax.plot(gt[:, a], gt[:, b], "-", c="tab:green", lw=1, label="queries, ground truth")
    if len(est):
        ax.scatter(est[:, a], est[:, b], s=18, marker="x", c="tab:red", label="queries, estimated")
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax.set_title("top view")
    return _png(fig)


def error_cdf_figure(queries: list[dict[str, Any]]) -> str:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    panels = ((axes[0], "t_err_m", T_LIMIT_M, "m"), (axes[1], "r_err_deg", R_LIMIT_DEG, "°"))
    for ax, key, limit, unit in panels:
        errs = np.sort(np.array([q[key] for q in queries], np.float64))
        finite = errs[np.isfinite(errs)]
        if len(errs):
            ax.step(finite, np.arange(1, len(finite) + 1) / len(errs), where="post")
        ax.axvline(limit, ls="--", c="0.5")
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(plt.NullFormatter())  # decades only: no overlapping labels
        ax.set_ylim(0, 1)
        ax.set_xlabel(f"{key.split('_')[0]} error ({unit})")
        ax.set_ylabel("fraction of queries")
        ax.set_title(f"{len(finite)} of {len(errs)} localized")
    return _png(fig)


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return "∞" if not np.isfinite(v) else f"{v:.3g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_cell(x)}" for k, x in v.items())
    return html.escape(str(v))


def _table(title: str, rows: Iterable[tuple[str, Any]]) -> str:
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{_cell(v)}</td></tr>" for k, v in rows)
    return f"<h2>{html.escape(title)}</h2><table>{body}</table>"


def _skip(d: dict[str, Any], *drop: str) -> list[tuple[str, Any]]:
    return [(k, v) for k, v in d.items() if k not in drop and not isinstance(v, list)]


STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
table { border-collapse: collapse; margin-bottom: 1.5em; }
th, td { border: 1px solid #ccc; padding: 4px 10px; text-align: left; font-size: 14px; }
th { background: #f3f3f3; font-weight: 600; }
figure { margin: 1em 0 2em; } figcaption { font-size: 13px; color: #555; }
img { max-width: 100%; }
"""


def _grid(title: str, header: list[str], rows: list[list[Any]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in r) + "</tr>" for r in rows)
    return f"<h2>{html.escape(title)}</h2><table><tr>{head}</tr>{body}</table>"


def summary_tables(report: dict[str, Any]) -> list[str]:
    """The paper-style tables: reconstruction quality per method, localization, the
    protections' numbers, the wire and the time of every step."""
    out = []
    rq = report.get("reconstruction_quality") or {}
    methods = [(k, v) for k, v in rq.items() if isinstance(v, dict) and {"ssim", "mae"} <= set(v)]
    if methods:
        out.append(_grid(f"Reconstruction quality ({rq.get('blocks', '?')} blocks, vs the frames)",
                         ["method", "SSIM ↑", "MAE ↓"],
                         [[k.replace("_", " "), v["ssim"], v["mae"]] for k, v in methods]))
    loc = report.get("localization") or {}
    if loc:
        out.append(_grid("Localization (events, no protection)",
                         ["accuracy (0.1 m / 5°)", "localized", "median t / R error", "map cameras"],
                         [[loc.get("accuracy"), f"{loc.get('num_localized')} / {loc.get('num_queries')}",
                           f"{_cell(loc.get('t_err_median_m'))} m / {_cell(loc.get('r_err_median_deg'))}°",
                           f"{loc.get('num_registered')} / {loc.get('num_reference')}"]]))
    sf = report.get("sensor_filter") or {}
    if sf:
        out.append(_grid("Sensor-level protection (faces)",
                         ["filter", "face sharpness filtered / unfiltered", "SSIM faces / background",
                          "ms per block"],
                         [[sf.get("filter"), sf.get("face_sharpness_ratio"),
                           f"{_cell(sf.get('ssim_faces'))} / {_cell(sf.get('ssim_background'))}",
                           sf.get("ms_per_block")]]))
    npr = report.get("network_protection") or {}
    last = npr.get("last_epoch") or {}
    if last:
        out.append(_grid(f"Network-level protection (the demo's {npr.get('epochs')}-epoch run shows "
                         "the mechanics; docs/privacy.md has the measured recipe and audit)",
                         ["MAE to F_Θ: private", "constant image", "rear weight swap", "front swap",
                          "device secrets in the server bundle"],
                         [[last.get("mae_private"), last.get("mae_constant"), last.get("mae_swap_rear"),
                           last.get("mae_swap_front"), npr.get("server_bundle_holds_device_secrets")]]))
    si = report.get("split_inference") or {}
    if si:
        out.append(_grid("Split inference over HTTP", ["blocks", "max |diff| vs torch", "bytes up",
                                                       "bytes down"],
                         [[si.get("blocks"), si.get("max_abs_diff_vs_torch"), f"{si.get('bytes_up', 0):,}",
                           f"{si.get('bytes_down', 0):,}"]]))
    steps = [[k.replace("_", " "), v["seconds"]] for k, v in report.items()
             if isinstance(v, dict) and "seconds" in v]
    if steps:
        out.append(_grid("Time per step (s)", ["step", "seconds"], steps))
    return out


def render(report: dict[str, Any], figures: list[tuple[str, str]]) -> str:
    """The page: the summary tables, every report section in full, then the figures."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>evtool demo report</title>"
             f"<style>{STYLE}</style></head><body><h1>evtool demo report</h1>"
             "<p>Privacy-preserving visual localization with event cameras, end to end on simulated "
             "data. Every number below is in <code>report.json</code>.</p>"]
    parts += summary_tables(report)
    parts.append("<h1>Every section</h1>")
    for section, values in report.items():
        if isinstance(values, dict):
            parts.append(_table(section.replace("_", " "), _skip(values)))
    for caption, data in figures:
        parts.append(f"<figure><img alt='{html.escape(caption)}' src='data:image/png;base64,{data}'>"
                     f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_demo_report(out: Path) -> Path:
    """``out/report.html`` from ``out/report.json`` and the files the demo wrote next to it."""
    from runtime.device.windows import WindowSpec, iter_windows
    from runtime.io import read_events

    report = json.loads((out / "report.json").read_text())
    figures: list[tuple[str, str]] = []
    room = Path(report["simulate"]["room"])
    rec = read_events(room)
    window = next(iter_windows([rec.events], WindowSpec().resolved(rec.width, rec.height)))
    figures.append(("Event frame: one window of the room (red: positive, blue: negative).",
                    event_frame_figure(window, rec.width, rec.height)))
    views = out / "network-protection" / "views.npz"
    if views.is_file():
        with np.load(views) as z:
            figures.append(("One block reconstructed by the public network, the private network "
                            "(with its watermark), and the server's best attack from what it "
                            "receives (rear weight swap; a white or flat tile is an attack that "
                            "recovers nothing). The demo's private run is 2 epochs: "
                            "docs/privacy.md has the measured recipe.",
                            image_row_figure([(str(n), z[n]) for n in z.files])))
    faces = sorted((out / "audit-sensor" / "fig").glob("faces_*.png"))
    legend = out / "audit-sensor" / "fig" / "faces_legend.txt"
    if faces:
        figures.append(("Face crops: " + (legend.read_text().strip() if legend.is_file() else ""),
                        _png_file(faces[0])))
    loc = json.loads((out / "localize" / "result.json").read_text())
    queries = loc.get("queries", [])
    if loc.get("reference_centers"):
        figures.append(("Map cameras (aligned to the ground truth), query ground truth and "
                        "estimates.", trajectory_figure(np.array(loc["reference_centers"]), queries)))
    if queries:
        figures.append((f"Per-query error CDFs; dashed: the accuracy thresholds ({T_LIMIT_M} m, "
                        f"{R_LIMIT_DEG}°).", error_cdf_figure(queries)))
    path = out / "report.html"
    path.write_text(render(report, figures))
    return path
