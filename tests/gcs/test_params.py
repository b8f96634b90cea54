"""The parameter protocol and the commands on the service's component, through the pipeline
with real MAVLink messages (no sockets)."""

import os

import pytest

os.environ["MAVLINK20"] = "1"

from onboard.config import Config, build  # noqa: E402
from onboard.engagement import Engagement, State  # noqa: E402
from onboard.mavlink.codec import mavlink  # noqa: E402
from onboard.pipeline import Pipeline  # noqa: E402
from onboard.pipeline.params import PARAMS, apply_saved, load_saved, save  # noqa: E402
from onboard.sensors import Pose  # noqa: E402

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def real(msg):
    return mavlink.MAVLink(None).parse_char(bytearray(msg.pack(GCS)))


class Station:
    """A pipeline and what it sent."""

    def __init__(self, config: Config | None = None):
        self.sent = []
        self.p = Pipeline(config or build(Config, {"sensor": {"modality": "bearing"}}),
                          planner=None, send=lambda m, **kw: self.sent.append(m))

    def ask(self, msg) -> list:
        self.sent.clear()
        self.p.on_mavlink(real(msg), 1000.0)
        return list(self.sent)

    def values(self, msgs) -> dict[str, float]:
        return {m.param_id: m.param_value for m in msgs if m.get_type() == "PARAM_VALUE"}

    def texts(self, msgs) -> list[str]:
        return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]

    def set(self, name: str, value: float) -> list:
        return self.ask(GCS.param_set_encode(1, 191, name.encode(), value,
                                             mavlink.MAV_PARAM_TYPE_REAL32))


def test_the_list_names_every_parameter_with_its_index_and_count():
    s = Station()
    for target in (191, mavlink.MAV_COMP_ID_ALL):
        got = [m for m in s.ask(GCS.param_request_list_encode(1, target))]
        assert [m.param_index for m in got] == list(range(len(PARAMS)))
        assert {m.param_count for m in got} == {len(PARAMS)}
        assert all(len(m.param_id) <= 16 and m.param_type == mavlink.MAV_PARAM_TYPE_REAL32
                   for m in got)
    values = s.values(got)
    assert values["RDF_MODALITY"] == 0 and values["RDF_BRG_SIGMA"] == 10.0
    assert values["RDF_CHANNEL"] == -1 and values["RDF_ALT_M"] == 30.0
    assert not s.ask(GCS.param_request_list_encode(1, 1))  # the autopilot's, not ours


def test_read_by_name_and_by_index():
    s = Station()
    (m,) = s.ask(GCS.param_request_read_encode(1, 191, b"RDF_FENCE_M", -1))
    assert (m.param_id, m.param_value) == ("RDF_FENCE_M", 5.0)
    (m,) = s.ask(GCS.param_request_read_encode(1, 191, b"", 1))
    assert m.param_id == PARAMS[1].name
    assert not s.ask(GCS.param_request_read_encode(1, 191, b"NO_SUCH", -1))


def test_a_live_setting_applies_to_every_part_at_once():
    s = Station()
    (value,) = [m for m in s.set("RDF_TEXT_S", 3.0) if m.get_type() == "PARAM_VALUE"]
    assert value.param_value == 3.0
    for part in (s.p, s.p.feedback, s.p.authority, s.p.commander, s.p.ingest):
        assert part.config.rates.statustext_period_s == 3.0
    s.set("RDF_CHANNEL", 434100)
    assert s.p.ingest.selected == 434100
    s.set("RDF_AUTO_ARM", 1.0)
    assert s.p.commander.config.autonomy.arm is True
    s.set("RDF_AUTO_ARM", 0.0)
    assert s.p.commander.config.autonomy.arm is False
    s.set("RDF_CHANNEL", -1)
    assert s.p.config.radio.channel is None


@pytest.mark.parametrize("name,value,reason", [
    ("RDF_BRG_SIGMA", 0.0, "out of range"),
    ("RDF_MODALITY", 1.5, "whole number"),
    ("RDF_AUTO_ARM", 2.0, "out of range"),
    ("RDF_ALT_M", 100.0, "altitude"),  # above RDF_ALT_MAX_M (60): the whole config is checked
    ("RDF_TEXT_S", float("nan"), "finite"),
])  # fmt: skip
def test_a_bad_value_is_refused_and_the_old_one_reported(name, value, reason):
    s = Station()
    before = s.values(s.ask(GCS.param_request_read_encode(1, 191, name.encode(), -1)))[name]
    sent = s.set(name, value)
    assert s.values(sent)[name] == before
    assert any(reason in t for t in s.texts(sent)), s.texts(sent)


def test_what_moves_the_vehicle_waits_until_not_engaged():
    s = Station()
    s.p.engagement = Engagement(State.ENGAGED)
    sent = s.set("RDF_ALT_M", 40.0)
    assert s.values(sent)["RDF_ALT_M"] == 30.0 and s.p.config.safety.altitude_m == 30.0
    assert any("not while engaged" in t for t in s.texts(sent))
    s.set("RDF_TEXT_S", 5.0)  # a rate is fine
    assert s.p.config.rates.statustext_period_s == 5.0
    s.p.engagement = Engagement(State.READY)
    s.set("RDF_ALT_M", 40.0)
    assert s.p.commander.config.safety.altitude_m == 40.0


