import json

import numpy as np
import pytest

from onboard.cli import main


def test_dry_run_training_end_to_end(tmp_path, data_dir):
    out = tmp_path / "m"
    rc = main(["train", "--modality", "bearing", "--metric", "fisher", "--dry-run",
               "--out", str(out), "--no-progress"])
    assert rc == 0
    for kind in ("map", "coef"):
        assert (out / f"bearing_fisher_{kind}.pt").is_file()
        card = (out / f"bearing_fisher_{kind}.md").read_text()
        assert "seed 0" in card and "Validation" in card
    assert not data_dir.exists()  # dry runs do not fill the cache


def test_train_architecture_flags_reach_the_checkpoint(tmp_path, data_dir):
    """``--gate`` and ``--residual-linear`` change the network that is trained and saved
    (bearing MI coefficients have neither by default)."""
    from models.checkpoint import Inference, read_checkpoint

    out = tmp_path / "m"
    rc = main(["train", "--modality", "bearing", "--metric", "mutual", "--kind", "coef",
               "--dry-run", "--gate", "--residual-linear", "--out", str(out), "--no-progress"])
    assert rc == 0
    ckpt = read_checkpoint(out / "bearing_mutual_coef.pt")
    assert ckpt["net_config"]["gate"] and ckpt["net_config"]["in_channels"] == 4
    assert ckpt["features"] == {"log_clip": 20.0, "log_scale": 10.0, "residual": True,
                                "residual_linear": True}
    assert "residual_linear" in (out / "bearing_mutual_coef.md").read_text()
    coef = Inference(ckpt).coefficients(np.full((28, 28), 1.0 / 784))
    assert coef.shape == (6, 6) and np.isfinite(coef).all()


def test_train_refuses_fisher_for_fov(tmp_path):
    rc = main(["train", "--modality", "fov", "--metric", "fisher", "--dry-run",
               "--out", str(tmp_path)])
    assert rc == 2


def test_evaluate_json_shape(dry_models, data_dir, capsys, tmp_path):
    rc = main(["evaluate", "--simulations", "1", "--steps", "2", "--json", "--workers", "1",
               "--models", str(dry_models), "--report", str(tmp_path / "rep")])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert [(c["modality"], c["metric"]) for c in out["cases"]] == [
        ("bearing", "fisher"), ("bearing", "mutual"), ("fov", "mutual")]
    for c in out["cases"]:
        assert set(c) == {"modality", "metric", "kl_map", "kl_coef", "kl_truncation", "time_ms",
                          "kl_coef_projected", "symmetrised", "by_peak"}
        for figures in (c, c["symmetrised"]):  # the two groups average back to the whole
            part, f = figures["by_peak"], figures["by_peak"]["fraction_concentrated"]
            for name in ("kl_map", "kl_coef"):
                peaked, rest = part[f"{name}_concentrated"], part[f"{name}_rest"]
                whole = f * (peaked or 0.0) + (1.0 - f) * (rest or 0.0)
                assert whole == pytest.approx(figures[name], rel=1e-9, abs=1e-15)
        assert set(c["time_ms"]) == {"map_exact", "map_network", "coef_exact", "coef_network"}
        assert all(v >= 0 for v in (c["kl_map"], c["kl_coef"], c["kl_truncation"],
                                    c["kl_coef_projected"]))
        sym = c["symmetrised"]
        assert set(sym) == {"kl_map", "kl_coef", "kl_coef_projected", "time_ms", "by_peak"}
        assert set(sym["time_ms"]) == {"map_network", "coef_network"}
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "0.069" in report  # the paper's figure beside ours
    assert "| fov | mutual | d4 |" in report
    assert "concentrated on one cell" in report
    assert (tmp_path / "rep" / "figure_fov_mutual.png").is_file()


@pytest.mark.parametrize("controller", ["random", "lawnmower"])
def test_evaluate_other_controllers(dry_models, data_dir, capsys, controller):
    rc = main(["evaluate", "--simulations", "1", "--steps", "1", "--json", "--workers", "1",
               "--models", str(dry_models), "--controller", controller])
    assert rc == 0
    assert len(json.loads(capsys.readouterr().out)["cases"]) == 3


@pytest.mark.parametrize(("modality", "metric"), [("bearing", "mutual"), ("fov", "mutual")])
def test_map_command_with_network(dry_models, monkeypatch, tmp_path, modality, metric):
    import onboard.inference.network

    monkeypatch.setattr(onboard.inference.network, "NETWORKS_DIR", dry_models)
    out, coef = tmp_path / "map.npy", tmp_path / "coef.npy"
    rc = main(["map", "--modality", modality, "--metric", metric, "--method", "network",
               "--out", str(out), "--coefficients-out", str(coef)])
    assert rc == 0
    phi = np.load(out)
    assert phi.shape == ((28, 28) if modality == "bearing" else (28, 28, 36))
    assert phi.sum() == pytest.approx(1.0)
    c = np.load(coef)
    assert c.shape == ((6, 6) if modality == "bearing" else (35, 35, 17))


def test_map_command_symmetry_option(dry_models, monkeypatch, tmp_path, config):
    import onboard.inference.network
    from models.checkpoint import Inference, checkpoint_path
    from onboard.examples import example_belief

    monkeypatch.setattr(onboard.inference.network, "NETWORKS_DIR", dry_models)
    path = checkpoint_path("bearing", "mutual", "map", dry_models)
    belief = example_belief(config.grid_geometry)
    for symmetry in ("d4", "none"):
        out = tmp_path / f"{symmetry}.npy"
        rc = main(["map", "--modality", "bearing", "--metric", "mutual", "--method", "network",
                   "--symmetry", symmetry, "--out", str(out)])
        assert rc == 0
        want = Inference.load(path, config.grid_geometry, config.sensor_for("bearing"),
                              "mutual", symmetry=symmetry, runtime="onnx").map(belief)
        # The shipped package runs the checkpoint's graph: equal to float32 rounding.
        np.testing.assert_allclose(np.load(out), want, rtol=2e-5, atol=1e-12)
    assert not np.array_equal(np.load(tmp_path / "d4.npy"), np.load(tmp_path / "none.npy"))


def test_map_command_network_missing_checkpoint(monkeypatch, tmp_path, capsys):
    import onboard.inference.network

    monkeypatch.setattr(onboard.inference.network, "NETWORKS_DIR", tmp_path)
    rc = main(["map", "--modality", "bearing", "--metric", "fisher", "--method", "network",
               "--out", str(tmp_path / "m.npy")])
    assert rc == 2
    assert "does not exist" in capsys.readouterr().err


def test_network_bench_stage_names():
    from onboard.config import Config
    from onboard.inference.bench_stages import network_stages

    names = set(network_stages(Config()))
    assert names == {f"{k}.{m}.{x}.network{d4}" for k in ("map", "coef") for d4 in ("", ".d4")
                     for m, x in [("bearing", "fisher"), ("bearing", "mutual"), ("fov", "mutual")]}
