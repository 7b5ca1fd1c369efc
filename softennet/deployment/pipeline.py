"""A three-stage stream: decode ahead, process in batches in the caller's thread, consume behind.

    items (iterator; decoding happens in next())  --queue-->  process(batch) -> results  --queue-->  consume(r)
         reader thread                                      calling thread                    writer thread

Both queues are bounded (``queue_size`` items), so a fast reader or a slow writer never holds more
than that many frames in memory; results reach ``consume`` in input order (one writer thread, FIFO
queues). The first exception of any stage stops the others and is re-raised in the calling thread.

Timing per item (seconds, ``time.perf_counter``): ``decode`` the time the reader spent producing it,
``ready`` when it had it, ``start`` when its batch began processing, ``done`` when ``process``
returned. Latency = decode + (done - start): what a live stream that the pipeline keeps up with would
see from a frame's arrival to its result. The time an item waited in the queue (start - ready) is
reported apart: reading files, the reader runs ahead and items wait, which a camera feed that arrives
in real time would not do. No torch here.
"""
from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator, Optional

import numpy as np

_END = object()  # end of stream
_POLL_S = 0.1  # how often a blocked stage checks whether another one failed


@dataclass
class StreamStats:
    """What :func:`run_stream` measured. Lists hold one value per item (latency, processing) or per
    batch (batch_s), in order; ``seconds`` is the wall time from start to the last item consumed."""

    items: int = 0
    seconds: float = 0.0
    latency_s: list[float] = field(default_factory=list)
    decode_s: list[float] = field(default_factory=list)
    processing_s: list[float] = field(default_factory=list)
    wait_s: list[float] = field(default_factory=list)
    batch_s: list[float] = field(default_factory=list)

    def summary(self) -> dict:
        """Frames/s and the p50/p95/max of each timing in milliseconds."""
        out: dict[str, Any] = {"frames": self.items, "seconds": self.seconds,
                               "fps": self.items / self.seconds if self.seconds > 0 else None}
        for key, values in (("latency_ms", self.latency_s), ("decode_ms", self.decode_s),
                            ("processing_ms", self.processing_s), ("queue_wait_ms", self.wait_s),
                            ("batch_ms", self.batch_s)):
            out[key] = percentiles_ms(values)
        return out


def percentiles_ms(values_s: list[float]) -> Optional[dict]:
    """{"p50", "p95", "mean", "max"} in milliseconds of durations in seconds (None when empty)."""
    if not values_s:
        return None
    ms = np.asarray(values_s, dtype=np.float64) * 1e3
    return {"p50": float(np.percentile(ms, 50)), "p95": float(np.percentile(ms, 95)),
            "mean": float(ms.mean()), "max": float(ms.max()), "n": int(ms.size)}


class _Failure:
    """The first exception raised by any stage, shared by all of them."""

    def __init__(self):
        self.lock = threading.Lock()
        self.exc: Optional[BaseException] = None
        self.stop = threading.Event()

    def set(self, exc: BaseException) -> None:
        with self.lock:
            if self.exc is None:
                self.exc = exc
        self.stop.set()


def _put(q: "queue.Queue", item, failure: _Failure) -> bool:
    """Put ``item``, giving up (False) when another stage failed."""
    while not failure.stop.is_set():
        try:
            q.put(item, timeout=_POLL_S)
            return True
        except queue.Full:
            continue
    return False


def _get(q: "queue.Queue", failure: _Failure):
    """The next item, or ``_END`` when another stage failed."""
    while not failure.stop.is_set():
        try:
            return q.get(timeout=_POLL_S)
        except queue.Empty:
            continue
    return _END


def _read(items: Iterator, q: "queue.Queue", failure: _Failure) -> None:
    try:
        while True:
            t0 = time.perf_counter()
            item = next(items, _END)
            t1 = time.perf_counter()
            if item is _END:
                break
            if not _put(q, (item, t1 - t0, t1), failure):
                return
    except BaseException as exc:  # a bad frame: re-raised in the calling thread
        failure.set(exc)
    _put(q, _END, failure)


def _write(consume: Callable[[Any], None], q: "queue.Queue", failure: _Failure) -> None:
    try:
        while True:
            result = _get(q, failure)
            if result is _END:
                return
            consume(result)
    except BaseException as exc:
        failure.set(exc)


def _next_batch(q: "queue.Queue", batch_size: int, failure: _Failure) -> tuple[list, list, bool]:
    """Up to ``batch_size`` items and their (decode time, ready time); the flag says the stream ended."""
    items, times = [], []
    while len(items) < batch_size:
        got = _get(q, failure)
        if got is _END:
            return items, times, True
        items.append(got[0])
        times.append(got[1:])
    return items, times, False


def run_stream(items: Iterable, process: Callable[[list], list], consume: Optional[Callable[[Any], None]] = None,
               *, batch_size: int = 1, queue_size: int = 8,
               on_batch: Optional[Callable[[int], None]] = None) -> StreamStats:
    """Run ``process`` over ``items`` in batches of ``batch_size`` with decoding and consuming overlapped.

    ``process(list of items) -> list of results`` (same length, same order) runs in this thread;
    ``consume(result)`` (optional) in a writer thread, in input order; ``on_batch(n)`` after each batch
    (progress). Returns the timings (:class:`StreamStats`).
    """
    if batch_size < 1 or queue_size < 1:
        raise ValueError(f"run_stream: batch_size and queue_size must be >= 1, got {batch_size}, {queue_size}")
    failure = _Failure()
    q_in: "queue.Queue" = queue.Queue(maxsize=queue_size)
    q_out: "queue.Queue" = queue.Queue(maxsize=queue_size)
    threads = [threading.Thread(target=_read, args=(iter(items), q_in, failure), name="stream-read", daemon=True)]
    if consume is not None:
        threads.append(threading.Thread(target=_write, args=(consume, q_out, failure), name="stream-write",
                                        daemon=True))
    stats = StreamStats()
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    try:
        ended = False
        while not ended and not failure.stop.is_set():
            batch, times, ended = _next_batch(q_in, batch_size, failure)
            if not batch:
                break
            start = time.perf_counter()
            results = process(batch)
            done = time.perf_counter()
            if len(results) != len(batch):
                raise RuntimeError(f"run_stream: process returned {len(results)} results for {len(batch)} items")
            stats.batch_s.append(done - start)
            stats.decode_s += [d for d, _ in times]
            stats.latency_s += [d + done - start for d, _ in times]
            stats.wait_s += [start - ready for _, ready in times]
            stats.processing_s += [done - start] * len(batch)
            stats.items += len(batch)
            if consume is not None:
                for r in results:
                    if not _put(q_out, r, failure):
                        break
            if on_batch is not None:
                on_batch(len(batch))
        if consume is not None:
            _put(q_out, _END, failure)
    except BaseException as exc:
        failure.set(exc)
    for t in threads:
        t.join()
    if failure.exc is not None:
        raise failure.exc
    stats.seconds = time.perf_counter() - t0
    return stats
