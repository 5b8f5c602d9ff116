"""Bundles on disk (DESIGN §4): manifests, verification, loading (no torch, no onnx).

``device/``: ``manifest.yaml``, ``front.onnx``, ``rear.onnx``, ``watermark.npy`` (files 0600).
``server/``: ``manifest.yaml``, ``middle.onnx``, ``triton/<model>/config.pbtxt`` +
``triton/<model>/1/model.onnx``, and ``map/`` once ``evtool map`` has run.

The manifest records the format version, scene id, export id, sensor and padded size, window /
voxel / filter settings, the split, every tensor's name, shape and dtype, the wire codec,
whether the device holds a watermark, the sha256 of every file, and ``manifest_sha256``: the
sha256 of the canonical (sorted-key JSON) manifest body without that field, so no field can
change unnoticed. :func:`load_bundle` verifies all of it and refuses a mismatch, a listed
file that is missing or outside the bundle (``..``, absolute, through a symbolic link), and a
file that is not listed (except a server bundle's ``map/``, which ``evtool map`` adds later
and the localizer checks on load, and the ``__pycache__/`` Triton's stub writes next to a
listed ``model.py``); the sessions check each graph's tensors against ``tensors``.

The digests are unkeyed: they detect a corrupted or carelessly edited bundle, not a
deliberate forgery (whoever can write the files can rewrite the manifest and its digest).
Keep bundles where only their owner can write (``export`` makes the device's files 0600).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import yaml

from runtime.errors import EvtoolError
from runtime.outputs import OUTPUT_MARKER, read_yaml_mapping

FORMAT_VERSION = 2  # 2: manifest_sha256, every file listed, the watermark flag
MANIFEST = "manifest.yaml"
WATERMARK_FILE = "watermark.npy"  # the device's secret (runtime.device.watermark reads and writes it)
MIDDLE_MODEL = "middle"  # the middle's model name on the wire (evtool serve and Triton)
DIGEST = "manifest_sha256"
LATER = {"server": ("map",)}  # directories added after export (not in the manifest)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class Bundle:
    root: Path
    manifest: dict[str, Any]

    @property
    def kind(self) -> str:
        return str(self.manifest["kind"])

    @property
    def sensor_size(self) -> tuple[int, int]:
        s = self.manifest["sensor"]
        return int(s["width"]), int(s["height"])

    @property
    def padding(self) -> dict[str, int]:
        return {k: int(v) for k, v in self.manifest["padding"].items()}

    @property
    def num_bins(self) -> int:
        return int(self.manifest["voxel"]["num_bins"])

    @property
    def unroll(self) -> int:
        return int(self.manifest["unroll"])

    @property
    def model_name(self) -> str:
        return str(self.manifest.get("model_name", MIDDLE_MODEL))

    @property
    def codec(self) -> str:
        return str(self.manifest["codec"])

    def path(self, name: str) -> Path:
        return self.root / name

    def tensors(self, part: str) -> dict[str, list[dict[str, Any]]]:
        return self.manifest["tensors"][part]

    def watermark(self) -> np.ndarray | None:
        """The device's secret watermark [B, H, W], if the manifest lists one."""
        if not self.manifest.get("watermark"):
            return None
        from runtime.device.watermark import load_watermark  # device code: the server never asks

        w, h = self.sensor_size
        return load_watermark(self.root / WATERMARK_FILE, (self.num_bins, h, w))


def manifest_digest(manifest: dict[str, Any]) -> str:
    body = {k: v for k, v in manifest.items() if k != DIGEST}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _present(root: Path, kind: str, listed: set[str] | None = None) -> set[str]:
    """Every file under ``root`` but the manifest, the output marker ``export`` writes (which
    bundle kind a directory holds: :mod:`runtime.outputs`), a later directory (a server's
    ``map/``) and
    the ``__pycache__/`` that Triton's Python stub writes next to a listed ``model.py``."""
    later = LATER.get(kind, ())
    stubs = {Path(n).parent for n in (listed or ()) if Path(n).name == "model.py"}
    out = set()
    for p in root.rglob("*"):
        rel = p.relative_to(root)
        if not (p.is_file() or p.is_symlink()) or rel.as_posix() in (MANIFEST, OUTPUT_MARKER) \
                or rel.parts[0] in later:
            continue
        if (len(rel.parts) >= 2 and rel.parts[-2] == "__pycache__" and rel.suffix == ".pyc"
                and rel.parent.parent in stubs):
            continue
        out.add(rel.as_posix())
    return out


