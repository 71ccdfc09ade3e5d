"""The FMU's variables: one table, made from the code at export time, that the slave registers,
the modelDescription lists and the user guide prints (docs/guide/fmu-plant.md; a test checks it).

- inputs: the four damper voltages by the DBC's command signals (DamperCmd_FL.Voltage ...), and
  for an FMU exported with an external road (`--road external`) the road heights under the four
  wheels zr1..zr4;
- outputs: every sensor of the DBC contract by message and signal name (BodySensor_FL.BodyAccel,
  SuspensionDeflection.Deflection_FL ...) in the DBC's units, the 18 states x1..x7, xd1..xd7,
  z1..z4 (the names of the plant's time series) and the RK3 substeps taken;
- parameters: every key of the car's parameter file by its dotted name (corner lists as [1]..[4]),
  and (but with an external road) the road, its seed and sine settings; the plant's own step dt_s.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from mr_hil.dbc import BODY, COMMAND_SIGNAL, COMMANDS, CORNERS, DEFLECTION_MESSAGE, DEFLECTION_SIGNALS, SENSOR_SIGNALS
from mr_hil.plant import kernel as pk
from mr_hil.plant.params import DEFAULT_PARAMETERS, SCHEMA, ParameterError
from mr_hil.settings import read_toml

# What each sensor signal is (the DBC names it; this says it in words), the kernel's row order.
SENSOR_TEXT = {"BodyDisplacement": "body displacement", "BodyVelocity": "body vertical velocity",
               "BodyAccel": "body vertical acceleration", "DeflectionRate": "damper stroke rate (extension +)"}
# Units of the parameter file's keys, by their suffix (longest first); the DBC's style (m/s^2).
KEY_UNITS = (("_n_s_per_m_v", "N.s/(m.V)"), ("_n_per_m_v", "N/(m.V)"), ("_n_s_per_m", "N.s/m"), ("_n_per_m", "N/m"),
             ("_m_per_s2", "m/s^2"), ("_kg_m2", "kg.m^2"), ("_per_m", "1/m"), ("_kmh", "km/h"), ("_kg", "kg"),
             ("_hz", "Hz"), ("_m", "m"), ("_v", "V"), ("_s", "s"))
DOF_TEXT = ("FL wheel", "FR wheel", "RL wheel", "RR wheel", "body heave", "body pitch (nose up +)",
            "body roll (right side down +)")


@dataclass(frozen=True)
class Variable:
    """One FMU variable. `role` says what it is bound to: ("voltage", corner), ("road", corner),
    ("sensor", row, corner), ("state", index), ("substeps",), ("param", dotted key, corner or -1),
    ("setting", name)."""

    name: str
    causality: str  # input, output, parameter
    type: str  # real, integer, boolean, string
    unit: str
    description: str
    role: tuple
    start: object = None  # inputs and parameters

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(d: dict) -> "Variable":
        return Variable(**{**d, "role": tuple(d["role"])})


@dataclass(frozen=True)
class RoadSettings:
    """The road and integration settings an FMU starts with (its non-car parameters)."""

    road: str = "bump1"
    seed: int = -1  # -1: no seed (an ISO road differs per instance)
    sine_amplitude_m: float = 0.01
    sine_frequency_hz: float = 1.0
    dt_s: float = 1e-3
    external_road: bool = False  # the road heights are inputs (the FMU has no road of its own)


SETTING_TEXT = {
    "road": ("string", "", "road name (bump1, bump2, step, sine, iso8608-A..H) or a CSV file path"),
    "seed": ("integer", "", "random seed of an ISO 8608 road (-1: none, a new road per instance)"),
    "sine_amplitude_m": ("real", "m", "amplitude of the sine road"),
    "sine_frequency_hz": ("real", "Hz", "frequency of the sine road"),
    "dt_s": ("real", "s", "the plant's own fixed step (RK3); a communication step must be a multiple of it"),
}
ROAD_SETTINGS = ("road", "seed", "sine_amplitude_m", "sine_frequency_hz")  # not with an external road


def key_unit(key: str) -> str:
    return next((unit for suffix, unit in KEY_UNITS if key.endswith(suffix)), "")


def parameter_values(path: str | Path | None = None, overrides: dict | None = None) -> dict:
    """The parameter file's values by dotted key ("body.mass_kg" -> 1100.0; corner lists as lists),
    checked as load_parameters checks them (ParameterError names a bad one)."""
    where = str(path) if path is not None else "parameters.toml (shipped)"
    data = read_toml(DEFAULT_PARAMETERS if path is None else Path(path), where, ParameterError, "parameter file")
    tables = SCHEMA.read(data, where, overrides, ParameterError)
    return {f"{section}.{key}": value for section, keys in tables.items() for key, value in keys.items()}


def _kind(value) -> str:
    return "boolean" if isinstance(value, bool) else "string" if isinstance(value, str) else "real"


def _parameters(values: dict) -> list[Variable]:
    """The parameter file's keys as parameters: numbers real, corner lists four reals ([1]..[4]),
    a text or a switch of the file string or boolean."""
    out = []
    for dotted, value in values.items():
        unit, text = key_unit(dotted), f"{dotted} (parameters.toml)"
        if isinstance(value, list):
            out += [Variable(f"{dotted}[{i + 1}]", "parameter", "real", unit, f"{dotted}, {corner} (parameters.toml)",
                             ("param", dotted, i), float(v)) for i, (corner, v) in enumerate(zip(CORNERS, value))]
        else:
            kind = _kind(value)
            out.append(Variable(dotted, "parameter", kind, unit if kind == "real" else "", text, ("param", dotted, -1),
                                float(value) if kind == "real" else value))
    return out


def _states() -> list[Variable]:
    units = ("m",) * 5 + ("rad", "rad")
    rates = ("m/s",) * 5 + ("rad/s", "rad/s")
    out = [Variable(f"x{j + 1}", "output", "real", units[j], f"{DOF_TEXT[j]} from static equilibrium", ("state", j))
           for j in range(pk.N_DOF)]
    out += [Variable(f"xd{j + 1}", "output", "real", rates[j], f"{DOF_TEXT[j]}: rate", ("state", pk.N_DOF + j))
            for j in range(pk.N_DOF)]
    out += [Variable(f"z{i + 1}", "output", "real", "m", f"LuGre internal state of the {c} damper",
                     ("state", 2 * pk.N_DOF + i)) for i, c in enumerate(CORNERS)]
    return out


def variables(values: dict, settings: RoadSettings, units: dict[tuple[str, str], str]) -> list[Variable]:
    """The FMU's variables in order: inputs, outputs, parameters. `values`: parameter_values();
    `units`: (message, signal) -> unit from the DBC (dbc_units())."""
    out = [Variable(f"{COMMANDS[i]}.{COMMAND_SIGNAL}", "input", "real", units[COMMANDS[i], COMMAND_SIGNAL],
                    f"{c} damper voltage command (clamped to [0, lugre.voltage_max_v] by the driver)", ("voltage", i),
                    0.0) for i, c in enumerate(CORNERS)]
    if settings.external_road:
        out += [Variable(f"zr{i + 1}", "input", "real", "m", f"road height under the {c} wheel (held over a "
                                                               "communication step)", ("road", i), 0.0)
                for i, c in enumerate(CORNERS)]
    for i, c in enumerate(CORNERS):
        out += [Variable(f"{BODY[i]}.{s}", "output", "real", units[BODY[i], s], f"{SENSOR_TEXT[s]} above the {c} wheel",
                         ("sensor", row, i)) for row, s in enumerate(SENSOR_SIGNALS)]
    out += [Variable(f"{DEFLECTION_MESSAGE}.{DEFLECTION_SIGNALS[i]}", "output", "real",
                     units[DEFLECTION_MESSAGE, DEFLECTION_SIGNALS[i]], f"suspension deflection at {c} (extension +)",
                     ("sensor", pk.DEFLECTION, i)) for i, c in enumerate(CORNERS)]
    out += _states()
    out.append(Variable("substeps", "output", "integer", "", "RK3 substeps taken so far (more than one per step "
                                                              "where the LuGre state is stiff)", ("substeps",)))
    out += _parameters(values)
    for name, (kind, unit, text) in SETTING_TEXT.items():
        if settings.external_road and name in ROAD_SETTINGS:
            continue
        out.append(Variable(name, "parameter", kind, unit, text, ("setting", name), getattr(settings, name)))
    return out


def dbc_units(dbc_path=None) -> dict[tuple[str, str], str]:
    """(message, signal) -> unit of every signal in the contract (cantools reads the DBC)."""
    from mr_hil.dbc.contract import Contract  # lazy: cantools (0.2 s), at export time only
    from mr_hil.dbc.signals import SignalMap  # lazy: with the contract

    contract = Contract(dbc_path)
    if contract.signal_map != SignalMap():
        raise ValueError(f"--dbc {dbc_path}: the FMU's variables are named after the classic contract's signals "
                         "(DamperCmd_FL.Voltage, ...); this contract lays them out otherwise (CAN FD?): export "
                         "without --dbc, or with a DBC of the classic layout")
    names = [*COMMANDS, *BODY, DEFLECTION_MESSAGE]
    return {(m, s): codec.unit for m in names for s, codec in contract[m].signals.items()}


def markdown_table(table: list[Variable]) -> str:
    """The variables as the user guide's table: name, causality, type, unit, start, what it is."""
    rows = ["| name | causality | type | unit | start | what |", "|---|---|---|---|---|---|"]
    for v in table:
        start = "" if v.start is None else (str(v.start).lower() if isinstance(v.start, bool) else f"{v.start:g}"
                                             if isinstance(v.start, float) else str(v.start))
        rows.append(f"| `{v.name}` | {v.causality} | {v.type} | {v.unit} | {start} | {v.description} |")
    return "\n".join(rows)


def default_table() -> list[Variable]:
    """The variables of an FMU exported with the defaults (the shipped car, bump1)."""
    return variables(parameter_values(), RoadSettings(), dbc_units())


if __name__ == "__main__":  # python -m mr_hil.fmi.variables: the user guide's table
    print(markdown_table(default_table()))
