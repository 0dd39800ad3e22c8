"""A bounded inference queue that batches requests of the same input shape.

Requests wait in an ``asyncio.Queue`` of ``queue_size``; a full queue is refused at once (the
caller answers 503 with Retry-After). One worker task takes up to ``max_batch`` requests that
arrive within ``max_wait`` seconds, groups them by input shape, and runs each group as one
session call on a dedicated thread, so inference never blocks the event loop.
"""

import asyncio
import time
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from service.engine import DepthEngine, PreparedInput


class QueueFull(Exception):
    """No room in the queue: retry later."""


@dataclass
class _Job:
    item: PreparedInput
    future: asyncio.Future
    enqueued: float = field(default_factory=time.perf_counter)


class InferenceQueue:
    def __init__(
        self,
        engine: DepthEngine,
        queue_size: int,
        max_batch: int,
        max_wait: float,
        on_batch: Callable[[int], None] = lambda size: None,
    ) -> None:
        self.engine = engine
        self.max_batch, self.max_wait = max_batch, max_wait
        self.on_batch = on_batch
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

    async def submit(self, item: PreparedInput, timeout: float) -> dict:
        """Outputs for ``item``; raises QueueFull at once, TimeoutError after ``timeout``."""
        job = _Job(item, asyncio.get_running_loop().create_future())
        try:
            self.queue.put_nowait(job)
        except asyncio.QueueFull:
            raise QueueFull from None
        return await asyncio.wait_for(asyncio.shield(job.future), timeout)

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            jobs = [await self.queue.get()]
            deadline = loop.time() + self.max_wait
            while len(jobs) < self.max_batch:
                remaining = deadline - loop.time()
                if remaining <= 0:
                    break
                try:
                    jobs.append(await asyncio.wait_for(self.queue.get(), remaining))
                except TimeoutError:
                    break
            groups: dict[tuple, list[_Job]] = defaultdict(list)
            for job in jobs:
                groups[job.item.shape_key].append(job)
            for group in groups.values():
                await self._infer(loop, group)

    async def _infer(self, loop: asyncio.AbstractEventLoop, group: list[_Job]) -> None:
        live = [job for job in group if not job.future.done()]  # timed-out callers are gone
        if not live:
            return
        started = time.perf_counter()
        for job in live:
            job.item.timings["queue"] = started - job.enqueued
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
