"""Soak: a long simulated flight with packet loss, latency, garbage and radio faults.

Bounded: ``SOAK_SIM_S`` simulated seconds (default 120, CI-sized; ``SOAK_SIM_S=600`` for the
10-minute soak) at ``SOAK_SPEEDUP`` (default 20). Checks: no crash, no unbounded growth (RSS,
queues, pending readings), and position targets only while engaged. A pilot mode change at
70 % of the search latches the service disengaged; nothing is commanded after it.
"""

from __future__ import annotations

import os
import time

from sim_bridge.faults import (
    FaultConfig,
    LinkFaultConfig,
    ModeChange,
    RadioFaultConfig,
)
from tests.replay.flight import (
    Running,
    free_port,
    make_bridge,
    rss_kb,
    service_config,
    wait_until,
)

SIM_S = float(os.environ.get("SOAK_SIM_S", "120"))
SPEEDUP = float(os.environ.get("SOAK_SPEEDUP", "20"))


def test_soak_with_loss_and_latency(tmp_path):
    radio_port = free_port()
    change_s = SIM_S  # set once engaged: 70 % of the way from engagement to the end
    faults = FaultConfig(
        link=LinkFaultConfig(loss_pct=3.0, latency_ms=40.0, jitter_ms=20.0, garbage_rate_hz=0.5),
        radio=RadioFaultConfig(outlier_prob=0.02, nan_prob=0.02, garbage_rate_hz=0.5),
    )
    # The clock starts once the service is built: starting its planning worker takes seconds
    # of wall time, which at this speed-up would be a minute of simulated flight.
    bridge = make_bridge(radio_port, speedup=SPEEDUP, faults=faults, start=False)
    service = None
    samples = []
    sent_while = {"engaged": 0, "not_engaged": 0, "after_change": 0}
    try:
        from onboard.service import Service

        service = Service(service_config(bridge, radio_port, tmp_path, mission="soak"))
        bridge.start()
        p = service.pipeline
        send = service._send

        def watched_send(msg, **kw):
            if msg.get_type().startswith("SET_POSITION_TARGET"):
                engaged = p.engagement.state.value == "engaged"
                sent_while["engaged" if engaged else "not_engaged"] += 1
                if bridge.now_s > change_s + 0.5:
                    sent_while["after_change"] += 1
            send(msg, **kw)

        service._send = watched_send
        p._send = watched_send
        run = Running(service)
        try:
            wall_limit = 60.0 + 3.0 * SIM_S / SPEEDUP
            t_wall = time.monotonic()
            assert wait_until(lambda: p.engagement.state.value == "engaged", wall_limit)
            engaged_s = bridge.now_s
            assert engaged_s < SIM_S - 30.0, f"engaged only at {engaged_s:.0f} s"
            change_s = engaged_s + 0.7 * (SIM_S - engaged_s)
            # The pilot's switch, scheduled in simulated time (the bridge consumes this list).
            bridge._mode_changes.append(ModeChange(change_s, "LOITER"))
            while bridge.now_s < SIM_S and time.monotonic() - t_wall < wall_limit:
                assert run.thread.is_alive(), "service loop died"
                assert bridge.error is None, bridge.error
                samples.append((bridge.now_s, rss_kb(), service._queue.qsize(),
                                len(p.pending)))
                time.sleep(0.5)
            assert bridge.now_s >= SIM_S, f"simulation reached only {bridge.now_s:.0f} s"
            wait_until(lambda: False, 0.5)
        finally:
            summary = run.stop()
    finally:
        bridge.stop()
    print(f"\nsoak {SIM_S:.0f} s simulated at {SPEEDUP:g}x: "
          f"measurements {summary['measurements']}, "
          f"targets {summary['targets_sent']}, sends {sent_while}, rejects {summary['rejects']}, "
          f"dropped events {summary['dropped_events']}, RSS first/last "
          f"{samples[0][1] / 1024:.0f}/{samples[-1][1] / 1024:.0f} MB, "
          f"max queue {max(s[2] for s in samples)}, max pending {max(s[3] for s in samples)}")
    assert sent_while["not_engaged"] == 0  # no target ever left while not engaged
    assert sent_while["after_change"] == 0  # latched after the pilot's mode change
    assert summary["engagement"] == "disengaged"
    assert summary["targets_sent"] > 0 and summary["measurements"] > SIM_S * 0.3
    assert max(s[3] for s in samples) <= 64 and max(s[2] for s in samples) < 20000
    mid = samples[len(samples) // 3][1]
    assert samples[-1][1] - mid < 150 * 1024, "RSS kept growing"
