"""The console script and the radio-only command, as subprocesses on free ports."""

from __future__ import annotations

import subprocess
import sys

from conftest import free_port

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
