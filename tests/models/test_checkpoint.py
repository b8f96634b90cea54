import dataclasses

import numpy as np
import pytest

from models.checkpoint import CheckpointMismatch, Inference, checkpoint_path, read_checkpoint
from onboard.geometry import Grid
from onboard.mappers import NetworkMapper
from tests.conftest import random_belief
from tests.models.conftest import CASES


@pytest.mark.parametrize("kind", ["map", "coef"])
@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_round_trip_rebuilds_the_same_network(dry_models, config, modality, metric, kind, rng):
    path = checkpoint_path(modality, metric, kind, dry_models)
    ckpt = read_checkpoint(path)  # weights_only=True
    for key in ("state_dict", "net_config", "grid", "sensor", "features", "fourier_order",
                "metric", "modality", "kind"):
        assert key in ckpt
    a = Inference.load(path, config.grid_geometry, config.sensor_for(modality), metric)
    b = Inference.load(path, config.grid_geometry, config.sensor_for(modality), metric)
    belief = random_belief(rng, config.grid.n, "peaked")
    fa = a.map if kind == "map" else a.coefficients
    fb = b.map if kind == "map" else b.coefficients
    np.testing.assert_array_equal(fa(belief), fb(belief))
    if kind == "coef":  # the default FOV sensor's maps have no odd-q coefficients
        assert ckpt["coef_q_step"] == (2 if modality == "fov" else 1)
        coef = fa(belief)
        if modality == "fov":
            K = ckpt["fourier_order"]
            assert not np.any(coef[K + 1 :: 2]) and np.any(coef[K + 2 :: 2])


def test_refuses_other_grid(dry_models, config):
    path = checkpoint_path("bearing", "fisher", "map", dry_models)
    msg = r"grid\.n: network has 28, configuration has 32"
    with pytest.raises(CheckpointMismatch, match=msg):
        Inference.load(path, Grid(size_m=200.0, n=32), config.sensor_for("bearing"))


def test_refuses_other_sensor(dry_models, config):
    path = checkpoint_path("bearing", "mutual", "coef", dry_models)
    sensor = dataclasses.replace(config.sensor_for("bearing"), sigma_deg=5.0)
    with pytest.raises(CheckpointMismatch, match=r"sensor\.sigma_deg"):
        Inference.load(path, config.grid_geometry, sensor)
    with pytest.raises(ValueError):  # CheckpointMismatch is a ValueError
        NetworkMapper(config.grid_geometry, sensor, "mutual", folder=dry_models)


def test_missing_checkpoint_names_the_file(tmp_path, config):
    with pytest.raises(FileNotFoundError, match="bearing_fisher_map.npz"):
        NetworkMapper(config.grid_geometry, config.sensor_for("bearing"), "fisher",
                      folder=tmp_path)


@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_shipped_checkpoints_match_the_default_config(config, modality, metric):
    path = checkpoint_path(modality, metric, "map")
    if not path.is_file():
        pytest.skip("no shipped checkpoint")
    mapper = NetworkMapper(config.grid_geometry, config.sensor_for(modality), metric)
    assert mapper.name == "network"


@pytest.mark.parametrize("kind", ["map", "coef"])
@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_shipped_checkpoints_were_trained_with_the_default_recipe(modality, metric, kind):
    """``onboard train`` with its defaults reproduces each shipped network's recipe: the
    settings in the checkpoint are ``default_settings`` for its case (bar the thread count, a
    command-line choice of the machine, and the initialisation seed, which draws one run of the
    recipe and is on the card; settings added since a run read as their defaults; an "auto"
    precision is whichever it resolved to on the training machine)."""
    from dataclasses import asdict

    from models.train import TrainSettings, default_settings

    path = checkpoint_path(modality, metric, kind)
    if not path.is_file():
        pytest.skip("no shipped checkpoint")
    recorded = {**asdict(TrainSettings()), **read_checkpoint(path)["meta"]["settings"]}
    want = asdict(default_settings(kind, modality, metric))

    def same(k, v):  # "auto" precisions are recorded as what they resolved to on the machine
        return want[k] == v or (want[k] == "auto" and v in ("float32", "bfloat16"))

    differ = {k: (v, want[k]) for k, v in recorded.items()
              if k not in ("threads", "init_seed") and not same(k, v)}
    assert not differ, f"{path.name}: recorded vs default {differ}"


@pytest.mark.parametrize("kind", ["map", "coef"])
@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_shipped_checkpoints_have_the_default_architecture(config, modality, metric, kind):
    """And its network config is ``default_net`` for its case (fields added since a run read
    as their defaults), so that ``onboard train`` rebuilds the shipped architecture."""
    from dataclasses import replace

    from models.nets import BeliefFeatures, CoefNetConfig, MapNetConfig
    from models.train import default_net

    path = checkpoint_path(modality, metric, kind)
    if not path.is_file():
        pytest.skip("no shipped checkpoint")
    ckpt = read_checkpoint(path)
    recorded = (MapNetConfig if kind == "map" else CoefNetConfig)(**ckpt["net_config"])
    order = config.fourier.r2_order if modality == "bearing" else config.fourier.se2_order
    want = replace(default_net(kind, modality, config.grid_geometry, order,
                               int(ckpt.get("coef_q_step", 1)), metric),
                   in_channels=BeliefFeatures(**ckpt["features"]).channels)
    assert recorded == want, f"{path.name}: recorded {recorded}, default {want}"


def test_checkpoint_without_q_step_reads_as_the_full_layout(dry_models, config, rng):
    """Checkpoints written before the even-q layout have no ``coef_q_step``: full layout."""
    ckpt = read_checkpoint(checkpoint_path("bearing", "mutual", "coef", dry_models))
    del ckpt["coef_q_step"]
    old = Inference(ckpt)
    assert old.q_step == 1
    new = Inference.load(checkpoint_path("bearing", "mutual", "coef", dry_models),
                         config.grid_geometry, config.sensor_for("bearing"), "mutual")
    belief = random_belief(rng, config.grid.n, "peaked")
    np.testing.assert_array_equal(old.coefficients(belief), new.coefficients(belief))
