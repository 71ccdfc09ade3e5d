"""Plug-in laws for tests/sweep/test_sweep.py (a sweep names them as "sweep_plugin_law:Class")."""

import numpy as np

from mr_hil.controller.laws import Law


class StrokeDamping(Law):
    """A law in plain Python: voltage proportional to the stroke speed (per-scenario gain: pid_p)."""

    name = "stroke-damping"
    uses = ("deflection_rate_m_s",)

    def voltage(self, dt_s, m, ok):
        return np.asarray(self.cal.pid_p) / 50.0 * np.abs(m["deflection_rate_m_s"]) * 10.0


class Broken(Law):
    """Fails where it is built (a law that raises per tick only gets the fail-safe voltage)."""

    name = "broken"

    def reset(self):
        raise RuntimeError("this law always fails")
