"""Several emitters, each on its own channel, and the KrakenSDR emulator in the bridge."""

from __future__ import annotations

import argparse
import math

import pytest
from conftest import kraken_bodies

from onboard.commands.args import join_negative_values
from onboard.geometry import bearing_deg, wrap_deg
from onboard.radio.kraken import KrakenSettings, decode_csv
from onboard.radio.wire import BearingReading, EpochStamped, decode_json
from onboard.sensors import BearingSensor
from sim_bridge.autopilot import AutopilotConfig
from sim_bridge.bridge import BridgeConfig, EmitterConfig, RadioConfig
from sim_bridge.cli import build_parser, config_from_args
from sim_bridge.clock import sim_utc_ms
from sim_bridge.kraken import KrakenEmulatorConfig
from sim_bridge.radio import Emitter

EMITTERS = (EmitterConfig(field_ne_m=(120.0, 80.0), channel=433920),
            EmitterConfig(field_ne_m=(20.0, 150.0), channel=868000))  # fmt: skip


def parse(*argv: str):
    p = build_parser()
    return config_from_args(p.parse_args(join_negative_values(p, list(argv))))


def test_one_emitter_without_a_channel_is_as_before():
    c = parse("--emitter-ned", "120,80")
    assert c.emitter == EmitterConfig(field_ne_m=(120.0, 80.0)) and c.more_emitters == ()
    c = parse("--emitter-latlon", "-35.36,149.17")
    assert c.emitter == EmitterConfig(latlon=(-35.36, 149.17)) and c.more_emitters == ()
    assert parse().emitter == EmitterConfig()  # random, from the seed


def test_emitters_repeat_with_channels_in_command_line_order():
    c = parse("--emitter-ned", "120,80@433920", "--emitter-latlon", "-35.36,149.17@868000",
              "--emitter-ned", "-10,20@1")
    assert c.emitter == EmitterConfig(field_ne_m=(120.0, 80.0), channel=433920)
    assert c.more_emitters == (EmitterConfig(latlon=(-35.36, 149.17), channel=868000),
                               EmitterConfig(field_ne_m=(-10.0, 20.0), channel=1))


@pytest.mark.parametrize("value", ["120,80@", "120,80@x", "120,80@-1", "120,80@16777216",
                                   "120@5", "120,80,3@5"],
                         ids=["empty", "word", "negative", "too-big", "one-coord", "three"])
def test_bad_emitter_values_are_refused(value, capsys):
    p = build_parser()
    with pytest.raises(SystemExit):
        p.parse_args(["--emitter-ned", value])
    assert "--emitter-ned" in capsys.readouterr().err


def test_several_emitters_need_distinct_channels():
    with pytest.raises(ValueError, match="distinct channels"):
        parse("--emitter-ned", "120,80", "--emitter-ned", "20,150")
    with pytest.raises(ValueError, match="distinct channels"):
        BridgeConfig(emitter=EMITTERS[0], more_emitters=(EMITTERS[0],))


def test_kraken_options():
    c = parse("--radio", "kraken", "--kraken-http", "127.0.0.1:0", "--kraken-post",
              "http://127.0.0.1:8042/doapost", "--kraken-array-offset-deg", "-90",
              "--bearing-sigma-deg", "4")
    assert c.radio.output == "kraken" and c.radio.sensor == BearingSensor(sigma_deg=4.0)
    assert c.radio.kraken == KrakenEmulatorConfig(http=("127.0.0.1", 0),
                                                  post_url="http://127.0.0.1:8042/doapost",
                                                  array_offset_deg=-90.0)
    assert parse("--radio", "bearing").radio.output == "udp"
    with pytest.raises(ValueError, match="bearing sensor"):
        RadioConfig(output="kraken")
    with pytest.raises((ValueError, argparse.ArgumentTypeError)):
        parse("--radio", "kraken", "--kraken-post", "ftp://x")


def true_bearing(bridge, emitter: Emitter) -> float:
    n, e, _ = bridge.autopilot.true_pose()
    return float(bearing_deg(n, e, emitter.home_north_m, emitter.home_east_m))


def test_bearing_payload_measures_each_emitter_on_its_channel(make_bridge, radio_sink):
    bridge = make_bridge(speedup=40.0, emitter=EMITTERS[0], more_emitters=EMITTERS[1:],
                         radio=RadioConfig(sensor=BearingSensor(sigma_deg=2.0),
                                           udp_target=radio_sink.getsockname()))
    readings = []
    for _ in range(200):
        if len(readings) >= 8:
            break
        try:
            readings.append(decode_json(radio_sink.recv(2048)))
        except TimeoutError:
            continue
    assert len(readings) == 8
    assert [r.channel for r in readings] == [433920, 868000] * 4
    assert [r.time_boot_ms for r in readings[::2]] == [r.time_boot_ms for r in readings[1::2]]
    for r in readings:  # the vehicle stands at home: every reading sees the same truth
        em = bridge.emitters[0] if r.channel == 433920 else bridge.emitters[1]
        assert abs(wrap_deg(r.bearing_deg - true_bearing(bridge, em))) < 5 * 2.0


def test_kraken_emulator_in_the_bridge_serves_both_channels(make_bridge):
    """Poll the bridge's emulated KrakenSDR: each line, made absolute with the true yaw and the
    array offset, is its emitter's true bearing within the noise, and is stamped in simulated
    UTC at the reading's instant."""
    offset, yaw = 30.0, 250.0
    bridge = make_bridge(
        speedup=10.0, emitter=EMITTERS[0], more_emitters=EMITTERS[1:],
        autopilot=AutopilotConfig(ahrs_ready_s=0.5, gps_fix_s=1.0, home_yaw_deg=yaw),
        radio=RadioConfig(sensor=BearingSensor(sigma_deg=2.0), output="kraken",
                          kraken=KrakenEmulatorConfig(http=("127.0.0.1", 0),
                                                      array_offset_deg=offset)))
    bodies = kraken_bodies(bridge.radio_out.url, 4)
    settings = KrakenSettings(array_offset_deg=offset, clock="utc")
    items = [i for body in bodies for i in decode_csv(body, settings)]
    assert all(isinstance(i, EpochStamped) and i.clock == "utc" for i in items)
    by_channel = {c: [i for i in items if i.reading.channel == c] for c in (433920, 868000)}
    assert all(len(v) >= 4 for v in by_channel.values())
    for em in bridge.emitters:
        for item in by_channel[em.channel]:
            r = item.reading
            assert isinstance(r, BearingReading) and r.relative
            absolute = r.bearing_deg + bridge.autopilot.true_pose()[2]
            assert abs(wrap_deg(absolute - true_bearing(bridge, em))) < 5 * 2.0 + 0.5
            # Whole simulated seconds (1 Hz) in simulated UTC, the frame's middle.
            t_s = (item.epoch_ms - sim_utc_ms(0.0)) / 1000.0
            assert t_s > 0 and math.isclose(t_s, round(t_s), abs_tol=1e-6)
    assert bridge.autopilot.true_pose()[2] == pytest.approx(yaw)  # it never turned


def test_an_rssi_payload_from_the_strength_options():
    from onboard.sensors import RssiSensor

    c = parse("--radio", "rssi", "--tx-power-dbm", "5", "--path-loss-exponent", "2.5",
              "--shadowing-db", "2")
    assert c.radio.sensor == RssiSensor(sigma_db=2.0, path_loss_exponent=2.5,
                                        true_p0_dbm=5.0 - 40.0)
