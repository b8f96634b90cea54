"""``sim-bridge``: a simulated ArduPilot/PX4 copter with an emitter and a radio payload.

``sim-bridge [OPTIONS]`` runs the whole vehicle; ``sim-bridge radio --mavlink CONN [OPTIONS]``
runs only the radio payload against any MAVLink vehicle (see ``sim-bridge radio --help``).
"""

from __future__ import annotations

import argparse
import secrets
import sys

from onboard.commands.args import join_negative_values
from onboard.geometry import GeoOrigin
from onboard.mavlink.signing import load_key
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
from sim_bridge.faults import FaultConfigError
from sim_bridge.flavours import FLAVOURS
from sim_bridge.options import (
    add_radio_options,
    emitter_fields,
    faults,
    floats,
    interval,
    kraken,
    mode_change,
    radio_output,
    sensor,
    strength,
)
from sim_bridge.vehicle import VehicleConfig

DEFAULT_HOME = "-35.363261,149.165230,584"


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
    v.add_argument("--home", type=lambda s: floats(s, 3, "--home"), default=DEFAULT_HOME,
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
    f.add_argument("--outage", type=interval, action="append", default=[], metavar="T1:T2",
                   help="MAVLink link outage (repeatable)")
    f.add_argument("--gps-loss", type=interval, action="append", default=[], metavar="T1:T2",
                   help="GPS loss: position messages stop, EKF flags bad (repeatable)")
    f.add_argument("--mode-change", type=mode_change, action="append", default=[],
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
    emitters = [EmitterConfig(**kw) for kw in emitter_fields(a)]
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
        emitter=emitters[0],
        more_emitters=tuple(emitters[1:]),
        radio=RadioConfig(sensor=sensor(a), rate_hz=a.radio_rate_hz, output=radio_output(a),
                          udp_target=a.radio_udp, strength=strength(a), kraken=kraken(a)),
        faults=faults(a),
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
    for emitter in bridge.emitters:
        print(emitter.describe(), flush=True)
    rc = config.radio
    if rc.sensor is not None:
        where = f"udp {rc.udp_target[0]}:{rc.udp_target[1]}" if rc.output == "udp" else "mavlink"
        if rc.output == "kraken":
            where = f"kraken {bridge.radio_out.url}"
        print(f"radio {rc.sensor.modality} {rc.rate_hz:g} Hz -> {where}", flush=True)
    try:
        bridge.run(duration_s=a.duration if a.duration is not None else float("inf"))
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