def _inside(root: Path, name: object) -> bool:
    """A ``files:`` entry names a regular file inside the bundle: relative, no ``..``, no
    symbolic link on the way (a manifest must not make evtool read or hash other files)."""
    if not isinstance(name, str) or not name or "\\" in name:
        return False
    rel = PurePosixPath(name)
    if rel.is_absolute() or ".." in rel.parts or "." in rel.parts:
        return False
    p = root
    for part in rel.parts:
        p = p / part
        if p.is_symlink():
            return False
    return True


def write_manifest(root: Path, manifest: dict[str, Any]) -> Path:
    """Hash every listed file and the manifest body, and write ``manifest.yaml``."""
    files = {}
    for name in manifest["files"]:
        p = root / name
        if not p.is_file():
            raise EvtoolError(f"{root}: bundle file {name} is missing")
        files[name] = sha256_file(p)
    extra = _present(root, str(manifest["kind"]), set(files)) - set(files)
    if extra:
        raise EvtoolError(f"{root}: files not in the bundle's manifest: {', '.join(sorted(extra))}")
    out = dict(manifest, files=files, format_version=FORMAT_VERSION)
    out[DIGEST] = manifest_digest(out)
    path = root / MANIFEST
    path.write_text(yaml.safe_dump(out, sort_keys=False))
    return path


def load_bundle(root: str | Path, *, kind: str | None = None) -> Bundle:
    """Read and verify a bundle: format, kind, every file's presence and sha256."""
    root = Path(root)
    mpath = root / MANIFEST
    manifest = read_yaml_mapping(mpath, f"{root}: not a bundle (no {MANIFEST})", "manifest")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise EvtoolError(f"{mpath}: format version {manifest.get('format_version')!r}, this "
                          f"evtool reads {FORMAT_VERSION}")
    if kind is not None and manifest.get("kind") != kind:
        raise EvtoolError(f"{root}: this is a {manifest.get('kind')!r} bundle, expected {kind!r}")
    for key in ("kind", "export_id", "sensor", "padding", "voxel", "unroll", "split", "codec",
                "tensors", "files", DIGEST):
        if key not in manifest:
            raise EvtoolError(f"{mpath}: manifest lacks {key!r}")
    try:
        digest = manifest_digest(manifest)
    except (TypeError, ValueError):  # a key that is not text (``1: abc``), a value JSON cannot hold
        raise EvtoolError(f"{mpath}: not a manifest evtool wrote (a key that is not text, or a "
                          "value that is not plain data); re-export the bundle") from None
    if manifest[DIGEST] != digest:
        raise EvtoolError(f"{mpath}: the manifest was modified after export (its fields do not "
                          "match manifest_sha256); re-export the bundle")
    files = manifest["files"]
    if not isinstance(files, dict):
        raise EvtoolError(f"{mpath}: 'files' must map names to sha256")
    outside = [str(n)[:80] for n in files if not _inside(root, n)]
    if outside:
        raise EvtoolError(f"{mpath}: 'files' names {outside[0]!r}, not a file inside the bundle "
                          "(a bundle lists only its own files)")
    extra = _present(root, str(manifest["kind"]), set(files)) - set(files)
    if extra:
        raise EvtoolError(f"{root}: files not listed in the manifest: {', '.join(sorted(extra)[:8])} "
                          "(a bundle is used only as exported)")
    if manifest.get("watermark") and WATERMARK_FILE not in files:
        raise EvtoolError(f"{mpath}: the bundle was exported with a watermark but does not list "
                          f"{WATERMARK_FILE}")
    for name, digest in files.items():
        p = root / name
        if not p.is_file():
            raise EvtoolError(f"{root}: {name} is listed in the manifest but missing")
        actual = sha256_file(p)
        if actual != digest:
            raise EvtoolError(f"{root}: {name} does not match its sha256 in the manifest "
                              "(modified or corrupted); re-export the bundle")
    return Bundle(root, manifest)


def check_pair(device: Bundle, server: Bundle) -> None:
    """Refuse a device and server bundle that were not exported together."""
    for key in ("scene_id", "split", "codec", "sensor", "padding", "export_id"):
        if device.manifest.get(key) != server.manifest.get(key):
            raise EvtoolError(f"device bundle {device.root} and server bundle {server.root} "
                              f"differ in {key!r}: they were not exported together")
