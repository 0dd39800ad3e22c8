"""A bounded inference queue that batches requests of the same input shape and drops work
nobody waits for.

Requests wait in an ``asyncio.Queue`` of ``queue_size``; a full queue is refused at once (the
caller answers 503 with Retry-After). One worker task takes up to ``max_batch`` live requests
that arrive within ``max_wait`` seconds, groups them by input shape, and runs each group as one
session call on a dedicated thread, so inference never blocks the event loop.

A request whose caller stops waiting (its timeout passed, or its client disconnected) is
*abandoned*: it is never inferred, no batch waits for it, and ``on_drop(reason)`` counts it. A
request abandoned while its batch is already running is still answered by the session call,
and its result is discarded.
"""

import asyncio
import time
from collections import defaultdict
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from service.engine import DepthEngine, PreparedInput


class QueueFull(Exception):
    """No room in the queue: retry later."""


class ClientDisconnected(Exception):
    """The client went away before its result was ready."""


@dataclass
class _Job:
    item: PreparedInput
    future: asyncio.Future
    enqueued: float = field(default_factory=time.perf_counter)
    abandoned: str | None = None
    """Why the caller stopped waiting (``timeout``, ``disconnected`` or ``cancelled``: the server
    is stopping), None while it waits."""

    def abandon(self, reason: str) -> None:
        self.abandoned = reason
        self.future.cancel()


class InferenceQueue:
    def __init__(
        self,
        engine: DepthEngine,
        queue_size: int,
        max_batch: int,
        max_wait: float,
        on_batch: Callable[[int], None] = lambda size: None,
        on_drop: Callable[[str], None] = lambda reason: None,
    ) -> None:
        self.engine = engine
        self.max_batch, self.max_wait = max_batch, max_wait
        self.on_batch, self.on_drop = on_batch, on_drop
        self.queue: asyncio.Queue[_Job] = asyncio.Queue(maxsize=queue_size)
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inference")
        self.worker: asyncio.Task | None = None

    def start(self) -> None:
        self.worker = asyncio.get_running_loop().create_task(self._run())

    async def stop(self) -> None:
        if self.worker is not None:
            self.worker.cancel()
        self.executor.shutdown(wait=True)

    @property
    def depth(self) -> int:
        return self.queue.qsize()

    async def submit(
        self,
        item: PreparedInput,
        timeout: float,
        disconnected: Callable[[], Awaitable[None]] | None = None,
    ) -> dict:
        """Outputs for ``item``.

        Raises QueueFull at once, TimeoutError after ``timeout`` seconds, ClientDisconnected
        when ``disconnected()`` (an awaitable that returns once the client is gone) returns
        first; in the last two cases the request is abandoned.
        """
        job = _Job(item, asyncio.get_running_loop().create_future())
        try:
            self.queue.put_nowait(job)
        except asyncio.QueueFull:
            raise QueueFull from None
        watcher = asyncio.ensure_future(disconnected()) if disconnected else None
        waiting = {job.future} if watcher is None else {job.future, watcher}
        try:
            done, _ = await asyncio.wait(waiting, timeout=timeout, return_when="FIRST_COMPLETED")
        except asyncio.CancelledError:
            job.abandon("cancelled")
            raise
        finally:
            if watcher is not None:
                watcher.cancel()
        if job.future.done():
            return job.future.result()
        if watcher is not None and watcher in done:
            job.abandon("disconnected")
            raise ClientDisconnected
        job.abandon("timeout")
        raise TimeoutError

    def _live(self, job: _Job) -> bool:
        """Whether ``job`` still has a caller; counts it as dropped if not."""
        if job.abandoned is None:
            return True
        self.on_drop(job.abandoned)
        return False

    async def _next_live(self) -> _Job:
        while not self._live(job := await self.queue.get()):
            pass
        return job

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            jobs = [await self._next_live()]
            deadline = loop.time() + self.max_wait
            while len(jobs) < self.max_batch:
                remaining = deadline - loop.time()
                if remaining <= 0:
                    break
                try:
                    jobs.append(await asyncio.wait_for(self._next_live(), remaining))
                except TimeoutError:
                    break
            groups: dict[tuple, list[_Job]] = defaultdict(list)
            for job in jobs:
                groups[job.item.shape_key].append(job)
            for group in groups.values():
                await self._infer(loop, group)

    async def _infer(self, loop: asyncio.AbstractEventLoop, group: list[_Job]) -> None:
        live = [job for job in group if self._live(job)]  # abandoned while the batch filled
        if not live:
            return
        started = time.perf_counter()
        for job in live:
            waited = job.item.timings.get("queue", 0.0)  # a second pass waits again
            job.item.timings["queue"] = waited + started - job.enqueued
        self.on_batch(len(live))
        try:
            outputs = await loop.run_in_executor(
                self.executor, self.engine.infer, [j.item for j in live]
            )
        except Exception as err:  # reported to each waiting request
            for job in live:
                if not job.future.done():
                    job.future.set_exception(err)
            return
        for job, out in zip(live, outputs, strict=True):
            if not job.future.done():
                job.future.set_result(out)
