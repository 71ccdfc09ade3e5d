"""A control law of your own, plugged into the bench: hybrid skyhook-groundhook, on-off.

Run it offline, on the ECU, in a report or a campaign, by naming this file and the class:

    plant-emulator --road bump1 --law examples/plugin_law.py:HybridOnOff
    controller --bus virtual --law examples/plugin_law.py:HybridOnOff
    hil-report --law examples/plugin_law.py:HybridOnOff

or, installed in a package, under a name registered in the "mr_suspension_hil.laws" entry-point
group (in that package's pyproject.toml):

    [project.entry-points."mr_suspension_hil.laws"]
    hybrid = "my_package.laws:HybridOnOff"

What a law gets, per tick: `m`, a dict of (B, 4) arrays (B scenarios; 1 in the ECU; corners FL,
FR, RL, RR) with the keys of mr_hil.controller.laws.INPUTS, and the controller period dt_s. `ok` (B, 4)
marks the corners whose inputs (those in `uses`) are finite; where it is False the ECU puts the
fail-safe voltage whatever the law returns, and a law with state must not update it there. It
returns voltages (B, 4); they are clamped to [0, V_max], and a NaN or an exception gives the
fail-safe voltage for that tick (counted, the run goes on). Its parameters live in its own
section of the calibration file, with the defaults below:

    [hybrid]
    alpha = 0.5              # 1: skyhook only, 0: groundhook only
    low_voltage_v = 0.0      # the "off" voltage
"""

import numpy as np

from mr_hil.controller.laws import Law


class HybridOnOff(Law):
    """High damping when alpha * skyhook demand + (1 - alpha) * groundhook demand is dissipative."""

    name = "hybrid-onoff"
    uses = ("body_vel_m_s", "deflection_rate_m_s")
    section = "hybrid"
    defaults = {"alpha": 0.5, "low_voltage_v": 0.0}

    def voltage(self, dt_s, m, ok):
        alpha = self.settings["alpha"]
        body, stroke = m["body_vel_m_s"], m["deflection_rate_m_s"]
        wheel = body - stroke  # the wheel's vertical velocity
        demand = alpha * body * stroke + (1.0 - alpha) * (-wheel) * stroke
        return np.where(demand > 0, self.cal.voltage_max_v, self.settings["low_voltage_v"])
