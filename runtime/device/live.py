"""The live device loop: ``evtool client localize --live SOURCE --rate HZ``.

One thread takes the camera's events as they arrive (:mod:`runtime.io.live`) and cuts them
into the bundle's windows, keeping only the newest (a ring of ``2 x unroll`` windows: memory
stays flat however long the camera runs). At each tick of the clock the loop takes the newest
complete query block (blocks are cut from the stream's start exactly as ``client localize``
cuts a file, so a tick's pose is that block's pose there), reconstructs it on the device,
extracts SIFT and asks the server's localizer. A tick that comes while the previous one is
still being served is reported as skipped, never queued: the loop cannot fall behind the
camera. Each tick is one JSON line: the tick, its wall time, the block and its event time,
status, pose (cam_from_world), inliers, the latency from the tick to the pose, and how old the
block's last event was at the tick.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from runtime.device.client import KServeClient, ServerError
from runtime.device.localize_client import localize_stream
from runtime.device.reconstructor import Reconstructor
from runtime.errors import EvtoolError

SKIPPED = "skipped"  # the previous tick was still being served
NO_NEW_BLOCK = "no new block"  # no complete block since the last tick (the camera saw little)
WAITING = "waiting for events"  # no complete block yet


@dataclass
class LiveSummary:
    ticks: int = 0
    served: int = 0  # ticks that localized a block (ok or not)
    localized: int = 0  # of which with a pose
    skipped: int = 0
    idle: int = 0  # ticks with no new block
    latencies_ms: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        lat = np.asarray(self.latencies_ms)
        return {"ticks": self.ticks, "served": self.served, "localized": self.localized,
                "skipped": self.skipped, "no_new_block": self.idle,
                "latency_ms_p50": round(float(np.median(lat)), 1) if len(lat) else None,
                "latency_ms_p99": round(float(np.percentile(lat, 99)), 1) if len(lat) else None}

    def describe(self) -> str:
        d = self.to_dict()
        lat = (f"; tick to pose p50 {d['latency_ms_p50']:.0f} ms, p99 {d['latency_ms_p99']:.0f} ms"
               if d["latency_ms_p50"] is not None else "")
        return (f"{self.ticks} ticks: {self.served} served ({self.localized} localized), "
                f"{self.skipped} skipped (still busy), {self.idle} with no new block{lat}")


class WindowRing:
    """The newest windows of a stream, with their index from the stream's start (windows are
    copied out of the chunks they view, so old chunks are freed)."""

    def __init__(self, keep: int) -> None:
        self.windows: deque[tuple[int, np.ndarray]] = deque(maxlen=keep)
        self.count = 0
        self.lock = threading.Lock()
        self.error: BaseException | None = None
        self.done = threading.Event()
        self.newest_t_us: int | None = None

    def fill(self, windows: Iterator[np.ndarray]) -> None:
        try:
            for w in windows:
                with self.lock:
                    self.windows.append((self.count, w.copy()))
                    self.count += 1
                    if len(w):
                        self.newest_t_us = int(w["t"][-1])
        except BaseException as e:  # handed to the loop, which stops and says it
            self.error = e
        finally:
            self.done.set()

    def block(self, unroll: int) -> tuple[int, list[np.ndarray]] | None:
        """The newest complete block (index, its windows): windows ``[k u, (k + 1) u)``."""
        with self.lock:
            k = self.count // unroll - 1
            if k < 0:
                return None
            first = k * unroll
            have = {i: w for i, w in self.windows}
            if first not in have:
                return None
            return k, [have[i] for i in range(first, first + unroll)]


def live_localize(rec: Reconstructor, client: KServeClient, windows: Iterator[np.ndarray], *,
                  rate_hz: float, write: Callable[[dict[str, Any]], None], query: str = "points",
                  duration_s: float | None = None, stop: threading.Event | None = None,
                  clock: Callable[[], float] = time.monotonic) -> LiveSummary:
    """Localize the newest block at ``rate_hz`` until the stream ends, ``duration_s`` passes or
    ``stop`` is set (Ctrl-C sets it); ``write`` gets one row per tick."""
    if not rate_hz > 0:
        raise EvtoolError(f"--rate must be positive, got {rate_hz}")
    stop = stop or threading.Event()
    unroll = rec.step.spec.unroll
    ring = WindowRing(2 * unroll)
    feeder = threading.Thread(target=ring.fill, args=(windows,), name="live-events", daemon=True)
    feeder.start()
    period = 1.0 / rate_hz
    summary = LiveSummary()
    start = clock()
    last_block = -1
    tick = 0
    try:
        while not stop.is_set():
            due = start + tick * period
            now = clock()
            if now < due:
                if stop.wait(due - now):
                    break
                continue
            if duration_s is not None and due - start >= duration_s:
                break
            if ring.error is not None:
                raise ring.error
            finished = ring.done.is_set()
            newest = ring.newest_t_us
            got = ring.block(unroll)
            if finished and (got is None or got[0] == last_block):
                break  # the stream ended and its last block is served
            row: dict[str, Any] = {"tick": tick, "wall_time": round(time.time(), 3)}
            summary.ticks += 1
            if got is None or got[0] == last_block:
                row["status"] = WAITING if got is None else NO_NEW_BLOCK
                summary.idle += 1
                write(row)
            else:
                k, wins = got
                last_block = k
                blk = rec.block_of(k, wins)
                try:
                    res = next(localize_stream([rec.image_of(blk)], client, query=query))
                except ServerError as e:  # a refusal (503 busy, ...) costs this tick, not the loop
                    res = {"block": k, "t_us": blk.t_end_us, "status": "server error",
                           "error": f"{e.status}: {e.message}"[:300]}
                latency = (clock() - due) * 1e3
                row.update(res)
                row.update(latency_ms=round(latency, 1),
                           behind_ms=round((newest - blk.t_end_us) / 1e3, 1) if newest else None)
                summary.served += 1
                summary.localized += res["status"] == "ok"
                summary.latencies_ms.append(latency)
                write(row)
            tick += 1
            missed = int((clock() - (start + tick * period)) // period) + 1
            for _ in range(max(0, missed)):  # ticks that came while this one was served
                if duration_s is not None and tick * period >= duration_s:
                    break
                summary.ticks += 1
                summary.skipped += 1
                write({"tick": tick, "wall_time": round(time.time(), 3), "status": SKIPPED})
                tick += 1
    finally:
        stop.set()
    if ring.error is not None:
        raise ring.error
    return summary


def json_lines(out: Any) -> Callable[[dict[str, Any]], None]:
    """A writer of one JSON line per row, flushed at once (a pipe's reader sees each pose)."""
    def write(row: dict[str, Any]) -> None:
        out.write(json.dumps(row) + "\n")
        out.flush()
    return write
