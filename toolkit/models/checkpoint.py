"""Checkpoint loading and saving.

Accepted files:

- E2VID's published layout (``E2VID_lightweight.pth.tar``): a torch file holding a dict with
  ``arch`` ("E2VIDRecurrent"), ``model`` (the config dict) and ``state_dict``. It is loaded with
  ``torch.load(weights_only=True)``; a file that needs full unpickling is refused unless the
  caller opts in with ``allow_unsafe=True`` (CLI: ``--unsafe-load``), which warns.
- Ours: a ``.safetensors`` file whose header metadata holds ``arch``, ``model`` (JSON) and any
  extra provenance; no pickle at all.

Every load checks the state dict against the architecture the config builds, and names the
first missing, unexpected or misshapen tensor.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pickle
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from runtime.bundle import WATERMARK_FILE
from runtime.device.watermark import load_watermark
from runtime.errors import EvtoolError
from runtime.outputs import read_yaml_mapping, write_private
from toolkit.models.e2vid import E2VIDConfig, E2VIDRecurrent

log = logging.getLogger(__name__)

FORMAT = "evtool-e2vid-1"


def _check_state_dict(model: torch.nn.Module, sd: dict[str, torch.Tensor], path: Path) -> None:
    expected = model.state_dict()
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    if missing:
        raise EvtoolError(f"{path}: checkpoint misses tensor {missing[0]!r}"
                          + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
    if unexpected:
        raise EvtoolError(f"{path}: checkpoint has unexpected tensor {unexpected[0]!r}"
                          + (f" (and {len(unexpected) - 1} more)" if len(unexpected) > 1 else ""))
    for k, v in expected.items():
        if tuple(sd[k].shape) != tuple(v.shape):
            raise EvtoolError(f"{path}: tensor {k!r} has shape {tuple(sd[k].shape)}, the config "
                              f"needs {tuple(v.shape)}")


def build_model(config: E2VIDConfig | dict[str, Any], state_dict: dict[str, torch.Tensor],
                source: Path) -> E2VIDRecurrent:
    if not isinstance(config, E2VIDConfig):
        known = {f.name for f in dataclasses.fields(E2VIDConfig)}
        extra = sorted(set(config) - known)
        if extra:
            log.warning("%s: ignoring config keys this architecture does not use: %s", source,
                        ", ".join(extra))
        config = {k: v for k, v in config.items() if k in known}
    try:
        cfg = config if isinstance(config, E2VIDConfig) else E2VIDConfig.from_dict(dict(config))
    except (TypeError, ValueError) as e:
        raise EvtoolError(f"{source}: bad model config ({e})") from None
    model = E2VIDRecurrent(cfg)
    sd = {k: v for k, v in state_dict.items()}
    _check_state_dict(model, sd, source)
    model.load_state_dict(sd)
    model.eval()
    return model


def load_checkpoint(path: str | Path, *, allow_unsafe: bool = False
                    ) -> tuple[E2VIDRecurrent, dict[str, Any]]:
    """Load a model and its metadata (``arch``, ``model`` config, provenance)."""
    path = Path(path)
    if not path.is_file():
        raise EvtoolError(f"{path}: no such checkpoint")
    if path.suffix == ".safetensors":
        from safetensors import safe_open
        from safetensors.torch import load_file

        try:
            with safe_open(str(path), framework="pt") as f:
                meta = dict(f.metadata() or {})
            sd = {k: v.float() if v.dtype == torch.float16 else v
                  for k, v in load_file(str(path)).items()}
        except Exception as e:
            raise EvtoolError(f"{path}: not a readable safetensors file ({e})") from None
        if meta.get("format") != FORMAT or "model" not in meta:
            raise EvtoolError(f"{path}: safetensors file is not an evtool E2VID checkpoint")
        info: dict[str, Any] = {k: (json.loads(v) if k in ("model", "extra") else v)
                                for k, v in meta.items()}
        return build_model(info["model"], sd, path), info
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, AttributeError) as e:
        if not allow_unsafe:
            raise EvtoolError(
                f"{path}: the checkpoint needs full unpickling, which can run arbitrary code; "
                "refused. If you trust the file, pass --unsafe-load (allow_unsafe=True)"
                f" [{type(e).__name__}]") from None
        warnings.warn(f"{path}: loading with full unpickling (allow_unsafe=True)", stacklevel=2)
        raw = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(raw, dict) or "state_dict" not in raw or "model" not in raw:
        raise EvtoolError(f"{path}: expected a dict with 'arch', 'model' and 'state_dict' "
                          "(E2VID's published layout)")
    arch = raw.get("arch", "E2VIDRecurrent")
    if arch != "E2VIDRecurrent":
        raise EvtoolError(f"{path}: arch {arch!r} is not supported (only E2VIDRecurrent)")
    model = build_model(raw["model"], raw["state_dict"], path)
    return model, {"arch": arch, "model": dict(raw["model"]),
                   **{k: v for k, v in raw.items() if k not in ("state_dict", "model", "arch")}}


def save_checkpoint(model: E2VIDRecurrent, path: str | Path, extra: dict[str, Any] | None = None,
                    *, half: bool = False, private: bool = False) -> Path:
    """Write ``model`` as a safetensors checkpoint with its config in the header
    (``half``: floating tensors stored as float16, loaded back as float32; ``private``: the file
    is 0600 from its creation, for a private network Θ')."""
    from safetensors.torch import save

    path = Path(path)
    if path.suffix != ".safetensors":
        raise EvtoolError(f"{path}: our checkpoints are .safetensors files")
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, "arch": "E2VIDRecurrent", "model": json.dumps(model.cfg.to_dict()),
            "extra": json.dumps(extra or {})}
    sd = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    if half:
        sd = {k: v.half() if v.is_floating_point() else v for k, v in sd.items()}
    data = save(sd, metadata=meta)
    if private:
        return write_private(path, data)
    path.write_bytes(data)
    return path


