"""The console script and the radio-only command, as subprocesses on free ports."""

from __future__ import annotations

import subprocess
import sys

from conftest import free_port, kraken_bodies

from onboard.radio.wire import decode_json
from sim_bridge.bridge import RadioConfig

CLI = [sys.executable, "-m", "sim_bridge.cli"]


def test_help_documents_options():
    out = subprocess.run([*CLI, "--help"], capture_output=True, text=True, timeout=20).stdout
    for flag in ("--listen", "--connect", "--flavour", "--speedup", "--emitter-ned", "--faults",
                 "--gps-loss", "--mode-change", "--radio-out", "sim-bridge radio"):
        assert flag in out
    out = subprocess.run([*CLI, "radio", "--help"], capture_output=True, text=True,
                         timeout=20).stdout
    assert "--mavlink" in out and "--origin" in out


def test_runs_and_prints_emitter_then_stops(tmp_path):
    port = free_port()
    faults = tmp_path / "f.yaml"
    faults.write_text("link: {loss_pct: 1}\n")
    r = subprocess.run([*CLI, "--listen", f"tcp:127.0.0.1:{port}", "--connect", "none",
                        "--speedup", "20", "--duration", "4", "--seed", "5", "--faults",
                        str(faults), "--radio-udp", f"127.0.0.1:{free_port()}"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert "emitter field_north_m=" in r.stdout and f"127.0.0.1:{port}" in r.stdout
    again = subprocess.run([*CLI, "--listen", "tcp:127.0.0.1:0", "--connect", "none",
                            "--speedup", "20", "--duration", "1", "--seed", "5"],
                           capture_output=True, text=True, timeout=30)
    emitter = [ln for ln in r.stdout.splitlines() if ln.startswith("emitter")]
    assert emitter == [ln for ln in again.stdout.splitlines() if ln.startswith("emitter")]


def test_bad_fault_file_is_rejected_with_key_path(tmp_path):
    faults = tmp_path / "f.yaml"
    faults.write_text("gps: {los: [[1, 2]]}\n")
    r = subprocess.run([*CLI, "--faults", str(faults), "--duration", "0"], capture_output=True,
                       text=True, timeout=20)
    assert r.returncode != 0 and "faults.gps.los" in r.stderr


def test_radio_only_asks_for_telemetry_and_paces_in_vehicle_time(make_bridge, radio_sink):
    """On a silent (ArduPilot-like) port at 20x: it asks for the pose itself, makes one reading
    per simulated second (not per wall second), and uses the field origin it is given."""
    bridge = make_bridge(radio=RadioConfig(sensor=None))
    addr = [a for k, a in bridge.hub.addresses() if k == "tcp_listen"][0]
    host, port = radio_sink.getsockname()
    origin = "-35.3641,149.1642"  # a leading minus, without "=": parsed all the same
    proc = subprocess.Popen([*CLI, "radio", "--mavlink", f"tcp:{addr[0]}:{addr[1]}",
                             "--radio", "bearing", "--radio-rate-hz", "1", "--duration", "30",
                             "--field-origin", origin, "--radio-udp", f"{host}:{port}",
                             "--seed", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        readings = []
        for _ in range(600):  # 0.1 s each at most
            if len(readings) >= 40:
                break
            try:
                readings.append(decode_json(radio_sink.recv(2048)))
            except TimeoutError:
                continue
        sim_s = bridge.now_s
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=5)
    assert len(readings) >= 40, err
    assert "origin=-35.3641000,149.1642000" in out
    assert all(0 <= r.bearing_deg < 360 for r in readings)
    t_ms = [r.time_boot_ms for r in readings]
    gaps = [b - a for a, b in zip(t_ms, t_ms[1:], strict=False)]
    assert all(950 <= g <= 1300 for g in gaps), gaps  # 1 Hz of vehicle time
    assert abs(t_ms[-1] / 1000 - sim_s) < 5.0  # stamped in the vehicle's clock


def test_radio_only_as_a_krakensdr_stamps_in_this_computers_clock(make_bridge):
    """``sim-bridge radio --radio kraken`` serves the emulated KrakenSDR's page beside a
    vehicle it only listens to: its lines carry the emitter's channel, are stamped in this
    computer's clock (as a Kraken on the companion computer stamps) and give bearings from
    the array."""
    import socket
    import time

    from onboard.radio.kraken import KrakenSettings, decode_csv
    from onboard.radio.wire import EpochStamped

    bridge = make_bridge(radio=RadioConfig(sensor=None))
    addr = [a for k, a in bridge.hub.addresses() if k == "tcp_listen"][0]
    port = free_port(socket.SOCK_STREAM)
    proc = subprocess.Popen([*CLI, "radio", "--mavlink", f"tcp:{addr[0]}:{addr[1]}",
                             "--radio", "kraken", "--kraken-http", f"127.0.0.1:{port}",
                             "--emitter-ned", "120,80@433920", "--field-origin",
                             "-35.3641,149.1642", "--duration", "30", "--seed", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        bodies = kraken_bodies(f"http://127.0.0.1:{port}/DOA_value.html", 5, period_s=0.05)
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=5)
    items = [i for b in bodies for i in decode_csv(b, KrakenSettings())]
    assert all(isinstance(i, EpochStamped) for i in items), items
    assert {i.reading.channel for i in items} == {433920}
    assert all(abs(i.epoch_ms / 1000.0 - time.time()) < 60.0 for i in items)
    assert all(i.reading.relative and 0 <= i.reading.bearing_deg < 360 for i in items)
    stamps = [i.epoch_ms for i in items]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    assert "radio kraken -> http://127.0.0.1" in out, err
