"""The car as an FMI co-simulation FMU (docs/guide/fmu-plant.md): the variable table, the car behind
the FMI calls, the slaves for pythonfmu (FMI 2.0) and pythonfmu3 (FMI 3.0), the bundle of the
project's code an FMU carries, and the exporter. The model is the plant's kernel, called, not copied."""
