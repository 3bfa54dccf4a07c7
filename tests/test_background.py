"""The read-ahead thread of the scorer, and its torch-free decoder processes."""

from __future__ import annotations

import sys
import threading
import time

import pytest

from unloc_stream.batch.background import Prefetch
from unloc_stream.batch.samples import DecoderPool, PrepareFactory


def test_prefetch_yields_everything_in_order_and_runs_ahead() -> None:
    produced: list[int] = []

    def source():
        for i in range(10):
            produced.append(i)
            yield i

    stream = Prefetch(source(), depth=3)
    deadline = time.monotonic() + 5
    while len(produced) < 4 and time.monotonic() < deadline:  # 3 queued + 1 waiting to be put
        time.sleep(0.01)
    assert produced == [0, 1, 2, 3]  # ahead of the consumer, but only by `depth`
    assert list(stream) == list(range(10))


def test_prefetch_reraises_the_producers_error_after_the_items_before_it() -> None:
    def source():
        yield 1
        yield 2
        raise ValueError("frame 3 is damaged")

    got: list[int] = []
    with pytest.raises(ValueError, match="frame 3 is damaged"):
        for x in Prefetch(source(), depth=8):
            got.append(x)
    assert got == [1, 2]


def test_prefetch_close_stops_the_producer_and_closes_the_generator() -> None:
    closed = threading.Event()

    def source():
        try:
            i = 0
            while True:
                yield i
                i += 1
        finally:
            closed.set()

    stream = Prefetch(source(), depth=2)
    it = iter(stream)
    assert [next(it), next(it)] == [0, 1]
    stream.close()
    assert closed.is_set()


def _torch_loaded() -> bool:
    return "torch" in sys.modules


def test_decoder_processes_start_without_torch() -> None:
    from unloc_core.config import preset

    pool = DecoderPool(1, PrepareFactory(preset("small").to_dict()))
    try:
        assert pool.submit(_torch_loaded).result(timeout=60) is False
        assert pool.started()
    finally:
        pool.shutdown(wait=True)
