"""The car as an FMI 2.0 co-simulation slave (pythonfmu): mr_hil.fmi.car.Car behind Fmi2Slave.

Loaded only inside an FMU (or by the exporter, which instantiates it once to write the
modelDescription): its variables come from the table in the FMU's resources (manifest.json).
pythonfmu 0.7 writes neither units nor InitialUnknowns, which the standard wants (FMPy's
validation says so); to_xml adds both.
"""

from __future__ import annotations


from xml.etree.ElementTree import Element, SubElement

import numpy as np

from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.variables import Boolean, Integer, Real, String

from mr_hil import __version__

from .car import Car
from .bundle import MODEL_NAME, leave_host_path, read_manifest

TYPES = {"real": Real, "integer": Integer, "boolean": Boolean, "string": String}


class CarSlave2(Fmi2Slave):
    """The full car with its four MR (LuGre) dampers, FMI 2.0 co-simulation."""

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
        for v in self.car.table:
            self.register_variable(self._variable(v), nested=False)
        self._position = np.full(len(self.vars), -1)  # value reference -> position in car.outputs_now()
        by_name = {var.name: vr for vr, var in self.vars.items()}
        self._position[[by_name[v.name] for v in self.car.real_outputs]] = np.arange(len(self.car.real_outputs))

    def _variable(self, v):
        car = self.car
        if v.causality == "parameter":
            extra = dict(causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed,
                         initial=Fmi2Initial.exact, getter=lambda: car.values[v.name],
                         setter=lambda x: car.values.__setitem__(v.name, x))
        elif v.causality == "input":
            extra = dict(causality=Fmi2Causality.input, variability=Fmi2Variability.continuous,
                         getter=lambda: car.input_value(v.role), setter=lambda x: car.set_input(v.role, x))
        else:
            extra = dict(causality=Fmi2Causality.output, initial=Fmi2Initial.calculated,
                         variability=Fmi2Variability.continuous if v.type == "real" else Fmi2Variability.discrete,
                         getter=lambda: car.output(v.role))
        return TYPES[v.type](v.name, description=v.description, **extra)

    def get_real(self, vrs):
        """All outputs at once when a master asks for outputs only (it does, after every step)."""
        positions = self._position[vrs]
        if len(positions) and positions.min() >= 0:
            return self.car.outputs_now()[positions].tolist()
        return super().get_real(vrs)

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
