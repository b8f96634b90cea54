"""MAVLink 2 message signing (optional, ``mavlink.signing_key_file``).

The key file holds exactly 32 bytes (raw; a 64-character hex line is accepted too). With
signing on, the link signs what it sends, and pymavlink's parser turns every incoming message
that is unsigned or badly signed into ``BAD_DATA`` with the reason "Invalid signature"; the
pipeline counts those as ``mavlink.bad_signature`` and uses nothing from them.

pymavlink records a stream's timestamp before it checks the signature, so one frame with a wrong
key and a future timestamp would make every later genuine packet of that stream look like a
replay. ``apply`` installs a check that verifies the signature first and touches no state for
a frame that fails it.

Signing timestamps (units of 10 us since 2015-01-01) must never go backwards for a key, or the
receivers drop our packets as replays. pymavlink starts from the wall clock, which a companion
computer without a real-time clock may have wrong after a reboot, so the service stores the
timestamp beside its checkpoint and starts from at least the stored value plus a margin.

After the start pymavlink only counts packets (one unit each), so a link sending tens of
packets a second falls behind real time by nearly a second every second; a peer that meets
the stream afresh (a ground station joining, an autopilot after a reboot) refuses a stream more
than a minute behind its own clock. ``keep_up`` moves the timestamp up to the clock before each
send, as an autopilot does with its own.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import types
from pathlib import Path

log = logging.getLogger("onboard.mavlink")

KEY_BYTES = 32
TIMESTAMP_NAME = "signing-timestamp"
# Ahead of the stored value on restart: covers what was sent after the last store (10 us units).
RESTART_MARGIN = 60 * 100_000
# Unsigned messages we still accept: none by default (SiK radios' RADIO_STATUS would go here).
ALLOWED_UNSIGNED: frozenset[int] = frozenset()


class SigningError(ValueError):
    pass


def load_key(path: str | Path) -> bytes:
    """The 32-byte key in ``path``; raises SigningError naming the file and the defect."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise SigningError(f"mavlink.signing_key_file: cannot read {str(p)!r}: {e}") from None
    if len(data) != KEY_BYTES:
        text = data.strip()
        try:
            if len(text) == 2 * KEY_BYTES:
                return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
        raise SigningError(
            f"mavlink.signing_key_file: {str(p)!r} must hold {KEY_BYTES} bytes "
            f"(or {2 * KEY_BYTES} hex digits), got {len(data)} bytes"
        )
    return data


def read_timestamp(directory: str | Path) -> int | None:
    p = Path(directory) / TIMESTAMP_NAME
    try:
        return int(p.read_text().strip())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        log.warning("signing timestamp %s unreadable (%s); using the clock", p, e)
        return None


def write_timestamp(directory: str | Path, timestamp: int) -> None:
    """Atomically (temp file, fsync, rename) store the signing timestamp."""
    p = Path(directory) / TIMESTAMP_NAME
    tmp = p.with_name(p.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(f"{int(timestamp)}\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, p)


def clock_timestamp(now_unix_s: float) -> int:
    """The signing timestamp of a wall-clock time (10 us units since 2015-01-01)."""
    return int(max(now_unix_s - 1420070400, 0) * 100_000)


def initial_timestamp(stored: int | None, now_unix_s: float) -> int:
    """Where to start signing: the clock, or past the stored value if that is later."""
    clock = clock_timestamp(now_unix_s)
    if stored is None:
        return clock
    return max(clock, stored + RESTART_MARGIN)


def keep_up(mav, now_unix_s: float) -> None:
    """Move an outgoing signing timestamp up to the clock; it never goes back."""
    s = mav.signing
    if s.sign_outgoing:
        s.timestamp = max(s.timestamp, clock_timestamp(now_unix_s))


def _allow_unsigned(mav, msg_id: int) -> bool:
    return msg_id in ALLOWED_UNSIGNED


# A new stream is accepted when its timestamp is at most this far behind ours (10 us units):
# one minute, as pymavlink and the MAVLink signing specification have it.
NEW_STREAM_WINDOW = 6000 * 1000


def check_signature(mav, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's ``check_signature`` in a safe order: signature, then timestamp, then state.

    A frame signed with another key (or forged) is refused without touching the stream's
    timestamp or ours; a genuine frame whose timestamp is not past its stream's is a replay and
    is refused too. Only a genuine, fresh frame moves the timestamps.
    """
    signing = mav.signing
    digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
        return False
    tlow, thigh = mav.mav_sign_unpacker.unpack(msgbuf[-12:-6])
    timestamp = tlow + (thigh << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None and timestamp <= last:
        return False
    if last is None and timestamp + NEW_STREAM_WINDOW < signing.timestamp:
        return False
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def apply(mav, key: bytes, timestamp: int, link_id: int = 0) -> None:
    """Sign outgoing and verify incoming on one pymavlink ``MAVLink`` object (``conn.mav``)."""
    s = mav.signing
    s.secret_key = key
    s.sign_outgoing = True
    s.allow_unsigned_callback = _allow_unsigned
    s.link_id = link_id
    s.timestamp = int(timestamp)
    mav.check_signature = types.MethodType(check_signature, mav)
