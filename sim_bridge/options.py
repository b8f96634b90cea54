"""Command-line options shared by ``sim-bridge`` and ``sim-bridge radio``: the payload, the
emitter and the faults, and the parsers of their values."""

from __future__ import annotations

import argparse
from dataclasses import replace

from onboard.radio.wire import CHANNEL_LIMIT
from onboard.sensors import BearingSensor, FovSensor, RssiSensor
from sim_bridge.faults import FaultConfig, Interval, ModeChange, load_faults_yaml
from sim_bridge.kraken import DEFAULT_HTTP as DEFAULT_KRAKEN_HTTP
from sim_bridge.kraken import KrakenEmulatorConfig
from sim_bridge.radio import FovStrengthModel


def floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers") from None
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers")
    return vals


def interval(text: str) -> Interval:
    try:
        a, b = (float(v) for v in text.split(":"))
        return Interval(a, b)
    except ValueError as e:
        msg = f"interval {text!r} must be T1:T2 with T1 < T2 ({e})"
        raise argparse.ArgumentTypeError(msg) from None


def mode_change(text: str) -> ModeChange:
    try:
        t, mode = text.split(":", 1)
        return ModeChange(float(t), mode.upper())
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"mode change {text!r} must be T:MODE ({e})") from None


def hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} must be HOST:PORT")
    return host, int(port)


def emitter_option(what: str, kind: str):
    """The parser of ``A,B[@CHANNEL]``: ``(kind, (A, B), channel or 0)``."""

    def parse(text: str) -> tuple[str, tuple[float, ...], int]:
        coords, at, channel = text.partition("@")
        if not at:
            return kind, floats(coords, 2, what), 0
        if not channel.isdigit() or not 0 <= int(channel) < CHANNEL_LIMIT:
            raise argparse.ArgumentTypeError(
                f"{what} channel must be an integer in [0, {CHANNEL_LIMIT}), got {channel!r}")
        return kind, floats(coords, 2, what), int(channel)

    return parse


def emitter_fields(a) -> list[dict]:
    """``Emitter.place`` / ``EmitterConfig`` keywords of each emitter given, in order; one
    random emitter (no position) when none is."""
    return [{"field_ne_m": xy if kind == "ned" else None,
             "latlon": xy if kind == "latlon" else None, "channel": channel}
            for kind, xy, channel in a.emitters or [("random", None, 0)]]  # fmt: skip


def kraken(a) -> KrakenEmulatorConfig:
    return KrakenEmulatorConfig(http=a.kraken_http, post_url=a.kraken_post,
                                array_offset_deg=a.kraken_array_offset_deg)


def radio_output(a) -> str:
    """Where the readings go: ``kraken`` for the KrakenSDR emulator, else ``--radio-out``."""
    return "kraken" if a.radio == "kraken" else a.radio_out


