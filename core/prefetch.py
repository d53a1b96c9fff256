"""Run an iterator a few items ahead on a worker thread.

Decoding and downscaling a video frame (OpenCV releases the GIL) then overlaps with tracking the
previous one: on 1080p footage that hides about a third of the front end's time on 2 cores.
"""
from __future__ import annotations

import queue
import threading
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")
_DONE = object()


def prefetched(items: Iterable[T], depth: int = 3) -> Iterator[T]:
    """Yield the items of `items`, produced up to `depth` ahead on a thread.

    The producer's exceptions are re-raised here, in order; closing the generator early (a cancel,
    an error in the consumer) stops the producer and closes its iterator.
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def produce() -> None:
        it = iter(items)
        try:
            for item in it:
                while not stop.is_set():
                    try:
                        q.put((True, item), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            _put_last(q, stop, (True, _DONE))
        except BaseException as exc:  # handed over to the consumer
            _put_last(q, stop, (False, exc))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    worker = threading.Thread(target=produce, daemon=True, name="prefetch")
    worker.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is _DONE:
                return
            yield item
    finally:
        stop.set()
        worker.join()


def _put_last(q: queue.Queue, stop: threading.Event, entry) -> None:
    while not stop.is_set():
        try:
            q.put(entry, timeout=0.1)
            return
        except queue.Full:
            continue
