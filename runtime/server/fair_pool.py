"""A thread pool fair between tenants (the server's bearer tokens).

A plain ``ThreadPoolExecutor`` runs jobs first come, first served: a token that queues 32
CPU-heavy localizer queries puts every other token's request behind all 32 (measured: another
token's stream windows went from 0.08 s to 6.8-9.6 s). Here each tenant's jobs wait in a queue
of their own; a free thread takes the oldest job of the tenant served longest ago (round robin
over the tenants with work waiting), and while several tenants are active (work waiting or
running, or a job submitted in the last ``active_s``) each runs at most its share of the
machine's cores at once (``per_tenant``, or ``min(threads, cores) // active`` and at least
one), so whatever one tenant sends, the others find a thread and a core free. A tenant alone
may use every thread but one (kept so that a newcomer's first job starts at once).
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any


class FairPool:
    def __init__(self, threads: int, per_tenant: int | None = None, *, cores: int | None = None,
                 active_s: float = 1.0, name: str = "fair") -> None:
        if threads < 1 or (per_tenant is not None and per_tenant < 1):
            raise ValueError("a fair pool needs at least one thread and one job per tenant")
        self.threads = threads
        self.per_tenant = per_tenant
        self.cores = max(1, min(threads, cores or os.cpu_count() or 1))
        self.active_s = active_s
        self._seen: dict[str, float] = {}  # each tenant's last submit (monotonic)
        self._cond = threading.Condition()
        self._queues: dict[str, deque[tuple[Future[Any], Callable[..., Any], tuple[Any, ...]]]] = {}
        self._running: dict[str, int] = {}
        self._served: dict[str, int] = {}  # each tenant's last turn (a tenant not seen: never)
        self._turn = 0
        self._closed = False
        self._threads = [threading.Thread(target=self._work, name=f"{name}-{i}", daemon=True)
                         for i in range(threads)]
        for t in self._threads:
            t.start()

    def submit(self, tenant: str, fn: Callable[..., Any], *args: Any) -> Future[Any]:
        """Run ``fn(*args)`` on a thread, in ``tenant``'s turn."""
        fut: Future[Any] = Future()
        with self._cond:
            if self._closed:
                raise RuntimeError("the pool is shut down")
            self._queues.setdefault(tenant, deque()).append((fut, fn, args))
            self._seen[tenant] = time.monotonic()
            self._cond.notify()
        return fut

    def cap(self) -> int:
        """Jobs one tenant may run at once now: every thread but one while it is the only
        active tenant (the one kept lets a newcomer start at once), else its share of the
        cores (or ``per_tenant``)."""
        now = time.monotonic()
        active = {t for t, q in self._queues.items() if q} | set(self._running) | {
            t for t, seen in self._seen.items() if now - seen < self.active_s}
        if len(active) <= 1:
            return max(1, self.threads - 1)
        return self.per_tenant or max(1, self.cores // len(active))

    def _take(self) -> tuple[str, Future[Any], Callable[..., Any], tuple[Any, ...]] | None:
        """The oldest job of the tenant served longest ago (never: first) among those with work
        waiting and fewer than ``per_tenant`` jobs running."""
        cap = self.cap()
        ready = [t for t, q in self._queues.items() if q and self._running.get(t, 0) < cap]
        if not ready:
            return None
        tenant = min(ready, key=lambda t: self._served.get(t, -1))
        queue = self._queues[tenant]
        fut, fn, args = queue.popleft()
        if not queue:
            del self._queues[tenant]
        self._turn += 1
        self._served[tenant] = self._turn
        self._running[tenant] = self._running.get(tenant, 0) + 1
        return tenant, fut, fn, args

    def _work(self) -> None:
        while True:
            with self._cond:
                job = self._take()
                while job is None:
                    if self._closed:
                        return
                    self._cond.wait(self.active_s)  # a tenant going quiet raises the others' cap
                    job = self._take()
            tenant, fut, fn, args = job
            try:
                if fut.set_running_or_notify_cancel():
                    try:
                        fut.set_result(fn(*args))
                    except BaseException as e:  # handed to the waiting request, as an executor does
                        fut.set_exception(e)
            finally:
                with self._cond:
                    self._running[tenant] -= 1
                    if not self._running[tenant]:
                        del self._running[tenant]
                    self._cond.notify_all()

    def shutdown(self, cancel_futures: bool = True) -> None:
        with self._cond:
            self._closed = True
            if cancel_futures:
                for queue in self._queues.values():
                    for fut, _, _ in queue:
                        fut.cancel()
                self._queues.clear()
            self._cond.notify_all()