def add_radio_options(p: argparse.ArgumentParser) -> None:
    """Payload, emitter and radio-fault options shared by both commands."""
    g = p.add_argument_group("radio payload and emitter")
    g.add_argument("--radio", choices=("fov", "bearing", "rssi", "kraken", "none"),
                   default="fov",
                   help="payload modality: two-antenna FOV (forward/aft dBm), beam-steered "
                        "bearing, or an omnidirectional antenna's received strength (rssi: "
                        "path loss from --tx-power-dbm less 40 dB at 1 m, "
                        "--path-loss-exponent, --shadowing-db); kraken: the bearing payload as "
                        "an emulated KrakenSDR serving /DOA_value.html on --kraken-http "
                        "(--radio-out is then unused); 'none' for no payload (default fov)")
    g.add_argument("--radio-rate-hz", type=float, default=1.0,
                   help="readings per second of simulated time (default 1)")
    g.add_argument("--radio-out", choices=("udp", "mavlink"), default="udp",
                   help="udp: JSON datagrams to --radio-udp; mavlink: DEBUG_VECT from component "
                        "158 on the MAVLink links (default udp)")
    g.add_argument("--radio-udp", type=hostport, default=("127.0.0.1", 14580),
                   metavar="HOST:PORT", help="the service's radio input (default 127.0.0.1:14580)")
    g.add_argument("--bearing-sigma-deg", type=float, default=10.0,
                   help="bearing noise standard deviation, deg (default 10)")
    g.add_argument("--fov-p", type=lambda s: floats(s, 3, "--fov-p"), default=(0.9, 0.5, 0.1),
                   metavar="FRONT,SIDE,BACK",
                   help="P(forward > aft) by sector (default 0.9,0.5,0.1)")
    g.add_argument("--fov-limits-deg", type=lambda s: floats(s, 2, "--fov-limits-deg"),
                   default=(60.0, 120.0), metavar="FRONT,BACK",
                   help="sector limits off the nose, deg (default 60,120)")
    g.add_argument("--tx-power-dbm", type=float, default=10.0, help="emitter power (default 10)")
    g.add_argument("--path-loss-exponent", type=float, default=2.2, help="(default 2.2)")
    g.add_argument("--front-back-db", type=float, default=15.0,
                   help="antenna front-to-back ratio, dB (default 15)")
    g.add_argument("--shadowing-db", type=float, default=3.0,
                   help="log-normal shadowing standard deviation, dB (default 3)")
    g.add_argument("--field-size-m", type=float, default=200.0,
                   help="side of the square search field, m (default 200)")
    g.add_argument("--field-origin", type=lambda s: floats(s, 2, "--field-origin"),
                   metavar="LAT,LON", help="south-west corner of the field (default: home)")
    g.add_argument("--emitter-ned", dest="emitters", action="append",
                   type=emitter_option("--emitter-ned", "ned"), metavar="NORTH,EAST[@CHANNEL]",
                   help="emitter in metres from the field's SW corner; repeatable, each on its "
                        "own channel (a frequency in kHz, e.g. 120,80@433920)")
    g.add_argument("--emitter-latlon", dest="emitters", action="append",
                   type=emitter_option("--emitter-latlon", "latlon"),
                   metavar="LAT,LON[@CHANNEL]",
                   help="emitter latitude/longitude, deg; repeatable like --emitter-ned")
    k = p.add_argument_group("KrakenSDR emulator (--radio kraken)")
    k.add_argument("--kraken-http", type=hostport, default=DEFAULT_KRAKEN_HTTP,
                   metavar="HOST:PORT",
                   help="serve GET /DOA_value.html here; port 0 picks one (default "
                        f"{DEFAULT_KRAKEN_HTTP[0]}:{DEFAULT_KRAKEN_HTTP[1]}, as the real one)")
    k.add_argument("--kraken-post", metavar="URL",
                   help="also POST each estimate in the Kraken Pro JSON form to this URL")
    k.add_argument("--kraken-array-offset-deg", type=float, default=0.0,
                   help="clockwise angle from the vehicle's nose to the array's zero "
                        "direction, deg (default 0)")
    p.add_argument("--seed", type=int, help="seed of every random draw (default: random, printed)")
    f = p.add_argument_group("faults (times in simulated seconds since boot)")
    f.add_argument("--faults", metavar="FILE.yaml",
                   help="fault schedule (format in docs/sim-bridge.md); "
                   "the flags below override or extend it")
    f.add_argument("--radio-outlier-prob", type=float, help="reading replaced by a uniform one")
    f.add_argument("--radio-nan-prob", type=float, help="reading replaced by NaN")
    f.add_argument("--radio-garbage-hz", type=float, help="malformed datagrams to the radio input")
    f.add_argument("--radio-loss-pct", type=float, help="readings dropped, percent")


def sensor(a):
    if a.radio == "none":
        return None
    if a.radio in ("bearing", "kraken"):
        return BearingSensor(sigma_deg=a.bearing_sigma_deg)
    if a.radio == "rssi":
        # The strength model's reference loss (40 dB at 1 m) gives the power at 1 m.
        return RssiSensor(sigma_db=a.shadowing_db, path_loss_exponent=a.path_loss_exponent,
                          true_p0_dbm=a.tx_power_dbm - FovStrengthModel().ref_loss_db)
    return FovSensor(a.fov_p[0], a.fov_p[1], a.fov_p[2], a.fov_limits_deg[0], a.fov_limits_deg[1])


def strength(a) -> FovStrengthModel:
    return FovStrengthModel(tx_power_dbm=a.tx_power_dbm, path_loss_exponent=a.path_loss_exponent,
                            front_back_db=a.front_back_db, shadowing_db=a.shadowing_db)


def faults(a) -> FaultConfig:
    fc = load_faults_yaml(a.faults) if a.faults else FaultConfig()
    radio = fc.radio
    for flag, key in (("radio_outlier_prob", "outlier_prob"), ("radio_nan_prob", "nan_prob"),
                      ("radio_garbage_hz", "garbage_rate_hz"), ("radio_loss_pct", "loss_pct")):
        if getattr(a, flag) is not None:
            radio = replace(radio, **{key: getattr(a, flag)})
    fc = replace(fc, radio=radio)
    if not hasattr(a, "loss_pct"):
        return fc
    link = fc.link
    for flag, key in (("loss_pct", "loss_pct"), ("latency_ms", "latency_ms"),
                      ("jitter_ms", "jitter_ms"), ("link_garbage_hz", "garbage_rate_hz")):
        if getattr(a, flag) is not None:
            link = replace(link, **{key: getattr(a, flag)})
    link = replace(link, outages=link.outages + tuple(a.outage))
    gps = replace(fc.gps, loss=fc.gps.loss + tuple(a.gps_loss))
    pilot = replace(fc.pilot, mode_changes=fc.pilot.mode_changes + tuple(a.mode_change))
    return replace(fc, link=link, gps=gps, pilot=pilot)
