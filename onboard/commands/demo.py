"""``onboard demo``: the simulated bridge and the service as separate processes on loopback.

The demo draws an emitter and a start point from the seed, starts ``sim-bridge`` (the
simulated autopilot, emitter and radio) and ``onboard run`` (the service, with autonomy on so
that it arms, takes off and selects the guided mode itself), listens as a ground station for the
service's NAMED_VALUE_FLOAT progress, stops the service after the search budget (vehicle time
from engagement), and prints a summary and a PNG of the trajectory over the final belief.

``--radio kraken`` flies the bearing payload as an emulated KrakenSDR instead of the project's
UDP JSON: the service polls its DOA_value.html over HTTP, maps its UTC stamps to boot time
through SYSTEM_TIME and turns its array-relative bearings into bearings from north with the
yaw at each reading's time (docs/radios.md). ``--emitters N`` puts N emitters on N channels;
the service searches the first and reports them all.
"""

from __future__ import annotations

import json
import math
import sys

# Channels of the demo's emitters when there are several, or when a KrakenSDR hears them:
# frequencies in kHz, 180 kHz apart from 433.92 MHz.
FIRST_CHANNEL_KHZ = 433_920
CHANNEL_STEP_KHZ = 180
# The emulated KrakenSDR's array points 90 degrees right of the nose (the service is told so).
KRAKEN_ARRAY_OFFSET_DEG = 90.0

HELP = "fly a simulated search end to end (bridge + service on loopback) and summarise it"


def add_arguments(p):
    p.add_argument("--modality", choices=["fov", "bearing", "rssi"], default=None,
                   help="payload (default fov; bearing with --radio kraken)")
    p.add_argument("--radio", choices=["native", "kraken"], default="native",
                   help="native: the project's UDP JSON; kraken: an emulated KrakenSDR polled "
                        "over HTTP (bearing)")
    p.add_argument("--emitters", type=int, default=1,
                   help="emitters, each on its own channel; the first is searched (default 1)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--speedup", type=float, default=10.0, help="simulated seconds per second")
    p.add_argument("--budget-s", type=float, default=150.0, help="search time after engagement")
    p.add_argument("--flavour", choices=["ardupilot", "px4"], default="ardupilot")
    p.add_argument("--maps", choices=["network", "exact"], default="network")
    p.add_argument("--planner", default="default")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--log-dir", help="keep the flight's logs (tlog, checkpoint) here")
    p.add_argument("--png", default="demo.png", help="trajectory picture (default demo.png)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--report", metavar="FILE.jsonl",
                   help="append the summary to this file as one JSON line")


