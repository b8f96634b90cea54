"""``sim-bridge``: a simulated ArduPilot/PX4 copter with an emitter and a radio payload.

``sim-bridge [OPTIONS]`` runs the whole vehicle; ``sim-bridge radio --mavlink CONN [OPTIONS]``
runs only the radio payload against any MAVLink vehicle (see ``sim-bridge radio --help``).
"""

from __future__ import annotations

import argparse
import secrets
import sys
from dataclasses import replace

from onboard.commands.args import join_negative_values
from onboard.geometry import GeoOrigin
from onboard.mavlink.signing import load_key
from onboard.sensors import BearingSensor, FovSensor
from sim_bridge.autopilot import AutopilotConfig
from sim_bridge.bridge import (
    DEFAULT_CONNECT,
    DEFAULT_LISTEN,
    Bridge,
    BridgeConfig,
    EmitterConfig,
    FieldConfig,
    RadioConfig,
)
from sim_bridge.clock import ClockConfig
from sim_bridge.faults import (
    FaultConfig,
    FaultConfigError,
    Interval,
    ModeChange,
    load_faults_yaml,
)
from sim_bridge.flavours import FLAVOURS
from sim_bridge.radio import FovStrengthModel
from sim_bridge.vehicle import VehicleConfig

DEFAULT_HOME = "-35.363261,149.165230,584"


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers") from None
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers")
    return vals


def _interval(text: str) -> Interval:
    try:
        a, b = (float(v) for v in text.split(":"))
        return Interval(a, b)
    except ValueError as e:
        msg = f"interval {text!r} must be T1:T2 with T1 < T2 ({e})"
        raise argparse.ArgumentTypeError(msg) from None


def _mode_change(text: str) -> ModeChange:
    try:
        t, mode = text.split(":", 1)
        return ModeChange(float(t), mode.upper())
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"mode change {text!r} must be T:MODE ({e})") from None


def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} must be HOST:PORT")
    return host, int(port)


