"""``evtool eval table``: the paper's localization tables over several scenes per condition,
with 95% intervals.

Tables (paper, Table loc_eval):

- (b) events against an intensity camera: ``intensity`` (the scene's frames) and ``none``;
- (c) the protection modes ``none`` / ``sensor`` / ``network`` / ``joint`` (the last two from
  retrain runs, ``--run``, one per room: a run is used only on the scene it was trained on,
  :func:`runs_by_scene`; a scene without one adds nothing to those cells, and a condition with
  none says "not run");
- (a) structure-based baselines through the same map-and-localize path: the binary event
  image, the timestamp image and direct integration (:data:`toolkit.eval.baselines.REPRESENTATIONS`),
  next to the reconstruction (``none``).

Columns are conditions, read from each scene's ``scene.yaml`` (its simulator preset: ``room``
normal, ``dark`` low light, ``hdr`` low light from one lamp, ``fast`` fast motion,
``people``; ``dark@0.01`` for a preset simulated at another light level,
:func:`scene_condition`); several scenes of one condition
(other seeds) pool into one cell. Per cell: accuracy at 0.1 m / 5° (failed queries count as
misses), median translation / rotation error, localized share, the number of queries and of
scenes, and a 95% interval for the accuracy from a two-level bootstrap (scenes resampled with
replacement, then queries within each: :func:`bootstrap_interval`), so a cell with few scenes or
few queries shows how little it says. Every (scene, row) is mapped ``map_draws`` times (3; seeded,
single-threaded incremental mapping: :func:`runtime.server.mapping.build_map`), the queries are
scored against each draw, and the bootstrap resamples the draws too (scenes, then draws, then
queries), so the interval includes the map's own spread; each cell also reports the accuracy of
each draw (``draw_accuracy``: draw ``j`` of every scene pooled), printed as "3 maps 0.91–0.95".

Everything is cached by content under ``--work`` (:class:`TableRunner`): the reference images of
a (scene, network, block settings) are made once and shared by the rows whose references are
the same (``none`` and ``sensor`` filter only the queries, as the paper's code does; ``network``
and ``joint`` likewise), each map is built once per set of reference images, and a rerun (or a
table with one more row) recomputes only what is new.

``denoise`` (``--denoise-ms``) sends every event row's events (the baselines' too) through the
background-activity filter first (:mod:`runtime.device.denoise`): a dt in µs, 0 for off, or
``"auto"``, decided per scene on its events (:func:`runtime.device.denoise.resolve_denoise`; each
scene's measure and choice go into the report's ``per_scene``); without it (None) a run keeps
its own block settings (a run trained with the filter keeps it) and the public checkpoint and
the baselines get the default, auto
(:func:`toolkit.eval.reference_map.effective_denoise`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from runtime.device.blocks import BlockSpec
from runtime.device.denoise import AUTO, AUTO_MIN_REMOVED_HZ, background_of, resolve_denoise
from runtime.device.face_detect import NETS as DETECTOR_NETS
from runtime.device.face_detect import graphs_dir
from runtime.device.face_mask import model_path as face_mask_path
from runtime.errors import EvtoolError
from runtime.server.localizer import MAX_LINE_ERROR_PX
from runtime.server.mapping import DEFAULT_MATCHER, DEFAULT_MAX_REFERENCE, DEFAULT_MIN_INLIERS, MapInfo
from toolkit.eval.baselines import REPRESENTATIONS, Representation
from toolkit.eval.localize import AlignedMap, align_map, score_queries
from toolkit.eval.protocol import PROTOCOL
from toolkit.eval.reference_map import (
    EventImages,
    Images,
    denoised_spec,
    effective_denoise,
    evenly_spaced,
    frame_images,
    make_map,
)
from toolkit.models.checkpoint import RUN_CONFIG, load_run_config
from toolkit.models.e2vid import E2VIDRecurrent

CONDITIONS = {"room": "normal", "dark": "low light", "hdr": "low light, one lamp", "fast": "fast motion",
              "people": "people"}


@dataclass(frozen=True)
class Method:
    key: str
    label: str
    source: str  # frames | public | private | representation
    mode: str = "none"


METHODS = {m.key: m for m in (
    Method("intensity", "intensity camera", "frames"),
    Method("none", "events (reconstruction)", "public"),
    Method("sensor", "events, sensor filter", "public", "sensor"),
    Method("network", "events, private network", "private", "network"),
    Method("joint", "events, both", "private", "joint"),
    Method("binary", "binary event image", "representation"),
    Method("timestamp", "timestamp image", "representation"),
    Method("integration", "direct integration", "representation"),
)}
DEFAULT_MAP_DRAWS = 3  # COLMAP maps per scene and row: their spread moved a cell by 0.02-0.04

TABLES = {
    "b": ("(b) events vs an intensity camera", ("intensity", "none")),
    "c": ("(c) protection modes", ("none", "sensor", "network", "joint")),
    "a": ("(a) structure-based baselines, same localizer", ("binary", "timestamp", "integration",
                                                            "none")),
}


# ---- statistics -----------------------------------------------------------------------------


def bootstrap_interval(groups: Sequence[np.ndarray | list[np.ndarray]], level: float = 0.95,
                       n_boot: int = 4000, seed: int = 0) -> tuple[float, float]:
    """Percentile interval of the pooled mean of ``groups`` (per scene: one array of per-query
    successes, or one per map draw) under a hierarchical bootstrap: scenes drawn with
    replacement, then the draws of each drawn scene, then queries within each draw. With one
    draw per scene it is the two-level (scenes, queries) bootstrap; with one scene the query
    (and draw) bootstrap; empty groups are skipped."""
    scenes = []
    for g in groups:
        draws = [np.asarray(d, np.float64) for d in (g if isinstance(g, list) else [g]) if len(d)]
        if draws:
            scenes.append(draws)
    if not scenes:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    k = len(scenes)
    means = np.empty(n_boot)
    for b in range(n_boot):
        picks = rng.integers(0, k, k)
        total = count = 0.0
        for draws in (scenes[i] for i in picks):
            chosen = draws if len(draws) == 1 else [draws[j] for j in rng.integers(0, len(draws),
                                                                                   len(draws))]
            for g in chosen:
                total += g[rng.integers(0, len(g), len(g))].sum()
                count += len(g)
        means[b] = total / count
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def _success(q: dict[str, Any]) -> bool:
    return bool(PROTOCOL.localized(q["t_err_m"], q["r_err_deg"]))


@dataclass
class Cell:
    """One (method, condition) cell: its scenes' per-query rows pooled, per scene one list of
    rows per map draw (the same queries against each draw of the scene's map)."""

    method: str
    condition: str
    scenes: list[str] = field(default_factory=list)
    per_scene: list[list[list[dict[str, Any]]]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        rows = [q for draws in self.per_scene for qs in draws for q in qs]
        if not rows:
            return {"method": self.method, "condition": self.condition, "num_queries": 0,
                    "num_scenes": len(self.scenes)}
        te = np.array([q["t_err_m"] for q in rows], np.float64)
        re = np.array([q["r_err_deg"] for q in rows], np.float64)
        ok = [[np.array([_success(q) for q in qs], np.float64) for qs in draws]
              for draws in self.per_scene]
        lo, hi = bootstrap_interval(ok)
        n_draws = min(len(d) for d in self.per_scene)
        # draw j of every scene pooled: the cell as one set of maps would give it
        by_draw = [float(np.mean(np.concatenate([d[j] for d in ok]))) for j in range(n_draws)]
        return {"method": self.method, "condition": self.condition,
                "accuracy": float(np.mean(np.concatenate([g for d in ok for g in d]))),
                "accuracy_95": [lo, hi],
                "t_err_median_m": float(np.median(te)), "r_err_median_deg": float(np.median(re)),
                "localized": float(np.mean([q["status"] == "ok" for q in rows])),
                "num_queries": sum(len(d[0]) for d in self.per_scene),
                "num_scenes": len(self.scenes), "scenes": self.scenes,
                "num_draws": n_draws, "draw_accuracy": by_draw,
                "per_scene_accuracy": [float(np.mean(np.concatenate(d))) if sum(map(len, d)) else None
                                       for d in ok]}


# ---- content keys -------------------------------------------------------------------------


def _digest(*parts: object) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(str((p.dtype, p.shape)).encode())
            h.update(np.ascontiguousarray(p).tobytes())
        elif isinstance(p, bytes):
            h.update(p)
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
        h.update(b"\0")
    return h.hexdigest()[:24]


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def scene_digest(scene: Path) -> str:
    """The scene's content: every file in it (events, ground truth, calibration, frames), not
    what evaluations wrote into it (``eval-localize/`` and the like)."""
    files = sorted(p for p in scene.rglob("*")
                   if p.is_file() and not p.relative_to(scene).parts[0].startswith("eval"))
    return _digest(*[(str(p.relative_to(scene)), _file_digest(p)) for p in files])


def model_digest(model: E2VIDRecurrent, watermark: np.ndarray | None) -> str:
    state = model.state_dict()
    return _digest(*[(k, v.detach().cpu().numpy()) for k, v in sorted(state.items())],
                   watermark if watermark is not None else "no watermark")


# simulator settings that say how much and how finely a scene is simulated, not its condition
NOT_CONDITION = frozenset({"preset", "seed", "duration_s", "width", "height", "fps_render"})


def scene_condition(scene: Path) -> str:
    """The scene's column: its simulator preset, with ``@X`` when it was simulated at another
    light level X than the preset's (``dark@0.01``: the dark preset at 1% of full light) and
    ``+key=value`` for every other setting of its light, sensors, motion or room that differs
    from the preset's (``dark@0.01+log_eps=0.0003``; sizes, seeds and durations are not
    conditions), so scenes simulated differently never pool (a scene from before a setting
    existed counts as that setting's default); a scene without ``scene.yaml`` (a real
    recording) is its own condition."""
    from toolkit.simulator.simulate import PRESETS, SimConfig

    meta = scene / "scene.yaml"
    cfg = (yaml.safe_load(meta.read_text()) or {}).get("config") or {} if meta.is_file() else {}
    if not cfg.get("preset"):
        return scene.name
    preset = str(cfg["preset"])
    if preset not in PRESETS:
        return preset
    ref = _flat(dataclasses.asdict(PRESETS[preset]))
    # a setting the scene's yaml lacks is newer than the scene: it was simulated as the field's
    # default says (each new field's default keeps the simulator's old behaviour)
    have = {**_flat(dataclasses.asdict(SimConfig())), **_flat(cfg)}
    differ = sorted(k for k in have.keys() & ref.keys()
                    if k not in NOT_CONDITION and _setting(have[k]) != _setting(ref[k]))
    name = preset
    if "illumination" in differ:
        name += f"@{float(have['illumination']):g}"
    return name + "".join(f"+{k}={_setting(have[k])}" for k in differ if k != "illumination")


def _flat(cfg: dict[str, Any]) -> dict[str, Any]:
    """Nested settings (the sensor's) flattened into one namespace."""
    out: dict[str, Any] = {}
    for k, v in cfg.items():
        out.update(_flat(v) if isinstance(v, dict) else {k: v})
    return out


def _setting(v: Any) -> str:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return str(list(v) if isinstance(v, tuple) else v)
    return f"{float(v):g}"


def runs_by_scene(scenes: Sequence[Path], runs: Sequence[Path]) -> dict[Path, Path]:
    """Each retrain run under the table scene it was trained on (its ``config.yaml``'s scene:
    the same path, or a scene with the same content when the run's path is another copy).

    A private network is retrained per room, so a run on any other scene would score a network
    outside the paper's protocol: a run whose scene is not in the table is an error, as are two
    runs of one scene."""
    by_path = {Path(s).resolve(): Path(s) for s in scenes}
    digest = functools.cache(scene_digest)  # each scene hashed at most once
    out: dict[Path, Path] = {}
    for run in runs:
        named = load_run_config(run).get("scene")
        if not named:
            raise EvtoolError(f"{run}: its {RUN_CONFIG} names no scene")
        recorded = Path(str(named))
        scene = by_path.get(recorded.resolve())
        if scene is None and recorded.is_dir():  # a copy of a table scene, by content
            scene = next((Path(s) for s in scenes if digest(Path(s)) == digest(recorded)), None)
        if scene is None:
            raise EvtoolError(f"{run} was retrained on {recorded}, which is not among the table's "
                              "scenes (a private network belongs to its room)")
        if scene in out:
            raise EvtoolError(f"{out[scene]} and {run} are both runs of {scene}: pass one")
        out[scene] = Path(run)
    return out


# ---- the runner --------------------------------------------------------------------------


def _save_images(path: Path, imgs: Images) -> None:
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, names=np.array(imgs.names), times=np.array(imgs.times_us, np.int64),
                        images=np.stack(imgs.images).astype(np.float32) if imgs.images
                        else np.zeros((0, 1, 1), np.float32))
    os.replace(tmp, path)


def _load_images(path: Path) -> Images:
    with np.load(path, allow_pickle=False) as z:
        return Images([str(n) for n in z["names"]], [int(t) for t in z["times"]], list(z["images"]))


@dataclass(frozen=True)
class Network:
    """A network for the event rows, with its watermark (private runs) and block settings."""

    model: E2VIDRecurrent
    watermark: np.ndarray | None = None
    spec: BlockSpec | None = None


class TableRunner:
    """Images, maps and scores per (scene, method), each cached under ``work`` by content."""

    def __init__(self, work: Path, public: Network, private: dict[Path, Network] | None = None, *,
                 fraction: float = PROTOCOL.reference_fraction, stride: int = PROTOCOL.stride,
                 max_reference: int = DEFAULT_MAX_REFERENCE,
                 matcher: str = DEFAULT_MATCHER,
                 representations: dict[str, Representation] | None = None,
                 denoise: int | str | None = None, query: str = "points",
                 map_draws: int = DEFAULT_MAP_DRAWS) -> None:
        if map_draws < 1:
            raise EvtoolError(f"map draws must be >= 1, got {map_draws}")
        self.work = Path(work)
        for d in ("refs", "queries", "maps", "results"):
            (self.work / d).mkdir(parents=True, exist_ok=True)
        self.public = public
        # the private network of each room, keyed by its scene's resolved path
        self.private = {Path(k).resolve(): v for k, v in (private or {}).items()}
        self.fraction, self.stride, self.max_reference = fraction, stride, max_reference
        self.matcher = matcher
        # the background-activity filter for every event row (None: each network's own spec;
        # "auto": per scene)
        resolve_denoise(denoise if denoise != AUTO else None)  # a bad setting fails here
        self.denoise = denoise
        self.query = query  # what each query sends (points or lines): part of a result's key
        self.map_draws = map_draws  # maps per scene and row, seeds 0..map_draws-1
        self.representations = {**REPRESENTATIONS, **(representations or {})}
        self._scene_keys: dict[Path, str] = {}
        self._net_keys: dict[int, str] = {}
        self.timings: dict[str, float] = {"images_s": 0.0, "maps_s": 0.0, "scoring_s": 0.0}
        self.built = {"refs": 0, "queries": 0, "maps": 0, "results": 0}

    def available(self, method: str, scene: Path | None = None) -> bool:
        """Whether ``method`` can run on ``scene`` (on some scene, when None): the private rows
        only where that room has its run."""
        m = METHODS.get(method)
        if m is None:
            return method in self.representations
        if m.source != "private":
            return True
        return bool(self.private) if scene is None else Path(scene).resolve() in self.private

    def _scene_key(self, scene: Path) -> str:
        if scene not in self._scene_keys:
            self._scene_keys[scene] = scene_digest(scene)
        return self._scene_keys[scene]

    def _net_key(self, net: Network) -> str:
        if id(net) not in self._net_keys:
            self._net_keys[id(net)] = model_digest(net.model, net.watermark)
        return self._net_keys[id(net)]

    def _spec(self, spec: BlockSpec | None, num_bins: int, scene: Path) -> BlockSpec | None:
        return denoised_spec(spec, num_bins, self.denoise, scene)

    def denoise_choice(self, scene: Path, method: str) -> dict[str, Any] | None:
        """What ``auto`` measured on ``scene`` and chose for ``method``'s events (None where the
        row's setting is not auto: the intensity camera, a run keeping its own, a dt, off)."""
        m = METHODS.get(method, Method(method, method, "representation"))
        if m.source == "frames":
            return None
        net = self.private.get(Path(scene).resolve()) if m.source == "private" else self.public
        own = net.spec if net is not None and m.source != "representation" else None
        auto = effective_denoise(self.denoise, own) == AUTO
        return background_of(scene).to_dict() if auto else None

    def _event_images(self, method: str, scene: Path) -> tuple[EventImages, str]:
        m = METHODS.get(method, Method(method, method, "representation"))
        if m.source == "representation":
            return EventImages(None, "none", spec=self._spec(None, 5, scene),
                               representation=self.representations[method]), method
        net = self.private.get(Path(scene).resolve()) if m.source == "private" else self.public
        if net is None:
            raise EvtoolError(f"row {method!r} on {scene} needs that room's retrain run (--run)")
        ei = EventImages(net.model, m.mode, net.watermark,
                         self._spec(net.spec, net.model.cfg.num_bins, scene))
        return ei, self._net_key(net)

    def images(self, scene: Path, method: str) -> tuple[Images, Images, str, str]:
        """Reference and query images of ``method`` on ``scene``, and their content keys."""
        scene_key = self._scene_key(scene)
        t0 = time.perf_counter()
        if method == "intensity":
            ref_key = _digest("frames", scene_key, self.fraction, self.max_reference)
            qry_key = _digest("frames-q", scene_key, self.fraction)
            paths = self.work / "refs" / f"{ref_key}.npz", self.work / "queries" / f"{qry_key}.npz"
            if not all(p.is_file() for p in paths):
                ref, qry = frame_images(scene, self.fraction)
                keep = evenly_spaced(len(ref.names), self.max_reference)
                ref = Images([ref.names[i] for i in keep], [ref.times_us[i] for i in keep],
                             [ref.images[i].astype(np.float32) / 255 for i in keep])
                qry.images = [x.astype(np.float32) / 255 for x in qry.images]
                _save_images(paths[0], ref)
                _save_images(paths[1], qry)
                self.built["refs"] += 1
                self.built["queries"] += 1
        else:
            ei, source_key = self._event_images(method, scene)
            qry_step = ei.spec
            ref_step = qry_step if ei.filter_reference else qry_step.with_filter(None)
            filt = qry_step.sensor_filter  # a learned face mask / a detector: keyed by content
            mask_key: str | None = None
            if filt is not None and filt.mask == "faces":
                mask_key = _file_digest(face_mask_path(filt.mask_model))
            elif filt is not None and filt.mask in ("detector", "people"):
                graphs = graphs_dir(filt.detect_model)
                mask_key = _digest(*(_file_digest(graphs / f"{n}.onnx") for n in DETECTOR_NETS))
            # a representation ignores the block settings' filter and watermark: keyed by name
            ref_key = _digest("events", scene_key, source_key, ref_step.to_manifest(),
                              self.fraction, self.stride, self.max_reference,
                              mask_key if ref_step.sensor_filter is not None else None)
            qry_key = _digest("events-q", scene_key, source_key, qry_step.to_manifest(),
                              self.fraction, mask_key)
            paths = self.work / "refs" / f"{ref_key}.npz", self.work / "queries" / f"{qry_key}.npz"
            if not paths[0].is_file():
                _save_images(paths[0], ei.references(scene, self.fraction, self.stride,
                                                     self.max_reference))
                self.built["refs"] += 1
            if not paths[1].is_file():
                _save_images(paths[1], ei.queries(scene, self.fraction))
                self.built["queries"] += 1
        self.timings["images_s"] += time.perf_counter() - t0
        return _load_images(paths[0]), _load_images(paths[1]), ref_key, qry_key

    def _map_key(self, ref_key: str, draw: int) -> str:
        # every mapping setting that changes a map (a new registration threshold, new maps)
        return _digest("map", ref_key, self.matcher, self.max_reference, DEFAULT_MIN_INLIERS,
                       "draw", draw)

    def aligned_map(self, scene: Path, ref: Images, ref_key: str, draw: int = 0) -> AlignedMap:
        """Draw ``draw`` of the map of these reference images (seeded, single-threaded
        mapping), built once (a new directory replaces the old only when complete), and its
        Sim3 to the scene's ground truth."""
        key = self._map_key(ref_key, draw)
        out = self.work / "maps" / key
        t0 = time.perf_counter()
        if not (out / "localizer.npz").is_file():  # build_map swaps a complete map in
            make_map(scene, ref, out, self.matcher, self.max_reference, guided=True, overwrite=True,
                     seed=draw)
            self.built["maps"] += 1
        self.timings["maps_s"] += time.perf_counter() - t0
        return AlignedMap(out, MapInfo.read(out), *align_map(out, ref, scene))

    def scene_result(self, scene: Path, method: str) -> dict[str, Any]:
        """``method`` on ``scene``: per map draw, the per-query rows and the map's summary
        (each cached)."""
        ref, qry, ref_key, qry_key = self.images(scene, method)
        choice = self.denoise_choice(scene, method)
        return {"scene": str(scene), "method": method, **({"denoise": choice} if choice else {}),
                "draws": [self._draw_result(scene, method, ref, qry, ref_key, qry_key, d)
                          for d in range(self.map_draws)]}

    def _draw_result(self, scene: Path, method: str, ref: Images, qry: Images, ref_key: str,
                     qry_key: str, draw: int) -> dict[str, Any]:
        # a points result keeps its old key (earlier caches stay valid); a lines result keys on
        # the line matches' inlier threshold too (line results at another threshold are others)
        parts = (self._map_key(ref_key, draw), qry_key) + (
            () if self.query == "points" else (self.query, MAX_LINE_ERROR_PX))
        res_path = self.work / "results" / f"{_digest('result', *parts)}.json"
        if res_path.is_file():  # the same content under another path is the same result
            return {**json.loads(res_path.read_text()), "scene": str(scene)}
        try:
            amap = self.aligned_map(scene, ref, ref_key, draw)
        except EvtoolError as e:  # no map (e.g. images without structure): every query fails
            out = {"scene": str(scene), "method": method, "draw": draw, "map_error": str(e),
                   "num_queries": len(qry.names), "num_localized": 0, "accuracy": 0.0,
                   "queries": [{"name": n, "t_us": t, "status": "no map", "inliers": 0,
                                "t_err_m": float("inf"), "r_err_deg": float("inf")}
                               for n, t in zip(qry.names, qry.times_us, strict=True)]}
        else:
            t0 = time.perf_counter()
            scored = score_queries(amap, scene, qry, self.query)
            self.timings["scoring_s"] += time.perf_counter() - t0
            out = {**scored, **amap.summary(), "method": method, "scene": str(scene), "draw": draw}
        tmp = res_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(out))
        os.replace(tmp, res_path)
        self.built["results"] += 1
        return out


