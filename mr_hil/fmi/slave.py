"""What the FMI 2.0 and FMI 3.0 slaves (slave2, slave3) share: the car built from the FMU's
resources, its variables declared in each standard's terms, and the positions that let a master's
read of the outputs take them all at once.

No pythonfmu import here: each slave passes its library's enums and classes in a Dialect.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bundle import MODEL_NAME, leave_host_path, read_manifest
from .car import Car


@dataclass(frozen=True)
class Dialect:
    """One standard's words for the variables: causality, variability and initial enums, the
    variable class per type of the table, the DefaultExperiment class, and whether a Real takes
    its unit as an argument (FMI 3.0) or in the XML afterwards (pythonfmu's FMI 2.0)."""

    causality: type
    variability: type
    initial: type
    types: dict
    experiment: type
    unit_argument: bool


def load_car(slave, dialect: Dialect) -> tuple[Car, dict]:
    """The car of the FMU's manifest, with the slave's model name, description and experiment."""
    leave_host_path(slave.resources)
    manifest = read_manifest(slave.resources)
    slave.modelName = MODEL_NAME
    slave.description = manifest["description"]
    slave.default_experiment = dialect.experiment(**manifest["experiment"])
    return Car(manifest["table"]), manifest


def register_car(slave, car: Car, dialect: Dialect) -> np.ndarray:
    """Registers every variable of the car's table; returns value reference -> position in
    car.outputs_now() (-1: not a real output)."""
    for v in car.table:
        slave.register_variable(variable(car, v, dialect), nested=False)
    position = np.full(len(slave.vars), -1)
    by_name = {var.name: vr for vr, var in slave.vars.items()}
    position[[by_name[v.name] for v in car.real_outputs]] = np.arange(len(car.real_outputs))
    return position


def variable(car: Car, v, d: Dialect):
    """One row of the variable table as the standard's variable, read and written through the car."""
    if v.causality == "parameter":
        extra = dict(causality=d.causality.parameter, variability=d.variability.fixed,
                     initial=d.initial.exact, getter=lambda: car.values[v.name],
                     setter=lambda x: car.values.__setitem__(v.name, x))
    elif v.causality == "input":
        extra = dict(causality=d.causality.input, variability=d.variability.continuous,
                     getter=lambda: car.input_value(v.role), setter=lambda x: car.set_input(v.role, x))
    else:
        extra = dict(causality=d.causality.output, initial=d.initial.calculated,
                     variability=d.variability.continuous if v.type == "real" else d.variability.discrete,
                     getter=lambda: car.output(v.role))
    if d.unit_argument and v.type == "real":
        extra["unit"] = v.unit or None
    return d.types[v.type](v.name, description=v.description, **extra)


def outputs_at_once(car: Car, position: np.ndarray, vrs) -> list | None:
    """The values a master asks for when it asks for real outputs only (it does, after every
    step), from one call of the car; None when the request holds anything else."""
    at = position[vrs]
    if len(at) and at.min() >= 0:
        return car.outputs_now()[at].tolist()
    return None
