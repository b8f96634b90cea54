"""What the ground station hears about the open world: P_OUT and P_ABS, no estimate while
either is high, and one WARNING when either rises past ``filter.warn_p``."""

from __future__ import annotations

from collections import Counter

from onboard.belief import Estimate
from onboard.config import Config
from onboard.mavlink.codec import mavlink
from onboard.pipeline.feedback import Feedback
from onboard.pipeline.output import Output


def estimate(p_outside=0.0, p_absent=0.0, status="located", radius=3.2) -> Estimate:
    return Estimate(120.0, 40.0, (16, 5), 117.9, 39.3, radius, 2.0, p_outside, p_absent, status)


def run(estimates) -> list:
    sent = []
    fb = Feedback(Config(), Output(1, lambda m, **kw: sent.append(m)))
    for k, e in enumerate(estimates):
        fb.tick(1000 * k, lambda e=e: e, k, Counter())  # a reading a second
    return sent


def named(sent, name):
    return [m.value for m in sent if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == name]


def warnings(sent):
    return [m.text for m in sent if m.get_type() == "STATUSTEXT"
            and m.severity == mavlink.MAV_SEVERITY_WARNING]  # fmt: skip


def test_probabilities_and_no_radius_reach_the_ground_station():
    sent = run([estimate(0.2, 0.05), estimate(0.1, 0.65, status="absent", radius=None)])
    assert named(sent, "P_OUT") == [0.2, 0.1]
    assert named(sent, "P_ABS") == [0.05, 0.65]
    assert named(sent, "R90") == [3.2, -1.0]  # no disc once no emitter is the likelier


def test_the_estimate_reaches_the_ground_station_in_degrees_to_a_centimetre():
    sent = run([estimate(), estimate()])
    ints = {m.name: m.value for m in sent if m.get_type() == "NAMED_VALUE_INT"}
    north, east, _ = Config().field.origin.geodetic_to_ned(ints["EST_LAT"] * 1e-7,
                                                          ints["EST_LON"] * 1e-7)
    assert abs(north - 120.0) < 0.02 and abs(east - 40.0) < 0.02


def test_outside_warns_once_until_it_falls_back():
    highs = [estimate(0.93, 0.0, status="outside")] * 3
    sent = run([estimate(0.1), *highs, estimate(0.2), *highs, estimate(0.4), *highs])
    # Said at the first rise, not while it stays high; again after it fell below 0.25 (at 0.2),
    # not after it dipped only to 0.4.
    assert warnings(sent) == ["emitter outside the field? p 0.93"] * 2
    # The periodic STATUSTEXT (every 10 s: ticks 0 and 10) says why there is no estimate.
    texts = [m.text for m in sent if m.get_type() == "STATUSTEXT"
             and m.severity == mavlink.MAV_SEVERITY_INFO]  # fmt: skip
    assert texts[1] == "no est: outside p0.93"
    # The estimate in latitude and longitude, back to the field's metres within a centimetre.
    word, lat, lon, r90, radius = texts[0].split()
    assert (word, r90, radius) == ("est", "r90", "3.2m") and len(texts[0]) <= 50
    north, east, _ = Config().field.origin.geodetic_to_ned(float(lat), float(lon))
    assert abs(north - 120.0) < 0.01 and abs(east - 40.0) < 0.01


def test_absent_says_there_is_no_estimate():
    sent = run([estimate(0.0, 0.97, status="absent", radius=None)])
    assert warnings(sent) == ["no emitter as modelled? p 0.97"]
    assert "no est: no emitter p0.97" in [m.text for m in sent if m.get_type() == "STATUSTEXT"]


def test_a_disc_without_a_fix_is_sent_but_not_called_an_estimate():
    """While the open hypotheses are above ``fix_p`` the disc (where the emitter is if there is
    one) reaches the ground station as R90, and the STATUSTEXT says there is no estimate yet."""
    sent = run([estimate(0.0, 0.3, status="unresolved", radius=42.0)])
    assert named(sent, "R90") == [42.0] and named(sent, "P_ABS") == [0.3]
    assert [m.text for m in sent if m.get_type() == "STATUSTEXT"] == ["no est yet N120 E40"]


