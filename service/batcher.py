"""Micro-batching: concurrent requests are collected into one model call.

A worker takes the first waiting item, then whatever else is already queued, and -- while the batch holds
fewer than ``max_batch`` poses and more requests are on their way (announced with :meth:`MicroBatcher.arrival`
when they start being received) -- waits up to ``max_wait_s`` for more; then it runs the batch in a thread
(``run_in_executor``), so the event loop keeps accepting and validating requests meanwhile. The queue is
bounded: a full queue is :class:`Overloaded` (HTTP 429 with ``Retry-After``). Every item carries a deadline
counted from its arrival: an item whose deadline passes while it waits is dropped without being computed,
and a caller whose deadline passes during the computation gets :class:`DeadlineExceeded` (HTTP 504) while
the computation finishes -- a running batch is not interruptible, and the worker stays busy until it is
done, so the concurrency bound holds. :meth:`MicroBatcher.close` refuses new jobs, finishes the queued
ones and stops the workers.

Work cap: an item also carries its ``points`` (poses x output points) and a batch stops growing at
``max_batch_points`` (0: no cap; a larger item still runs, alone). On a CPU the model's cost is linear in
poses x points with a small fixed cost per call: batching pays for small requests and not for large ones,
where it only multiplies the latency (measured by ``bench/bench_service.py --sweep``; numbers in
``docs/api.md``).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger("closet.service")


class Overloaded(Exception):
    def __init__(self, retry_after: int):
        super().__init__(f"queue full; retry after {retry_after} s")
        self.retry_after = retry_after


class Draining(Exception):
    """The batcher is shutting down (or not started) and takes no new work. ``timed_out``: a waiting request was
    answered because the graceful-shutdown timeout is nearly over (rather than refused on arrival)."""

    def __init__(self, message: str, timed_out: bool = False):
        super().__init__(message)
        self.timed_out = timed_out


class DeadlineExceeded(Exception):
    pass


@dataclass(eq=False)
class BatchItem:
    """One submission waiting in (or taken from) the queue: its payload and size in poses, its deadline and
    future, and the timings of its run (enqueued, started, ended; the poses of the batch it ran in)."""

    payload: Any
    size: int
    deadline: float  # loop.time() seconds
    future: asyncio.Future
    points: int = 0  # poses x output points, for max_batch_points
    t_enqueue: float = field(default_factory=time.perf_counter)
    t_start: float = 0.0
    t_end: float = 0.0
    batch_size: int = 0  # poses in the batch this item ran in
    abandoned: bool = False

    @property
    def queue_s(self) -> float:
        return max(0.0, self.t_start - self.t_enqueue)

    @property
    def compute_s(self) -> float:
        return max(0.0, self.t_end - self.t_start)

    @property
    def result(self) -> Any:
        """What ``run_batch`` returned for this item (once its future is done)."""
        return self.future.result()


_STOP = object()

#: ``observer(batch_poses, compute_seconds, queue_seconds_per_job)``
Observer = Callable[[int, float, Sequence[float]], None]


class Arrival:
    """A request on its way to :meth:`MicroBatcher.submit` (receiving, validating). While any are on their
    way, an idle worker waits up to ``max_wait_s`` to batch them; with none, it starts at once, so a lone
    request pays no batching delay."""

    def __init__(self, batcher: MicroBatcher):
        self._batcher = batcher
        self._open = True
        batcher._arriving += 1

    def close(self) -> None:
        if self._open:
            self._open = False
            self._batcher._arriving -= 1

    def __enter__(self) -> Arrival:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class MicroBatcher:
    """Collects jobs into batches of at most ``max_batch`` poses and runs ``run_batch(payloads) -> results``
    in worker threads. ``results[i]`` may be an exception instance, which is raised to item ``i``'s caller."""

    def __init__(self, run_batch: Callable[[list[Any]], list[Any]], *, max_batch: int = 8, max_wait_s: float = 0.005,
                 queue_size: int = 64, workers: int = 1, observer: Observer | None = None, name: str = "batcher",
                 max_batch_points: int = 0):
        self.run_batch = run_batch
        self.max_batch = max_batch
        self.max_batch_points = max_batch_points
        self.max_wait_s = max_wait_s
        self.queue_size = queue_size
        self.workers = workers
        self.observer = observer
        self.name = name
        self._queue: asyncio.Queue | None = None
        self._tasks: list[asyncio.Task] = []
        self._executor: ThreadPoolExecutor | None = None
        self._closed = True
        self._running = 0  # batches being computed
        self._arriving = 0  # announced requests not yet queued (see Arrival)
        self._ewma_s = 0.0  # smoothed seconds per batch, for Retry-After
        self._pending: set[BatchItem] = set()  # submitted jobs whose caller still waits (see abort)

    # ---- lifecycle -----------------------------------------------------------------------------
    async def start(self) -> None:
        if self._tasks:
            return
        self._queue = asyncio.Queue()  # bounded by submit: continuations of admitted requests may exceed it
        self._executor = ThreadPoolExecutor(self.workers, thread_name_prefix=f"closet-{self.name}")
        self._closed = False
        self._tasks = [asyncio.create_task(self._worker(), name=f"{self.name}-worker{i}") for i in range(self.workers)]

    async def close(self, timeout: float = 30.0) -> None:
        """Refuse new jobs, finish the queued and running ones (within ``timeout``), stop the workers."""
        if self._closed and not self._tasks:
            return
        self._closed = True
        try:
            async with asyncio.timeout(timeout):
                for _ in self._tasks:
                    await self._queue.put(_STOP)  # behind every queued item: FIFO drains them first
                await asyncio.gather(*self._tasks, return_exceptions=True)
        except TimeoutError:
            log.error("%s: %d item(s) still queued after %.0f s; dropping them", self.name, self.qsize, timeout)
            for t in self._tasks:
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
        while self._queue is not None and not self._queue.empty():
            item = self._queue.get_nowait()
            if item is not _STOP and not item.future.done():
                item.future.set_exception(Draining("shutting down"))
        self._tasks = []
        if self._executor is not None:
            self._executor.shutdown(wait=False)
            self._executor = None

    # ---- state ---------------------------------------------------------------------------------
    @property
    def accepting(self) -> bool:
        return not self._closed

    @property
    def qsize(self) -> int:
        return 0 if self._queue is None else self._queue.qsize()

    @property
    def running(self) -> int:
        return self._running

    def retry_after(self) -> int:
        per_batch = self._ewma_s or 1.0
        waves = (self.qsize / max(1, self.max_batch)) / max(1, self.workers) + 1
        return max(1, min(3600, math.ceil(per_batch * waves)))

    # ---- submitting ----------------------------------------------------------------------------
    def arrival(self) -> Arrival:
        """Announce a request early (context manager); pass it to :meth:`submit`."""
        return Arrival(self)

    async def submit(self, payload: Any, size: int, deadline: float, arrival: Arrival | None = None,
                     points: int = 0, continuation: bool = False) -> BatchItem:
        """Queue one item of ``size`` poses (``points``: poses x output points, for the work cap) and return
        it once it ran: its ``result`` and its timings. A ``continuation`` (a later chunk of a request that
        was already admitted) is queued even when the queue is full: only new requests get :class:`Overloaded`."""
        try:
            if self._closed or self._queue is None:
                raise Draining("not accepting work")
            loop = asyncio.get_running_loop()
            if not continuation and self._queue.qsize() >= self.queue_size:
                raise Overloaded(self.retry_after())
            item = BatchItem(payload, size, deadline, loop.create_future(), points)
            self._queue.put_nowait(item)
        finally:
            if arrival is not None:
                arrival.close()
        self._pending.add(item)
        try:
            await asyncio.wait_for(asyncio.shield(item.future), max(0.0, deadline - loop.time()))
        except TimeoutError:
            item.abandoned = True
            if item.future.done() and not item.future.cancelled():
                item.future.exception()  # mark retrieved
            raise DeadlineExceeded() from None
        except asyncio.CancelledError:  # the client went away: skip it if it has not started
            item.abandoned = True
            raise
        finally:
            self._pending.discard(item)
        return item

    def abort(self) -> int:
        """Answer every waiting caller now with :class:`Draining` (the server's shutdown timeout is nearly
        over): queued jobs are then skipped, running ones finish unobserved. Returns how many were waiting."""
        n = 0
        for item in list(self._pending):
            if not item.future.done():
                item.abandoned = True
                item.future.set_exception(Draining("shutdown timeout", timed_out=True))
                n += 1
        return n

    # ---- workers -------------------------------------------------------------------------------
    def _expire(self, item: BatchItem, now: float) -> bool:
        if item.abandoned or item.future.done():
            return True
        if now >= item.deadline:
            item.future.set_exception(DeadlineExceeded())
            item.future.exception()  # the caller may have stopped waiting already
            return True
        return False

    async def _worker(self) -> None:
        loop = asyncio.get_running_loop()
        carry: BatchItem | None = None
        stop = False
        while not stop:
            first = carry if carry is not None else await self._queue.get()
            carry = None
            if first is _STOP:
                break
            batch: list[BatchItem] = []
            total = points = 0
            cap = self.max_batch_points
            if not self._expire(first, loop.time()):
                batch.append(first)
                total, points = first.size, first.points
            wait_until = loop.time() + self.max_wait_s
            while total < self.max_batch and not (cap and points >= cap):
                try:
                    item = self._queue.get_nowait()
                except asyncio.QueueEmpty:
                    remaining = wait_until - loop.time()
                    if remaining <= 0 or not batch or self._closed or self._arriving <= 0:
                        break
                    try:
                        item = await asyncio.wait_for(self._queue.get(), remaining)
                    except TimeoutError:
                        break
                if item is _STOP:
                    stop = True
                    break
                if self._expire(item, loop.time()):
                    continue
                if batch and (total + item.size > self.max_batch or (cap and points + item.points > cap)):
                    carry = item
                    break
                batch.append(item)
                total += item.size
                points += item.points
            if batch:
                await self._run(batch, total, loop)
        if carry is not None:  # pragma: no cover - only when stopping mid-collection
            await self._run([carry], carry.size, loop)

    async def _run(self, batch: list[BatchItem], total: int, loop) -> None:
        t0 = time.perf_counter()
        for it in batch:
            it.t_start, it.batch_size = t0, total
        self._running += 1
        try:
            results = await loop.run_in_executor(self._executor, self.run_batch, [it.payload for it in batch])
            if len(results) != len(batch):  # pragma: no cover - a bug in run_batch
                raise RuntimeError(f"run_batch returned {len(results)} results for {len(batch)} jobs")
        except Exception as exc:  # pragma: no cover - run_batch reports per-job errors itself
            log.exception("%s: batch of %d failed", self.name, total)
            results = [exc] * len(batch)
        finally:
            self._running -= 1
        t1 = time.perf_counter()
        dt = t1 - t0
        self._ewma_s = dt if self._ewma_s == 0 else 0.8 * self._ewma_s + 0.2 * dt
        for it, r in zip(batch, results):
            it.t_end = t1
            if it.future.done():
                continue
            if isinstance(r, BaseException):
                if not it.abandoned:
                    it.future.set_exception(r)
            else:
                it.future.set_result(r)
        if self.observer is not None:
            try:
                self.observer(total, dt, [it.queue_s for it in batch])
            except Exception:  # pragma: no cover - metrics must not break serving
                log.exception("batch observer failed")
