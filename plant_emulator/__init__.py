"""The HIL simulator: 7-DOF full car, passive and MR (LuGre) dampers, roads, sensors."""

__version__ = "0.1.0"
