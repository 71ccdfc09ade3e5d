"""The settings engine itself: a declared schema refuses unknown names with the closest valid one,
checks every value by its kind (in the file and in dotted overrides), and fills in defaults."""

import pytest

from mr_hil.settings import Invalid
from mr_hil.settings.kinds import Choice, DottedTable, ListOf, Number, PerCorner, Text, Whole
from mr_hil.settings.schema import Key, Sections, Table

POSITIVE = Number(0.0, strict=True, what="positive")
SCHEMA = Sections({
    "body": {"mass_kg": Key(POSITIVE), "note": Key(Text(), "none")},
    "corners": {"wheel_mass_kg": Key(PerCorner(POSITIVE))},
    "drive": {"mode": Key(Choice(("eco", "sport")), "eco")},
}, overrides_of="test")
FILE = {"body": {"mass_kg": 1100}, "corners": {"wheel_mass_kg": [25, 25, 25, 25]}}


class Refused(ValueError):
    pass


def read(data=FILE, overrides=None, schema=SCHEMA):
    return schema.read(data, "f.toml", overrides, Refused)


def test_values_defaults_and_overrides():
    v = read(overrides={"drive.mode": "sport", "corners.wheel_mass_kg": (30, 30, 30, 31)})
    assert v == {"body": {"mass_kg": 1100.0, "note": "none"}, "corners": {"wheel_mass_kg": [30.0, 30.0, 30.0, 31.0]},
                 "drive": {"mode": "sport"}}
    assert isinstance(v["body"]["mass_kg"], float)


@pytest.mark.parametrize("data, overrides, message", [
    ({**FILE, "bdy": {}}, None, "f.toml: [bdy]: unknown section; did you mean [body]?"),
    ({**FILE, "xyz": {}}, None, "f.toml: [xyz]: unknown section; allowed: [body], [corners], [drive]"),
    ({**FILE, "body": {"mass_kg": 1, "mas_kg": 1}}, None,
     "f.toml: [body] mas_kg: unknown key; did you mean [body] mass_kg?"),
    ({**FILE, "drive": {"mass_kg": 1}}, None, "f.toml: [drive] mass_kg: unknown key; did you mean [body] mass_kg?"),
    ({**FILE, "mode": "eco"}, None, "f.toml: mode: unknown key outside any section; did you mean [drive] mode?"),
    (FILE, {"body.mode": "eco"}, "test override 'body.mode': unknown key; did you mean 'drive.mode'?"),
    ({"body": {"mass_kg": 1}}, None, "f.toml: missing section [corners]"),
    ({"body": {}, "corners": FILE["corners"]}, None, "f.toml: missing [body] mass_kg"),
    (FILE, {"body.mass_kg": 0}, "test override 'body.mass_kg' = 0 must be positive"),
    (FILE, {"body.mass_kg": True}, "test override 'body.mass_kg' = True is not a number"),
    (FILE, {"body.mass_kg": float("inf")}, "test override 'body.mass_kg' = inf is not finite"),
    (FILE, {"body.note": " "}, "test override 'body.note' = ' ': must be a non-empty string"),
    (FILE, {"drive.mode": "race"}, "test override 'drive.mode' = 'race'; allowed: eco, sport"),
    (FILE, {"corners.wheel_mass_kg": [1, 2]}, "test override 'corners.wheel_mass_kg' must be a list of 4 numbers "
                                              "(FL, FR, RL, RR)"),
    (FILE, {"corners.wheel_mass_kg": [1, 2, -3, 4]}, "test override 'corners.wheel_mass_kg'[2] = -3 must be positive"),
])
def test_a_bad_file_or_override_is_refused_naming_the_key(data, overrides, message):
    with pytest.raises(Refused) as err:
        read(data, overrides)
    assert str(err.value) == message


def test_an_override_supplies_a_missing_key_and_more_sections_can_be_declared():
    assert read({"corners": FILE["corners"]}, {"body.mass_kg": 900})["body"]["mass_kg"] == 900.0
    law = SCHEMA.with_sections({"hybrid": {"alpha": Key(Number(), 0.5)}})
    assert read(overrides={"hybrid.alpha": -1}, schema=law)["hybrid"] == {"alpha": -1.0}
    with pytest.raises(Refused, match=r"\[hybrid\] alpah: unknown key; did you mean \[hybrid\] alpha\?"):
        read({**FILE, "hybrid": {"alpah": 1}}, schema=law)
    with pytest.raises(Refused, match=r"\[hybrid\]: unknown section"):
        read({**FILE, "hybrid": {"alpha": 1}})


TABLE = Table({"name": Key(Text()), "seeds": Key(ListOf("a list of seeds", Whole()), (0,)),
               "params": Key(DottedTable("a table of dotted keys"), {}), "anything": Key(None, None)})


def test_a_flat_table_reads_its_keys_with_defaults():
    assert TABLE.read({"name": " x ", "params": {"body": {"mass_kg": 1}}}, "[t]", Refused) == \
        {"name": "x", "seeds": (0,), "params": {"body.mass_kg": 1}, "anything": None}


@pytest.mark.parametrize("table, message", [
    ({"name": "x", "seed": [1]}, "[t]: unknown key 'seed'; did you mean 'seeds'?"),
    ({"name": "x", "zzz": 1}, "[t]: unknown key 'zzz'; allowed: name, seeds, params, anything"),
    ({}, "[t]: missing key 'name' (required)"),
    ({"name": "x", "seeds": []}, "[t]: seeds is empty: must be a list of seeds"),
    ({"name": "x", "seeds": 3}, "[t]: seeds = 3: must be a list of seeds"),
    ({"name": "x", "seeds": [1, 1]}, "[t]: seeds: 1 is listed twice"),
    ({"name": "x", "seeds": [1, -1]}, "[t]: seeds = -1: must be a whole number >= 0"),
    ({"name": "x", "params": 5}, "[t]: params = 5: must be a table of dotted keys"),
])
def test_a_flat_table_refuses_naming_the_key(table, message):
    with pytest.raises(Refused) as err:
        TABLE.read(table, "[t]", Refused)
    assert str(err.value) == message


def test_a_kind_alone_raises_invalid_with_its_own_words():
    sweep_like = Number(0.0, strict=True, what="a positive number of Hz",
                        out_of_range="{label} = {value!r}: must be {what}")
    with pytest.raises(Invalid, match=r"^\[sweep\] rate_hz = -1: must be a positive number of Hz$"):
        sweep_like.check(-1, "[sweep] rate_hz")
    assert Number(0.0).check(0, "x") == 0.0  # at least 0, not above it
