"""A flight whose grid follows the belief (``area.follow``): the service zooms in on the emitter
and a replay of its tlog reproduces the re-gridded belief exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.config import load_config
from onboard.replay import config_beside, replay
from onboard.service import Service
from tests.replay.flight import EMITTER_NE, fly, free_port, make_bridge, service_config


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("window")
    radio_port = free_port()
    bridge = make_bridge(radio_port, speedup=10.0)
    try:
        service = Service(service_config(bridge, radio_port, log_dir, area={"follow": True}))
        summary = fly(bridge, service, search_sim_s=40.0)
    finally:
        bridge.stop()
    mission = log_dir / "flight"
    (tlog,) = mission.glob("flight-*.tlog")
    return {"tlog": tlog, "summary": summary, "belief": np.load(mission / "belief.npy")}


def test_the_grid_zooms_in_on_the_emitter(flight):
    s = flight["summary"]
    w = s["window"]
    assert w["size_m"] < 100.0  # from the 200 m field
    assert w["north_m"] < EMITTER_NE[0] < w["north_m"] + w["size_m"]
    assert w["east_m"] < EMITTER_NE[1] < w["east_m"] + w["size_m"]
    n, e = s["estimate_ned"]
    assert s["status"] == "located" and math.hypot(n - EMITTER_NE[0], e - EMITTER_NE[1]) < 3.0


def test_replay_reproduces_the_regridded_flight_bit_for_bit(flight):
    s = flight["summary"]
    r = replay([flight["tlog"]], load_config(config_beside(flight["tlog"])))
    out = r.summary()
    assert out["window"] == s["window"]
    e = r.pipeline.estimate()
    assert [e.mean_north_m, e.mean_east_m] == s["estimate_ned"]
    assert e.radius90_m == s["radius90_m"] and e.entropy_nats == s["entropy_nats"]
    assert np.array_equal(r.pipeline.filter.belief, flight["belief"])
