"""Diagnostics of an ECU as ISO 14229-1 (UDS) defines them, over ISO 15765-2 (ISO-TP): generic,
nothing of this car.

- `dtc`: diagnostic trouble codes and their status byte (testFailed, confirmedDTC, ...), kept
  across operation cycles; a monitor reports each completed test, passed or failed.
- `server`: the UDS services (session control, tester present, DTC read and clear, data by
  identifier, routine control), one request in, one response out, with negative response codes.
- `transport`: the ISO-TP link (can-isotp's transport logic) fed frame by frame by the node's
  own bus port and processed at tick boundaries, never blocking.
- `tester`: the other side, udsoncan's client, for tools that read an ECU's DTCs (hil-test).
"""