def quiet_run(counts, period_ms=1000) -> list:
    """Ticks ``period_ms`` apart, with ``counts[k]`` readings applied so far at tick ``k``."""
    sent = []
    fb = Feedback(Config(), Output(1, lambda m, **kw: sent.append(m)))
    for k, n in enumerate(counts):
        fb.tick(period_ms * k, estimate, n, Counter())
    return sent


def infos(sent):
    return [m.text for m in sent if m.get_type() == "STATUSTEXT"
            and m.severity == mavlink.MAV_SEVERITY_INFO]  # fmt: skip


def test_a_radio_that_goes_quiet_is_a_warning_and_its_return_is_said():
    # Readings for 5 s, then none for 25 s (the WARNING at 10 s of silence, once), then again.
    counts = [*range(5), *[4] * 25, 5, 6, *[6] * 9, 7]
    sent = quiet_run(counts)
    assert warnings(sent) == ["no radio readings for 10 s"]
    assert "radio readings again after 26 s" in infos(sent)
    # Nine seconds of quiet (ticks 31 to 40) is no warning; ten after the last reading is.
    assert warnings(quiet_run([*counts, *[7] * 10])) == ["no radio readings for 10 s"] * 2


def test_a_radio_that_never_starts_is_a_warning_and_quiet_under_the_limit_is_none():
    assert warnings(quiet_run([0] * 10)) == []  # 9 s of vehicle time: not yet
    sent = quiet_run([0] * 40)
    assert warnings(sent) == ["no radio readings for 10 s"]  # once, not every tick
    # Ticks at 10 Hz count vehicle time, not ticks.
    assert warnings(quiet_run([0] * 99, period_ms=100)) == []
    assert warnings(quiet_run([0] * 101, period_ms=100)) == ["no radio readings for 10 s"]


def test_the_searched_channel_going_quiet_is_a_warning_while_another_talks():
    sent = []
    fb = Feedback(Config(), Output(1, lambda m, **kw: sent.append(m)))
    for k in range(30):  # 433920 searched: quiet after 5 s; 434100 talks throughout
        counts = {433920: min(k, 5), 434100: k}
        fb.tick(1000 * k, estimate, sum(counts.values()), Counter(), None, (433920, counts))
    assert warnings(sent) == ["no radio readings for 10 s"]
    # Searching the other channel instead: it has news at once.
    fb.tick(30_000, estimate, 40, Counter(), None, (434100, {433920: 5, 434100: 35}))
    assert "radio readings again after 25 s" in infos(sent)


def test_a_radio_that_starts_late_on_a_channel_of_its_own_is_said_to_have_started():
    """The first channel heard becomes the searched one (``radio.channel`` -1)."""
    sent = []
    fb = Feedback(Config(), Output(1, lambda m, **kw: sent.append(m)))
    for k in range(15):
        fb.tick(1000 * k, estimate, 0, Counter(), None, (0, {}))
    fb.tick(15_000, estimate, 1, Counter(), None, (433920, {433920: 1}))
    assert warnings(sent) == ["no radio readings for 10 s"]
    assert "radio readings again after 15 s" in infos(sent)


def test_the_vehicle_clock_starting_again_starts_the_wait_again():
    """A reboot 5 s into a quiet radio: the wait counts from the new clock's first tick."""
    sent = []
    fb = Feedback(Config(), Output(1, lambda m, **kw: sent.append(m)))
    for t_ms in range(100_000, 105_001, 1000):
        fb.tick(t_ms, estimate, 0, Counter())
    fb.clock_reset()
    for t_ms in range(0, 9001, 1000):
        fb.tick(t_ms, estimate, 0, Counter())
    assert warnings(sent) == []  # 5 s and then 9 s: neither is 10
    fb.tick(10_000, estimate, 0, Counter())
    assert warnings(sent) == ["no radio readings for 10 s"]
