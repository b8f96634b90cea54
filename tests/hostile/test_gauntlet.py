"""One long, signed flight through the faults, each once: link garbage throughout, a reading
flood, a wild vehicle timestamp injected on the link, a full disk, a forged and a replayed
frame in the autopilot's name, and the autopilot's clock starting again (as after a reboot).
The service must stay engaged after each (after the clock restart, once the pilot has selected
GUIDED again if the gap disengaged it), find the emitter, and keep its memory flat.

``GAUNTLET_SIM_S`` simulated seconds (default 600, CI-sized; 1800 for the 30-minute soak) at
``GAUNTLET_SPEEDUP`` (default 2.5: the simulated autopilot shares this process, and at 5x a
fifth of a second in which its thread waits its turn on a loaded 2-core machine is already the
second of vehicle time after which a position is stale).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

from onboard.mavlink.codec import mavlink
from sim_bridge.faults import AutopilotFaultConfig, FaultConfig, LinkFaultConfig
from tests.replay.flight import (
    EMITTER_NE,
    ORIGIN,
    Running,
    pilot_reselects_guided,
    rss_kb,
    start_flight,
    tcp_url,
    wait_until,
)

SIM_S = float(os.environ.get("GAUNTLET_SIM_S", "600"))
SPEEDUP = float(os.environ.get("GAUNTLET_SPEEDUP", "2.5"))


KEY = bytes(range(32))
FLOOD = """
import socket, sys
port, now_ms = int(sys.argv[1]), int(sys.argv[2])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for k in range(5000):
    body = f'{{"v": 1, "time_boot_ms": {now_ms - 500 + k // 5}, "bearing_deg": 90.0}}'
    s.sendto(body.encode(), ("127.0.0.1", port))
"""


def test_gauntlet(tmp_path):
    forge_s, restart_s = 0.6 * SIM_S, 0.8 * SIM_S
    faults = FaultConfig(link=LinkFaultConfig(loss_pct=1.0, garbage_rate_hz=0.5,
                                              forgeries=(forge_s,)),
                         autopilot=AutopilotFaultConfig(clock_restarts=(restart_s,)))
    key_file = tmp_path / "signing.key"
    key_file.write_bytes(KEY)
    bridge, service, radio_port = start_flight(
        tmp_path, speedup=SPEEDUP, bridge_overrides={"faults": faults, "signing_key": KEY},
        mission="gauntlet", logging={"checkpoint_period_s": 0.5},
        mavlink={"signing_key_file": str(key_file)})  # fmt: skip
    run = Running(service)
    p = service.pipeline
    engaged = lambda: p.engagement.state.value == "engaged"  # noqa: E731
    rss = []
    try:
        assert wait_until(engaged, 60), p.engagement.state
        t0 = bridge.now_s
        step = (SIM_S - (t0 - 0.0)) / 5.0

        def fly_to(t_s):
            deadline = time.monotonic() + 3.0 * (t_s - bridge.now_s) / SPEEDUP + 30.0
            while bridge.now_s < t_s and time.monotonic() < deadline:
                assert run.thread.is_alive(), "service loop died"
                rss.append(rss_kb())
                time.sleep(0.25)
            assert bridge.now_s >= t_s

        fly_to(t0 + step)
        # A flood: 5,000 valid-looking readings as fast as one socket sends them, from another
        # process, as from another device (a sender in this one would also take turns with the
        # simulated autopilot's thread, which a real autopilot does not share with the service).
        now_ms = int(bridge.now_s * 1000)
        applied_before = len(p.measurements)
        limited_before = p.rejects["reading.rate_limited"] + p.rejects["reading.duplicate"]
        subprocess.run([sys.executable, "-c", FLOOD, str(radio_port), str(now_ms)], check=True,
                       timeout=60)
        fly_to(bridge.now_s + step / 2)
        assert engaged(), "after the flood"
        # The kernel's socket buffer takes some of the burst; of what arrives, one reading per
        # 20 ms of the flood's own 1 s of timestamps is applied, beside the bridge's own.
        limited = p.rejects["reading.rate_limited"] + p.rejects["reading.duplicate"]
        flood_counts = (limited - limited_before, len(p.measurements) - applied_before)
        # A wild timestamp: one GLOBAL_POSITION_INT from the vehicle's autopilot a thousand
        # seconds ahead, handed to the service as its link thread hands what it receives (the
        # simulator's router does not forward a packet claiming its own ids).
        enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        lat, lon, _ = ORIGIN.ned_to_geodetic(100.0, 100.0)
        wild = enc.global_position_int_encode(int(bridge.now_s * 1000) + 1_000_000,
                                              int(lat * 1e7), int(lon * 1e7), 614000, 30000,
                                              0, 0, 0, 0)  # fmt: skip
        service._put(("mav", mavlink.MAVLink(None).parse_char(bytearray(wild.pack(enc))),
                      time.time()))  # fmt: skip
        fly_to(bridge.now_s + step / 2)
        assert engaged(), "after the wild timestamp"
        # The disk fills up.
        service.tlog._file = open("/dev/full", "ab")  # noqa: SIM115
        service.checkpointer.path = Path("/dev/full/checkpoint.npz")
        fly_to(min(bridge.now_s + step, forge_s - 5.0))
        assert engaged(), "after the full disk"
        # A stranger's position 10 km away under a wrong key, and a replayed genuine frame.
        forged_before = p.rejects["mavlink.bad_signature"]
        fly_to(forge_s + 10.0)
        assert bridge.forged_sent == 2 and engaged(), "after the forged frames"
        forged = p.rejects["mavlink.bad_signature"] - forged_before
        # The autopilot's clock starts again: the pose history goes and the search goes on
        # on the new clock. Should the gap have made the position stale, the service has
        # disengaged and waits for the pilot to select GUIDED again.
        fly_to(restart_s + 5.0)
        assert p.vehicle.clock.resets >= 1
        if not engaged():
            pilot_reselects_guided(tcp_url(bridge), signing_key=KEY)
        assert wait_until(engaged, 30), p.engagement.state
        fly_to(SIM_S)
    finally:
        summary = run.stop()
        bridge.stop()
    n, e = summary["estimate_ned"]
    error = math.hypot(n - EMITTER_NE[0], e - EMITTER_NE[1])
    r = summary["rejects"]
    print(f"\ngauntlet {SIM_S:.0f} s at {SPEEDUP:g}x: flood dropped / applied {flood_counts}, "
          f"forged frames refused {forged}, error {error:.1f} m, rejects {r}, "
          f"dropped events {summary['dropped_events']}, "
          f"tlog {summary['tlog_error']}, checkpoint errors {summary['checkpoint_errors']}, "
          f"RSS {rss[len(rss) // 4] / 1024:.0f} -> {rss[-1] / 1024:.0f} MB")
    assert summary["engagement"] == "engaged" and error <= 10.0, summary["estimate_ned"]
    assert flood_counts[0] >= 1000 and flood_counts[1] <= 51 + step / 2 * 2.5, flood_counts
    assert r.get("vehicle.clock_outlier", 0) >= 1 and summary["clock_resets"] >= 1
    assert forged == 2, forged
    assert summary["tlog_error"] and summary["checkpoint_errors"] > 0
    assert rss[-1] - rss[len(rss) // 4] < 150 * 1024, "RSS kept growing"