def add_radio_options(p: argparse.ArgumentParser) -> None:
    """Payload, emitter and radio-fault options shared by both commands."""
    g = p.add_argument_group("radio payload and emitter")
    g.add_argument("--radio", choices=("fov", "bearing", "none"), default="fov",
                   help="payload modality: two-antenna FOV (forward/aft dBm) or beam-steered "
                        "bearing; 'none' for no payload (default fov)")
    g.add_argument("--radio-rate-hz", type=float, default=1.0,
                   help="readings per second of simulated time (default 1)")
    g.add_argument("--radio-out", choices=("udp", "mavlink"), default="udp",
                   help="udp: JSON datagrams to --radio-udp; mavlink: DEBUG_VECT from component "
                        "158 on the MAVLink links (default udp)")
    g.add_argument("--radio-udp", type=_hostport, default=("127.0.0.1", 14580),
                   metavar="HOST:PORT", help="the service's radio input (default 127.0.0.1:14580)")
    g.add_argument("--bearing-sigma-deg", type=float, default=10.0,
                   help="bearing noise standard deviation, deg (default 10)")
    g.add_argument("--fov-p", type=lambda s: _floats(s, 3, "--fov-p"), default=(0.9, 0.5, 0.1),
                   metavar="FRONT,SIDE,BACK",
                   help="P(forward > aft) by sector (default 0.9,0.5,0.1)")
    g.add_argument("--fov-limits-deg", type=lambda s: _floats(s, 2, "--fov-limits-deg"),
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
    g.add_argument("--field-origin", type=lambda s: _floats(s, 2, "--field-origin"),
                   metavar="LAT,LON", help="south-west corner of the field (default: home)")
    e = g.add_mutually_exclusive_group()
    e.add_argument("--emitter-ned", type=lambda s: _floats(s, 2, "--emitter-ned"),
                   metavar="NORTH,EAST", help="emitter in metres from the field's SW corner")
    e.add_argument("--emitter-latlon", type=lambda s: _floats(s, 2, "--emitter-latlon"),
                   metavar="LAT,LON", help="emitter latitude/longitude, deg")
    p.add_argument("--seed", type=int, help="seed of every random draw (default: random, printed)")
    f = p.add_argument_group("faults (times in simulated seconds since boot)")
    f.add_argument("--faults", metavar="FILE.yaml", help="fault schedule (format in README); "
                   "the flags below override or extend it")
    f.add_argument("--radio-outlier-prob", type=float, help="reading replaced by a uniform one")
    f.add_argument("--radio-nan-prob", type=float, help="reading replaced by NaN")
    f.add_argument("--radio-garbage-hz", type=float, help="malformed datagrams to the radio input")
    f.add_argument("--radio-loss-pct", type=float, help="readings dropped, percent")


def _sensor(a):
    if a.radio == "none":
        return None
    if a.radio == "bearing":
        return BearingSensor(sigma_deg=a.bearing_sigma_deg)
    return FovSensor(a.fov_p[0], a.fov_p[1], a.fov_p[2], a.fov_limits_deg[0], a.fov_limits_deg[1])


def _strength(a) -> FovStrengthModel:
    return FovStrengthModel(tx_power_dbm=a.tx_power_dbm, path_loss_exponent=a.path_loss_exponent,
                            front_back_db=a.front_back_db, shadowing_db=a.shadowing_db)


def _faults(a) -> FaultConfig:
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sim-bridge",
        description="Simulated ArduPilot Copter / PX4 multicopter over MAVLink 2 (system 1, "
                    "component 1), with a simulated emitter and radio payload and fault "
                    "injection. With no arguments: ArduPilot flavour, --listen "
                    f"{DEFAULT_LISTEN[0]}, --connect {DEFAULT_CONNECT[0]}, FOV payload to UDP "
                    "127.0.0.1:14580, random emitter (printed on stdout).",
        epilog="Radio only, attached to another vehicle: sim-bridge radio --mavlink CONN "
               "(see sim-bridge radio --help).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    v = p.add_argument_group("vehicle and autopilot")
    v.add_argument("--flavour", choices=sorted(FLAVOURS), default="ardupilot",
                   help="ardupilot: Copter modes (GUIDED=4); px4: PX4 modes (OFFBOARD)")
    v.add_argument("--listen", action="append", metavar="tcp:HOST:PORT|udp:HOST:PORT",
                   help=f"serve MAVLink here; repeatable; 'none' for no listener (default "
                        f"{DEFAULT_LISTEN[0]}); port 0 picks a free port")
    v.add_argument("--connect", action="append", metavar="udpout:HOST:PORT|tcp:HOST:PORT",
                   help=f"send MAVLink there; repeatable; 'none' for none (default "
                        f"{DEFAULT_CONNECT[0]})")
    v.add_argument("--sysid", type=int, default=1, help="MAVLink system id")
    v.add_argument("--home", type=lambda s: _floats(s, 3, "--home"), default=DEFAULT_HOME,
                   metavar="LAT,LON,ALT", help="home latitude, longitude (deg), altitude AMSL (m)")
    v.add_argument("--home-yaw-deg", type=float, default=0.0, help="heading at boot, deg")
    v.add_argument("--gps-fix-s", type=float, default=5.0,
                   help="simulated seconds until the first GPS fix (EKF origin and home set)")
    v.add_argument("--max-speed", type=float, default=5.0, help="horizontal speed limit, m/s")
    v.add_argument("--max-accel", type=float, default=2.5, help="acceleration limit, m/s^2")
    v.add_argument("--max-yaw-rate", type=float, default=45.0, help="yaw-rate limit, deg/s")
    v.add_argument("--climb-speed", type=float, default=2.5, help="climb-rate limit, m/s")
    v.add_argument("--descent-speed", type=float, default=1.5, help="descent-rate limit, m/s")
    v.add_argument("--speedup", type=float, default=1.0,
                   help="simulated seconds per wall second (time_boot_ms follows it)")
    v.add_argument("--step-ms", type=float, default=10.0, help="physics step, simulated ms")
    v.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    v.add_argument("--verbose", action="store_true", help="echo STATUSTEXT on stderr")
    v.add_argument("--free-streams", action="store_true",
                   help="stream all telemetry on every link from boot; without it an ArduPilot "
                        "link sends only HEARTBEAT (and STATUSTEXT) until its peer asks, as "
                        "ArduPilot does with its default stream rates (PX4 streams anyway)")
    v.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing with this 32-byte key: sign everything sent, drop "
                   "unsigned or badly signed input")
    add_radio_options(p)
    f = [g for g in p._action_groups if g.title and g.title.startswith("faults")][0]
    f.add_argument("--loss-pct", type=float, help="MAVLink packet loss, percent, each direction")
    f.add_argument("--latency-ms", type=float, help="MAVLink one-way latency, ms")
    f.add_argument("--jitter-ms", type=float, help="extra latency uniform in [0, J] ms")
    f.add_argument("--outage", type=_interval, action="append", default=[], metavar="T1:T2",
                   help="MAVLink link outage (repeatable)")
    f.add_argument("--gps-loss", type=_interval, action="append", default=[], metavar="T1:T2",
                   help="GPS loss: position messages stop, EKF flags bad (repeatable)")
    f.add_argument("--mode-change", type=_mode_change, action="append", default=[],
                   metavar="T:MODE", help="pilot switches to MODE at T (repeatable)")
    f.add_argument("--link-garbage-hz", type=float, help="random bytes sent on MAVLink links")
    return p


