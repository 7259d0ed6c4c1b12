"""Micro-batching: concurrent requests collected into one engine call.

Generic over `predict(list[T]) -> list[R]`; each submitted item names the predict callable
it must run on (the engine that was active when the request arrived), so a swap never moves
a request to another engine: a batch only ever holds items of one callable. Inference runs
in one worker thread, off the event loop; the queue is bounded and a full queue is refused
at once (Overloaded), never an unbounded wait.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

T = TypeVar("T")
R = TypeVar("R")
Predict = Callable[[list[T]], list[R]]


class Overloaded(Exception):
    """The queue cannot take the items now; the caller should retry later."""


@dataclass(frozen=True)
class BatchInfo:
    """How one item was served: ms waiting in the queue, ms of its batch's predict call,
    the batch's size."""

    queue_ms: float
    inference_ms: float
    batch_size: int


@dataclass
class _Item:
    predict: Callable
    value: Any
    future: asyncio.Future
    enqueued: float


class MicroBatcher(Generic[T, R]):
    """Collects items into batches of at most `max_batch`, waiting at most `max_wait_ms`
    after a batch's first item arrived; holds at most `max_queue` waiting items.

    adaptive (default): a batch waits only while callers have announced items still on their
    way (`arriving`, e.g. requests being decoded), so a lone request is never delayed by
    max_wait_ms; under load, items queue while the previous batch runs and batch anyway.
    Not adaptive: every batch waits up to max_wait_ms for company.
    `on_batch(size)` and `on_depth(depth)` are optional observers (metrics)."""

    def __init__(self, max_batch: int = 16, max_wait_ms: float = 4.0, max_queue: int = 64,
                 on_batch: Callable[[int], None] | None = None,
                 on_depth: Callable[[int], None] | None = None, adaptive: bool = True):
        if max_batch < 1 or max_queue < 1 or max_wait_ms < 0:
            raise ValueError("max_batch and max_queue must be >= 1, max_wait_ms >= 0")
        self.max_batch, self.max_wait_s, self.max_queue = max_batch, max_wait_ms / 1000.0, max_queue
        self._on_batch, self._on_depth = on_batch, on_depth
        self.adaptive, self._arriving = adaptive, 0
        self._queue: collections.deque[_Item] = collections.deque()
        self._wakeup: asyncio.Event | None = None
        self._task: asyncio.Task | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._closing = False

    @property
    def depth(self) -> int:
        """Items waiting (not yet in a running batch)."""
        return len(self._queue)

    @contextlib.contextmanager
    def arriving(self, n: int = 1):
        """Announce n items on their way for the duration of the block; submit them right
        after it (on the event loop: no await between the block's end and the submit)."""
        self._arriving += n
        try:
            yield
        finally:
            self._arriving -= n
            if self._wakeup is not None:
                self._wakeup.set()  # a batch waiting for these should look again

    async def start(self) -> None:
        self._wakeup = asyncio.Event()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inference")
        self._closing = False
        self._task = asyncio.create_task(self._run(), name="micro-batcher")

    async def stop(self) -> None:
        """Finish every queued item, then stop the worker."""
        self._closing = True
        if self._wakeup is not None:
            self._wakeup.set()
        if self._task is not None:
            await self._task
            self._task = None
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    async def submit(self, predict: Predict, item: T) -> tuple[R, BatchInfo]:
        """Run one item through `predict` in some batch; raises Overloaded when full."""
        return (await self.submit_many(predict, [item]))[0]

    async def submit_many(self, predict: Predict, items: Sequence[T]) -> list[tuple[R, BatchInfo]]:
        """Queue all items or none (Overloaded): a batch request is never half-admitted."""
        if self._task is None or self._closing:
            raise Overloaded("the batcher is not running")
        if len(self._queue) + len(items) > self.max_queue:
            raise Overloaded(f"queue full ({len(self._queue)} of {self.max_queue} waiting)")
        loop = asyncio.get_running_loop()
        now = time.perf_counter()
        queued = [_Item(predict, value, loop.create_future(), now) for value in items]
        self._queue.extend(queued)
        self._depth_changed()
        self._wakeup.set()
        return list(await asyncio.gather(*(q.future for q in queued)))

    def _depth_changed(self) -> None:
        if self._on_depth is not None:
            self._on_depth(len(self._queue))

    def _take(self, batch: list[_Item]) -> None:
        """Move queued items of the batch's callable into it, up to max_batch, keeping order:
        an item of another callable ends the batch (it starts the next one)."""
        while self._queue and len(batch) < self.max_batch:
            # ==, not `is`: each `engine.predict` is a new bound-method object, equal for one engine.
            if batch and self._queue[0].predict != batch[0].predict:
                break
            batch.append(self._queue.popleft())

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            if not self._queue:
                if self._closing:
                    return
                self._wakeup.clear()
                await self._wakeup.wait()
                continue
            batch: list[_Item] = []
            self._take(batch)
            # Wait for more only until the first item's deadline; items queued while the
            # previous batch ran are already late and go at once.
            deadline = batch[0].enqueued + self.max_wait_s
            while len(batch) < self.max_batch and not self._closing:
                remaining = deadline - time.perf_counter()
                if remaining <= 0 or (self._queue and self._queue[0].predict != batch[0].predict):
                    break
                if self.adaptive and self._arriving == 0 and not self._queue:
                    break  # nobody is on the way: do not make this batch wait
                self._wakeup.clear()
                try:
                    await asyncio.wait_for(self._wakeup.wait(), remaining)
                except TimeoutError:
                    pass
                self._take(batch)
            self._depth_changed()
            await self._serve(loop, batch)

    async def _serve(self, loop: asyncio.AbstractEventLoop, batch: list[_Item]) -> None:
        started = time.perf_counter()
        values = [item.value for item in batch]
        try:
            results = await loop.run_in_executor(self._executor, batch[0].predict, values)
            if len(results) != len(batch):
                raise RuntimeError(f"predict returned {len(results)} results for {len(batch)} items")
            outcomes: list[tuple[bool, Any]] = [(True, r) for r in results]
        except Exception as exc:  # noqa: BLE001 - sorted out per item below
            if len(batch) == 1:
                outcomes = [(False, exc)]
            else:
                # One bad item must not fail the others: run each alone to find it.
                outcomes = []
                for value in values:
                    try:
                        outcomes.append((True, (await loop.run_in_executor(self._executor, batch[0].predict,
                                                                           [value]))[0]))
                    except Exception as single:  # noqa: BLE001
                        outcomes.append((False, single))
        done = time.perf_counter()
        if self._on_batch is not None:
            self._on_batch(len(batch))
        for item, (ok, value) in zip(batch, outcomes):
            if item.future.done():  # the caller went away
                continue
            if ok:
                info = BatchInfo((started - item.enqueued) * 1000.0, (done - started) * 1000.0, len(batch))
                item.future.set_result((value, info))
            else:
                item.future.set_exception(value)
