"""The read-ahead thread: order, error hand-over, early stop."""
import threading
import time

import pytest

from core.prefetch import prefetched


def test_yields_every_item_in_order():
    assert list(prefetched(range(100), depth=2)) == list(range(100))
    assert list(prefetched([])) == []


def test_producer_errors_reach_the_consumer_after_the_good_items():
    def items():
        yield 1
        yield 2
        raise ValueError("stream ended at frame 3")

    got = []
    with pytest.raises(ValueError, match="frame 3"):
        for x in prefetched(items()):
            got.append(x)
    assert got == [1, 2]


def test_closing_early_stops_the_producer_and_closes_its_iterator():
    produced, closed = [], threading.Event()

    def items():
        try:
            for i in range(10_000):
                produced.append(i)
                yield i
        finally:
            closed.set()

    gen = prefetched(items(), depth=2)
    assert next(gen) == 0
    gen.close()
    assert closed.wait(2)
    time.sleep(0.05)
    assert len(produced) <= 5  # read ahead by at most the queue depth (+ the one in hand)
    assert not any(t.name == "prefetch" and t.is_alive() for t in threading.enumerate())
