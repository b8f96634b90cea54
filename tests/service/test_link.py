"""The link's outbox over a real loopback socket: stale or superseded targets never leave."""

import os
import socket
import time

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

from onboard.mavlink import codec  # noqa: E402
from onboard.mavlink.link import MavlinkLink  # noqa: E402
from onboard.mavlink.tlog import TlogWriter  # noqa: E402


def test_expired_and_invalid_messages_are_dropped_and_not_logged(tmp_path):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    port = rx.getsockname()[1]
    link = MavlinkLink(f"udpout:127.0.0.1:{port}", on_message=lambda m, t: None,
                       heartbeat_hz=0)  # fmt: skip
    link.tlog = TlogWriter(tmp_path / "out.tlog")
    enc = link.mav

    def target(t_ms):
        return codec.encode_position_target_global(enc, t_ms, 1, 1, -35.0, 149.0, 30.0, 0.0)

    now = time.time()
    # Queued while the link's thread is not running (as when it stalls reconnecting).
    link.send(target(1), expires_s=now - 1.0, tag="target")  # too old
    link.send(target(2), expires_s=now + 60.0, still_valid=lambda: False, tag="target")  # ended
    link.send(target(3), expires_s=now + 60.0, still_valid=lambda: True, tag="target")
    link.send(codec.encode_statustext(enc, "plain"))
    link.start()
    got = []
    parser = mavutil.mavlink.MAVLink(None)
    try:
        deadline = time.monotonic() + 5.0
        while len(got) < 2 and time.monotonic() < deadline:
            try:
                data = rx.recv(4096)
            except TimeoutError:
                continue
            got += parser.parse_buffer(data) or []
    finally:
        link.stop()
        link.join(2)
        link.tlog.close()
        rx.close()
    kinds = [(m.get_type(), getattr(m, "time_boot_ms", None)) for m in got]
    assert kinds == [("SET_POSITION_TARGET_GLOBAL_INT", 3), ("STATUSTEXT", None)]
    assert link.expired["target"] == 2 and link.written["target"] == 1
    log = mavutil.mavlink_connection(str(tmp_path / "out.tlog"))
    logged = []
    while (m := log.recv_match()) is not None:
        logged.append((m.get_type(), getattr(m, "time_boot_ms", None)))
    assert logged == kinds
