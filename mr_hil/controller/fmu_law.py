"""A controller FMU as the ECU's law (`--law fmu:PATH.fmu`): the variable convention, the checks of
an FMU against it, and the FMU run through FMPy, one instance per scenario, one doStep per tick.

The convention (docs/guide/fmu-law.md has the table, made from `convention()`):
- inputs `<law input>_<corner>` (body_disp_m_FL, ..., deflection_rate_m_s_RR: the law inputs of
  mr_hil.dbc.LAW_INPUTS with the corner as suffix), Real. An FMU declares the inputs it reads,
  each at all four corners; optionally `time_s`, set to the communication point before each step.
- outputs `voltage_v_<corner>`, Real: the voltage read after doStep(t, h) is held over [t, t + h].
- parameters: its Real, Integer and Boolean parameters are keys of the calibration file's section
  `[fmu_<modelIdentifier>]`, their start values the defaults.
Time is an input: t is 0 at the run's start (reset) and goes up by the control period per step;
nothing here reads a clock. FMI 2.0 co-simulation (FMPy's FMU2Slave) and FMI 3.0 co-simulation
(FMU3Slave).
"""

from __future__ import annotations

import atexit
import ctypes
import shutil
import tempfile
import weakref
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from mr_hil.dbc import CORNERS, LAW_INPUTS
from mr_hil.settings import did_you_mean

PREFIX = "fmu:"  # --law fmu:PATH.fmu
TIME_INPUT = "time_s"
SECTION_PREFIX = "fmu_"  # the calibration section: fmu_<modelIdentifier>
MEANING = {  # what each law input is, and its unit (mr_hil.controller.laws' docstring)
    "body_disp_m": ("m", "body displacement above the wheel, up positive"),
    "body_vel_m_s": ("m/s", "body velocity above the wheel"),
    "body_accel_m_s2": ("m/s²", "body acceleration above the wheel"),
    "deflection_rate_m_s": ("m/s", "damper stroke rate, extension positive"),
}
INPUT_NAMES = {key: tuple(f"{key}_{c}" for c in CORNERS) for key in LAW_INPUTS}
OUTPUT_NAMES = tuple(f"voltage_v_{c}" for c in CORNERS)
PARAMETER_TYPES = {"Real": float, "Float64": float, "Float32": float, "Integer": int, "Int32": int,
                   "Int64": int, "Boolean": bool}
REAL = ("Real", "Float64")
FMI_VERSIONS = ("2.0", "3.0")


class FmuError(ValueError):
    """An FMU that does not fit the convention or cannot run (one line: what, where, what is allowed)."""


def convention() -> list[tuple[str, str, str, str]]:
    """The variables a controller FMU has: (name, causality, unit, meaning), in the docs' order."""
    rows = [(name, "input", MEANING[key][0], f"{MEANING[key][1]}, corner {c}")
            for key in LAW_INPUTS for name, c in zip(INPUT_NAMES[key], CORNERS)]
    rows.append((TIME_INPUT, "input (optional)", "s", "the communication point t of the step (the law's time)"))
    rows += [(name, "output", "V", f"damper voltage, corner {c}, held over [t, t + h]")
             for name, c in zip(OUTPUT_NAMES, CORNERS)]
    return rows


def convention_table() -> str:
    """convention() as the Markdown table of docs/guide/fmu-law.md (a test keeps the two equal)."""
    lines = ["| variable | causality | unit | what it is |", "|---|---|---|---|"]
    lines += [f"| `{n}` | {c} | {u} | {m} |" for n, c, u, m in convention()]
    return "\n".join(lines)