def _free_port(kind) -> int:
    import socket

    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(args) -> int:
    import socket
    import subprocess
    import tempfile
    import time
    from pathlib import Path

    import numpy as np
    import yaml

    from onboard.config import Config
    from onboard.geometry import Grid
    from onboard.mavlink.codec import mavlink
    from onboard.mavlink.link import open_connection

    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if args.json else print
    if args.quiet:
        say = lambda *a: None  # noqa: E731
    kraken = args.radio == "kraken"
    if args.modality is None:
        args.modality = "bearing" if kraken else "fov"
    if kraken and args.modality != "bearing":
        print("onboard demo: error: a KrakenSDR reports bearings: --radio kraken needs "
              "--modality bearing", file=sys.stderr)
        return 2
    if not 1 <= args.emitters <= 8:
        print("onboard demo: error: --emitters must be in [1, 8]", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    config = Config()
    grid = Grid(size_m=config.field.size_m)
    origin = config.field.origin
    margin = config.safety.geofence_margin_m
    target = rng.uniform(0.0, grid.size_m, 2)
    start = rng.uniform(margin, grid.size_m - margin, 2)
    # The first emitter and the start are the single-emitter demo's for the same seed.
    targets = [target] + [rng.uniform(0.0, grid.size_m, 2) for _ in range(args.emitters - 1)]
    on_channels = kraken or args.emitters > 1
    channels = ([FIRST_CHANNEL_KHZ + CHANNEL_STEP_KHZ * k for k in range(args.emitters)]
                if on_channels else [0])  # fmt: skip
    home_lat, home_lon, _ = origin.ned_to_geodetic(*start)
    work = Path(args.log_dir) if args.log_dir else Path(tempfile.mkdtemp(prefix="onboard-demo-"))
    work.mkdir(parents=True, exist_ok=True)
    mav_port = _free_port(socket.SOCK_STREAM)
    radio_port = _free_port(socket.SOCK_DGRAM)
    kraken_port = _free_port(socket.SOCK_STREAM)
    gcs_port = _free_port(socket.SOCK_DGRAM)
    radio: dict = {"udp_listen": f"127.0.0.1:{radio_port}"}
    if kraken:
        # Poll faster than the emulator's page changes (one frame per simulated second).
        radio = {"udp_listen": "", "inputs": [{
            "kind": "kraken_http", "url": f"http://127.0.0.1:{kraken_port}/DOA_value.html",
            "period_s": min(0.2, 0.4 / args.speedup), "clock": "utc",
            "array_offset_deg": KRAKEN_ARRAY_OFFSET_DEG}]}
    if on_channels:
        radio["channel"] = channels[0]
    service_config = {
        "sensor": {"modality": args.modality},
        "maps": {"provider": args.maps},
        "planner": {"name": args.planner},
        "mavlink": {"connection": f"tcp:127.0.0.1:{mav_port}"},
        "radio": radio,
        "autonomy": {"set_mode": True, "arm": True, "takeoff": True},
        "logging": {"log_dir": str(work)},
        "mission_id": f"demo-{args.modality}-{args.seed}",
    }
    config_path = work / "service.yaml"
    config_path.write_text(yaml.safe_dump(service_config))
    bridge_cmd = [
        sys.executable, "-m", "sim_bridge.cli", "--flavour", args.flavour,
        "--listen", f"tcp:127.0.0.1:{mav_port}", "--connect", f"udpout:127.0.0.1:{gcs_port}",
        f"--home={home_lat:.8f},{home_lon:.8f},{origin.alt_m}",
        f"--field-origin={origin.lat_deg},{origin.lon_deg}",
        "--speedup", str(args.speedup), "--seed", str(args.seed), "--gps-fix-s", "2",
    ]  # fmt: skip
    if kraken:
        bridge_cmd += ["--radio", "kraken", "--kraken-http", f"127.0.0.1:{kraken_port}",
                       "--kraken-array-offset-deg", str(KRAKEN_ARRAY_OFFSET_DEG)]
    else:
        bridge_cmd += ["--radio", args.modality, "--radio-udp", f"127.0.0.1:{radio_port}"]
    for (n, e), channel in zip(targets, channels, strict=True):
        at = f"@{channel}" if on_channels else ""
        bridge_cmd += ["--emitter-ned", f"{n:.3f},{e:.3f}{at}"]
    # A new flight each time: never resume an earlier demo's checkpoint from the same folder.
    service_cmd = [
        sys.executable, "-m", "onboard.cli", "run", "--config", str(config_path), "--fresh",
    ]  # fmt: skip
    gcs = open_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    bridge = subprocess.Popen(
        bridge_cmd, stdout=subprocess.DEVNULL, stderr=open(work / "bridge.log", "w")
    )
    service = None
    progress: dict[str, float] = {}
    engaged_ms = None
    now_ms = 0
    wall_limit = time.monotonic() + 60.0 + 3.0 * (args.budget_s + 60.0) / args.speedup
    try:
        time.sleep(0.3)
        service = subprocess.Popen(
            service_cmd, stdout=subprocess.DEVNULL, stderr=open(work / "service.log", "w")
        )
        say(f"emitter at north {target[0]:.1f} m, east {target[1]:.1f} m; start at "
            f"({start[0]:.1f}, {start[1]:.1f}) m; {args.modality} payload"
            f"{' (KrakenSDR)' if kraken else ''}, {args.flavour}, speed-up {args.speedup:g}")
        for (n, e), channel in list(zip(targets, channels, strict=True))[1:]:
            say(f"another emitter on channel {channel} at north {n:.1f} m, east {e:.1f} m")
        next_print = 0.0
        while time.monotonic() < wall_limit:
            if service.poll() is not None or bridge.poll() is not None:
                break
            msg = gcs.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            kind = msg.get_type()
            t = getattr(msg, "time_boot_ms", None)
            if msg.get_srcComponent() == 1 and isinstance(t, int):
                now_ms = max(now_ms, t)
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1 and now_ms == 0:
                # Like any ground station on an ArduPilot link: nothing streams until asked.
                gcs.mav.command_long_send(
                    msg.get_srcSystem(), 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 250_000, 0, 0, 0, 0, 0,
                )  # fmt: skip
            if kind == "STATUSTEXT" and msg.get_srcComponent() == 191:
                text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                if "engaged:" in text and "disengaged" not in text and engaged_ms is None:
                    engaged_ms = now_ms
                    say(f"[{now_ms / 1000:6.1f} s] engaged: searching for {args.budget_s:g} s")
            elif kind == "NAMED_VALUE_FLOAT" and msg.get_srcComponent() == 191:
                name = msg.name if isinstance(msg.name, str) else msg.name.decode(errors="replace")
                progress[name.rstrip("\x00")] = msg.value
            if engaged_ms is not None:
                flight_s = (now_ms - engaged_ms) / 1000.0
                if flight_s >= next_print and "ENTROPY" in progress:
                    next_print += 10.0
                    err = math.hypot(
                        progress.get("EST_N", 0) - target[0], progress.get("EST_E", 0) - target[1]
                    )
                    n, e = progress.get("EST_N", 0.0), progress.get("EST_E", 0.0)
                    say(
                        f"[{flight_s:6.1f} s] entropy {progress['ENTROPY']:5.2f} nats, "
                        f"estimate ({n:6.1f}, {e:6.1f}) m, "
                        f"90% radius {progress.get('R90', 0):5.1f} m, error {err:5.1f} m"
                    )
                if flight_s >= args.budget_s:
                    break
    finally:
        if service is not None and service.poll() is None:
            service.terminate()
            try:
                service.wait(timeout=20)
            except subprocess.TimeoutExpired:
                service.kill()
        bridge.terminate()
        try:
            bridge.wait(timeout=10)
        except subprocess.TimeoutExpired:
            bridge.kill()
        gcs.close()
    summary_path = work / service_config["mission_id"] / "summary.json"
    if engaged_ms is None or not summary_path.exists():
        print(f"onboard demo: error: the search did not run (logs in {work})", file=sys.stderr)
        return 1
    s = json.loads(summary_path.read_text())
    est = s["estimate_ned"]
    result = {
        "modality": args.modality,
        "target_ned": [float(target[0]), float(target[1])],
        "estimate_ned": est,
        "estimate_lat_lon_deg": s["estimate_lat_lon_deg"],
        "error_m": math.hypot(est[0] - target[0], est[1] - target[1]),
        "radius90_m": s["radius90_m"],
        "p_outside": s["p_outside"],
        "p_absent": s["p_absent"],
        "status": s["status"],
        "flight_s": (now_ms - engaged_ms) / 1000.0,
        "measurements": s["measurements"],
        "targets_sent": s["targets_sent"],
        "radio": args.radio,
        "channel": s["channel"],
        "channels": _channel_results(s["channels"], targets, channels),
        "clock_sigma_ms_median": s["clock_sigma_ms_median"],
        "rejects": s["rejects"],
    }
    belief_path = work / service_config["mission_id"] / "belief.npy"
    if args.png and belief_path.exists():
        from onboard.plots import plot_trajectory

        traj = np.asarray(s["trajectory_ne"]).reshape(-1, 2)
        Path(args.png).parent.mkdir(parents=True, exist_ok=True)
        plot_trajectory(np.load(belief_path), grid, traj[:, 0], traj[:, 1], args.png,
                        target_ne=target, estimate_ne=est,
                        title=f"{args.modality} demo, seed {args.seed}: "
                        f"error {result['error_m']:.1f} m")  # fmt: skip
    if args.log_dir:
        kept = f"logs {work}"
    else:  # a temporary folder: nothing is left behind but the picture
        import shutil

        shutil.rmtree(work, ignore_errors=True)
        kept = "logs not kept (--log-dir DIR keeps them)"
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        with open(args.report, "a") as f:
            f.write(json.dumps({"seed": args.seed, "budget_s": args.budget_s, **result}) + "\n")
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"emitter ({target[0]:.1f}, {target[1]:.1f}) m, "
            f"estimate ({est[0]:.1f}, {est[1]:.1f}) m: error {result['error_m']:.1f} m, "
            f"90% radius {_metres(result['radius90_m'])} after {result['flight_s']:.0f} s "
            f"(p outside {result['p_outside']:.2f}, absent {result['p_absent']:.2f}), "
            f"{result['measurements']} readings, {result['targets_sent']} targets sent; "
            f"picture {args.png}; {kept}"
        )
        for channel, c in result["channels"].items():
            if len(result["channels"]) > 1:
                err = "no readings" if c["error_m"] is None else f"error {c['error_m']:.1f} m"
                print(f"  channel {channel}{' (searched)' if c.get('selected') else ''}: "
                      f"{c.get('readings', 0)} readings, {err}")
    return 0


def _channel_results(summaries: dict, targets, channels) -> dict:
    """Each emitter's channel: the service's estimate, the truth and the error."""
    out = {}
    for (n, e), channel in zip(targets, channels, strict=True):
        s = dict(summaries.get(str(channel), {}))
        est = s.get("estimate_ned")
        s["target_ned"] = [float(n), float(e)]
        s["error_m"] = None if est is None else math.hypot(est[0] - n, est[1] - e)
        out[str(channel)] = s
    return out


def _metres(v: float | None) -> str:
    return "none" if v is None else f"{v:.1f} m"
