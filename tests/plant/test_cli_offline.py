"""`plant-emulator` offline: files written, summary contents, usage errors exit 2."""

import csv
import json
import subprocess
import sys

import pytest

from mr_hil.cli.plant_emulator import main


def test_offline_run_writes_timeseries_and_summary(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["--road", "bump1", "--damper", "mr", "--voltage", "1.2", "--duration", "2", "--out", str(out)]) == 0
    with open(out / "timeseries.csv") as fh:
        header = next(csv.reader(fh))
        rows = sum(1 for _ in fh)
    required = ["t_s", *(f"x{i}" for i in range(1, 8)), *(f"zr{i}" for i in range(1, 5)),
                *(f"v{i}" for i in range(1, 5)), *(f"f{i}" for i in range(1, 5))]
    assert header[: len(required)] == required or set(required) <= set(header)
    assert rows == 2001
    summary = json.loads((out / "summary.json").read_text())
    assert summary["damper"] == "mr" and summary["voltage_v"] == 1.2 and summary["road"]["name"] == "bump1"
    assert summary["metrics"]["peak_heave_m"] > 0.03
    printed = capsys.readouterr().out
    assert "peak heave" in printed and "summary.json" in printed
    # judged as a bus run is: the same verdict shape, the same last line
    assert summary["verdict"] == {"clean": True, "invalid": False, "reasons": [], "line": "run clean"}
    assert printed.strip().splitlines()[-1] == "plant-emulator: run clean"


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--road", "bump9"], "unknown road 'bump9'; allowed: bump1"),
        (["--road", "bump1", "--damper", "soft"], "invalid choice: 'soft'"),
        (["--road", "bump1", "--speed", "-3"], "must be a positive finite number"),
        (["--road", "bump1", "--duration", "nan"], "must be a positive finite number"),
        (["--road", "bump1", "--voltage", "1"], "--voltage applies to --damper mr only"),
        (["--road", "bump1", "--damper", "mr", "--voltage", "7"], "exceeds the damper's V_max 2.5 V"),
        (["--road", "bump1", "--params", "missing.toml"], "no such parameter file"),
    ],
)
def test_usage_errors_exit_2_with_a_message(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_bad_parameter_file_names_the_key(tmp_path, capsys):
    from mr_hil.plant.params import DEFAULT_PARAMETERS

    text = DEFAULT_PARAMETERS.read_text()
    cases = {
        "mass_kg = 1100.0": ("mass_kg = -5.0", "[body] mass_kg = -5.0 must be positive"),
        "a0_per_m = 1400.0": ("a0_per_m = \"fast\"", "[lugre] a0_per_m = 'fast' is not a number"),
        "c_m = 0.5": ("", "missing [geometry] c_m"),
        "wheel_mass_kg = [25.0, 25.0, 25.0, 25.0]": ("wheel_mass_kg = [25.0, 25.0, nan, 25.0]", "wheel_mass_kg[2] = nan is not finite"),
    }
    for i, (old, (new, message)) in enumerate(cases.items()):
        path = tmp_path / f"p{i}.toml"
        assert old in text
        path.write_text(text.replace(old, new))
        with pytest.raises(SystemExit) as exc:
            main(["--road", "bump1", "--params", str(path), "--out", str(tmp_path / "o")])
        assert exc.value.code == 2
        assert message in capsys.readouterr().err


def test_help_lists_the_roads():
    done = subprocess.run([sys.executable, "-m", "mr_hil.cli.plant_emulator", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "iso8608-A..H" in done.stdout


@pytest.mark.parametrize("module", ["mr_hil.cli.plant_emulator", "mr_hil.cli.controller", "mr_hil.cli.hil_test",
                                    "mr_hil.cli.hil_sweep", "mr_hil.cli.hil_report"])
def test_building_the_parser_imports_nothing_heavy(module):
    """--help answers at once: no numba, CAN, cantools, rerun, scipy or numpy just to parse options."""
    code = (f"import sys, {module} as m; m.build_parser().format_help(); "
            "print(sorted({n.split('.')[0] for n in sys.modules} & {'numba', 'can', 'cantools', 'rerun', 'scipy', "
            "'numpy', 'pyarrow', 'skfuzzy'}))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
