"""Progress for the ground station and the log: NAMED_VALUE_FLOAT ``EST_N``, ``EST_E``, ``R90``,
``ENTROPY`` at ``rates.feedback_hz`` and the estimate as STATUSTEXT every
``rates.statustext_period_s``, both in vehicle time."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable

from onboard.belief import Estimate
from onboard.config import Config
from onboard.mavlink import codec
from onboard.pipeline.output import Output

log = logging.getLogger("onboard.service")


class Feedback:
    def __init__(self, config: Config, out: Output):
        self.config = config
        self.out = out
        self._next_values_ms = 0
        self._next_text_ms = 0

    def tick(self, now: int, estimate: Callable[[], Estimate], readings: int,
             rejects: Counter) -> None:
        rates = self.config.rates
        if now < self._next_values_ms and now < self._next_text_ms:
            return
        e = estimate()
        if now >= self._next_values_ms:
            self._next_values_ms = now + int(1000 / rates.feedback_hz)
            for name, value in (("EST_N", e.mean_north_m), ("EST_E", e.mean_east_m),
                                ("R90", e.radius90_m), ("ENTROPY", e.entropy_nats)):  # fmt: skip
                self.out.emit(codec.encode_named_float(self.out.mav, now, name, value))
        if now >= self._next_text_ms:
            self._next_text_ms = now + int(rates.statustext_period_s * 1000)
            self.out.statustext(
                f"est N{e.mean_north_m:.0f} E{e.mean_east_m:.0f} r90 {e.radius90_m:.0f}m")
            log.info(
                "estimate north %.1f m east %.1f m, 90%% radius %.1f m, entropy %.2f nats, "
                "%d readings, rejects %s", e.mean_north_m, e.mean_east_m, e.radius90_m,
                e.entropy_nats, readings, dict(rejects) or "none",
            )  # fmt: skip
