"""The live loop's event source: the vehicle's messages are not held behind a reading flood."""

from __future__ import annotations

import threading

from onboard.loop import MAX_EVENTS_PER_TICK, LiveEvents


def test_a_position_queued_behind_a_reading_flood_comes_in_the_first_batch():
    q = LiveEvents()
    for k in range(5000):
        q.put(("udp", b"reading %d" % k, float(k)))
    q.put(("mav", "GLOBAL_POSITION_INT", 5000.0))
    stop = threading.Event()
    first_batch = []
    for event in q.events(stop):
        if event[0] == "tick":
            break
        first_batch.append(event)
    # The position first, then at most one lane's worth of readings, in their own order.
    assert first_batch[0] == ("mav", "GLOBAL_POSITION_INT", 5000.0)
    readings = first_batch[1:]
    assert 0 < len(readings) <= MAX_EVENTS_PER_TICK
    assert [e[2] for e in readings] == [float(k) for k in range(len(readings))]


def test_every_event_comes_out_once_with_ticks_between_batches():
    q = LiveEvents()
    sent = [("udp" if k % 3 else "mav", k, float(k)) for k in range(1000)]
    for e in sent:
        q.put(e)
    stop = threading.Event()
    got, ticks = [], 0
    for event in q.events(stop):
        if event[0] == "tick":
            ticks += 1
            if len(got) == len(sent) or ticks > 100:
                break
            continue
        got.append(event)
    assert sorted(got, key=lambda e: e[1]) == sent
    assert ticks >= len(sent) // (2 * MAX_EVENTS_PER_TICK)
    # Each lane keeps its own arrival order.
    for lane in ("mav", "udp"):
        assert [e for e in got if e[0] == lane] == [e for e in sent if e[0] == lane]


def test_a_full_lane_drops_and_counts_and_the_other_lane_still_takes():
    q = LiveEvents(maxsize=10)
    for k in range(15):
        q.put(("udp", k, float(k)))
    q.put(("mav", "HEARTBEAT", 0.0))
    assert q.dropped == 5 and q.qsize() == 11