def _links(values, default):
    if values is None:
        return default
    return tuple(v for v in values if v.lower() != "none")


def config_from_args(a) -> BridgeConfig:
    home = GeoOrigin(*a.home)
    fo = a.field_origin
    return BridgeConfig(
        autopilot=AutopilotConfig(flavour=a.flavour, system_id=a.sysid, home=home,
                                  home_yaw_deg=a.home_yaw_deg, gps_fix_s=a.gps_fix_s,
                                  ahrs_ready_s=min(2.0, a.gps_fix_s)),
        vehicle=VehicleConfig(max_speed_mps=a.max_speed, max_accel_mps2=a.max_accel,
                              max_yaw_rate_dps=a.max_yaw_rate, climb_speed_mps=a.climb_speed,
                              descent_speed_mps=a.descent_speed),
        clock=ClockConfig(speedup=a.speedup, step_s=a.step_ms / 1000.0),
        listen=_links(a.listen, DEFAULT_LISTEN),
        connect=_links(a.connect, DEFAULT_CONNECT),
        search_field=FieldConfig(None if fo is None else fo[0], None if fo is None else fo[1],
                                 a.field_size_m),
        emitter=EmitterConfig(field_ne_m=a.emitter_ned, latlon=a.emitter_latlon),
        radio=RadioConfig(sensor=_sensor(a), rate_hz=a.radio_rate_hz, output=a.radio_out,
                          udp_target=a.radio_udp, strength=_strength(a)),
        faults=_faults(a),
        seed=a.seed,
        echo_statustext=a.verbose,
        signing_key=None if a.signing_key is None else load_key(a.signing_key),
        free_streams=a.free_streams,
    )


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "radio":
        from sim_bridge.radio_only import main as radio_main

        return radio_main(argv[1:])
    parser = build_parser()
    a = parser.parse_args(join_negative_values(parser, argv))
    if a.seed is None:
        a.seed = secrets.randbelow(2**31)
    try:
        config = config_from_args(a)
        bridge = Bridge(config)
    except (ValueError, FaultConfigError, OSError) as e:
        parser.error(str(e))
    print(f"sim-bridge {config.autopilot.flavour} sysid={config.autopilot.system_id} "
          f"seed={config.seed} speedup={config.clock.speedup:g}", flush=True)
    for kind, addr in bridge.hub.addresses():
        print(f"link {kind} {addr[0]}:{addr[1]}" if addr else f"link {kind}", flush=True)
    print(bridge.emitter.describe(), flush=True)
    rc = config.radio
    if rc.sensor is not None:
        where = f"udp {rc.udp_target[0]}:{rc.udp_target[1]}" if rc.output == "udp" else "mavlink"
        print(f"radio {rc.sensor.modality} {rc.rate_hz:g} Hz -> {where}", flush=True)
    try:
        bridge.run(duration_s=a.duration if a.duration is not None else float("inf"))
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
