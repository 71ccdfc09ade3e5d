"""simulate_voltages: the plant driven by a given voltage history (what an FMU master does)."""

import numpy as np
import pytest

from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import Stepper, simulate, simulate_voltages


def test_a_constant_history_is_the_constant_voltage_run(params):
    road = make_road("bump1", duration_s=1.0)
    held = simulate(params, road, damper="mr", voltage_v=[0.3, 0.9, 1.5, 2.1], duration_s=1.0)
    given = simulate_voltages(params, road, np.tile([0.3, 0.9, 1.5, 2.1], (1000, 1)))
    assert given.fingerprint() == held.fingerprint()


def test_row_k_is_held_from_t_k_to_t_k_plus_1_per_corner(params):
    """A step on one corner at step 400, against the Stepper told the same by hand; the other
    corners keep theirs, and the voltage above V_max is clamped by the driver as always."""
    road = make_road("bump2", duration_s=1.0)
    volts = np.tile([0.5, 0.5, 0.5, 9.0], (1000, 1))
    volts[400:, 1] = 2.0
    run = simulate_voltages(params, road, volts)
    by_hand = Stepper(params, [road], damper="mr", duration_s=1.0, dt_s=1e-3, speed_kmh=params.speed_kmh)
    by_hand.set_voltage([0.5, 0.5, 0.5, 9.0])
    by_hand.step(0, 400)
    by_hand.set_voltage([0.5, 2.0, 0.5, 9.0])
    by_hand.step(400, 600)
    assert run.fingerprint() == by_hand.result(1000).fingerprint()
    assert np.array_equal(run.voltage_v[[399, 400], 0, 1], [0.5, 2.0])
    assert np.all(run.voltage_v[:, 0, 3] == params.lugre.voltage_max_v)


@pytest.mark.parametrize("shape", [(0, 4), (10, 3), (4,)])
def test_a_history_of_another_shape_is_refused(params, shape):
    with pytest.raises(ValueError, match=r"voltage history must be \(steps, 4\)"):
        simulate_voltages(params, make_road("bump1"), np.zeros(shape))
