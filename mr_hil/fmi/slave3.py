"""The car as an FMI 3.0 co-simulation slave (pythonfmu3): mr_hil.fmi.car.Car behind Fmi3Slave.

The same car and variable table as the FMI 2.0 slave (mr_hil.fmi.slave2), plus the independent
variable `time` that FMI 3.0 asks for. pythonfmu3 passes no stop time to the slave, so a named
road is built for the default experiment's stop time (held flat after its end).
"""

from __future__ import annotations

import numpy as np
from pythonfmu3 import Fmi3Causality, Fmi3Initial, Fmi3Slave, Fmi3Variability
from pythonfmu3.default_experiment import DefaultExperiment
from pythonfmu3.unit import Unit
from pythonfmu3.variables import Boolean, Float64, Int32, String

from mr_hil import __version__

from .bundle import MODEL_NAME, leave_host_path, read_manifest
from .car import Car

TYPES = {"real": Float64, "integer": Int32, "boolean": Boolean, "string": String}


class CarSlave3(Fmi3Slave):
    """The full car with its four MR (LuGre) dampers, FMI 3.0 co-simulation."""

    author = "mr-suspension-hil"
    license = "MIT"
    version = __version__

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        leave_host_path(self.resources)
        manifest = read_manifest(self.resources)
        self.modelName = MODEL_NAME
        self.description = manifest["description"]
        self.default_experiment = DefaultExperiment(**manifest["experiment"])
        self.car = Car(manifest["table"])
        self.car.stop_time = manifest["experiment"]["stop_time"]
        self.time = 0.0
        self.register_variable(Float64("time", causality=Fmi3Causality.independent,
                                       variability=Fmi3Variability.continuous, description="simulated time"))
        self.register_units([Unit(u) for u in sorted({v.unit for v in self.car.table if v.unit})])
        for v in self.car.table:
            self.register_variable(self._variable(v), nested=False)
        self._position = np.full(len(self.vars), -1)  # value reference -> position in car.outputs_now()
        by_name = {var.name: vr for vr, var in self.vars.items()}
        self._position[[by_name[v.name] for v in self.car.real_outputs]] = np.arange(len(self.car.real_outputs))

    def _variable(self, v):
        car = self.car
        unit = {"unit": v.unit or None} if v.type == "real" else {}
        if v.causality == "parameter":
            extra = dict(causality=Fmi3Causality.parameter, variability=Fmi3Variability.fixed,
                         initial=Fmi3Initial.exact, getter=lambda: car.values[v.name],
                         setter=lambda x: car.values.__setitem__(v.name, x))
        elif v.causality == "input":
            extra = dict(causality=Fmi3Causality.input, variability=Fmi3Variability.continuous,
                         getter=lambda: car.input_value(v.role), setter=lambda x: car.set_input(v.role, x))
        else:
            extra = dict(causality=Fmi3Causality.output, initial=Fmi3Initial.calculated,
                         variability=Fmi3Variability.continuous if v.type == "real" else Fmi3Variability.discrete,
                         getter=lambda: car.output(v.role))
        return TYPES[v.type](v.name, description=v.description, **unit, **extra)

    def get_float64(self, vrs):
        """All outputs at once when a master asks for outputs only (it does, after every step)."""
        positions = self._position[vrs]
        if len(positions) and positions.min() >= 0:
            return self.car.outputs_now()[positions].tolist()
        return super().get_float64(vrs)

    def setup_experiment(self, start_time):
        self.car.t0 = self.time = start_time

    def exit_initialization_mode(self):
        self.car.start()

    def do_step(self, current_time, step_size):
        self.car.do_step(current_time, step_size)
        self.time = current_time + step_size
        return True
