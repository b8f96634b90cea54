import pytest

from onboard.config import Config, ConfigError, build, load_config


def test_defaults_and_empty_file(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("")
    assert load_config(p) == Config() == load_config(None)
    c = Config()
    assert c.grid_geometry.n == 28 and c.grid_geometry.size_m == 200.0
    assert c.sensor_for("bearing").sigma_deg == 10.0


@pytest.mark.parametrize(
    "data,message",
    [
        ({"grid": {"m": 3}}, "grid.m: unknown key"),
        ({"grid": {"n": "28"}}, "grid.n: must be an integer"),
        ({"grid": {"n": 1}}, "grid: grid n must be an integer >= 2"),
        ({"sensor": {"modality": "radar"}}, "sensor.modality: must be one of"),
        ({"sensor": {"fov": {"p_front": 1.5}}}, "sensor.fov: fov p_front must be in (0, 1)"),
        (
            {"sensor": {"bearing": {"sigma_deg": True}}},
            "sensor.bearing.sigma_deg: must be a number",
        ),
        ({"field": {"origin": {"lat_deg": 95}}}, "field.origin: origin lat_deg"),
        ({"field": []}, "field: must be a mapping"),
        ({"maps": {"symmetry": "c4"}}, "maps.symmetry: must be one of"),
    ],
)
def test_bad_values_name_the_key(data, message):
    with pytest.raises(ConfigError) as e:
        build(Config, data)
    assert message in str(e.value)


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text("grid: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "bad.yaml")


def test_sample_config_is_valid_and_equals_the_defaults():
    from pathlib import Path

    sample = Path(__file__).resolve().parents[1] / "deploy" / "onboard.sample.yaml"
    assert load_config(sample) == Config()


def test_a_field_given_by_its_centre_puts_that_point_in_the_middle():
    cfg = build(Config, {"field": {"size_m": 1500.0,
                                   "centre": {"lat_deg": 51.5, "lon_deg": -0.12, "alt_m": 20.0}}})
    north, east, down = cfg.field.origin.geodetic_to_ned(51.5, -0.12, 20.0)
    assert abs(north - 750.0) < 1e-3 and abs(east - 750.0) < 1e-3 and abs(down) < 1e-9
    with pytest.raises(ConfigError, match="size_m"):
        build(Config, {"field": {"size_m": -5.0}})


def test_bad_area_settings_name_the_section():
    with pytest.raises(ConfigError, match="area: zoom mass"):
        build(Config, {"area": {"follow": True, "mass": 1.5}})
    with pytest.raises(ConfigError, match="area.every: must be an integer"):
        build(Config, {"area": {"every": 2.5}})
    assert build(Config, {"area": {"follow": True}}).zoom().area.size_m == 200.0
    assert Config().zoom() is None


def test_the_rssi_sensor_is_configured_and_checked():
    cfg = build(Config, {"sensor": {"modality": "rssi", "rssi": {"sigma_db": 6.0,
                                                                 "p0_levels": 5}}})
    sensor = cfg.sensor_for()
    assert sensor.modality == "rssi" and sensor.sigma_db == 6.0 and len(sensor.hypotheses()) == 5
    known = build(Config, {"sensor": {"rssi": {"p0_dbm": -30}}}).sensor_for("rssi")
    assert known.hypotheses() == (known,)
    for data, message in [
        ({"sensor": {"rssi": {"sigma_db": 0}}}, "sensor.rssi: rssi sigma_db must be"),
        ({"sensor": {"rssi": {"z_min_dbm": -5.0}}}, "sensor.rssi: rssi range needs"),
        ({"sensor": {"rssi": {"p0_levels": 1.5}}}, "sensor.rssi.p0_levels: must be an integer"),
        ({"sensor": {"rssi": {"gain": 1}}}, "sensor.rssi.gain: unknown key"),
        ({"sensor": {"modality": "rssi"}, "maps": {"metric": "fisher"}}, "fisher needs"),
    ]:
        with pytest.raises(ConfigError, match=message):
            build(Config, data)


def test_noise_weights_are_checked_against_the_levels():
    cfg = build(Config, {"filter": {"noise_levels": [1, 2, 3], "noise_weights": [3, 2, 1]}})
    assert cfg.filter.noise_weights == (3, 2, 1)
    assert build(Config, {"filter": {"noise_weights": [0.5, 0.5]}}).filter.noise_weights
    for data, message in [
        ({"filter": {"noise_weights": [1, 1, 1]}}, "one weight per noise level of fov"),
        ({"filter": {"noise_levels": [1, 2], "noise_weights": [1]}}, "one weight per noise"),
        ({"filter": {"noise_weights": [1, -1]}}, "noise_weights must be"),
        ({"filter": {"noise_weights": "heavy"}}, "filter.noise_weights"),
    ]:
        with pytest.raises(ConfigError, match=message):
            build(Config, data)


def test_rssi_maps_are_exact_whatever_the_provider(caplog):
    from onboard.mappers import ExactMapper, NetworkMapper, mapper_for

    cfg = build(Config, {"sensor": {"modality": "rssi"}})
    assert cfg.maps.provider == "network"
    with caplog.at_level("INFO", logger="onboard.mappers"):
        mapper = mapper_for(cfg)
    assert isinstance(mapper, ExactMapper) and "no network is needed" in caplog.text
    assert mapper.basis.__class__.__name__ == "CosineBasis"
    with pytest.raises(ValueError, match="no map networks for the rssi sensor"):
        NetworkMapper(cfg.grid_geometry, cfg.sensor_for(), "mutual")
