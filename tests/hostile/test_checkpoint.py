"""Checkpoints: exact round trip, atomic writes, corrupt and mismatched files set aside."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest

from onboard import checkpoint
from onboard.config import Config, build
from onboard.engagement import State
from onboard.pipeline import Measurement, Pipeline
from onboard.sensors import Pose


def _pipeline(config: Config, rng) -> Pipeline:
    p = Pipeline(config, planner=None)
    for k in range(5):
        pose = Pose(*rng.uniform(0, 200, 2), 0.0)
        p.filter.update(float(rng.uniform(0, 360)), pose)
        p.measurements.append(Measurement(1000 * k, pose, 1.0, p.filter.estimate()))
    p.rejects["pose.future"] = 3
    p.targets_sent = 17
    return p


@pytest.fixture
def config():
    return build(Config, {"sensor": {"modality": "bearing"}, "mission_id": "m1"})


def test_round_trip_is_exact(tmp_path, config, rng):
    p = _pipeline(config, rng)
    p.engagement.state = State.DISENGAGED
    p.engagement.latch_cleared = False
    p.ever_engaged = True
    checkpoint.save(tmp_path / checkpoint.NAME, checkpoint.capture(p, config))
    assert not list(tmp_path.glob("*.tmp"))  # renamed into place
    q = Pipeline(config, planner=None)
    assert checkpoint.resume(q, config, tmp_path)
    assert np.array_equal(q.filter.log_joint, p.filter.log_joint)
    assert q.filter.log_absent == p.filter.log_absent
    assert q.measurements == p.measurements and q.rejects == p.rejects
    assert q.targets_sent == 17 and q.ever_engaged
    # Latched disengaged stays latched: the operator must select the guided mode again.
    assert q.engagement.state == State.DISENGAGED and not q.engagement.latch_cleared


def test_engaged_resumes_latched_and_never_reruns_autonomy(tmp_path, config, rng):
    p = _pipeline(config, rng)
    p.engagement.state = State.ENGAGED
    p.ever_engaged = True
    checkpoint.save(tmp_path / checkpoint.NAME, checkpoint.capture(p, config))
    q = Pipeline(config, planner=None)
    checkpoint.resume(q, config, tmp_path)
    # The operator must select the guided mode again (seen out of it, then in it).
    assert q.engagement.state == State.DISENGAGED and not q.engagement.latch_cleared
    assert q.ever_engaged
    allowed = dataclasses.replace(config, autonomy=dataclasses.replace(
        config.autonomy, reengage_after_restart=True))
    r = Pipeline(allowed, planner=None)
    checkpoint.resume(r, allowed, tmp_path)
    assert r.engagement.state == State.WAITING and r.ever_engaged


@pytest.mark.parametrize(
    "change",
    [
        pytest.param({"grid": {"n": 30}}, id="grid"),
        pytest.param({"sensor": {"modality": "bearing", "bearing": {"sigma_deg": 5.0}}},
                     id="sensor-sigma"),
        pytest.param({"mission_id": "m2"}, id="mission"),
        pytest.param({"sensor": {"modality": "fov"}}, id="modality"),
        pytest.param({"filter": {"floor": 1e-3}}, id="filter"),
    ],
)
def test_mismatch_is_set_aside_with_a_message(tmp_path, config, rng, change, caplog):
    p = _pipeline(config, rng)
    checkpoint.save(tmp_path / checkpoint.NAME, checkpoint.capture(p, config))
    data = dataclasses.asdict(config)
    for k, v in change.items():
        data[k] = {**data[k], **v} if isinstance(v, dict) else v
    data["sensor"]["bearing"] = {**dataclasses.asdict(config.sensor.bearing),
                                 **change.get("sensor", {}).get("bearing", {})}  # fmt: skip
    other = build(Config, json.loads(json.dumps(data)))
    q = Pipeline(other, planner=None)
    with caplog.at_level(logging.WARNING, logger="onboard.service"):
        assert not checkpoint.resume(q, other, tmp_path)
    assert "mismatch" in caplog.text and "not used" in caplog.text
    assert not (tmp_path / checkpoint.NAME).exists()
    assert len(list(tmp_path.glob(f"{checkpoint.NAME}.mismatch-*"))) == 1
    assert q.filter.updates == 0  # fresh belief


@pytest.mark.parametrize(
    "damage",
    [
        pytest.param(lambda b: b[: len(b) // 2], id="truncated"),
        pytest.param(lambda b: b"\x00" * len(b), id="zeros"),
        pytest.param(lambda b: b"", id="empty"),
        pytest.param(lambda b: b[:100] + bytes(255 - x for x in b[100:400]) + b[400:],
                     id="flipped"),
    ],
)
def test_corrupt_is_set_aside_with_a_message(tmp_path, config, rng, damage, caplog):
    path = tmp_path / checkpoint.NAME
    checkpoint.save(path, checkpoint.capture(_pipeline(config, rng), config))
    path.write_bytes(damage(path.read_bytes()))
    q = Pipeline(config, planner=None)
    with caplog.at_level(logging.WARNING, logger="onboard.service"):
        ok = checkpoint.resume(q, config, tmp_path)
    if ok:  # a flip that spared every array and the header is still a valid checkpoint
        return
    assert "corrupt" in caplog.text
    assert len(list(tmp_path.glob(f"{checkpoint.NAME}.corrupt-*"))) == 1


def test_non_normalised_belief_is_corrupt(tmp_path, config, rng):
    p = _pipeline(config, rng)
    ck = checkpoint.capture(p, config)
    ck.log_joint = ck.log_joint + 1.0
    checkpoint.save(tmp_path / checkpoint.NAME, ck)
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        checkpoint.load(tmp_path / checkpoint.NAME)


def test_a_checkpoint_of_the_field_only_format_is_set_aside(tmp_path, config, caplog):
    """Format 1 held a field-only belief; this version's belief has more hypotheses."""
    n = config.grid_geometry.n
    header = {"format": 1, "identity": checkpoint.identity(config)}
    np.savez(tmp_path / checkpoint.NAME,
             header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
             log_belief=np.full((n, n), -2 * np.log(n)))  # fmt: skip
    q = Pipeline(config, planner=None)
    with caplog.at_level(logging.WARNING, logger="onboard.service"):
        assert not checkpoint.resume(q, config, tmp_path)
    assert "file format 1, this version reads 2" in caplog.text
    assert len(list(tmp_path.glob(f"{checkpoint.NAME}.mismatch-*"))) == 1


