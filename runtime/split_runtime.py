"""Split inference on onnxruntime: the device's front and rear, and a middle to call.

Per window the device pads the (watermarked, :mod:`runtime.device.blocks`) voxel with E2VID's centred
zero padding, runs the front and hands the wire tensor to the middle, which keeps its own
recurrent state. The rear runs once per block on the last window's middle output when it
holds no recurrent layer (the paper's split), else once per window. States reset at each
block start.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Protocol

import numpy as np

from runtime.bundle import Bundle
from runtime.errors import EvtoolError
from runtime.onnx_session import open_session

_NP = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(uint8)": np.uint8,
       "tensor(int8)": np.int8}


class PartSession:
    """One part's ONNX graph on onnxruntime, with its states as named arrays."""

    @classmethod
    def of(cls, bundle: Bundle, part: str, threads: int = 1) -> PartSession:
        """``<part>.onnx`` of a bundle, checked against the tensors its manifest lists."""
        session = cls(bundle.path(f"{part}.onnx"), threads)
        session.check(bundle.tensors(part), f"{bundle.root}: {part}.onnx")
        return session

    def check(self, spec: dict[str, list[dict[str, object]]], where: str) -> None:
        """Refuse a graph whose inputs or outputs (names, dtypes, fixed dims) are not the ones
        ``spec`` (a manifest's ``tensors`` entry) lists: a manifest that lies about its graph
        would otherwise fail later, on a user's data, or not at all."""
        graph = {"inputs": {i.name: i for i in self.sess.get_inputs()},
                 "outputs": {o.name: o for o in self.sess.get_outputs()}}
        for side in ("inputs", "outputs"):
            listed = {str(t["name"]): t for t in spec.get(side, [])}
            if set(listed) != set(graph[side]):
                raise EvtoolError(f"{where}: the manifest lists {side} {sorted(listed)[:6]}, the "
                                  f"graph has {sorted(graph[side])[:6]}; re-export the bundle")
            for name, t in listed.items():
                node = graph[side][name]
                shape = t.get("shape")
                fixed = [d for d in node.shape]
                if (np.dtype(_NP.get(node.type, np.void)) != np.dtype(str(t.get("dtype")))
                        or not isinstance(shape, list) or len(shape) != len(fixed)
                        or any(isinstance(g, int) and g != m for g, m in zip(fixed, shape, strict=True))):
                    raise EvtoolError(f"{where}: {side[:-1]} {name} is {node.type} {fixed} in the "
                                      f"graph, {t.get('dtype')} {shape} in the manifest; re-export "
                                      "the bundle")

    def __init__(self, path: Path, threads: int = 1) -> None:
        self.path = path
        self.sess = open_session(path, threads, what="split-network graph")
        # a symbolic axis (the middle's batch axis, export/onnx_export.py) is one request's: 1
        self.inputs = {i.name: (tuple(d if isinstance(d, int) else 1 for d in i.shape), _NP[i.type])
                       for i in self.sess.get_inputs()}
        self.outputs = [o.name for o in self.sess.get_outputs()]
        self.state_names = [n[len("state_in."):] for n in self.inputs if n.startswith("state_in.")]

    def zero_states(self) -> dict[str, np.ndarray]:
        return {s: np.zeros(self.inputs[f"state_in.{s}"][0], np.float32) for s in self.state_names}

    def run(self, feeds: dict[str, np.ndarray], states: dict[str, np.ndarray]
            ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Returns (outputs without states, new states)."""
        all_feeds = dict(feeds)
        all_feeds.update({f"state_in.{k}": v for k, v in states.items()})
        res = self.sess.run(None, all_feeds)
        outs, new_states = {}, {}
        for name, val in zip(self.outputs, res, strict=True):
            if name.startswith("state_out."):
                new_states[name[len("state_out."):]] = val
            else:
                outs[name] = val
        return outs, new_states


class Middle(Protocol):
    """Runs the middle over one block's wire tensors (state reset at the block start);
    returns the middle output of every window, or of the last only."""

    def run_block(self, wires: list[np.ndarray], every_window: bool) -> list[np.ndarray]: ...


WindowFn = Callable[[np.ndarray, dict[str, np.ndarray]], tuple[np.ndarray, dict[str, np.ndarray]]]


def middle_window(part: PartSession, wire: np.ndarray, states: dict[str, np.ndarray]
                  ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """One window through the middle: (wire, states) -> (middle output, new states)."""
    o, states = part.run({"front_out": wire}, states)
    return o["middle_out"], states


def run_middle_block(part: PartSession, wires: Iterable[np.ndarray], every_window: bool,
                     window: WindowFn | None = None) -> list[np.ndarray]:
    """The middle over one block's wire tensors, states from zero: the middle output of every
    window, or of the last only. Shared by :class:`LocalMiddle` and the server's block mode,
    whose ``window`` (wire, states) -> (output, states) goes through its batcher."""
    states = part.zero_states()
    outs = []
    for w in wires:
        o, states = window(w, states) if window is not None else middle_window(part, w, states)
        outs.append(o)
    return outs if every_window else outs[-1:]


class LocalMiddle:
    """The middle part run in-process (offline use and tests)."""

    def __init__(self, server: Bundle, threads: int = 1) -> None:
        self.part = PartSession.of(server, "middle", threads)

    def run_block(self, wires: list[np.ndarray], every_window: bool) -> list[np.ndarray]:
        return run_middle_block(self.part, wires, every_window)


class DeviceRuntime:
    """The device side of one bundle: front and rear sessions and the padding."""

    def __init__(self, device: Bundle, threads: int = 1) -> None:
        self.bundle = device
        self.front = PartSession.of(device, "front", threads)
        self.rear = PartSession.of(device, "rear", threads)
        pad = device.padding
        self.pad = (pad["top"], pad["bottom"], pad["left"], pad["right"])
        self.width, self.height = device.sensor_size
        self.skip_names = [n for n in self.rear.inputs if n.startswith("skip.")]
        self.rear_every_window = bool(self.rear.state_names)

    def prepare(self, voxel: np.ndarray) -> np.ndarray:
        """[B, H, W] voxel (already watermarked) -> padded [1, B, Hp, Wp] front input."""
        b, h, w = voxel.shape
        if (h, w) != (self.height, self.width) or b != self.bundle.num_bins:
            raise EvtoolError(f"voxel shape {voxel.shape} does not match the bundle "
                              f"({self.bundle.num_bins}, {self.height}, {self.width})")
        top, bottom, left, right = self.pad
        return np.pad(voxel.astype(np.float32, copy=False), ((0, 0), (top, bottom), (left, right)))[None]

    def crop(self, image: np.ndarray) -> np.ndarray:
        top, _, left, _ = self.pad
        return image[0, 0, top:top + self.height, left:left + self.width]

    def fronts(self, voxels: list[np.ndarray] | np.ndarray
               ) -> tuple[list[np.ndarray], list[dict[str, np.ndarray]]]:
        """The front over one block's window voxels, state from zero: the wire tensor and the
        skip tensors of every window."""
        front_states = self.front.zero_states()
        wires, skips = [], []
        for v in voxels:
            fo, front_states = self.front.run({"voxel": self.prepare(v)}, front_states)
            wires.append(fo["front_out"])
            skips.append({k: fo[k] for k in self.skip_names})
        return wires, skips

    def rears(self, outs: list[np.ndarray], skips: list[dict[str, np.ndarray]]) -> np.ndarray:
        """The rear over the middle's outputs (every window's when the rear is recurrent, else
        the last one's) -> image [H, W] float32 in [0, 1]."""
        if self.rear_every_window:
            rear_states = self.rear.zero_states()
            for mid, sk in zip(outs, skips, strict=True):
                ro, rear_states = self.rear.run({"middle_out": mid, **sk}, rear_states)
        else:
            ro, _ = self.rear.run({"middle_out": outs[-1], **skips[-1]}, self.rear.zero_states())
        return self.crop(ro["image"]).astype(np.float32)

    def reconstruct_block(self, voxels: list[np.ndarray] | np.ndarray, middle: Middle
                          ) -> np.ndarray:
        """One block of window voxels [T x [B, H, W]] (watermark included) -> image [H, W]
        float32 in [0, 1]."""
        wires, skips = self.fronts(voxels)
        return self.rears(middle.run_block(wires, self.rear_every_window), skips)
