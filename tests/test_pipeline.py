"""softennet.deployment.pipeline.run_stream: order, batching, bounded look-ahead, timings, errors from every stage."""
from __future__ import annotations

import threading
import time

import pytest

from softennet.deployment.pipeline import percentiles_ms, run_stream


def test_results_reach_the_consumer_in_order_with_batches_and_timings():
    seen, batches = [], []

    def process(batch):
        batches.append(list(batch))
        time.sleep(0.002 * (len(batches) % 3))  # uneven processing times
        return [x * 10 for x in batch]

    def consume(r):
        time.sleep(0.001 * (r % 7 == 0))  # a consumer that lags now and then
        seen.append(r)

    stats = run_stream(range(23), process, consume, batch_size=4, queue_size=2)
    assert seen == [x * 10 for x in range(23)]
    assert [len(b) for b in batches] == [4, 4, 4, 4, 4, 3] and sum(batches, []) == list(range(23))
    assert stats.items == 23 and len(stats.latency_s) == 23 and len(stats.batch_s) == 6
    assert all(lat >= proc >= 0 for lat, proc in zip(stats.latency_s, stats.processing_s))
    summary = stats.summary()
    assert summary["frames"] == 23 and summary["fps"] > 0
    assert summary["latency_ms"]["p50"] <= summary["latency_ms"]["p95"] <= summary["latency_ms"]["max"]


def test_reader_never_runs_more_than_the_queues_ahead():
    produced = []
    consumed = []
    ahead = []

    def items():
        for i in range(40):
            produced.append(i)
            ahead.append(len(produced) - len(consumed))
            yield i

    def consume(r):
        time.sleep(0.003)  # the slowest stage: the others must wait for it
        consumed.append(r)

    run_stream(items(), lambda b: b, consume, batch_size=1, queue_size=3)
    assert consumed == list(range(40))
    # at most: queue_size waiting to be processed, one in process, queue_size waiting to be consumed,
    # one being consumed, one being produced
    assert max(ahead) <= 3 + 1 + 3 + 1 + 1


@pytest.mark.parametrize("where", ["read", "process", "consume"])
def test_the_first_error_of_any_stage_is_raised_and_every_thread_stops(where):
    before = threading.active_count()

    def items():
        for i in range(100):
            if where == "read" and i == 5:
                raise ValueError("bad frame 5")
            yield i

    def process(batch):
        if where == "process" and 7 in batch:
            raise ValueError("bad batch with 7")
        return batch

    def consume(r):
        if where == "consume" and r == 3:
            raise ValueError("cannot write 3")

    with pytest.raises(ValueError, match="bad frame 5|bad batch with 7|cannot write 3"):
        run_stream(items(), process, consume, batch_size=2, queue_size=2)
    time.sleep(0.05)
    assert threading.active_count() == before


def test_without_consumer_and_bad_arguments():
    stats = run_stream(iter([]), lambda b: b)
    assert stats.items == 0 and stats.summary()["latency_ms"] is None
    with pytest.raises(ValueError, match="batch_size and queue_size"):
        run_stream([1], lambda b: b, batch_size=0)
    with pytest.raises(RuntimeError, match="returned 1 results for 2 items"):
        run_stream([1, 2], lambda b: b[:1], batch_size=2)


def test_percentiles_against_numpy_definition():
    p = percentiles_ms([0.001 * i for i in range(1, 101)])  # 1..100 ms
    assert p["p50"] == pytest.approx(50.5) and p["p95"] == pytest.approx(95.05)
    assert p["max"] == pytest.approx(100.0) and p["n"] == 100 and percentiles_ms([]) is None