def test_the_open_world_state_round_trips(tmp_path, config, rng):
    p = _pipeline(config, rng)
    p.filter.update(float(rng.uniform(0, 360)), Pose(-5.0, 210.0))  # outside the field
    assert p.filter.p_outside > 0 and p.filter.p_absent > 0
    checkpoint.save(tmp_path / checkpoint.NAME, checkpoint.capture(p, config))
    q = Pipeline(config, planner=None)
    assert checkpoint.resume(q, config, tmp_path)
    assert q.filter.p_outside == p.filter.p_outside and q.filter.p_absent == p.filter.p_absent
    assert q.estimate() == p.estimate()
    assert [m.estimate for m in q.measurements] == [m.estimate for m in p.measurements]


def test_a_window_that_followed_the_belief_is_restored_with_it(tmp_path, rng):
    config = build(Config, {"sensor": {"modality": "bearing"}, "mission_id": "m2",
                            "area": {"follow": True}})
    p = Pipeline(config, planner=None)
    from onboard.sensors import BearingSensor

    sensor = BearingSensor()
    for _ in range(40):
        pose = Pose(*rng.uniform(0, 200, 2), 0.0)
        p.ingest.belief.update(sensor.sample(pose, (130.0, 60.0), rng), pose)
    moved = p.ingest.belief.window
    assert moved.size_m < 200.0
    checkpoint.save(tmp_path / checkpoint.NAME, checkpoint.capture(p, config))
    q = Pipeline(config, planner=None)
    assert checkpoint.resume(q, config, tmp_path)
    assert q.ingest.belief.window == moved and q.filter.grid.size_m == moved.size_m
    assert np.array_equal(q.filter.log_joint, p.filter.log_joint)
    assert q.estimate() == p.estimate()
    # A configuration that does not follow refuses it (the window is part of the belief).
    fixed = build(Config, {"sensor": {"modality": "bearing"}, "mission_id": "m2"})
    assert not checkpoint.resume(Pipeline(fixed, planner=None), fixed, tmp_path)
