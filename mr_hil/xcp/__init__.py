"""An XCP slave (ASAM MCD-1 XCP 1.x protocol layer, XCP on CAN transport layer), generic: no physics.

- `memory`: the slave's address space: a calibration area (characteristics, written by DOWNLOAD,
  range-checked, applied by the application at a moment it chooses) and a measurement area
  (written by the application, read by UPLOAD and DAQ).
- `daq`: dynamic DAQ lists (FREE_DAQ .. START_STOP_SYNCH) sampled at an event channel.
- `slave`: the command processor: one CTO in, its response packets out; DTOs at an event.
- `a2l`: the ASAP2 (A2L) description of that memory and of the XCP on CAN interface.

Nothing here reads a clock or a bus: the application hands in command packets and the event's
time, and sends what comes back (mr_hil.controller.xcp_ecu wires it into the ECU).
"""
