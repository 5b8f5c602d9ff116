"""Serving defaults shared by ``evtool serve``, the exported Triton configuration and the CLI
(one place, so they cannot drift)."""

DEFAULT_MAX_SEQUENCES = 64  # live stream-mode sequences held at once (least recently used go)
DEFAULT_IDLE_TIMEOUT_S = 60.0  # a stream sequence unused this long is dropped
