"""Running the server bundle's ``triton-python/`` repository on the real Triton server.

``make triton`` unpacks the ``tritonserver`` binary (2.51) that the ``nvidia-pytriton`` wheel
ships, with its libraries and the Python-backend stubs, into ``.triton/`` (the wheel is not
pip-installed: pytriton itself pins numpy < 2, the binaries do not need it). Without a GPU
Triton logs CUDA warnings and serves on the CPU. :func:`triton_command` gives the command and
environment: ``LD_LIBRARY_PATH`` to the wheel's libraries, the stub for this Python copied into
the python backend, and this interpreter first on ``PATH`` (the stub imports numpy and
onnxruntime from the ``python3`` it finds). That interpreter is ``.triton/env`` (numpy < 2 and
onnxruntime): measured, the wheel's stub returns every output tensor **empty** (0 bytes, HTTP
200) when the numpy on its ``PATH`` is 2.x, and correct outputs with numpy 1.26.

Triton has no bearer tokens: deploy it behind an authenticating proxy, or keep ``evtool serve``
in front of it (docs/serve.md).
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

from runtime.errors import EvtoolError

REPO = Path(__file__).resolve().parents[1]
PYTRITON_WHEEL = "nvidia-pytriton==0.7.0"


def triton_home() -> Path | None:
    """The unpacked wheel: ``EVTOOL_TRITON_HOME`` or the repository's ``.triton/``."""
    home = Path(os.environ.get("EVTOOL_TRITON_HOME", REPO / ".triton"))
    return home if (home / ".unpacked").is_file() else None  # written last by `make triton`


def triton_command(model_repository: Path, *, http_port: int, grpc_port: int, metrics_port: int,
                   home: Path | None = None, host: str = "127.0.0.1"
                   ) -> tuple[list[str], dict[str, str]]:
    """tritonserver's argv and environment, its HTTP and gRPC ports bound to ``host`` (this
    machine only by default: tritonserver has no authentication)."""
    home = home or triton_home()
    if home is None:
        raise EvtoolError("no tritonserver: run `make triton` (or set EVTOOL_TRITON_HOME)")
    server = home / "pytriton" / "tritonserver"
    version = sorted((home / "env" / "lib").glob("python3.*"))
    minor = version[0].name.removeprefix("python") if version else \
        f"{sys.version_info.major}.{sys.version_info.minor}"
    stub = server / "python_backend_stubs" / minor / "triton_python_backend_stub"
    if not stub.is_file():
        raise EvtoolError(f"the wheel has no Python-backend stub for Python {sys.version_info[:2]}")
    target = server / "backends" / "python" / "triton_python_backend_stub"
    if not target.is_file() or target.stat().st_size != stub.stat().st_size:
        shutil.copyfile(stub, target)
        target.chmod(0o755)
    env = dict(os.environ)
    libs = str(home / "nvidia_pytriton.libs")
    env["LD_LIBRARY_PATH"] = f"{libs}:{env['LD_LIBRARY_PATH']}" if env.get("LD_LIBRARY_PATH") else libs
    python_env = home / "env" / "bin"
    if not (python_env / "python3").exists():
        raise EvtoolError(f"{home}: no python-backend environment (env/, numpy < 2 + onnxruntime): "
                          "run `make triton`")
    env["PATH"] = f"{python_env}:{env.get('PATH', '')}"
    env["PYTHONDONTWRITEBYTECODE"] = "1"  # leave the bundle as exported
    argv = [str(server / "bin" / "tritonserver"), f"--model-repository={model_repository}",
            f"--backend-directory={server / 'backends'}", f"--http-port={http_port}",
            f"--grpc-port={grpc_port}", f"--metrics-port={metrics_port}", "--allow-metrics=false",
            f"--http-address={host}", f"--grpc-address={host}", f"--metrics-address={host}",
            "--log-verbose=0"]
    return argv, env