def run_table(scenes: Iterable[Path], runner: TableRunner, tables: Sequence[str] = ("b", "c", "a"),
              progress_enabled: bool | None = None) -> dict[str, Any]:
    """Every cell of ``tables`` over ``scenes`` (grouped by condition); the JSON report."""
    from runtime.progress import progress

    scenes = [Path(s) for s in scenes]
    for s in scenes:
        if not (s / "scene.yaml").is_file() and not (s / "groundtruth.txt").is_file():
            raise EvtoolError(f"{s}: not a scene directory (no scene.yaml / groundtruth.txt)")
    for t in tables:
        if t not in TABLES:
            raise EvtoolError(f"unknown table {t!r} (expected some of {', '.join(TABLES)})")
    methods = list(dict.fromkeys(m for t in tables for m in TABLES[t][1]))
    condition = {s: scene_condition(s) for s in scenes}
    conditions = list(dict.fromkeys(condition.values()))
    conditions.sort(key=_condition_order)
    cells = {(m, c): Cell(m, c) for m in methods for c in conditions}
    per_scene: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    todo = [(s, m) for s in scenes for m in methods if runner.available(m, s)]
    runnable = {(m, condition[s]) for s, m in todo}  # a cell with none of its scenes: "not run"
    with progress("eval table", total=len(todo), unit="cells", enabled=progress_enabled) as bar:
        for scene, method in todo:
            res = runner.scene_result(scene, method)
            cell = cells[(method, condition[scene])]
            cell.scenes.append(scene.name)
            cell.per_scene.append([d["queries"] for d in res["draws"]])
            per_scene.append({**res, "draws": [
                {k: v for k, v in d.items() if k not in ("queries", "reference_centers", "scene",
                                                          "method")} for d in res["draws"]]})
            bar.advance()
    return {"tables": {t: {"title": TABLES[t][0], "methods": list(TABLES[t][1])} for t in tables},
            "conditions": conditions,
            "cells": [cells[k].summary() | {"available": k in runnable} for k in cells],
            "per_scene": per_scene, "seconds": round(time.perf_counter() - t0, 1),
            "timings": {k: round(v, 1) for k, v in runner.timings.items()},
            "built": dict(runner.built),
            "settings": {"fraction": runner.fraction, "stride": runner.stride,
                         "max_reference": runner.max_reference, "matcher": runner.matcher,
                         "denoise": runner.denoise, "query": runner.query,
                         "map_draws": runner.map_draws}}


