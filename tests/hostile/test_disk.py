"""A full disk in flight: the tlog and the checkpoint stop being written, the ground station is
told once, and the search goes on."""

import errno
import time
from pathlib import Path

from onboard.mavlink.tlog import TlogWriter
from tests.replay.flight import Running, start_flight, wait_until


def test_tlog_on_a_full_device_stops_writing_and_keeps_the_error(tmp_path):
    w = TlogWriter(tmp_path / "x.tlog")
    w._file.close()
    w._file = open("/dev/full", "ab")  # noqa: SIM115 - every write fails with ENOSPC
    for _ in range(5000):
        w.write(b"\xfd" + bytes(40), time.time())
    w.flush()
    w.close()
    assert w.error is not None and w.error.errno == errno.ENOSPC
    assert w.packets < 5000


def test_a_full_disk_in_flight_is_said_and_the_search_goes_on(tmp_path):
    bridge, service, _ = start_flight(tmp_path, logging={"checkpoint_period_s": 0.2})
    texts = []
    send = service._send

    def watched(msg, **kw):
        if msg.get_type() == "STATUSTEXT":
            texts.append(msg.text)
        send(msg, **kw)

    service._send = service.pipeline.out._send = watched
    run = Running(service)
    try:
        assert wait_until(lambda: service.pipeline.engagement.state.value == "engaged", 60)
        readings = len(service.pipeline.measurements)
        service.tlog._file = open("/dev/full", "ab")  # noqa: SIM115 - the disk fills up
        service.checkpointer.path = Path("/dev/full/checkpoint.npz")  # and so does the folder
        t0 = bridge.now_s
        assert wait_until(lambda: bridge.now_s >= t0 + 20.0, 30)
        assert service.pipeline.engagement.state.value == "engaged"
    finally:
        summary = run.stop()
        bridge.stop()
    assert summary["measurements"] > readings + 20  # readings went on being applied
    assert "No space left" in summary["tlog_error"] and summary["checkpoint_errors"] > 0
    said = [t for t in texts if t.startswith("emitter search: ")]
    assert "emitter search: log: No space left on device" in said, said
    assert "emitter search: checkpoint not written" in said, said
    assert not list(tmp_path.rglob("*.tmp"))
    assert not service.checkpointer._writer.is_alive()  # the writer thread ends with the service
