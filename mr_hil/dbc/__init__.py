"""This car's bus contract: the DBC files (suspension.dbc, suspension_secoc.dbc) and the one map
from the model's quantities to their frames and signals, which the plant, the ECU and the
offline loop all use.

Light to import (no cantools): the names here are plain data; the loaded contract, with its
codecs, enums and cycle times read from the DBC, is `dbc.contract.Contract`.

One name per layer for each sensor of a corner: the plant kernel's sensor row
(mr_hil.plant.kernel BODY_DISP .. DEFLECTION_RATE), the DBC signal of BodySensor_XX
(`SENSOR_SIGNALS`), and the law input (`LAW_INPUTS`, mr_hil.controller.law_kernel.INPUTS); the three
share one order, row j of the kernel is signal j is input j (tests/dbc/test_dbc.py checks it).
"""

CORNERS = ("FL", "FR", "RL", "RR")  # docs/design.md §1: 1 FL, 2 FR, 3 RL, 4 RR
BODY = tuple(f"BodySensor_{c}" for c in CORNERS)  # the plant's sensor frames, one per corner
COMMANDS = tuple(f"DamperCmd_{c}" for c in CORNERS)  # the ECU's damper commands, one per corner
COMMAND_INDEX = {name: i for i, name in enumerate(COMMANDS)}
# BodySensor_XX's signals in the kernel's sensor-row order, and the law input each one is.
SENSOR_SIGNALS = ("BodyDisplacement", "BodyVelocity", "BodyAccel", "DeflectionRate")
LAW_INPUTS = ("body_disp_m", "body_vel_m_s", "body_accel_m_s2", "deflection_rate_m_s")
DEFLECTION_MESSAGE = "SuspensionDeflection"
DEFLECTION_SIGNALS = tuple(f"Deflection_{c}" for c in CORNERS)
COMMAND_SIGNAL = "Voltage"  # DamperCmd_XX: the voltage; SensorCounterEcho, FailSafe beside it
STATUS, RUN_INFO, CONTROLLER_STATUS, SYNC = "PlantStatus", "RunInfo", "ControllerStatus", "SecOcSync"
PLANT, ECU = "PLANT", "ECU"  # the DBC's node names

# What the two processes need from a contract file (a user's DBC may add more).
REQUIRED_SIGNALS: dict[str, tuple[str, ...]] = {
    **{name: (COMMAND_SIGNAL, "SensorCounterEcho", "FailSafe") for name in COMMANDS},
    **{name: SENSOR_SIGNALS for name in BODY},
    STATUS: ("RunState", "Lockstep", "RoadId", "SimTime", "FailSafeMask"),
    RUN_INFO: ("RunId", "Duration"),
    CONTROLLER_STATUS: ("Law", "FailSafeMask", "FaultStaleSensor", "FaultInvalidFrame", "FaultOverrun",
                        "FaultInternal", "Overruns"),
    DEFLECTION_MESSAGE: DEFLECTION_SIGNALS,
}
RUN_STATES = ("init", "running", "finished", "fault")  # PlantStatus.RunState's VAL_ table, checked on load

# The quantization table (dbc.contract.Contract.quantization, read by offline.loop_kernel.quantize):
# q[corner, row, column]; rows 0..3 the corner's SENSOR_SIGNALS, row Q_COMMAND its COMMAND_SIGNAL;
# columns: minimum, maximum, scale, offset, lowest raw, highest raw. Compiled kernels read these
# constants, so this module is part of the kernel cache key (mr_hil.jit.KEYED_MODULES).
Q_COMMAND = len(SENSOR_SIGNALS)
Q_MIN, Q_MAX, Q_SCALE, Q_OFFSET, Q_RAW_LO, Q_RAW_HI = 0, 1, 2, 3, 4, 5
Q_COLUMNS = 6
