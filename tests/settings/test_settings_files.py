"""Parameter and calibration files: unknown sections and keys are refused with the closest valid
key, and dotted overrides ("body.mass_kg") are checked exactly like the file's own values."""

import numpy as np
import pytest

from mr_hil.cli.plant_emulator import main as plant_main
from mr_hil.controller.config import DEFAULT_CALIBRATION, CalibrationError, load_calibration
from mr_hil.plant.params import DEFAULT_PARAMETERS, ParameterError, load_parameters

PARAMS = DEFAULT_PARAMETERS.read_text()
CAL = DEFAULT_CALIBRATION.read_text()


def edited(tmp_path, text, old, new, name="f.toml"):
    assert old in text
    path = tmp_path / name
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.parametrize("old, new, message", [
    ("mass_kg = 1100.0", "mas_kg = 1100.0", "[body] mas_kg: unknown key; did you mean [body] mass_kg?"),
    ("[geometry]\n", "[geometry]\nmass_kg = 900.0\n", "[geometry] mass_kg: unknown key; did you mean [body] mass_kg?"),
    ("[lugre]", "[lugr]", "[lugr]: unknown section; did you mean [lugre]?"),
    ("[vehicle]", "[chassis]", "[chassis]: unknown section; allowed: [body], [geometry], [corners], [lugre], [vehicle], [tyre]"),
    ("[body]", "wheel_mass_kg = 30.0\n[body]", "wheel_mass_kg: unknown key outside any section; did you mean "
                                               "[corners] wheel_mass_kg?"),
])
def test_unknown_parameter_keys_are_refused_with_the_closest(tmp_path, old, new, message):
    path = edited(tmp_path, PARAMS, old, new)
    with pytest.raises(ParameterError) as err:
        load_parameters(path)
    assert str(err.value) == f"{path}: {message}"


def test_unknown_parameter_key_on_the_command_line_is_a_usage_error(tmp_path, capsys):
    path = edited(tmp_path, PARAMS, "speed_kmh = 10.0", "speed_kph = 50.0")
    with pytest.raises(SystemExit) as exc:
        plant_main(["--road", "bump1", "--params", str(path), "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    assert f"{path}: [vehicle] speed_kph: unknown key; did you mean [vehicle] speed_kmh?" in capsys.readouterr().err


@pytest.mark.parametrize("old, new, message", [
    ("kf_v = 20.0", "kf = 20.0", "[fuzzy] kf: unknown key; did you mean [fuzzy] kf_v?"),
    ("[skyhook]                    #", "[sky_hook]                    #", "[sky_hook]: unknown section; did you mean "
                                                                         "[skyhook]?"),
    ("c_sky_n_s_per_m = 3000.0", "c_ground_n_s_per_m = 3000.0",
     "[skyhook] c_ground_n_s_per_m: unknown key; did you mean [groundhook] c_ground_n_s_per_m?"),
])
def test_unknown_calibration_keys_are_refused_with_the_closest(tmp_path, old, new, message):
    path = edited(tmp_path, CAL, old, new)
    with pytest.raises(CalibrationError) as err:
        load_calibration(path)
    assert str(err.value) == f"{path}: {message}"


def test_parameter_overrides_change_the_car():
    base = load_parameters()
    p = load_parameters(overrides={"body.mass_kg": 1300.0, "corners.wheel_mass_kg": [30, 30, 30, 31],
                                   "vehicle.speed_kmh": 20})
    assert p.body_mass_kg == 1300.0 and p.speed_kmh == 20.0
    np.testing.assert_array_equal(p.wheel_mass_kg, [30.0, 30.0, 30.0, 31.0])
    assert (p.pitch_inertia_kg_m2, p.lugre) == (base.pitch_inertia_kg_m2, base.lugre)
    assert "overrides" in p.source and base.body_mass_kg == 1100.0


@pytest.mark.parametrize("overrides, message", [
    ({"body.mas_kg": 1300.0}, "parameter override 'body.mas_kg': unknown key; did you mean 'body.mass_kg'?"),
    ({"mass_kg": 1300.0}, "parameter override 'mass_kg': unknown key; did you mean 'body.mass_kg'?"),
    ({"geometry.mass_kg": 1.0}, "parameter override 'geometry.mass_kg': unknown key; did you mean 'body.mass_kg'?"),
    ({"body.mass_kg": -1.0}, "parameter override 'body.mass_kg' = -1.0 must be positive"),
    ({"lugre.sigma_a_n_per_m": float("nan")}, "parameter override 'lugre.sigma_a_n_per_m' = nan is not finite"),
    ({"body.mass_kg": "heavy"}, "parameter override 'body.mass_kg' = 'heavy' is not a number"),
    ({"corners.wheel_mass_kg": 30.0}, "parameter override 'corners.wheel_mass_kg' must be a list of 4 numbers "
                                      "(FL, FR, RL, RR)"),
    ({"corners.wheel_mass_kg": [30, 30, 0, 30]}, "parameter override 'corners.wheel_mass_kg'[2] = 0 must be positive"),
])
def test_parameter_overrides_are_checked_like_the_file(overrides, message):
    with pytest.raises(ParameterError) as err:
        load_parameters(overrides=overrides)
    assert str(err.value) == message


def test_calibration_overrides():
    cal = load_calibration(overrides={"pid.p_v_per_m": 50.0, "fuzzy.voltage_map": "one-sided"})
    assert (cal.pid_p, cal.fuzzy_voltage_map, cal.pid_d) == (50.0, "one-sided", 2.0)
    for overrides, message in [
        ({"pid.p_v_per": 1.0}, "calibration override 'pid.p_v_per': unknown key; did you mean 'pid.p_v_per_m'?"),
        ({"fuzzy.kf_v": 0}, "calibration override 'fuzzy.kf_v' = 0 must be > 0"),
        ({"pid.voltage_map": "both"}, "calibration override 'pid.voltage_map' = 'both'; allowed: abs, one-sided"),
    ]:
        with pytest.raises(CalibrationError) as err:
            load_calibration(overrides=overrides)
        assert str(err.value) == message
    with pytest.raises(CalibrationError, match="failsafe_voltage_v = 3.0 exceeds voltage_max_v = 2.5"):
        load_calibration(overrides={"limits.failsafe_voltage_v": 3.0})


def test_an_override_can_supply_a_key_the_file_lacks(tmp_path):
    path = edited(tmp_path, PARAMS, "c_m = 0.5", "")
    with pytest.raises(ParameterError, match=r"missing \[geometry\] c_m"):
        load_parameters(path)
    assert load_parameters(path, overrides={"geometry.c_m": 0.6}).c_m == 0.6
