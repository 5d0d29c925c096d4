"""Dynamic batching: gather concurrent requests into one model call on a worker thread.

:class:`DynamicBatcher` owns a bounded ``asyncio.Queue`` and one inference thread. Connection handlers
``await submit(request)``; a batching task takes the first waiting request, keeps taking more until
``max_batch`` are gathered or ``max_wait_ms`` have passed since the first, and runs the batch on the
worker thread (the event loop never blocks on the model). While one batch runs, the next one gathers.
When ``max_queue`` requests are waiting, ``submit`` waits for room (back-pressure: that connection is
not read further until then). With ``senders`` (the number of clients connected), the wait also ends as
soon as every connected client has a request outstanding: a lone client never waits ``max_wait_ms``.
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

__all__ = ["DynamicBatcher", "Submitted"]


@dataclass
class Submitted:
    """A queued request: its payload, the future its handler awaits and when it was queued."""

    request: Any
    future: asyncio.Future
    queued_at: float = field(default_factory=time.perf_counter)


class DynamicBatcher:
    """Batches requests for ``infer_fn`` (a list of requests -> a list of outcomes, same order; must not
    raise: exceptions there are given to every request of the batch).

    Args:
        infer_fn: runs on the worker thread.
        max_batch: most requests per call (>= 1).
        max_wait_ms: longest wait for more requests after the first of a batch (>= 0).
        max_queue: most requests waiting (>= 1); ``submit`` waits beyond that.
        senders: callable giving how many clients could send (e.g. open connections), or None.
    """

    def __init__(
        self,
        infer_fn: Callable[[Sequence[Any]], Sequence[Any]],
        max_batch: int = 8,
        max_wait_ms: float = 5.0,
        max_queue: int = 64,
        senders: Callable[[], int] | None = None,
    ) -> None:
        if int(max_batch) < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if not float(max_wait_ms) >= 0:
            raise ValueError(f"max_wait_ms must be >= 0, got {max_wait_ms}")
        if int(max_queue) < 1:
            raise ValueError(f"max_queue must be >= 1, got {max_queue}")
        self.infer_fn = infer_fn
        self.max_batch, self.max_wait_s, self.max_queue = (
            int(max_batch),
            float(max_wait_ms) / 1e3,
            int(max_queue),
        )
        self.senders = senders
        self.outstanding = 0  # submitted, not yet answered (queued, gathering or running)
        self.batch_sizes: Counter[int] = Counter()  # batch size -> number of model calls
        self._queue: asyncio.Queue[Submitted] | None = None
        self._task: asyncio.Task | None = None
        self._get: asyncio.Task | None = None
        self._executor: ThreadPoolExecutor | None = None

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """Start the batching task and the worker thread (inside the running loop)."""
        self._queue = asyncio.Queue(self.max_queue)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="spatialvla-infer")
        self._task = asyncio.get_running_loop().create_task(self._run(), name="spatialvla-batcher")

    async def stop(self) -> None:
        """Stop batching; requests still queued get ``ConnectionAbortedError``."""
        for task in (self._task, self._get):
            if task is not None:
                task.cancel()
        if self._task is not None:
            await asyncio.gather(self._task, return_exceptions=True)
        while self._queue is not None and not self._queue.empty():
            item = self._queue.get_nowait()
            if not item.future.done():
                item.future.set_exception(ConnectionAbortedError("the server is shutting down"))
        if self._executor is not None:
            self._executor.shutdown(wait=True)
        self._task = self._get = self._executor = None

    @property
    def queued(self) -> int:
        """Requests waiting for a batch."""
        return 0 if self._queue is None else self._queue.qsize()

    # ------------------------------------------------------------------ requests
    async def submit(self, request: Any) -> tuple[Any, float]:
        """Queue ``request`` and wait for its outcome; returns ``(outcome, queue_ms)`` where queue_ms is the
        time from queueing to the start of its batch's model call."""
        if self._task is None or self._queue is None:
            raise RuntimeError("the batcher is not running (call start() inside the event loop)")
        item = Submitted(request, asyncio.get_running_loop().create_future())
        self.outstanding += 1
        try:
            await self._queue.put(item)  # waits while max_queue requests are queued (back-pressure)
            return await item.future
        finally:
            self.outstanding -= 1

    def _more_may_come(self) -> bool:
        """False when every possible sender already has a request outstanding."""
        return self.senders is None or self.senders() > self.outstanding

    async def _next(self, timeout: float | None) -> Submitted | None:
        """The next queued item, or None after ``timeout`` seconds; a pending get survives a timeout (no
        item is lost to cancellation)."""
        if self._get is None:
            self._get = asyncio.ensure_future(self._queue.get())
        done, _ = await asyncio.wait({self._get}, timeout=timeout)
        if not done:
            return None
        item, self._get = self._get.result(), None
        return item

    async def _gather(self) -> list[Submitted]:
        """One batch: the first waiting request, then more until max_batch or max_wait."""
        batch = [await self._next(None)]
        deadline = time.perf_counter() + self.max_wait_s
        while len(batch) < self.max_batch:
            if not self._queue.empty() and self._get is None:
                batch.append(self._queue.get_nowait())
                continue
            if not self._more_may_come():
                break
            item = await self._next(max(0.0, deadline - time.perf_counter()))
            if item is None:
                break
            batch.append(item)
        return [b for b in batch if not b.future.done()]  # drop requests whose client went away

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = await self._gather()
            if not batch:
                continue
            started = time.perf_counter()
            try:
                outcomes = await loop.run_in_executor(
                    self._executor, self.infer_fn, [b.request for b in batch]
                )
                if len(outcomes) != len(batch):
                    raise RuntimeError(
                        f"infer_fn returned {len(outcomes)} outcomes for {len(batch)} requests"
                    )
            except Exception as exc:  # infer_fn broke its contract: fail this batch, keep serving
                outcomes = [exc] * len(batch)
            self.batch_sizes[len(batch)] += 1
            for item, outcome in zip(batch, outcomes):
                if item.future.done():
                    continue
                if isinstance(outcome, BaseException):
                    item.future.set_exception(outcome)
                else:
                    item.future.set_result((outcome, (started - item.queued_at) * 1e3))
