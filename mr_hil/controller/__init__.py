"""The ECU: control laws, their calibration, and the controller node on a bus."""