@dataclass(frozen=True)
class FmuDescription:
    """What the law needs of an FMU's model description, checked against the convention."""

    path: str
    fmi_version: str
    model_name: str
    model_identifier: str
    guid: str  # FMI 2.0 guid / FMI 3.0 instantiationToken
    generation_tool: str
    uses: tuple[str, ...]  # the law inputs it reads (each at every corner)
    input_refs: tuple[int, ...]  # value references of uses' inputs, [input][corner] order
    time_ref: int | None
    output_refs: tuple[int, ...]
    parameters: dict = field(default_factory=dict)  # name -> (type, value reference, default)
    once_per_process: bool = False  # canBeInstantiatedOnlyOncePerProcess: no batch of it

    @property
    def section(self) -> str:
        return SECTION_PREFIX + self.model_identifier

    @property
    def defaults(self) -> dict[str, float]:
        return {name: float(default) for name, (_, _, default) in self.parameters.items()}

    def summary(self) -> dict:
        inputs = [n for key in self.uses for n in INPUT_NAMES[key]] + [TIME_INPUT] * (self.time_ref is not None)
        return {"path": self.path, "fmi_version": self.fmi_version, "model_name": self.model_name,
                "guid": self.guid, "generation_tool": self.generation_tool, "inputs": inputs,
                "outputs": list(OUTPUT_NAMES), "section": self.section}


def describe(path: str) -> FmuDescription:
    """The FMU at `path` checked against the convention (FmuError naming every misfit)."""
    file = Path(path)
    if not file.is_file():
        raise FmuError("no such file")
    stat = file.stat()
    return _describe(str(file.resolve()), stat.st_mtime_ns, stat.st_size)


@lru_cache(maxsize=32)
def _describe(path: str, mtime_ns: int, size: int) -> FmuDescription:
    from fmpy import read_model_description  # lazy: FMPy (lxml, ctypes wrappers) costs 0.1 s; only for an FMU law

    try:
        md = read_model_description(path, validate=True)
    except Exception as exc:  # not a zip, no modelDescription.xml, or one that fails FMPy's validation
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise FmuError(f"not a valid FMU ({first})") from None
    if md.fmiVersion not in FMI_VERSIONS:
        raise FmuError(f"FMI {md.fmiVersion}; a controller FMU is FMI 2.0 or 3.0 co-simulation")
    if md.coSimulation is None:
        raise FmuError(f"a model-exchange FMU; the law needs co-simulation (FMI {md.fmiVersion} CS: export "
                       "it for co-simulation, e.g. OpenModelica buildModelFMU(..., fmuType=\"cs\"))")
    variables = {v.name: v for v in md.modelVariables}
    uses, refs, problems = _check_inputs(variables)
    outputs = []
    for name in OUTPUT_NAMES:
        v = variables.get(name)
        if v is None or v.causality != "output" or v.type not in REAL:
            others = [n for n, w in variables.items() if w.causality == "output" and n not in OUTPUT_NAMES]
            hint = did_you_mean(name, others) if others else "it has no other outputs"
            problems.append(f"no Real output {name!r} ({hint})")
        else:
            outputs.append(v.valueReference)
    if problems:
        raise FmuError("; ".join(problems))
    time = variables.get(TIME_INPUT)
    parameters = {v.name: (v.type, v.valueReference, _start(v)) for v in md.modelVariables
                  if v.causality == "parameter" and v.variability in ("fixed", "tunable") and v.type in PARAMETER_TYPES}
    return FmuDescription(path, md.fmiVersion, md.modelName, md.coSimulation.modelIdentifier, md.guid,
                          md.generationTool or "", uses, refs, None if time is None else time.valueReference,
                          tuple(outputs), parameters, bool(md.coSimulation.canBeInstantiatedOnlyOncePerProcess))


def _check_inputs(variables: dict) -> tuple[tuple, tuple, list[str]]:
    """The law inputs the FMU reads, their value references, and what is wrong with its inputs."""
    known = [n for names in INPUT_NAMES.values() for n in names] + [TIME_INPUT]
    inputs = {n: v for n, v in variables.items() if v.causality == "input"}
    problems = [f"input {n!r} is not a law input ({did_you_mean(n, known)})" for n in inputs if n not in known]
    problems += [f"input {n!r} is {v.type}, not Real" for n, v in inputs.items() if n in known and v.type not in REAL]
    uses, refs = [], []
    for key, names in INPUT_NAMES.items():
        have = [c for n, c in zip(names, CORNERS) if n in inputs]
        if have and len(have) < len(names):
            missing = ", ".join(n for n in names if n not in inputs)
            problems.append(f"missing input {missing} (it reads {key} at {', '.join(have)}: every corner or none)")
        elif have:
            uses.append(key)
            refs += [inputs[n].valueReference for n in names]
    if not uses and not problems:
        problems.append(f"it reads none of the law inputs ({', '.join(known[:-1])})")
    return tuple(uses), tuple(refs), problems


