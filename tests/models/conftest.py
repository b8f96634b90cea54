"""Shared fixtures: dry-run checkpoints for every case, trained once per test session."""

import numpy as np
import pytest

from onboard.config import Config

CASES = [("bearing", "fisher"), ("bearing", "mutual"), ("fov", "mutual")]


def grid_np(a, element):
    """A D4 element ``(t, k)`` on the first two axes, in numpy: transpose if ``t``, then
    ``k`` quarter turns (the reference the torch transforms are checked against)."""
    t, k = element
    if t:
        a = np.swapaxes(a, 0, 1)
    return np.ascontiguousarray(np.rot90(a, k, axes=(0, 1)))


@pytest.fixture(scope="session")
def config():
    return Config()


@pytest.fixture(scope="session")
def dry_models(tmp_path_factory):
    """A folder holding all six dry-run checkpoints (tiny data, two epochs)."""
    from models.train import TrainSettings, train_case

    folder = tmp_path_factory.mktemp("dry_models")
    cfg = Config()
    for modality, metric in CASES:
        for kind in ("map", "coef"):
            train_case(cfg.grid_geometry, cfg.sensor_for(modality), metric, kind, dry_run=True,
                       out_dir=folder, settings=TrainSettings(epochs=1, threads=2),
                       progress=False)
    return folder


@pytest.fixture
def data_dir(tmp_path, monkeypatch):
    d = tmp_path / "data"
    monkeypatch.setenv("ONBOARD_DATA_DIR", str(d))
    return d
