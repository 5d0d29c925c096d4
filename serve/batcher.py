"""Dynamic batching: gather concurrent requests into one model call on a worker thread.

:class:`DynamicBatcher` owns a bounded ``asyncio.Queue`` and one inference thread. Connection handlers
``await submit(request)``; a batching task takes the first waiting request, keeps taking more until
``max_batch`` are gathered or the wait has passed since the first (``max_wait_ms``, or ``wait_fraction`` of
the last model call's duration when that is longer: under CPU load the clients' next requests arrive
later, and the wait grows with the call so that they still join), and runs the batch on the worker thread
(the event loop never blocks on the model). While one batch runs, requests queue for the next.
When ``max_queue`` requests are waiting, ``submit`` waits for room (back-pressure: that connection is
not read further until then). With ``senders`` (the number of clients connected), the wait also ends as
soon as every connected client has a request outstanding: a lone client never waits ``max_wait_ms``.

One model call at a time: the worker is a single daemon thread and the batching task waits for a call to
finish before it hands over the next batch, so batching never runs calls side by side (each call gets the
process's torch threads to itself; more concurrent clients make bigger batches, not more calls). The
worker is a daemon thread, so :meth:`DynamicBatcher.stop` with a ``timeout`` returns (and the process can
exit) while a model call is still running.
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["DynamicBatcher", "Submitted", "InferenceWorker"]


@dataclass(eq=False)  # compared and hashed by identity (kept in a set)
class Submitted:
    """A queued request: its payload, the future its handler awaits and when it was queued."""

    request: Any
    future: asyncio.Future
    queued_at: float = field(default_factory=time.perf_counter)


def _set_future(future: asyncio.Future, result: Any, error: BaseException | None) -> None:
    if future.done():
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(result)


class InferenceWorker:
    """One daemon thread that runs ``fn(arg)`` calls one after another; :meth:`run` is awaitable.

    A daemon thread (not a ``ThreadPoolExecutor``, whose threads are joined at interpreter exit): a model
    call still running at shutdown does not hold the process. ``calls`` / ``peak_running`` count the calls
    made and the most that ever ran at once (1 by construction).
    """

    def __init__(self, name: str = "spatialvla-infer") -> None:
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self.running = self.peak_running = self.calls = 0
        self._stopped = False
        self._thread = threading.Thread(target=self._main, name=name, daemon=True)
        self._thread.start()

    def _main(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None or self._stopped:  # a call queued before stop() is not started
                return
            fn, arg, loop, future = job
            with self._lock:
                self.running += 1
                self.calls += 1
                self.peak_running = max(self.peak_running, self.running)
            result, error = None, None
            try:
                result = fn(arg)
            except BaseException as exc:  # noqa: BLE001 - handed to the awaiting task
                error = exc
            finally:
                with self._lock:
                    self.running -= 1
            try:
                loop.call_soon_threadsafe(_set_future, future, result, error)
            except RuntimeError:  # the event loop is closed: nobody waits for this answer any more
                pass

    async def run(self, fn: Callable[[Any], Any], arg: Any) -> Any:
        """``fn(arg)`` on the worker thread; its result (or its exception)."""
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        self._jobs.put((fn, arg, loop, future))
        return await future

    @property
    def busy(self) -> bool:
        """True while a call runs."""
        return self.running > 0

    def stop(self, timeout: float | None = None) -> bool:
        """Let the thread end after its current call; wait up to ``timeout`` s (None: forever, 0: not at
        all). True when the thread has ended. A call queued but not started is dropped."""
        self._stopped = True
        self._jobs.put(None)
        if timeout is None or timeout > 0:
            self._thread.join(timeout)
        return not self._thread.is_alive()


class DynamicBatcher:
    """Batches requests for ``infer_fn`` (a list of requests -> a list of outcomes, same order; must not
    raise: exceptions there are given to every request of the batch).

    Args:
        infer_fn: runs on the worker thread.
        max_batch: most requests per call (>= 1).
        max_wait_ms: wait for more requests after the first of a batch (>= 0), at least.
        wait_fraction: the wait is ``max(max_wait_ms, wait_fraction * last model call)`` (>= 0; 0: only
            ``max_wait_ms``).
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
        wait_fraction: float = 0.1,
    ) -> None:
        if int(max_batch) < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if not float(max_wait_ms) >= 0:
            raise ValueError(f"max_wait_ms must be >= 0, got {max_wait_ms}")
        if int(max_queue) < 1:
            raise ValueError(f"max_queue must be >= 1, got {max_queue}")
        if not 0 <= float(wait_fraction) <= 1:
            raise ValueError(f"wait_fraction must be in [0, 1], got {wait_fraction}")
        self.wait_fraction = float(wait_fraction)
        self.last_call_s = 0.0  # duration of the last model call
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
        self._pending: set[Submitted] = set()  # submitted, not answered yet (queued, gathering, running)
        self.worker: InferenceWorker | None = None

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """Start the batching task and the worker thread (inside the running loop)."""
        self._queue = asyncio.Queue(self.max_queue)
        self.worker = InferenceWorker()
        self._task = asyncio.get_running_loop().create_task(self._run(), name="spatialvla-batcher")

    async def stop(self, timeout: float | None = None) -> bool:
        """Stop batching: requests still queued, and those of a model call still running, get
        ``ConnectionAbortedError`` at once; then wait up to ``timeout`` s (None: until it ends) for that
        call. True when no call was left running."""
        for task in (self._task, self._get):
            if task is not None:
                task.cancel()
        if self._task is not None:
            await asyncio.gather(self._task, return_exceptions=True)
        if self._get is not None:
            await asyncio.gather(self._get, return_exceptions=True)
        for item in list(self._pending):
            if not item.future.done():
                item.future.set_exception(ConnectionAbortedError("the server is shutting down"))
        ended = True
        if self.worker is not None:
            self.worker.stop(0)
            deadline = None if timeout is None else time.perf_counter() + timeout
            while self.worker.busy and (deadline is None or time.perf_counter() < deadline):
                await asyncio.sleep(0.005)  # the event loop stays free (close frames go out meanwhile)
            ended = not self.worker.busy
        self._task = self._get = None
        return ended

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
        self._pending.add(item)
        try:
            await self._queue.put(item)  # waits while max_queue requests are queued (back-pressure)
            return await item.future
        finally:
            self.outstanding -= 1
            self._pending.discard(item)

    @property
    def wait_s(self) -> float:
        """How long a batch waits for more requests after its first (while more may come), seconds."""
        return max(self.max_wait_s, self.wait_fraction * self.last_call_s)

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
        deadline = time.perf_counter() + self.wait_s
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
        while True:
            batch = await self._gather()
            if not batch:
                continue
            started = time.perf_counter()
            try:
                outcomes = await self.worker.run(self.infer_fn, [b.request for b in batch])
                if len(outcomes) != len(batch):
                    raise RuntimeError(
                        f"infer_fn returned {len(outcomes)} outcomes for {len(batch)} requests"
                    )
            except Exception as exc:  # infer_fn broke its contract: fail this batch, keep serving
                outcomes = [exc] * len(batch)
            self.last_call_s = time.perf_counter() - started
            self.batch_sizes[len(batch)] += 1
            for item, outcome in zip(batch, outcomes):
                if item.future.done():
                    continue
                if isinstance(outcome, BaseException):
                    item.future.set_exception(outcome)
                else:
                    item.future.set_result((outcome, (started - item.queued_at) * 1e3))
