"""The car as an FMI 2.0 co-simulation slave (pythonfmu): mr_hil.fmi.car.Car behind Fmi2Slave.

Loaded only inside an FMU (or by the exporter, which instantiates it once to write the
modelDescription): its variables come from the table in the FMU's resources (manifest.json).
pythonfmu 0.7 writes neither units nor InitialUnknowns, which the standard wants (FMPy's
validation says so); to_xml adds both.
"""

from __future__ import annotations

from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.variables import Boolean, Integer, Real, String

from mr_hil import __version__

from .slave import Dialect, load_car, outputs_at_once, register_car

FMI2 = Dialect(Fmi2Causality, Fmi2Variability, Fmi2Initial,
               {"real": Real, "integer": Integer, "boolean": Boolean, "string": String}, DefaultExperiment,
               unit_argument=False)


class CarSlave2(Fmi2Slave):
    """The full car with its four MR (LuGre) dampers, FMI 2.0 co-simulation."""

    author = "mr-suspension-hil"
    license = "MIT"
    version = __version__

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.car, _ = load_car(self, FMI2)
        self._position = register_car(self, self.car, FMI2)

    def get_real(self, vrs):
        values = outputs_at_once(self.car, self._position, vrs)
        return super().get_real(vrs) if values is None else values

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self.car.t0, self.car.stop_time = start_time, stop_time

    def exit_initialization_mode(self):
        self.car.start()

    def do_step(self, current_time, step_size):
        self.car.do_step(current_time, step_size)
        return True

    def to_xml(self, model_options=None):
        root = super().to_xml(model_options or {})
        units = {v.name: v.unit for v in self.car.table if v.unit}
        for element in root.iter("ScalarVariable"):
            if element.get("name") in units:
                element.find("Real").set("unit", units[element.get("name")])
        definitions = Element("UnitDefinitions")
        for unit in sorted(set(units.values())):
            SubElement(definitions, "Unit", name=unit)
        root.insert(list(root).index(root.find("CoSimulation")) + 1, definitions)
        outputs = root.find("ModelStructure/Outputs")
        initial = SubElement(root.find("ModelStructure"), "InitialUnknowns")
        for unknown in outputs:
            SubElement(initial, "Unknown", index=unknown.get("index"))
        return root
