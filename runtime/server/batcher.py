"""Dynamic batching of one part's windows across sequences (``evtool serve``).

Every stream window and every window of a block request is one item: its wire tensor and the
recurrent state it continues from. ``runners`` threads each take whatever items are waiting (at
most ``max_batch``), stack them along the batch axis, run the part once and hand every caller its
own slice of the outputs and states. Nothing waits for a batch to fill: a lone request runs at
once, as before; under load, the requests that arrived while the runners were busy make the next
batch. The middle is exported with a dynamic batch axis (``export/onnx_export.py``) and
onnxruntime computes each batch entry as it would alone, so results are bitwise those of
unbatched runs (``tests/test_serve.py``).

Windows of one sequence never share a batch: a sequence's next window is only submitted once
its previous one answered (the server holds the sequence's lock; a block request submits its
windows one after another).
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass, field

import numpy as np

from runtime.split_runtime import PartSession


@dataclass
class Pending:
    """One submitted window: :meth:`result` waits for its output and new states."""

    wire: np.ndarray
    states: dict[str, np.ndarray]
    done: threading.Event = field(default_factory=threading.Event)
    out: np.ndarray | None = None
    new_states: dict[str, np.ndarray] | None = None
    error: BaseException | None = None

    def result(self, timeout: float | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        if not self.done.wait(timeout):
            raise TimeoutError("the window did not run in time")
        if self.error is not None:
            raise self.error
        assert self.out is not None and self.new_states is not None
        return self.out, self.new_states


class WindowBatcher:
    """Runs ``part`` (inputs ``wire_in`` + states, outputs ``wire_out`` + states) on batches of
    windows from concurrent callers. Batch sizes seen are counted in :attr:`batch_sizes`.

    The runners start with the first window (or :meth:`start`); windows :meth:`submit`-ted
    before that wait in the queue and make the first batches together."""

    def __init__(self, part: PartSession, wire_in: str, wire_out: str, *, max_batch: int = 16,
                 runners: int = 1) -> None:
        if max_batch < 1 or runners < 1:
            raise ValueError("max_batch and runners must be >= 1")
        self.part, self.wire_in, self.wire_out = part, wire_in, wire_out
        self.max_batch = max_batch
        self.batch_sizes: dict[int, int] = {}
        self._queue: queue.SimpleQueue[Pending | None] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._runners = runners
        self._threads: list[threading.Thread] = []  # started on the first window
        self._closed = False

    def start(self) -> None:
        """Start the runners (once; later calls do nothing)."""
        with self._lock:
            if not self._threads:
                self._threads = [threading.Thread(target=self._loop, name=f"batch-{i}", daemon=True)
                                 for i in range(self._runners)]
                for t in self._threads:
                    t.start()

    def submit(self, wire: np.ndarray, states: dict[str, np.ndarray]) -> Pending:
        """Queue one window ([1, ...] wire tensor, its states) without waiting, nor starting the
        runners."""
        if self._closed:
            raise RuntimeError("the batcher is closed")
        item = Pending(wire, states)
        self._queue.put(item)
        return item

    def run(self, wire: np.ndarray, states: dict[str, np.ndarray]
            ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """One window ([1, ...] wire tensor, its states) -> (output [1, ...], new states)."""
        item = self.submit(wire, states)
        if not self._threads:
            self.start()
        return item.result()

    def close(self) -> None:
        """Stops the runners once the windows already queued have run."""
        self._closed = True
        for _ in self._threads:
            self._queue.put(None)
        for t in self._threads:
            t.join(10)

    def _loop(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            items = [first]
            while len(items) < self.max_batch:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:  # closing: finish this batch, then stop
                    self._queue.put(None)
                    break
                items.append(nxt)
            self._run(items)

    def _run(self, items: list[Pending]) -> None:
        n = len(items)
        with self._lock:
            self.batch_sizes[n] = self.batch_sizes.get(n, 0) + 1
        try:
            if n == 1:
                outs, states = self.part.run({self.wire_in: items[0].wire}, items[0].states)
                items[0].out, items[0].new_states = outs[self.wire_out], states
            else:
                wire = np.concatenate([it.wire for it in items])
                stacked = {k: np.concatenate([it.states[k] for it in items])
                           for k in items[0].states}
                outs, states = self.part.run({self.wire_in: wire}, stacked)
                out = outs[self.wire_out]
                for i, it in enumerate(items):
                    # copies: a sequence's state must not keep the whole batch alive
                    it.out = out[i:i + 1].copy()
                    it.new_states = {k: v[i:i + 1].copy() for k, v in states.items()}
        except BaseException as e:  # noqa: BLE001 - every waiting caller gets the error
            for it in items:
                it.error = e
        finally:
            for it in items:
                it.done.set()
