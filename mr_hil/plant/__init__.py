"""The car: the 7-DOF full-car model with passive or MR (LuGre) dampers, roads, sensors, and the plant on a bus."""