def test_the_sensor_model_applies_at_the_next_start(tmp_path):
    s = Station()
    persisted = {}
    s.p.params.persist = persisted.update
    sent = s.set("RDF_BRG_SIGMA", 15.0)
    assert s.values(sent)["RDF_BRG_SIGMA"] == 15.0  # reported as set
    assert s.p.config.sensor.bearing.sigma_deg == 10.0  # still flying the old model
    assert any("next start" in t for t in s.texts(sent))
    s.set("RDF_TEXT_S", 4.0)  # a live change does not carry the pending one in
    assert s.p.config.sensor.bearing.sigma_deg == 10.0
    assert persisted == {"sensor.bearing.sigma_deg": 15.0, "rates.statustext_period_s": 4.0}
    save(tmp_path, persisted)
    config, skipped = apply_saved(s.p.config, load_saved(tmp_path))
    assert not skipped and config.sensor.bearing.sigma_deg == 15.0
    assert config.rates.statustext_period_s == 4.0


def test_saved_values_that_no_longer_fit_are_skipped_and_named(tmp_path):
    (tmp_path / "params.yaml").write_text("safety.altitude_m: 1000\nnot.a.key: 1\n")
    config, skipped = apply_saved(Config(), load_saved(tmp_path))
    assert config.safety.altitude_m == 30.0 and len(skipped) == 2
    (tmp_path / "params.yaml").write_text(": : not yaml [")
    assert load_saved(tmp_path) == {}


def command(s: Station, cmd: int, p1: float = 0.0, target: int = 191):
    sent = s.ask(GCS.command_long_encode(1, target, cmd, 0, p1, 0, 0, 0, 0, 0, 0))
    acks = [m for m in sent if m.get_type() == "COMMAND_ACK"]
    return (acks[0].command, acks[0].result) if acks else None, sent


def test_every_command_is_acknowledged():
    s = Station()
    assert command(s, 31011)[0] == (31011, mavlink.MAV_RESULT_ACCEPTED)  # pause
    assert s.p.authority.paused
    assert "paused by the operator" in s.p.authority.conditions(1000.0).blockers()
    s.p.engagement = Engagement(State.DISENGAGED)
    assert command(s, 31010)[0] == (31010, mavlink.MAV_RESULT_ACCEPTED)  # start
    assert not s.p.authority.paused and s.p.engagement.latch_cleared
    s.p.ingest.belief.update(10.0, Pose(10.0, 10.0, 0.0))
    assert command(s, 31012)[0] == (31012, mavlink.MAV_RESULT_ACCEPTED)  # reset
    assert s.p.filter.updates == 0
    assert command(s, 31013, 433920)[0] == (31013, mavlink.MAV_RESULT_ACCEPTED)
    assert s.p.ingest.selected == 433920 and s.p.params.values["RDF_CHANNEL"] == 433920
    assert command(s, 31013, 1.5)[0] == (31013, mavlink.MAV_RESULT_DENIED)
    assert command(s, 31013, -3)[0] == (31013, mavlink.MAV_RESULT_DENIED)
    assert command(s, mavlink.MAV_CMD_DO_SET_MODE)[0] == (mavlink.MAV_CMD_DO_SET_MODE,
                                                          mavlink.MAV_RESULT_UNSUPPORTED)
    assert command(s, 31010, target=1)[0] is None  # the autopilot's, not ours


def test_another_component_id_answers_as_itself():
    s = Station(build(Config, {"mavlink": {"component_id": 194}}))
    assert command(s, 31011, target=191)[0] is None
    assert command(s, 31011, target=194)[0] == (31011, mavlink.MAV_RESULT_ACCEPTED)
    first = s.ask(GCS.param_request_list_encode(1, 194))[0]
    packed = mavlink.MAVLink(None).parse_char(bytearray(first.pack(s.p.out.mav)))
    assert packed.get_srcComponent() == 194


@pytest.mark.parametrize("param", PARAMS, ids=lambda p: p.name)
def test_every_parameter_takes_back_its_own_value(param):
    s = Station()
    value = s.p.params.values[param.name]
    assert s.p.params.set(param.name, value) is None
    assert s.p.params.values[param.name] == value
    if param.choices:  # and every one of its choices
        for i in range(len(param.choices)):
            assert s.p.params.set(param.name, float(i)) is None


def test_the_docs_and_the_qgc_actions_file_name_what_the_service_answers():
    import json
    from pathlib import Path

    from onboard.pipeline import commands

    root = Path(__file__).resolve().parents[2]
    doc = (root / "docs" / "gcs.md").read_text()
    for p in PARAMS:
        assert f"| `{p.name}` | `{p.key}` |" in doc, p.name
    actions = json.loads((root / "deploy" / "qgc-actions.json").read_text())
    assert actions["fileType"] == "MavlinkActions" and actions["version"] == 1
    assert [a["mavCmd"] for a in actions["actions"]] == [
        commands.START, commands.PAUSE, commands.RESET, commands.SELECT_CHANNEL]
    assert all(a["compId"] == 191 and a["label"] and a["description"]
               for a in actions["actions"])
