"""The ECU: fixed-rate loop, control laws, CAN I/O, safety fallbacks."""

__version__ = "0.1.0"
