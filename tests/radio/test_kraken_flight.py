"""The whole chain on loopback: the simulated vehicle with an emulated KrakenSDR hearing two
emitters on two channels, the service polling its page over HTTP (UTC stamps through
SYSTEM_TIME, bearings from the array made absolute with the offset and the yaw), and the
flight's tlog replayed to the same beliefs for both channels."""

from __future__ import annotations

import math

import numpy as np

from onboard.config import load_config
from onboard.replay import config_beside, replay
from onboard.sensors import BearingSensor
from onboard.service import Service
from sim_bridge.bridge import EmitterConfig
from sim_bridge.bridge import RadioConfig as BridgeRadio
from sim_bridge.kraken import KrakenEmulatorConfig
from tests.replay.flight import fly, make_bridge, service_config

SEARCHED = (120.0, 70.0, 433920)
OTHER = (40.0, 160.0, 434100)
OFFSET_DEG = -60.0  # the array's zero 60 degrees left of the nose


def test_two_emitters_through_an_emulated_krakensdr_and_the_replay(tmp_path):
    emitters = [EmitterConfig(field_ne_m=(n, e), channel=c) for n, e, c in (SEARCHED, OTHER)]
    radio = BridgeRadio(sensor=BearingSensor(), rate_hz=2.0, output="kraken",
                        kraken=KrakenEmulatorConfig(http=("127.0.0.1", 0),
                                                    array_offset_deg=OFFSET_DEG))  # fmt: skip
    bridge = make_bridge(None, speedup=5.0, start=False, emitter=emitters[0],
                         more_emitters=(emitters[1],),
                         radio=radio)  # fmt: skip
    inputs = [{"kind": "kraken_http", "url": bridge.radio_out.url, "period_s": 0.05,
               "clock": "utc", "array_offset_deg": OFFSET_DEG}]
    config = service_config(bridge, None, tmp_path, radio={"inputs": inputs,
                                                           "channel": SEARCHED[2]})
    try:
        service = Service(config)
        bridge.start()
        summary = fly(bridge, service, search_sim_s=45.0, wall_limit_s=60.0)
    finally:
        bridge.stop()
    channels = summary["channels"]
    assert summary["channel"] == SEARCHED[2] and set(channels) == {"433920", "434100"}
    for n, e, c in (SEARCHED, OTHER):
        got = channels[str(c)]
        assert got["readings"] >= 30, summary["rejects"]
        error = math.hypot(got["estimate_ned"][0] - n, got["estimate_ned"][1] - e)
        assert error < 10.0, (c, got)
    assert summary["clocks"]["utc"]["locked"]
    assert summary["clock_sigma_ms_median"] < 5.0

    (tlog,) = (tmp_path / "flight").glob("flight-*.tlog")
    r = replay([tlog], load_config(config_beside(tlog)))
    assert r.pipeline.channel_summaries() == channels  # both channels, bit for bit
    assert np.array_equal(r.pipeline.filter.belief, np.load(tmp_path / "flight" / "belief.npy"))
    assert r.pipeline.measurements[-1] == service.pipeline.measurements[-1]