def _start(v) -> float:
    """A parameter's start value as a number (FMPy keeps it as the XML text)."""
    if v.start is None:
        return 0.0
    if v.type == "Boolean":
        return float(str(v.start).strip().lower() in ("true", "1"))
    return float(v.start)


def _unzipped(desc: FmuDescription) -> str:
    """The FMU extracted once per process and version of its file (removed at exit)."""
    stat = Path(desc.path).stat()
    return _extract(desc.path, stat.st_mtime_ns, stat.st_size)


@lru_cache(maxsize=32)
def _extract(path: str, mtime_ns: int, size: int) -> str:
    from fmpy import extract  # lazy: FMPy costs 0.1 s; only for an FMU law

    where = tempfile.mkdtemp(prefix="mr_hil_fmu_")
    atexit.register(shutil.rmtree, where, True)
    return extract(path, where)


def parameter_values(desc: FmuDescription, settings: dict, where: str, batch: int = 1) -> list[dict]:
    """Per scenario, the calibration section's values as the FMU's types (an Integer must be whole, a
    Boolean 0 or 1). A value may be one per scenario ((B, 1), a sweep's batch) or one for all."""
    out = [{} for _ in range(batch)]
    for name, value in settings.items():
        kind = desc.parameters[name][0]
        cast = PARAMETER_TYPES[kind]
        for b, x in enumerate(np.broadcast_to(np.asarray(value, dtype=float).reshape(-1), (batch,))):
            x = float(x)
            if cast is not float and (x != int(x) or (cast is bool and x not in (0, 1))):
                allowed = "0 or 1" if cast is bool else "a whole number"
                raise FmuError(f"{where}: [{desc.section}] {name} = {x!r}: the FMU's {kind} parameter takes {allowed}")
            out[b][name] = cast(x)
    return out


class FmuRunner:
    """`batch` instances of one controller FMU; step() is one doStep of each (scenario b: row b)."""

    def __init__(self, desc: FmuDescription, batch: int, parameters: list[dict]):
        if batch > 1 and desc.once_per_process:
            raise FmuError(f"it can be instantiated only once per process (canBeInstantiatedOnlyOncePerProcess); "
                           f"a batch of {batch} scenarios needs {batch} (hil-sweep --chunk 1)")
        self.desc, self.batch, self.parameters = desc, batch, parameters
        self.n_in = len(desc.input_refs)
        self.inputs = np.zeros((batch, self.n_in))
        self.outputs = np.zeros((batch, len(OUTPUT_NAMES)))
        self.t = 0.0
        adapter = _Fmi2 if desc.fmi_version == "2.0" else _Fmi3
        self.instances = []
        self._finalizer = weakref.finalize(self, _free, self.instances)
        try:
            unzipped = _unzipped(desc)
            for b in range(batch):
                self.instances.append(adapter(desc, unzipped, f"law{b}", self.inputs[b], self.outputs[b]))
        except Exception as exc:  # FMPy: a library that does not load, an instance the FMU refuses
            self.close()
            raise FmuError(f"cannot instantiate it ({exc})") from None

    def start(self) -> None:
        """(Re)start every instance at t = 0 with its scenario's parameters."""
        for instance, parameters in zip(self.instances, self.parameters):
            instance.start(parameters)
        self.t = 0.0

    def step(self, h: float, inputs: np.ndarray) -> np.ndarray:
        """One doStep(t, h) per instance with inputs (B, n_in) set first; the outputs (B, 4) after."""
        t, self.t = self.t, self.t + h  # the next communication point is this one plus the step, failed or not
        self.inputs[:] = inputs
        for instance in self.instances:
            instance.step(t, h)  # FMPy raises on a status worse than Warning: the law failed this tick
        return self.outputs.copy()

    def close(self) -> None:
        self._finalizer()


def _free(instances) -> None:
    for instance in instances:
        instance.free()