def save_published_layout(model: E2VIDRecurrent, path: str | Path) -> Path:
    """Write the E2VID published layout (``arch``/``model``/``state_dict`` torch dict)."""
    path = Path(path)
    torch.save({"arch": "E2VIDRecurrent", "model": model.cfg.to_dict(),
                "state_dict": model.state_dict()}, path)
    return path


SHIPPED_BASE = Path(__file__).resolve().parents[2] / "models" / "base-small.safetensors"
"""The public base every command defaults to (models/README.md has its provenance)."""

RUN_MODEL = "model.safetensors"
RUN_CONFIG = "config.yaml"


def load_run(run_dir: str | Path, *, allow_unsafe: bool = False
             ) -> tuple[E2VIDRecurrent, dict[str, Any]]:
    """The model of a run directory (``evtool retrain`` / ``pretrain`` output)."""
    run_dir = Path(run_dir)
    path = run_dir / RUN_MODEL
    if not path.is_file():
        raise EvtoolError(f"{run_dir}: not a run directory (no {RUN_MODEL})")
    return load_checkpoint(path, allow_unsafe=allow_unsafe)


def load_run_watermark(run_dir: str | Path) -> np.ndarray | None:
    """The run's secret noise watermark [B, H, W] float32, if it has one."""
    p = Path(run_dir) / WATERMARK_FILE
    return load_watermark(p) if p.is_file() else None


def load_run_config(run: str | Path) -> dict[str, Any]:
    """A retrain run's ``config.yaml``: its settings, sensor size, block spec and split."""
    path = Path(run) / RUN_CONFIG
    data = read_yaml_mapping(path, f"{run}: not a retrain run (no {RUN_CONFIG})",
                             "retrain run configuration")
    if "retrain" not in data:
        raise EvtoolError(f"{path}: not a retrain run configuration")
    return data
