"""Stream mode's server-side state: each token's live sequences (the middle's recurrent state per
``sequence_id``), capped per token in count, expired when idle, least recently used evicted, and
why each ended, so a device asking for one the server no longer holds is told (HTTP 409)."""

from __future__ import annotations

import hashlib
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from runtime.kserve import ProtocolError
from runtime.server.served import LogOnce

SequenceKey = tuple[str, Any]


def sequence_key(seq_id: Any) -> SequenceKey | None:
    """Triton's sequence ids: an unsigned integer or a string, 1 and "1" distinct; 0 / "" /
    absent mean no sequence (block mode)."""
    if seq_id is None or seq_id == "" or (type(seq_id) is int and seq_id == 0):
        return None
    if type(seq_id) is int and 0 < seq_id < 2 ** 64:
        return ("int", seq_id)
    if isinstance(seq_id, str) and len(seq_id) <= 128:
        return ("str", seq_id)
    raise ProtocolError("sequence_id must be an integer in [1, 2^64) or a string of at most 128 "
                        "characters")


def sequence_index(params: dict[str, Any]) -> int | None:
    """``sequence_index``: the window's position in its sequence (0 for ``sequence_start``)."""
    v = params.get("sequence_index")
    if v is None:
        return None
    if type(v) is not int or not 0 <= v < 2 ** 63:
        raise ProtocolError("parameter 'sequence_index' must be a non-negative integer")
    return v


@dataclass
class Sequence:
    """A live stream sequence: its recurrent state, and the last window's index, input digest
    and answer (a repeated window, e.g. resent after a response was lost, gets that answer
    again instead of advancing the state twice)."""

    states: dict[str, np.ndarray]
    last_used: float
    lock: threading.Lock = field(default_factory=threading.Lock)
    windows: int = 0  # windows applied so far; the last one's index is windows - 1
    last_digest: bytes = b""
    last_out: np.ndarray | None = None


def window_digest(x: np.ndarray) -> bytes:
    """What identifies a window's input: a repeat must carry the same bytes."""
    return hashlib.blake2b(np.ascontiguousarray(x).data, digest_size=16).digest()


@dataclass
class _TokenStore:
    """One token's live sequences (least recently used first) and why others ended."""

    seqs: OrderedDict[SequenceKey, Sequence] = field(default_factory=OrderedDict)
    gone: OrderedDict[SequenceKey, str] = field(default_factory=OrderedDict)


class SequenceStore:
    """Every token's live sequences: at most ``max_sequences`` per token (its least recently
    used evicted beyond), each dropped after ``idle_timeout_s`` without a window. Thread-safe."""

    def __init__(self, max_sequences: int, idle_timeout_s: float, once: LogOnce | None = None) -> None:
        self.max_sequences = max_sequences
        self.idle_timeout_s = idle_timeout_s
        self._tokens: dict[str, _TokenStore] = {}
        self._lock = threading.Lock()
        self._once = once or LogOnce()

    # under self._lock
    def _store(self, client: str) -> _TokenStore:
        return self._tokens.setdefault(client, _TokenStore())

    def _forget(self, store: _TokenStore, key: SequenceKey, why: str) -> None:
        store.seqs.pop(key, None)
        store.gone[key] = why
        while len(store.gone) > 4 * self.max_sequences:
            store.gone.popitem(last=False)

    def _expire(self, now: float) -> None:
        idle = self.idle_timeout_s
        for store in self._tokens.values():
            for key in [k for k, s in store.seqs.items() if now - s.last_used > idle]:
                self._forget(store, key, f"expired after {idle:g} s idle")

    def held(self, client: str, key: SequenceKey) -> Sequence:
        """The live sequence, marked used; HTTP 409 saying why when the server does not hold it."""
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            store = self._store(client)
            seq = store.seqs.get(key)
            if seq is None:
                why = store.gone.get(key, "unknown (never started, or the server restarted)")
                raise ProtocolError(f"sequence {key[1]!r} is {why}; restart it with "
                                    "sequence_start", 409)
            seq.last_used = now
            store.seqs.move_to_end(key)
            return seq

    def live(self, client: str, key: SequenceKey) -> Sequence | None:
        with self._lock:
            return self._store(client).seqs.get(key)

    def begin(self, client: str, key: SequenceKey, seq: Sequence) -> None:
        """Hold ``seq`` under ``key`` (replacing a live one), evicting beyond the cap."""
        with self._lock:
            store = self._store(client)
            store.seqs[key] = seq
            store.seqs.move_to_end(key)
            store.gone.pop(key, None)
            while len(store.seqs) > self.max_sequences:
                old, _ = store.seqs.popitem(last=False)
                self._forget(store, old, f"evicted (this token holds at most {self.max_sequences} "
                                         "live sequences)")
                self._once(f"evict:{client}", "a token reached its cap of %d live sequences; its "
                           "least recently used are evicted", self.max_sequences)

    def end(self, client: str, key: SequenceKey) -> None:
        with self._lock:
            store = self._store(client)
            if key in store.seqs:
                self._forget(store, key, "ended (sequence_end was sent)")
