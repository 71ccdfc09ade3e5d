"""The car as an FMI 3.0 co-simulation slave (pythonfmu3): mr_hil.fmi.car.Car behind Fmi3Slave.

The same car and variable table as the FMI 2.0 slave (mr_hil.fmi.slave2), plus the independent
variable `time` that FMI 3.0 asks for. pythonfmu3 passes no stop time to the slave, so a named
road is built for the default experiment's stop time (held flat after its end).
"""

from __future__ import annotations

from pythonfmu3 import Fmi3Causality, Fmi3Initial, Fmi3Slave, Fmi3Variability
from pythonfmu3.default_experiment import DefaultExperiment
from pythonfmu3.unit import Unit
from pythonfmu3.variables import Boolean, Float64, Int32, String

from mr_hil import __version__

from .slave import Dialect, load_car, outputs_at_once, register_car

FMI3 = Dialect(Fmi3Causality, Fmi3Variability, Fmi3Initial,
               {"real": Float64, "integer": Int32, "boolean": Boolean, "string": String}, DefaultExperiment,
               unit_argument=True)


class CarSlave3(Fmi3Slave):
    """The full car with its four MR (LuGre) dampers, FMI 3.0 co-simulation."""

    author = "mr-suspension-hil"
    license = "MIT"
    version = __version__

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.car, manifest = load_car(self, FMI3)
        self.car.stop_time = manifest["experiment"]["stop_time"]
        self.time = 0.0
        self.register_variable(Float64("time", causality=Fmi3Causality.independent,
                                       variability=Fmi3Variability.continuous, description="simulated time"))
        self.register_units([Unit(u) for u in sorted({v.unit for v in self.car.table if v.unit})])
        self._position = register_car(self, self.car, FMI3)

    def get_float64(self, vrs):
        values = outputs_at_once(self.car, self._position, vrs)
        return super().get_float64(vrs) if values is None else values

    def setup_experiment(self, start_time):
        self.car.t0 = self.time = start_time

    def exit_initialization_mode(self):
        self.car.start()

    def do_step(self, current_time, step_size):
        self.car.do_step(current_time, step_size)
        self.time = current_time + step_size
        return True
