"""The car behind the FMI calls (mr_hil.fmi.car), its variable table and the bundle, without a
master: every parameter reaches the car, bad ones are refused by name, the external road is
what the inputs say, and the bundle's checks."""

import dataclasses
import json

import numpy as np
import pytest

from mr_hil import jit
from mr_hil.fmi import bundle
from mr_hil.fmi.car import Car, FmuError
from mr_hil.fmi.variables import RoadSettings, dbc_units, parameter_values, variables
from mr_hil.plant import kernel as pk
from mr_hil.plant.params import SCHEMA, TYRE_MODELS, ParameterError, load_parameters
from mr_hil.plant.roads import make_road


@pytest.fixture(scope="module")
def table():
    return variables(parameter_values(), RoadSettings(), dbc_units())


def same_car(p, q) -> bool:
    return all(np.array_equal(np.asarray(getattr(p, f.name)), np.asarray(getattr(q, f.name))) if f.name != "lugre"
               else p.lugre == q.lugre for f in dataclasses.fields(p) if f.name != "source")


def test_every_key_of_the_parameter_file_is_a_parameter_with_its_unit(table):
    names = {v.name: v for v in table if v.causality == "parameter"}
    for dotted in SCHEMA.dotted:
        assert dotted in names or f"{dotted}[1]" in names, dotted
    assert names["lugre.sigma_0_n_per_m_v"].unit == "N/(m.V)" and names["body.pitch_inertia_kg_m2"].unit == "kg.m^2"
    assert names["vehicle.speed_kmh"].unit == "km/h" and names["corners.wheel_mass_kg[3]"].unit == "kg"


def other_choice(value: str) -> str:
    """A text parameter's other allowed value (the tyre model is the one there is)."""
    return next(m for m in TYRE_MODELS if m != value)


def test_each_car_parameter_reaches_the_car(table):
    """Changed alone, each parameter gives the car that the parameter file with that change gives."""
    for v in table:
        if v.role[0] != "param":
            continue
        car = Car(table)
        new = other_choice(v.start) if isinstance(v.start, str) else v.start * 1.25
        car.values[v.name] = new
        car.start()
        key, corner = v.role[1], v.role[2]
        value = new if corner < 0 else [x * (1.25 if i == corner else 1) for i, x in
                                        enumerate(parameter_values()[key])]
        assert same_car(car.params, load_parameters(overrides={key: value})), v.name
        assert not same_car(car.params, load_parameters()), v.name


def test_the_road_settings_reach_the_road(table):
    car = Car(table)
    car.values.update(road="iso8608-C", seed=7, **{"vehicle.speed_kmh": 30.0})
    car.stop_time = 4.0
    car.start()
    ref = make_road("iso8608-C", speed_kmh=30.0, duration_s=4.0, seed=7, wheelbase_m=2.6)
    assert np.array_equal(car.road.left_m, ref.left_m) and car.S[pk.SPEED] == 30.0 / 3.6
    car = Car(table)
    car.values.update(road="sine", sine_amplitude_m=0.02, sine_frequency_hz=2.0, dt_s=5e-4)
    car.start()
    ref = make_road("sine", sine_amplitude_m=0.02, sine_frequency_hz=2.0, wheelbase_m=2.6)
    assert np.array_equal(car.road.left_m, ref.left_m) and car.dt == 5e-4


@pytest.mark.parametrize("name,value,message", [
    ("body.mass_kg", -3.0, "body.mass_kg"),
    ("corners.tyre_stiffness_n_per_m[2]", 0.0, "corners.tyre_stiffness_n_per_m"),
    ("road", "bump9", "unknown road 'bump9'"),
    ("dt_s", 0.0, "dt_s must be a positive number"),
])
def test_a_bad_parameter_is_refused_by_name(table, name, value, message):
    car = Car(table)
    car.values[name] = value
    with pytest.raises((ParameterError, FmuError, ValueError), match=message.replace("[", r"\[")):
        car.start()


def test_the_master_steps_on_the_plant_grid_from_where_the_car_is(table):
    car = Car(table)
    car.t0 = 10.0
    car.start()
    car.do_step(10.0, 0.003)
    assert car.k == 3
    with pytest.raises(FmuError, match=r"communication step 0.0015 s is not a whole multiple"):
        car.do_step(10.003, 0.0015)
    with pytest.raises(FmuError, match="is not where the car is"):
        car.do_step(10.0, 0.001)


def test_the_external_road_gives_each_corner_its_input():
    car = Car(variables(parameter_values(), RoadSettings(external_road=True), dbc_units()))
    assert "road" not in car.values and car.external
    car.start()
    for i, h in enumerate((0.011, -0.022, 0.033, -0.044)):
        car.set_input(("road", i), h)
    assert np.array_equal(car.zr0, [0.011, -0.022, 0.033, -0.044])
    car.do_step(0.0, 0.002)
    assert np.array_equal(car.zr0, [0.011, -0.022, 0.033, -0.044])  # the kernel's own lookups, held


def test_the_voltage_is_clamped_by_the_driver_and_the_sensors_see_it(table):
    car = Car(table)
    car.start()
    car.do_step(0.0, 0.001)
    car.set_input(("voltage", 0), 7.0)
    assert car.v[0] == load_parameters().lugre.voltage_max_v and car.input_value(("voltage", 0)) == 7.0


def test_the_bundle_uses_the_cache_folder_of_jit(monkeypatch, tmp_path):
    for env in ({"MR_HIL_CACHE_DIR": str(tmp_path / "a")}, {"XDG_CACHE_HOME": str(tmp_path / "b")}, {}):
        monkeypatch.delenv("MR_HIL_CACHE_DIR", raising=False)
        monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        assert bundle.cache_root() == jit.cache_root()


def test_an_fmu_of_other_sources_than_the_loaded_mr_hil_is_refused(tmp_path):
    files = bundle.digests(bundle_root := jit.ROOT.parent, ["mr_hil/plant/kernel.py", "mr_hil/jit/__init__.py"])
    files["mr_hil/plant/kernel.py"] = "0" * 64
    (tmp_path / bundle.MANIFEST).write_text(json.dumps({"files": files}))
    with pytest.raises(bundle.BundleError, match=rf"differs from the mr_hil already loaded .*from {bundle_root}.* "
                                                 r"in mr_hil/plant/kernel.py: load the FMU in a process of its own"):
        bundle.install(tmp_path)


def test_a_key_of_text_or_a_switch_becomes_a_string_or_boolean_parameter():
    """A parameter file key that is not a number (a model choice, a switch) keeps its type."""
    values = {**parameter_values(), "tyre.model": "unilateral", "tyre.lift_off": True}
    by_name = {v.name: v for v in variables(values, RoadSettings(), dbc_units())}
    assert (by_name["tyre.model"].type, by_name["tyre.model"].start) == ("string", "unilateral")
    assert (by_name["tyre.lift_off"].type, by_name["tyre.lift_off"].start) == ("boolean", True)
    assert Car(list(by_name.values())).overrides()["tyre.model"] == "unilateral"


def test_before_initialization_ends_the_outputs_are_the_car_at_rest(table):
    """A master may read outputs in initialization mode: the car at rest, whose sensors after the
    start are zero too (static equilibrium, no force)."""
    car = Car(table)
    before = car.outputs_now().copy()
    assert not before.any() and car.output(("substeps",)) == 0 and car.output(("sensor", 2, 0)) == 0.0
    car.start()
    assert np.array_equal(car.outputs_now(), before)
