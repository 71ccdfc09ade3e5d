"""`plant-emulator --export-fmu`: the car and road options become the FMU's start values (read
back with FMPy); usage errors are one line, exit 2; the guide's variable table is the code's."""

import re
from pathlib import Path

import pytest
from fmpy import read_model_description

from mr_hil.cli.plant_emulator import main
from mr_hil.fmi.variables import default_table, markdown_table

FD_DBC = Path(__file__).resolve().parents[2] / "mr_hil" / "dbc" / "suspension_fd.dbc"
GUIDE = Path(__file__).resolve().parents[2] / "docs" / "guide" / "fmu-plant.md"


def test_export_takes_the_car_and_road_options_as_start_values(tmp_path, capsys):
    path = tmp_path / "out" / "car.fmu"
    assert main(["--export-fmu", str(path), "--fmi", "3", "--road", "sine", "--sine-amplitude", "0.02", "--seed", "3",
                 "--speed", "40", "--duration", "3", "--set", "body.mass_kg=1300",
                 "--set", "corners.wheel_mass_kg=[30,31,32,33]"]) == 0
    assert f"wrote {path} (FMI 3.0" in capsys.readouterr().out
    md = read_model_description(str(path))
    start = {v.name: v.start for v in md.modelVariables}
    assert md.fmiVersion == "3.0" and md.defaultExperiment.stopTime == "3.0"
    assert (start["road"], start["seed"], float(start["sine_amplitude_m"])) == ("sine", "3", 0.02)
    assert float(start["vehicle.speed_kmh"]) == 40 and float(start["body.mass_kg"]) == 1300
    assert float(start["corners.wheel_mass_kg[4]"]) == 33


def test_export_with_an_external_road_has_the_road_inputs(tmp_path):
    path = tmp_path / "car.fmu"
    assert main(["--export-fmu", str(path), "--road", "external", "--quiet"]) == 0
    variables = {v.name: v for v in read_model_description(str(path)).modelVariables}
    assert all(variables[f"zr{i}"].causality == "input" and variables[f"zr{i}"].unit == "m" for i in range(1, 5))
    assert not {"road", "seed", "sine_amplitude_m"} & set(variables)


def test_a_csv_road_is_named_by_its_full_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "my_road.csv").write_text("distance_m,left_m,right_m\n0,0,0\n5,0.03,0\n6,0,0\n")
    assert main(["--export-fmu", "car.fmu", "--road", "my_road.csv", "--quiet"]) == 0
    start = {v.name: v.start for v in read_model_description("car.fmu").modelVariables}
    assert start["road"] == str(tmp_path / "my_road.csv")


@pytest.mark.parametrize("argv,message", [
    (["--export-fmu", "car.zip"], "--export-fmu car.zip: the file name must end in .fmu"),
    (["--export-fmu", "car.fmu", "--law", "pid"], "--export-fmu writes the plant for another master"),
    (["--export-fmu", "car.fmu", "--voltage", "1"], "--voltage does not apply to --export-fmu"),
    (["--export-fmu", "car.fmu", "--out", "x"], "--out does not apply to --export-fmu"),
    (["--export-fmu", "car.fmu", "--set", "body.mas_kg=3"], "did you mean 'body.mass_kg'?"),
    (["--export-fmu", "car.fmu", "--road", "bump9"], "unknown road 'bump9'"),
    (["--export-fmu", "car.fmu", "--fmi", "4"], "invalid choice: 4"),
    (["--road", "bump1", "--fmi", "3"], "--fmi does not apply to an offline run without --law; it is for --export-fmu"),
    (["--dt", "0.001"], "the following arguments are required: --road"),
    (["--export-fmu", "car.fmu", "--road", "external", "--seed", "2"], "--seed does not apply to --road external"),
    (["--export-fmu", "car.fmu", "--save", "x.rrd"], "--export-fmu records nothing"),
    (["--export-fmu", "car.fmu", "--dbc", str(FD_DBC)], "variables are named after the classic contract's signals"),
])
def test_usage_errors_are_one_line_and_exit_2(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and message in err and len(err.splitlines()) == 1, err
    assert not list(tmp_path.iterdir())  # nothing written


def test_the_guides_variable_table_is_the_codes():
    text = GUIDE.read_text(encoding="utf-8")
    block = re.search(r"<!-- variables -->\n(.*?)\n<!-- /variables -->", text, re.S)
    assert block, "docs/guide/fmu-plant.md: the table between <!-- variables --> and <!-- /variables -->"
    assert block.group(1).strip() == markdown_table(default_table()), "regenerate: python -m mr_hil.fmi.variables"
