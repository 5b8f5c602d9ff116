"""The middle as a Triton **python-backend** model (copied as ``triton-python/middle/1/model.py``).

Self-contained on purpose: it runs inside Triton's Python stub with only numpy and onnxruntime
importable (NVIDIA's containers, or the ``tritonserver`` of the ``nvidia-pytriton`` wheel), not
evtool. It runs ``middle.onnx`` next to it, the same graph ``evtool serve`` runs, and keeps each
sequence's recurrent state keyed by the sequence batcher's CORRID control input: zeros on START,
dropped on END, a least-recently-used cap and an idle expiry of its own (Triton does not tell a
python model when it drops an idle sequence). Tensor names, datatypes and shapes are the ones
``evtool serve`` speaks, so ``evtool client --transport stream`` works against either server.

The same file serves ``middle_block`` (no sequence batcher): block mode, the windows of a block
stacked in one request, as ``evtool serve`` does without a ``sequence_id``.

A request parameter ``sequence_index`` (the window's position, as ``evtool serve`` takes it)
makes a window idempotent: the same index with the same bytes again (resent after its answer
was lost) gets the stored answer, any other index than the next is refused with a request to
restart; without it every window advances the state.

Settings come from the config's ``parameters``: ``max_sequences``, ``idle_timeout_s``,
``threads``, ``max_block``. A window for a sequence it does not hold is an error whose message asks for
``sequence_start`` (the device restarts its block, as after HTTP 409 from ``evtool serve``).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

_NP = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(int8)": np.int8,
       "tensor(uint8)": np.uint8}


class TritonPythonModel:
    def initialize(self, args: dict[str, Any]) -> None:
        import onnxruntime as ort
        import triton_python_backend_utils as pb_utils  # provided by Triton's stub

        self.pb = pb_utils
        cfg = json.loads(args["model_config"])
        params = {k: v["string_value"] for k, v in cfg.get("parameters", {}).items()}
        self.max_sequences = int(params.get("max_sequences", "64"))
        self.idle_s = float(params.get("idle_timeout_s", "60"))
        self.block_mode = "sequence_batching" not in cfg
        self.max_block = int(params.get("max_block", "64"))
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(params.get("threads", "1"))
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        path = Path(args["model_repository"]) / args["model_version"] / "middle.onnx"
        self.sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.outputs = [o.name for o in self.sess.get_outputs()]
        # the batch axis is symbolic in the graph: one sequence's state has batch 1
        self.zero = {i.name: np.zeros([d if isinstance(d, int) else 1 for d in i.shape], _NP[i.type])
                     for i in self.sess.get_inputs() if i.name.startswith("state_in.")}
        # per sequence: state, last use, windows applied, the last window's digest and answer
        self.states: OrderedDict[Any, tuple[Any, ...]] = OrderedDict()

    def _key(self, value: Any) -> Any:
        return value.decode() if isinstance(value, bytes) else int(value)

    def _window(self, x: np.ndarray, key: Any, start: bool, end: bool, index: int | None) -> np.ndarray:
        now = time.monotonic()
        for k in [k for k, (_, used, *_) in self.states.items() if now - used > self.idle_s]:
            del self.states[k]
        digest = hashlib.blake2b(np.ascontiguousarray(x).data, digest_size=16).digest()
        held = self.states.get(key)
        if index is not None and held is not None:
            _, _, windows, last_digest, last_out = held
            if start and index == 0 and windows == 1 and last_digest == digest:
                self.states[key] = (held[0], now, *held[2:])  # the first window again
                return last_out
            if not start and index == windows - 1:
                if last_digest != digest:
                    raise ValueError(f"window {index} of sequence {key!r} was already applied with "
                                     "other data; restart it with sequence_start")
                self.states[key] = (held[0], now, *held[2:])
                return last_out
            if not start and index != windows:
                raise ValueError(f"window {index} of sequence {key!r} is out of order (expected "
                                 f"{windows}); restart it with sequence_start")
        if start:
            states, windows = self.zero, 0
        elif held is not None:
            states, windows = held[0], held[2]
        else:
            raise ValueError(f"sequence {key!r} is unknown (never started, expired after "
                             f"{self.idle_s:g} s idle, evicted, or the server restarted); restart "
                             "it with sequence_start")
        if not np.isfinite(x.astype(np.float32)).all():
            raise ValueError("front_out holds non-finite values (NaN or Inf)")
        res = dict(zip(self.outputs, self.sess.run(None, {"front_out": x, **states}), strict=True))
        if end:
            self.states.pop(key, None)
        else:
            self.states[key] = ({f"state_in.{n[len('state_out.'):]}": v for n, v in res.items()
                                 if n.startswith("state_out.")}, now, windows + 1, digest,
                                res["middle_out"])
            self.states.move_to_end(key)
            while len(self.states) > self.max_sequences:
                self.states.popitem(last=False)
        return res["middle_out"]

    def _block(self, request: Any) -> np.ndarray:
        """Block mode (the ``middle_block`` model): the windows stacked [T, C, h, w], the state
        from zero, the last window's output (every window's with ``block_outputs: "all"``)."""
        x = self.pb.get_input_tensor_by_name(request, "front_out").as_numpy()
        params = json.loads(request.parameters() or "{}")
        every = params.get("block_outputs", "last")
        if every not in ("last", "all"):
            raise ValueError('parameter block_outputs must be "last" or "all"')
        if not 1 <= x.shape[0] <= self.max_block:
            raise ValueError(f"a block holds 1 to {self.max_block} windows, got {x.shape[0]}")
        if not np.isfinite(x.astype(np.float32)).all():
            raise ValueError("front_out holds non-finite values (NaN or Inf)")
        states, outs = self.zero, []
        for t in range(x.shape[0]):
            res = dict(zip(self.outputs, self.sess.run(None, {"front_out": x[t:t + 1], **states}),
                           strict=True))
            states = {f"state_in.{n[len('state_out.'):]}": v for n, v in res.items()
                      if n.startswith("state_out.")}
            outs.append(res["middle_out"])
        return np.concatenate(outs if every == "all" else outs[-1:])

    def execute(self, requests: list[Any]) -> list[Any]:
        pb = self.pb
        if self.block_mode:
            out = []
            for request in requests:
                try:
                    out.append(pb.InferenceResponse([pb.Tensor("middle_out", self._block(request))]))
                except Exception as e:
                    out.append(pb.InferenceResponse(error=pb.TritonError(str(e))))
            return out
        responses = []
        for request in requests:
            try:
                x = pb.get_input_tensor_by_name(request, "front_out").as_numpy()  # [B, C, h, w]
                start = pb.get_input_tensor_by_name(request, "START").as_numpy().reshape(-1)
                end = pb.get_input_tensor_by_name(request, "END").as_numpy().reshape(-1)
                corr = pb.get_input_tensor_by_name(request, "CORRID").as_numpy().reshape(-1)
                index = json.loads(request.parameters() or "{}").get("sequence_index")
                if index is not None and (type(index) is not int or index < 0 or x.shape[0] != 1):
                    raise ValueError("parameter sequence_index must be a non-negative integer, "
                                     "for one window")
                outs = [self._window(x[b:b + 1], self._key(corr[b]), bool(start[b]), bool(end[b]),
                                     index) for b in range(x.shape[0])]
                responses.append(pb.InferenceResponse([pb.Tensor("middle_out", np.concatenate(outs))]))
            except Exception as e:  # one bad request never takes the others down
                responses.append(pb.InferenceResponse(error=pb.TritonError(str(e))))
        return responses