MIN_QUERIES = 30  # a cell of fewer queries is printed, but marked: too few to mean anything



def _cell_text(c: dict[str, Any]) -> str:
    if not c.get("available", True):
        return "not run"
    if not c.get("num_queries"):
        return "—"
    lo, hi = c["accuracy_95"]
    draws = c.get("draw_accuracy") or []
    spread = (f", {len(draws)} maps {min(draws):.2f}–{max(draws):.2f}" if len(draws) > 1 else "")
    text = (f"{c['accuracy']:.2f} [{lo:.2f}, {hi:.2f}] ({c['num_queries']} q, {c['num_scenes']} s"
            f"{spread})")
    return f"*{text}: too few queries*" if c["num_queries"] < MIN_QUERIES else text


def _condition_order(c: str) -> tuple[int, str]:
    preset = c.split("@")[0].split("+")[0]
    return (list(CONDITIONS).index(preset) if preset in CONDITIONS else len(CONDITIONS), c)


def condition_label(c: str) -> str:
    """``low light (`dark`)``; ``low light, 0.01 of full light (`dark@0.01`)``;
    ``low light, log_eps 0.0003 (`dark+log_eps=0.0003`)``."""
    head, *changes = c.split("+")
    preset, _, light = head.partition("@")
    parts = [CONDITIONS.get(preset, preset)] + ([f"{light} of full light"] if light else [])
    parts += [ch.replace("=", " ") for ch in changes]
    return f"{', '.join(parts)} (`{c}`)"


