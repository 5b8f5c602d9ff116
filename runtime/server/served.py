"""What the KServe layer (:mod:`runtime.server.app`) serves: models behind one protocol
(:class:`ServedModel`) in a :class:`ModelRegistry`, and the checks every model's inputs share."""

from __future__ import annotations

import logging
from typing import Any, Protocol

import numpy as np

from runtime.errors import EvtoolError
from runtime.kserve import ProtocolError

log = logging.getLogger("evtool.server")

MODEL_VERSION = "1"


class LogOnce:
    """Log each named condition once (a flood of bad clients must not flood the log)."""

    def __init__(self) -> None:
        self.seen: set[str] = set()

    def __call__(self, key: str, message: str, *args: object) -> None:
        if key not in self.seen:
            self.seen.add(key)
            log.warning(message + " (logged once)", *args)


class ServedModel(Protocol):
    """What the KServe layer asks of a model: its metadata, readiness, one inference, the
    largest legal request body, a line for the log, and closing at shutdown."""

    name: str

    def metadata(self) -> dict[str, Any]: ...

    def ready(self) -> bool: ...

    def infer(self, inputs: dict[str, np.ndarray], params: dict[str, Any], client: str
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]: ...

    def max_request_bytes(self) -> int: ...

    def summary(self) -> str | None: ...

    def close(self) -> None: ...


class ModelRegistry:
    def __init__(self) -> None:
        self.models: dict[str, ServedModel] = {}

    def add(self, model: ServedModel) -> None:
        if model.name in self.models:
            raise EvtoolError(f"model {model.name!r} registered twice")
        self.models[model.name] = model

    def get(self, name: str, version: str | None = None) -> ServedModel:
        model = self.models.get(name)
        if model is None:
            raise ProtocolError(f"unknown model {name[:64]!r} (serving: {', '.join(self.models)})", 404)
        if version is not None and version != MODEL_VERSION:
            raise ProtocolError(f"model {name} has no version {version[:16]!r} (versions: "
                                f"{MODEL_VERSION})", 404)
        return model


def check_finite(name: str, x: np.ndarray) -> None:
    """Refuse NaN/Inf before a tensor touches any state."""
    if x.dtype.kind == "f" and not np.isfinite(x).all():
        raise ProtocolError(f"{name} holds non-finite values (NaN or Inf)")


def flag(params: dict[str, Any], key: str) -> bool:
    v = params.get(key, False)
    if not isinstance(v, bool):
        raise ProtocolError(f"parameter {key!r} must be true or false")
    return v
