import pytest

from po4ao.config import ConfigError, list_presets, load_config, parse_override


def test_presets_load():
    names = list_presets()
    assert {"tiny", "small", "lab", "vlt", "elt"} <= set(names)
    for name in names:
        assert load_config(name).preset == name


def test_vlt_has_table1_values():
    c = load_config("vlt")
    assert (c.telescope.diameter_m, c.telescope.obstruction_ratio) == (8.0, 0.14)
    assert (c.wfs.subapertures, c.wfs.modulation_lambda_over_d, c.wfs.wavelength_m) == (41, 0.0, 0.85e-6)
    assert c.wfs.photons_per_frame_0mag == 1.25e8
    assert c.dm.actuators_across == 41 and c.dm.coupling == 0.3
    assert c.science.wavelength_m == 1.65e-6 and c.loop.frame_rate_hz == 1000
    a = c.atmosphere
    assert a.r0_m == 0.16 and a.L0_m == 30
    assert a.heights_m == (0, 4000, 10000) and a.cn2_fractions == (0.5, 0.35, 0.15)
    assert a.wind_speeds_mps == (10, 26, 35) and a.wind_directions_deg == (0, 45, 180)
    p = c.po4ao
    assert (p.planning_horizon, p.history_obs, p.history_act, p.ensemble_size) == (4, 15, 15, 5)
    assert (p.dynamics_iterations, p.policy_iterations, p.batch_size, p.episode_frames) == (15, 10, 32, 500)
    e = load_config("elt")
    assert (e.telescope.diameter_m, e.telescope.obstruction_ratio, e.wfs.subapertures) == (40.0, 0.30, 121)
    assert e.wfs.modulation_lambda_over_d == 2.0 and e.wfs.photons_per_frame_0mag == 2.7e9
    lab = load_config("lab")
    assert lab.po4ao.history_obs == 10 and lab.wfs.modulation_lambda_over_d == 3.0
    assert lab.science.coronagraph == "lyot" and lab.science.lyot_mask_radius_lambda_over_d == 2.5
    assert lab.atmosphere.injection == "dm" and load_config("vlt").atmosphere.injection == "pupil"


def test_overrides_and_file(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("wfs: {magnitude: 9}\nloop: {delay_frames: 3}\n")
    c = load_config("tiny", f, ["loop.gain=0.3", "atmosphere.wind_speeds_mps=[5, 6]"])
    assert c.wfs.magnitude == 9 and c.loop.delay_frames == 3 and c.loop.gain == 0.3
    assert c.atmosphere.wind_speeds_mps == (5.0, 6.0)
    assert parse_override("a.b=1e6") == {"a": {"b": "1e6"}}  # coerced to float by the schema


@pytest.mark.parametrize("overrides, field", [
    (["atmosphere.r0_m=-0.1"], "atmosphere.r0_m"),
    (["loop.delay_frames=0"], "loop.delay_frames"),
    (["dm.actuators_across=5"], "dm.actuators_across"),
    (["wfs.kind=shack"], "wfs.kind"),
    (["atmosphere.injection=tweeter"], "atmosphere.injection"),
    (["supervisor.restore_frames=-1"], "supervisor.restore_frames"),
    (["loop.bootstrap=modulate"], "loop.bootstrap"),
    (["loop.bootstrap=modulated", "wfs.kind=ideal"], "loop.bootstrap"),
    (["loop.bootstrap=modulated", "wfs.field_stop_lambda_over_d=3"], "loop.bootstrap_modulation_lambda_over_d"),
    (["loop.bootstrap_frames=0"], "loop.bootstrap_frames"),
    (["loop.bootstrap_gain=0"], "loop.bootstrap_gain"),
    (["supervisor.recapture_frames=50", "wfs.kind=ideal"], "supervisor.recapture_frames"),
    (["supervisor.recapture_frames=2"], "supervisor.recapture_frames"),
    (["supervisor.lost_ratio=1"], "supervisor.lost_ratio"),
    (["supervisor.lost_frames=0"], "supervisor.lost_frames"),
    (["loop.nonsense=1"], "loop.nonsense"),
    (["loop.gain=abc"], "loop.gain"),
    (["atmosphere.cn2_fractions=[0.5, 0.2]"], "atmosphere.cn2_fractions"),
])
def test_bad_values_name_the_field(overrides, field):
    with pytest.raises(ConfigError) as exc:
        load_config("tiny", overrides=overrides)
    assert str(exc.value).startswith(field)


def test_bad_preset_and_files(tmp_path):
    with pytest.raises(ConfigError, match="unknown preset"):
        load_config("nope")
    with pytest.raises(ConfigError, match="does not exist"):
        load_config("tiny", tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("wfs: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config("tiny", bad)