def to_markdown(report: dict[str, Any]) -> str:
    """The report's tables: accuracy [95% interval] (queries, scenes) per cell, then the median
    errors and localized share."""
    conds = report["conditions"]
    cells = {(c["method"], c["condition"]): c for c in report["cells"]}
    head = "| | " + " | ".join(condition_label(c) for c in conds) + " |"
    rule = "| --- |" + " --- |" * len(conds)
    out = []
    for t in report["tables"].values():
        out += [f"### {t['title']}", "", "accuracy at 0.1 m / 5° [95% interval] (queries, scenes)",
                "", head, rule]
        for m in t["methods"]:
            out.append(f"| {METHODS[m].label if m in METHODS else m} | "
                       + " | ".join(_cell_text(cells[(m, c)]) for c in conds) + " |")
        out.append("")
    out += ["### median t / R error, localized share", "", head, rule]
    for m in dict.fromkeys(m for t in report["tables"].values() for m in t["methods"]):
        row = []
        for c in conds:
            x = cells[(m, c)]
            row.append(f"{x['t_err_median_m']:.3f} m / {x['r_err_median_deg']:.2f}° / "
                       f"{x['localized']:.2f}" if x.get("num_queries") else "—")
        out.append(f"| {METHODS[m].label if m in METHODS else m} | " + " | ".join(row) + " |")
    tm = report["timings"]
    settings = report.get("settings", {})
    dn = settings.get("denoise", settings.get("denoise_us"))  # denoise_us: reports before auto
    chosen = {Path(r["scene"]).name: r["denoise"] for r in report["per_scene"] if r.get("denoise")}
    if chosen:  # auto, given or the default for the public network and the baselines
        on = sorted(k for k, v in chosen.items() if v["chosen_us"] is not None)
        rates = ", ".join(f"{k} {v['removed_hz_per_pixel']:.1f}" for k, v in sorted(chosen.items()))
        how = ("" if dn == AUTO
               else " (the default for the public network and the baselines; a run keeps its own)")
        out += ["", f"event rows with the background-activity filter where `auto` chose it{how} "
                f"(removed Hz/pixel >= {AUTO_MIN_REMOVED_HZ}: on in {', '.join(on) or 'no scene'}; "
                f"measured: {rates})"]
    elif dn:
        out += ["", f"event rows after the background-activity filter (dt {dn / 1000:g} ms)"]
    elif dn == 0:
        out += ["", "event rows without the background-activity filter (`--denoise-ms off`)"]
    if any(0 < c.get("num_queries", 0) < MIN_QUERIES for c in report["cells"]):
        out += ["", f"*italics*: fewer than {MIN_QUERIES} queries, too few to tell cells apart "
                "(simulate longer scenes or more seeds)"]
    query = report.get("settings", {}).get("query", "points")
    if query != "points":
        out += ["", f"queries sent as {query} (`--query {query}`)"]
    out += ["", f"{len(report['per_scene'])} scene × method runs in {report['seconds']:.0f} s "
            f"(images {tm['images_s']:.0f} s, maps {tm['maps_s']:.0f} s, scoring "
            f"{tm['scoring_s']:.0f} s; built now: {report['built']})", ""]
    return "\n".join(out)
