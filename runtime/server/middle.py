"""The middle of the split as a served model: KServe parameters in, the middle graph run per
window (batched across requests), the recurrent state kept per sequence (stream mode,
:mod:`runtime.server.sequences`) or per request (block mode)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from runtime.bundle import Bundle
from runtime.kserve import ProtocolError, datatype_of
from runtime.server.batcher import WindowBatcher
from runtime.server.sequences import Sequence, SequenceStore, sequence_index, sequence_key, window_digest
from runtime.server.served import MODEL_VERSION, LogOnce, check_finite, flag
from runtime.server.server_limits import DEFAULT_LIMITS, ServingLimits
from runtime.split_runtime import PartSession, middle_window, run_middle_block


class MiddleModel:
    """The middle part: stream mode (stateful sequences) and block mode (stateless)."""

    platform = "onnxruntime_onnx"

    def __init__(self, bundle: Bundle, *, threads: int = 1, limits: ServingLimits = DEFAULT_LIMITS,
                 once: LogOnce | None = None) -> None:
        self.bundle = bundle
        self.name = bundle.model_name
        self.part = PartSession.of(bundle, "middle", threads)
        # windows of concurrent sequences share onnxruntime calls (runtime/server/batcher.py)
        self.batcher = (WindowBatcher(self.part, "front_out", "middle_out",
                                      max_batch=limits.max_batch, runners=limits.workers)
                        if limits.max_batch > 1 else None)
        spec = bundle.tensors("middle")
        self.input = next(t for t in spec["inputs"] if t["name"] == "front_out")
        self.output = next(t for t in spec["outputs"] if t["name"] == "middle_out")
        self.in_dtype = np.dtype(self.input["dtype"])
        self.limits = limits
        # a live sequence holds its recurrent state and its last answer (for a repeated window)
        answer = int(np.prod([d if isinstance(d, int) else 1 for d in self.output["shape"]]))
        self.state_bytes = (sum(a.nbytes for a in self.part.zero_states().values())
                            + answer * np.dtype(self.output["dtype"]).itemsize)
        # per token: the count cap, lowered to what the byte budget holds
        self.max_sequences = max(1, min(limits.max_sequences,
                                        limits.max_state_bytes // max(self.state_bytes, 1)))
        self.sequences = SequenceStore(self.max_sequences, limits.idle_timeout_s, once)

    # -- metadata
    def metadata(self) -> dict[str, Any]:
        def entry(t: dict[str, Any]) -> dict[str, Any]:
            return {"name": t["name"], "datatype": datatype_of(np.zeros(0, t["dtype"])),
                    "shape": t["shape"]}

        return {"name": self.name, "versions": [MODEL_VERSION], "platform": self.platform,
                "inputs": [entry(self.input)], "outputs": [entry(self.output)],
                "parameters": {"export_id": self.bundle.manifest.get("export_id", ""),
                               "max_sequences_per_token": self.max_sequences,
                               "state_bytes_per_sequence": self.state_bytes,
                               "sequence_idle_timeout_s": self.limits.idle_timeout_s,
                               "max_block_windows": self.limits.max_block}}

    def ready(self) -> bool:
        return True

    def max_request_bytes(self) -> int:
        """The largest legal block request, with room for the header."""
        per = int(np.prod(self.input["shape"])) * self.in_dtype.itemsize
        return per * self.limits.max_block + (1 << 16)

    def summary(self) -> str | None:
        return (f"sequences: at most {self.max_sequences} per token, {self.state_bytes / 1e6:.1f} MB "
                f"of state each, {self.limits.idle_timeout_s:g} s idle timeout")

    def close(self) -> None:
        if self.batcher is not None:
            self.batcher.close()

    # -- inference
    def _window(self, x: np.ndarray, states: dict[str, np.ndarray]
                ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """One window: (wire [1, ...], states) -> (middle output, new states)."""
        if self.batcher is not None:
            return self.batcher.run(x, states)
        return middle_window(self.part, x, states)

    def _check(self, x: np.ndarray, block: bool) -> None:
        want = list(self.input["shape"])
        if x.dtype != self.in_dtype:
            raise ProtocolError(f"front_out must be {datatype_of(np.zeros(0, self.in_dtype))}, "
                                f"got {datatype_of(x)}")
        shape = list(x.shape)
        if block:
            if (len(shape) != len(want) or shape[1:] != want[1:]
                    or not 1 <= shape[0] <= self.limits.max_block):
                raise ProtocolError(f"block mode: front_out must be [T, {', '.join(map(str, want[1:]))}]"
                                    f" with 1 <= T <= {self.limits.max_block}, got {shape}")
        elif shape != want:
            raise ProtocolError(f"stream mode: front_out must be {want}, got {shape}")
        check_finite("front_out", x)

    def infer(self, inputs: dict[str, np.ndarray], params: dict[str, Any], client: str
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        # everything is validated before any state is read or written
        if set(inputs) != {"front_out"}:
            raise ProtocolError(f"model {self.name} takes exactly one input 'front_out', got "
                                f"{sorted(inputs)[:8]}")
        x = inputs["front_out"]
        seq_id = params.get("sequence_id")
        key = sequence_key(seq_id)
        outputs = params.get("block_outputs", "last")
        if outputs not in ("last", "all"):
            raise ProtocolError("parameter 'block_outputs' must be \"last\" or \"all\"")
        if key is None:
            if "sequence_index" in params or params.get("sequence_start") or params.get("sequence_end"):
                raise ProtocolError("sequence_index, sequence_start and sequence_end need a sequence_id")
            self._check(x, block=True)
            outs = run_middle_block(self.part, (x[t:t + 1] for t in range(x.shape[0])),
                                    outputs == "all", self._window)
            return {"middle_out": np.concatenate(outs)}, {}
        start, end = flag(params, "sequence_start"), flag(params, "sequence_end")
        index = sequence_index(params)
        if start and index not in (None, 0):
            raise ProtocolError("sequence_start goes with sequence_index 0")
        self._check(x, block=False)
        digest = window_digest(x) if index is not None else b""
        if start:
            live = self.sequences.live(client, key)
            if live is not None and index == 0:
                with live.lock:  # the first window again (its answer was lost): the same answer
                    if live.windows == 1 and live.last_digest == digest and live.last_out is not None:
                        return {"middle_out": live.last_out}, {"sequence_id": seq_id}
            # the new sequence enters the store only once its first window ran; a live one
            # under the same id is replaced (or, with sequence_end, ended)
            seq = Sequence(self.part.zero_states(), time.monotonic())
            out, seq.states = self._window(x, seq.states)
            seq.windows, seq.last_digest, seq.last_out = 1, digest, out
            if end:
                self.sequences.end(client, key)
            else:
                self.sequences.begin(client, key, seq)
        else:
            seq = self.sequences.held(client, key)
            with seq.lock:
                if index is not None and index == seq.windows - 1:
                    if digest != seq.last_digest or seq.last_out is None:
                        raise ProtocolError(f"window {index} of sequence {seq_id!r} was already "
                                            "applied with other data; restart the sequence", 409)
                    return {"middle_out": seq.last_out}, {"sequence_id": seq_id}
                if index is not None and index != seq.windows:
                    raise ProtocolError(f"window {index} of sequence {seq_id!r} is out of order "
                                        f"(the server expects window {seq.windows}); restart the "
                                        "sequence", 409)
                out, seq.states = self._window(x, seq.states)
                seq.windows, seq.last_digest, seq.last_out = seq.windows + 1, digest, out
            if end:
                self.sequences.end(client, key)
        return {"middle_out": out}, {"sequence_id": seq_id}