def _buffers(kind, refs, values: np.ndarray):
    """ctypes arrays of the value references, and one over `values` (no copy: numpy's memory)."""
    vr = (ctypes.c_uint * len(refs))(*refs)
    return vr, values.ctypes.data_as(ctypes.POINTER(kind))


class _Instance:
    """One co-simulation instance, its inputs and outputs bound to rows of the runner's arrays."""

    def __init__(self, desc: FmuDescription, unzipped: str, name: str, inputs: np.ndarray, outputs: np.ndarray):
        slave_class, real = self.api()
        self.desc, self.t_value = desc, np.zeros(1)
        self.slave = slave_class(guid=desc.guid, unzipDirectory=unzipped, modelIdentifier=desc.model_identifier,
                                 instanceName=name)
        self.slave.instantiate()
        self.started = False
        self._in = _buffers(real, desc.input_refs, inputs)
        self._out = _buffers(real, desc.output_refs, outputs)
        self._time = _buffers(real, (desc.time_ref,), self.t_value) if desc.time_ref is not None else None
        self.keep = (inputs, outputs)  # the memory the buffers point into

    def free(self) -> None:
        try:
            if self.started:
                self.slave.terminate()
            self.slave.freeInstance()
        except Exception:  # at exit, the library may be gone already
            pass

    def start(self, parameters: dict) -> None:
        """(Re)initializes the instance with the calibration's parameters set."""
        if self.started:
            self.slave.reset()
        for name, value in parameters.items():
            kind, ref, _ = self.desc.parameters[name]
            self.setter(kind)([ref], [value])
        self.initialize()
        self.started = True

    def step(self, t: float, h: float) -> None:
        """One doStep from t: the inputs (and time) in, the outputs out, through the preset buffers."""
        self.set_reals(self._in, len(self.desc.input_refs))
        if self._time is not None:
            self.t_value[0] = t
            self.set_reals(self._time, 1)
        self.do_step(t, h)
        self.get_reals(self._out, len(self.desc.output_refs))


class _Fmi2(_Instance):
    """FMI 2.0 co-simulation (FMPy's FMU2Slave)."""

    @staticmethod
    def api():
        from fmpy.fmi2 import FMU2Slave, fmi2Real  # lazy: FMPy costs 0.1 s; only for an FMU law

        return FMU2Slave, fmi2Real

    def setter(self, kind: str):
        s = self.slave
        return {float: s.setReal, int: s.setInteger, bool: s.setBoolean}[PARAMETER_TYPES[kind]]

    def initialize(self) -> None:
        self.slave.setupExperiment(startTime=0.0)
        self.slave.enterInitializationMode()
        self.slave.exitInitializationMode()

    def set_reals(self, buffers, n: int) -> None:
        self.slave.fmi2SetReal(self.slave.component, buffers[0], n, buffers[1])

    def get_reals(self, buffers, n: int) -> None:
        self.slave.fmi2GetReal(self.slave.component, buffers[0], n, buffers[1])

    def do_step(self, t: float, h: float) -> None:
        self.slave.fmi2DoStep(self.slave.component, t, h, 1)


class _Fmi3(_Instance):
    """FMI 3.0 co-simulation (FMPy's FMU3Slave)."""

    @staticmethod
    def api():
        from fmpy.fmi3 import FMU3Slave, fmi3Float64  # lazy: FMPy costs 0.1 s; only for an FMU law

        return FMU3Slave, fmi3Float64

    def setter(self, kind: str):
        s = self.slave
        return {float: s.setFloat64, int: s.setInt64 if kind == "Int64" else s.setInt32,
                bool: s.setBoolean}[PARAMETER_TYPES[kind]]

    def initialize(self) -> None:
        self.slave.enterInitializationMode(startTime=0.0)
        self.slave.exitInitializationMode()

    def set_reals(self, buffers, n: int) -> None:
        self.slave.fmi3SetFloat64(self.slave.component, buffers[0], n, buffers[1], n)

    def get_reals(self, buffers, n: int) -> None:
        self.slave.fmi3GetFloat64(self.slave.component, buffers[0], n, buffers[1], n)

    def do_step(self, t: float, h: float) -> None:
        self.slave.doStep(t, h)
