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
    # infer requests of one token running at once while other tokens are active (None: its
    # share of the cores; alone, a token may use every thread), the threads taken in turn by
    # token (runtime.server.fair_pool): one token's flood leaves threads and cores to the others
    max_running_per_token: int | None = None
    # bytes of answers one token's clients have not read yet (held in the server until they
    # are): beyond, its next requests get 503 (one answer larger than this is still sent)
    max_unread_bytes_per_token: int = 32 << 20
    # bytes of the bodies of one token's requests in progress (queued ones included): beyond,
    # its next requests get 503 (one body larger than this is still taken)
    max_body_bytes_per_token: int = 32 << 20
    # a 503 (a limit reached) is answered after this delay: a client that ignores Retry-After
    # and asks again at once costs the server a few requests a second, not hundreds
    refusal_delay_s: float = 0.25
    write_timeout_s: float = 30.0  # an answer the client stops reading this long: connection closed
    max_connections: int = 256  # open sockets; beyond: closed at once
    header_timeout_s: float = 10.0  # a connection must send a complete request head this fast
    body_timeout_s: float = 30.0  # and its whole body (from the head to the last byte)
    json_offload_bytes: int = 256 << 10  # JSON bodies larger than this are parsed in a process


    @property
    def infer_threads(self) -> int:
        """Threads that run infer requests: enough for every runner's batch."""
        return self.workers * max(self.max_batch, 1)




DEFAULT_LIMITS = ServingLimits()
