"""Broken plug-in laws for the run-health tests (issue 24: such laws passed as clean runs); the
tests copy this file next to their runs and name the laws as path/to/health_laws.py:CLASS."""

import numpy as np

from mr_hil.controller.laws import Law


class EveryHundredth(Law):
    """Raises on every 100th call."""

    name = "every-hundredth"

    def reset(self):
        self.calls = 0

    def voltage(self, dt_s, m, ok):
        self.calls += 1
        if self.calls % 100 == 0:
            raise RuntimeError("boom")
        return np.full(ok.shape, 1.0)


class AlwaysNaN(Law):
    """NaN on every call: the car is the passive-equal car, which must not read as a clean run."""

    name = "always-nan"

    def voltage(self, dt_s, m, ok):
        return np.full(ok.shape, np.nan)
