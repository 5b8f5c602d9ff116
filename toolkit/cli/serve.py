"""The server: evtool serve (KServe v2) and evtool triton."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.common import (
    app,
    given_options,
)


def _tokens(token: list[str] | None, token_file: Path | None) -> list[str]:
    import os

    from runtime.server.app import load_tokens

    return load_tokens(token, token_file, os.environ.get("EVTOOL_TOKENS"))


@app.command()
def serve(
    server_bundle: Annotated[Path, typer.Argument(help="Server bundle directory.")],
    host: Annotated[str, typer.Option(help="Address to bind.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535, help="Port.")] = 8000,
    token: Annotated[list[str] | None, typer.Option(
        help="Accepted bearer token (repeatable; visible in `ps`: prefer --token-file or "
             "EVTOOL_TOKENS).")] = None,
    token_file: Annotated[Path | None, typer.Option(
        "--token-file", help="One token per line (keep it 0600).")] = None,
    threads: Annotated[int, typer.Option(min=1, help="onnxruntime threads per request.")] = 1,
    workers: Annotated[int | None, typer.Option(
        min=1, help="Inference runners: batches computed at once (default 4).")] = None,
    max_batch: Annotated[int | None, typer.Option(
        "--max-batch", min=1, help="Windows of different sequences stacked into one onnxruntime "
        "call (default 1: no batching; results are identical either way).")] = None,
    max_sequences: Annotated[int | None, typer.Option(
        "--max-sequences", min=1, help="Live stream sequences per token (default 64).")] = None,
    max_state_mb: Annotated[float | None, typer.Option(
        "--max-state-mb", min=1, help="Recurrent state held per token, MB (default 268).")] = None,
    idle_timeout: Annotated[float | None, typer.Option(
        "--idle-timeout", help="Seconds before an idle sequence is dropped (default 60).")] = None,
    max_pending: Annotated[int | None, typer.Option(
        "--max-pending", min=1, help="Infer requests admitted at once; beyond: 503 (default 64).")] = None,
    max_pending_per_token: Annotated[int | None, typer.Option(
        "--max-pending-per-token", min=1, help="Infer requests one token may have in progress; "
        "bodies still arriving included; beyond: 503, other tokens still served (default 32).")] = None,
    max_connections: Annotated[int | None, typer.Option(
        "--max-connections", min=1, help="Open connections (default 256).")] = None,
    header_timeout: Annotated[float | None, typer.Option(
        "--header-timeout", min=0.1, help="Seconds a connection has to send a request head "
        "(default 10).")] = None,
    body_timeout: Annotated[float | None, typer.Option(
        "--body-timeout", min=0.1, help="Seconds a request has to send its whole body after its "
        "head; beyond: 408 (default 30).")] = None,
    max_running_per_token: Annotated[int | None, typer.Option(
        "--max-running-per-token", min=1, help="Infer requests of one token running at once while "
        "other tokens are active; its others wait their turn, taken in turn with other tokens' "
        "(default: its share of the cores; a token alone: every inference thread but one).")] = None,
    max_unread_mb: Annotated[float | None, typer.Option(
        "--max-unread-mb", min=0.001, help="Answers one token's clients may leave unread, MB; "
        "beyond: 503 for that token (default 33).")] = None,
    write_timeout: Annotated[float | None, typer.Option(
        "--write-timeout", min=0.1, help="Seconds a client may stop reading its answer before its "
        "connection is closed (default 30).")] = None,
    ssl_certfile: Annotated[Path | None, typer.Option(
        "--ssl-certfile", help="TLS certificate (PEM).")] = None,
    ssl_keyfile: Annotated[Path | None, typer.Option("--ssl-keyfile", help="TLS private key (PEM).")] = None,
) -> None:
    """Serve the middle part (and the localizer, once mapped) over KServe v2 / HTTP(S)."""
    from runtime.server.serve import serve as run
    from runtime.server.server_limits import ServingLimits

    limits = ServingLimits(**given_options(
        max_sequences=max_sequences, idle_timeout_s=idle_timeout, workers=workers,
        max_batch=max_batch, max_pending=max_pending, max_connections=max_connections,
        max_pending_per_token=max_pending_per_token, header_timeout_s=header_timeout,
        body_timeout_s=body_timeout, max_running_per_token=max_running_per_token,
        write_timeout_s=write_timeout,
        max_unread_bytes_per_token=None if max_unread_mb is None else int(max_unread_mb * 1e6),
        max_state_bytes=None if max_state_mb is None else int(max_state_mb * 1e6)))
    run(server_bundle, host=host, port=port, tokens=_tokens(token, token_file), threads=threads,
        limits=limits, ssl_certfile=ssl_certfile, ssl_keyfile=ssl_keyfile)


@app.command("triton")
def triton_cmd(
    server_bundle: Annotated[Path, typer.Argument(help="Server bundle directory.")],
    http_port: Annotated[int, typer.Option("--http-port", min=1, max=65535)] = 8000,
    grpc_port: Annotated[int, typer.Option("--grpc-port", min=1, max=65535)] = 8001,
    metrics_port: Annotated[int, typer.Option("--metrics-port", min=1, max=65535)] = 8002,
    host: Annotated[str, typer.Option(
        "--host", help="Address to bind (default this machine only: tritonserver has no "
                       "authentication; 0.0.0.0 only behind an authenticating proxy).")
                    ] = "127.0.0.1",
) -> None:
    """Serve the bundle's python-backend repository on the real tritonserver (`make triton`).

    No authentication: it listens on 127.0.0.1 unless --host says otherwise; put an
    authenticating proxy in front (docs/serve.md)."""
    import os

    from runtime.bundle import load_bundle
    from toolkit.triton import triton_command

    bundle = load_bundle(server_bundle, kind="server")
    argv, env = triton_command(bundle.root / "triton-python", http_port=http_port, grpc_port=grpc_port,
                               metrics_port=metrics_port, host=host)
    exposed = "" if host in ("127.0.0.1", "localhost", "::1") else \
        " -- reachable from other machines: put an authenticating proxy in front"
    typer.echo(f"tritonserver on http://{host}:{http_port} (gRPC {grpc_port}); no authentication"
               f"{exposed}", err=True)
    os.execvpe(argv[0], argv, env)
