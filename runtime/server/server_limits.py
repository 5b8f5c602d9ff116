"""Serving defaults shared by ``evtool serve``, the exported Triton configuration and the CLI
(one place, so they cannot drift). docs/serve.md explains each bound."""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_MAX_SEQUENCES = 64  # live stream-mode sequences per token (its least recently used go)
DEFAULT_IDLE_TIMEOUT_S = 60.0  # a stream sequence unused this long is dropped


@dataclass(frozen=True)
class ServingLimits:
    """Every bound of ``evtool serve``; each is reported once in the log when it is hit."""

    max_sequences: int = DEFAULT_MAX_SEQUENCES  # per token: one token never evicts another's
    max_state_bytes: int = 256 << 20  # per token, recurrent state held for its sequences
    idle_timeout_s: float = DEFAULT_IDLE_TIMEOUT_S
    max_block: int = 64  # windows per block-mode request
    workers: int = 4  # inference runners: batches computed at once (onnxruntime releases the GIL)
    # windows of different sequences stacked into one onnxruntime call; 1: none. Off by default:
    # on the CPU provider it measured no faster (bench/serve.py, docs/serve.md)
    max_batch: int = 1
    max_pending: int = 64  # infer requests admitted at once (body in, waiting or running); beyond: 503
    # per token, bodies still arriving included: a token sending slow bodies holds only its share
    max_pending_per_token: int = 32
    max_connections: int = 256  # open sockets; beyond: closed at once
    header_timeout_s: float = 10.0  # a connection must send a complete request head this fast
    body_timeout_s: float = 30.0  # and its whole body (from the head to the last byte)
    json_offload_bytes: int = 256 << 10  # JSON bodies larger than this are parsed in a process


DEFAULT_LIMITS = ServingLimits()
