"""MAVLink 2 message signing (optional, ``mavlink.signing_key_file``).

The key file holds exactly 32 bytes (raw; a 64-character hex line is accepted too). With
signing on, the link signs what it sends, and pymavlink's parser turns every incoming message
that is unsigned or badly signed into ``BAD_DATA`` with the reason "Invalid signature"; the
pipeline counts those as ``mavlink.bad_signature`` and uses nothing from them.

Signing timestamps (units of 10 us since 2015-01-01) must never go backwards for a key, or the
receivers drop our packets as replays. pymavlink starts from the wall clock, which a companion
computer without a real-time clock may have wrong after a reboot, so the service stores the
timestamp beside its checkpoint and starts from at least the stored value plus a margin.
"""

from __future__ import annotations

import logging
import os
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


def initial_timestamp(stored: int | None, now_unix_s: float) -> int:
    """Where to start signing: the clock, or past the stored value if that is later."""
    clock = int(max(now_unix_s - 1420070400, 0) * 100_000)
    if stored is None:
        return clock
    return max(clock, stored + RESTART_MARGIN)


def _allow_unsigned(mav, msg_id: int) -> bool:
    return msg_id in ALLOWED_UNSIGNED


def apply(mav, key: bytes, timestamp: int, link_id: int = 0) -> None:
    """Sign outgoing and verify incoming on one pymavlink ``MAVLink`` object (``conn.mav``)."""
    s = mav.signing
    s.secret_key = key
    s.sign_outgoing = True
    s.allow_unsigned_callback = _allow_unsigned
    s.link_id = link_id
    s.timestamp = int(timestamp)
