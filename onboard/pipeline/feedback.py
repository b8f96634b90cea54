"""Progress for the ground station and the log: NAMED_VALUE_FLOAT ``EST_N``, ``EST_E``, ``R90``
(the 90 % disc of the emitter if there is one; -1 once no emitter is the likelier),
``ENTROPY``, ``P_OUT`` and ``P_ABS``, and NAMED_VALUE_INT
``EST_LAT``, ``EST_LON`` (the mean in 1e-7 degrees) at ``rates.feedback_hz``, and
the estimate (or why there is none) as STATUSTEXT every ``rates.statustext_period_s``, both in
vehicle time. When ``p_outside`` or ``p_absent`` rises past ``filter.warn_p`` a WARNING
STATUSTEXT says so at once; it is said again only after the probability has fallen below half
of that.

When no reading of the searched channel has been applied to its belief for
``rates.radio_silence_s`` of vehicle time (a radio that stopped, never started, or whose
readings are all refused), a WARNING STATUSTEXT says so once, and an INFO one when readings
come again: without them the search flies on but learns nothing.

With readings on more than one channel, or on a channel other than 0, NAMED_VALUE_INT
``CHANNEL`` says which one is searched (the values above are its), and every other channel's
estimate follows the searched one's STATUSTEXT as ``ch<channel> <estimate>``."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Mapping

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
        self._warned: set[str] = set()
        # The readings watch: by channel, the count last seen and the vehicle time it changed.
        self._counts: dict[int, int] = {}
        self._news_ms: dict[int, int] = {}
        self._started = False
        self._start_ms = 0
        self._silent: int | None = None  # the WARNING said: since when the search has had none

    def tick(self, now: int, estimate: Callable[[], Estimate], readings: int,
             rejects: Counter, channels: Callable[[], tuple[int, dict]] | None = None,
             searched: tuple[int, Mapping[int, int]] | None = None) -> None:
        """``readings``: applied so far, all channels; ``channels()``: the channel searched
        and, by every other channel with readings, the function that gives its estimate;
        ``searched``: the channel searched and the readings applied so far by channel (None:
        one channel, 0, with ``readings``)."""
        rates = self.config.rates
        selected, counts = (0, {0: readings}) if searched is None else searched
        self._watch_readings(now, selected, counts, rejects)
        if now < self._next_values_ms and now < self._next_text_ms:
            return
        e = estimate()
        if now >= self._next_values_ms:
            self._next_values_ms = now + int(1000 / rates.feedback_hz)
            radius = -1.0 if e.radius90_m is None else e.radius90_m
            for name, value in (("EST_N", e.mean_north_m), ("EST_E", e.mean_east_m),
                                ("R90", radius), ("ENTROPY", e.entropy_nats),
                                ("P_OUT", e.p_outside), ("P_ABS", e.p_absent)):  # fmt: skip
                self.out.emit(codec.encode_named_float(self.out.mav, now, name, value))
            # The mean in 1e-7 degrees (about a centimetre), where a float would round to metres.
            lat, lon = e.lat_lon(self.config.field.origin)
            for name, value in (("EST_LAT", lat), ("EST_LON", lon)):
                self.out.emit(codec.encode_named_int(self.out.mav, now, name, round(value * 1e7)))
            selected, others = self._channels(channels)
            if others or selected:
                self.out.emit(codec.encode_named_int(self.out.mav, now, "CHANNEL", selected))
            self._warn(e)
        if now >= self._next_text_ms:
            self._next_text_ms = now + int(rates.statustext_period_s * 1000)
            origin = self.config.field.origin
            self.out.statustext(e.short(origin))
            _, others = self._channels(channels)
            for channel, other_estimate in others.items():
                other = other_estimate()
                self.out.statustext(f"ch{channel} {other.short(origin)}")
                log.info("channel %d: %s", channel, other.describe(origin))
            log.info("estimate %s, entropy %.2f nats, %d readings, rejects %s", e.describe(origin),
                     e.entropy_nats, readings, dict(rejects) or "none")  # fmt: skip

    def clock_reset(self) -> None:
        """The vehicle clock started again: the readings watch counts from the next tick."""
        self._started = False

    def _watch_readings(self, now: int, selected: int, counts: Mapping[int, int],
                        rejects: Counter) -> None:
        """A WARNING once the searched channel has had no reading for
        ``rates.radio_silence_s`` (counted from the first tick if it never had one), an INFO
        when the search has readings again. ``counts``: readings applied so far, by channel."""
        if not self._started:
            self._started, self._start_ms, self._news_ms, self._silent = True, now, {}, None
        for channel, n in counts.items():
            if n != self._counts.get(channel, 0):
                self._counts[channel], self._news_ms[channel] = n, now
        since = self._news_ms.get(selected, self._start_ms)  # the searched channel's last news
        if since == now and now != self._start_ms:
            if self._silent is not None:
                gap_s = max(now - self._silent, 0) / 1000.0
                self.out.statustext(f"radio readings again after {gap_s:.0f} s")
                log.info("radio readings again after %.1f s", gap_s)
            self._silent = None
            return
        quiet_s = self.config.rates.radio_silence_s
        if self._silent is None and now - since >= quiet_s * 1000:
            self._silent = since
            self.out.statustext(f"no radio readings for {quiet_s:.0f} s",
                                codec.mavlink.MAV_SEVERITY_WARNING)
            log.warning("no reading applied on channel %d for %.1f s (%d so far; rejects %s)",
                        selected, quiet_s, counts.get(selected, 0), dict(rejects) or "none")

    @staticmethod
    def _channels(channels) -> tuple[int, dict]:
        return (0, {}) if channels is None else channels()

    def _warn(self, e: Estimate) -> None:
        level = self.config.filter.warn_p
        for what, p, text in (("outside", e.p_outside, "emitter outside the field?"),
                              ("absent", e.p_absent, "no emitter as modelled?")):  # fmt: skip
            if p >= level and what not in self._warned:
                self._warned.add(what)
                self.out.statustext(f"{text} p {p:.2f}", codec.mavlink.MAV_SEVERITY_WARNING)
                log.warning("%s (p %.2f): %s", text, p, e.describe(self.config.field.origin))
            elif p < level / 2:
                self._warned.discard(what)
