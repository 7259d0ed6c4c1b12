"""The micro-batcher on its own: generic over predict(list) -> list, so a plain numpy
function stands in for nothing; it is simply another predict callable."""

import asyncio
import threading

import numpy as np
import pytest

from service.batching import MicroBatcher, Overloaded


class Doubler:
    """predict(list) -> list that records its batches and the thread it ran on."""

    def __init__(self, gate: threading.Event | None = None):
        self.batches: list[list[int]] = []
        self.threads: set[str] = set()
        self.gate = gate

    def __call__(self, items: list[int]) -> list[int]:
        if self.gate is not None:
            self.gate.wait(5)
        self.batches.append(list(items))
        self.threads.add(threading.current_thread().name)
        if any(i < 0 for i in items):
            raise ValueError("negative item")
        return list((np.asarray(items) * 2).tolist())


def run(coro):
    return asyncio.run(coro)


def test_concurrent_items_share_one_call_off_the_loop():
    async def main():
        b = MicroBatcher(max_batch=8, max_wait_ms=50, max_queue=64)
        await b.start()
        f = Doubler()
        out = await asyncio.gather(*(b.submit(f, i) for i in range(8)))
        await b.stop()
        return f, out

    f, out = run(main())
    assert [r for r, _ in out] == [2 * i for i in range(8)]
    assert f.batches == [list(range(8))]
    assert all(info.batch_size == 8 for _, info in out)
    assert f.threads and threading.main_thread().name not in f.threads


class Model:
    def __init__(self, factor: int):
        self.factor = factor

    def predict(self, items: list[int]) -> list[int]:
        return [self.factor * i for i in items]


def test_bound_methods_of_one_object_share_a_batch():
    """`engine.predict` is a new bound-method object at every access: same engine, same batch."""
    async def main():
        b = MicroBatcher(max_batch=16, max_wait_ms=50, max_queue=64)
        await b.start()
        one, two = Model(2), Model(3)
        res = await asyncio.gather(*(b.submit(one.predict if i < 4 else two.predict, i) for i in range(8)))
        await b.stop()
        return res

    res = run(main())
    assert [r for r, _ in res] == [0, 2, 4, 6, 12, 15, 18, 21]
    assert [info.batch_size for _, info in res] == [4] * 8


def test_max_batch_splits():
    async def main():
        b = MicroBatcher(max_batch=3, max_wait_ms=20, max_queue=64)
        await b.start()
        f = Doubler()
        await asyncio.gather(*(b.submit(f, i) for i in range(7)))
        await b.stop()
        return f

    assert [len(x) for x in run(main()).batches] == [3, 3, 1]


def test_batches_never_mix_callables():
    async def main():
        b = MicroBatcher(max_batch=16, max_wait_ms=20, max_queue=64)
        await b.start()
        old, new = Doubler(), Doubler()
        res = await asyncio.gather(*(b.submit(old if i < 4 else new, i) for i in range(8)))
        await b.stop()
        return old, new, res

    old, new, res = run(main())
    assert old.batches == [[0, 1, 2, 3]] and new.batches == [[4, 5, 6, 7]]
    assert [r for r, _ in res] == [2 * i for i in range(8)]


def test_full_queue_is_refused_at_once():
    async def main():
        gate = threading.Event()
        b = MicroBatcher(max_batch=1, max_wait_ms=0, max_queue=2)
        await b.start()
        f = Doubler(gate)
        first = asyncio.ensure_future(b.submit(f, 1))   # taken by the worker, blocked on gate
        await asyncio.sleep(0.05)
        waiting = [asyncio.ensure_future(b.submit(f, i)) for i in (2, 3)]
        await asyncio.sleep(0.01)
        with pytest.raises(Overloaded):
            await b.submit(f, 4)
        with pytest.raises(Overloaded):
            await b.submit_many(f, [5])
        gate.set()
        out = [r for r, _ in await asyncio.gather(first, *waiting)]
        await b.stop()
        return out

    assert run(main()) == [2, 4, 6]


def test_one_bad_item_fails_alone():
    async def main():
        b = MicroBatcher(max_batch=8, max_wait_ms=50, max_queue=64)
        await b.start()
        f = Doubler()
        res = await asyncio.gather(*(b.submit(f, i) for i in (1, -1, 3)), return_exceptions=True)
        await b.stop()
        return res

    res = run(main())
    assert res[0][0] == 2 and res[2][0] == 6
    assert isinstance(res[1], ValueError)


def test_stop_finishes_queued_items():
    async def main():
        b = MicroBatcher(max_batch=2, max_wait_ms=0, max_queue=64)
        await b.start()
        f = Doubler()
        pending = [asyncio.ensure_future(b.submit(f, i)) for i in range(5)]
        await asyncio.sleep(0)
        await b.stop()
        return [r for r, _ in await asyncio.gather(*pending)]

    assert run(main()) == [0, 2, 4, 6, 8]


def test_adaptive_lone_item_does_not_wait_for_company():
    async def main():
        b = MicroBatcher(max_batch=8, max_wait_ms=10_000, max_queue=8)
        await b.start()
        out = await b.submit(Doubler(), 21)
        await b.stop()
        return out

    result, info = run(main())
    assert result == 42 and info.batch_size == 1
    assert info.queue_ms < 5_000  # far below max_wait: nobody was announced, so no waiting


def test_adaptive_batch_waits_for_announced_items():
    async def main():
        b = MicroBatcher(max_batch=2, max_wait_ms=10_000, max_queue=8)
        await b.start()
        f = Doubler()

        async def late():
            with b.arriving(1):
                await asyncio.sleep(0.05)  # e.g. still decoding
            return await b.submit(f, 2)

        res = await asyncio.gather(b.submit(f, 1), late())
        await b.stop()
        return f, res

    f, res = run(main())
    assert f.batches == [[1, 2]] and [info.batch_size for _, info in res] == [2, 2]


def test_not_adaptive_waits_up_to_max_wait():
    async def main():
        b = MicroBatcher(max_batch=2, max_wait_ms=10_000, max_queue=8, adaptive=False)
        await b.start()
        f = Doubler()

        async def late():
            await asyncio.sleep(0.05)  # unannounced: only a non-adaptive batcher waits for it
            return await b.submit(f, 2)

        await asyncio.gather(b.submit(f, 1), late())
        await b.stop()
        return f

    assert run(main()).batches == [[1, 2]]
