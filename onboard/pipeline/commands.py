"""Commands to the service's own component (docs/gcs.md#commands): COMMAND_LONG or COMMAND_INT
with a ``MAV_CMD_USER_*`` id, each answered with a COMMAND_ACK.

- ``MAV_CMD_USER_1`` (31010), **start**: the search may command again. It clears a pause, and a
  disengaged service engages when the vehicle allows: the command is the operator's consent, so
  the guided mode need not be selected again.
- ``MAV_CMD_USER_2`` (31011), **pause**: the service stops commanding and does not engage until
  start; readings are still applied.
- ``MAV_CMD_USER_3`` (31012), **reset**: the belief back to its prior; param 1 = 1 for every
  channel, else the searched one.
- ``MAV_CMD_USER_4`` (31013), **channel**: search channel param 1 (its belief as learnt so far);
  the same as setting ``RDF_CHANNEL``.

Any other command addressed to the service is answered MAV_RESULT_UNSUPPORTED; a channel that is
not a whole number in [0, 2^24) is MAV_RESULT_DENIED.
"""

from __future__ import annotations

import logging
import math

from onboard.mavlink.codec import mavlink
from onboard.radio.wire import CHANNEL_LIMIT

log = logging.getLogger("onboard.service")

START = mavlink.MAV_CMD_USER_1
PAUSE = mavlink.MAV_CMD_USER_2
RESET = mavlink.MAV_CMD_USER_3
SELECT_CHANNEL = mavlink.MAV_CMD_USER_4
NAMES = {START: "start", PAUSE: "pause", RESET: "reset", SELECT_CHANNEL: "channel"}


def handle(pipeline, msg) -> int:
    """Carry out one command for ``pipeline``; returns the MAV_RESULT to acknowledge."""
    cmd = msg.command
    if cmd == START:
        pipeline.authority.start()
        pipeline.out.statustext("emitter search: start commanded")
    elif cmd == PAUSE:
        pipeline.authority.pause()
        pipeline.out.statustext("emitter search: paused by the operator")
    elif cmd == RESET:
        ingest = pipeline.ingest
        channels = list(ingest.beliefs) if msg.param1 == 1 else [ingest.selected]
        for channel in channels:
            ingest.reset(channel)
        pipeline.out.statustext(f"emitter search: belief reset ({len(channels)} channel"
                                f"{'s' if len(channels) != 1 else ''})")  # fmt: skip
    elif cmd == SELECT_CHANNEL:
        c = msg.param1
        if not (math.isfinite(c) and c == int(c) and 0 <= c < CHANNEL_LIMIT):
            return mavlink.MAV_RESULT_DENIED
        if pipeline.params.set("RDF_CHANNEL", float(c)) is not None:
            return mavlink.MAV_RESULT_DENIED
        pipeline.out.statustext(f"emitter search: channel {int(c)} searched")
    else:
        return mavlink.MAV_RESULT_UNSUPPORTED
    log.info("command %s from %d/%d", NAMES[cmd], msg.get_srcSystem(), msg.get_srcComponent())
    return mavlink.MAV_RESULT_ACCEPTED
