"""The car inside the FMU, whatever the FMI version: the plant's compiled step (mr_hil.plant.kernel,
the one model of the project) driven by a master's communication steps.

The master sets the voltages (and, exported with an external road, the road heights) and asks for a step of
H seconds; the car takes H / dt_s fixed plant steps of dt_s with the voltages held (zero-order
hold), each step splitting into RK3 substeps where the LuGre state is stiff, exactly as the
offline run does (mr_hil.plant.simulate.simulate_voltages gives the same numbers, bit for bit).
Time is an input: the master's communication point must be where the car is.

An external road is a two-point road table read at speed 0: the front axle at distance 0 sees
the last point (FL left, FR right), the rear axle one wheelbase of 1 m behind sees the first (RL,
RR), so the kernel's own road lookup returns the four inputs, held over the step.
"""

from __future__ import annotations

import math

import numpy as np

from mr_hil.plant import kernel as pk
from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import Road, make_road
from mr_hil.plant.simulate import road_table, scenario_vector

from .variables import Variable

# A communication step or point this close to the plant's grid (relative to dt) is on it.
GRID_TOLERANCE = 1e-6


class FmuError(ValueError):
    """What the master asked cannot be done (the message says what and what is allowed)."""


class Car:
    """The plant of one FMU instance: parameters until start(), then steps."""

    def __init__(self, table: list[Variable]):
        self.table = table
        self.values = {v.name: v.start for v in table if v.causality == "parameter"}
        self.command = np.zeros(pk.N_CORNERS)  # the voltage inputs as set
        self.road_in = np.zeros(pk.N_CORNERS)  # the road inputs as set
        self.started = False
        self.external = any(v.role[0] == "road" for v in table)  # exported with an external road
        self.t0 = 0.0  # the experiment's start time: the plant's t = 0 (at rest, road distance 0)
        self.stop_time: float | None = None
        # The real outputs in table order, as positions in (state, sensor rows flattened): a master
        # reads them all after every step, one copy instead of a call each.
        self.real_outputs = [v for v in table if v.causality == "output" and v.type == "real"]
        self._source = np.array([v.role[1] if v.role[0] == "state" else
                                 pk.N_STATES + v.role[1] * pk.N_CORNERS + v.role[2] for v in self.real_outputs])
        self._now = np.zeros(pk.N_STATES + pk.N_SENSORS * pk.N_CORNERS)

    # -- parameters and the scenario ---------------------------------------------------------------
    def setting(self, name: str):
        return self.values[name]

    def overrides(self) -> dict:
        """The parameter values as load_parameters' dotted overrides (corner lists whole)."""
        out: dict = {}
        for v in self.table:
            if v.role[0] == "param":
                key, corner = v.role[1], v.role[2]
                if corner < 0:
                    out[key] = self.values[v.name]
                else:
                    out.setdefault(key, [0.0] * pk.N_CORNERS)[corner] = self.values[v.name]
        return out

    def start(self) -> None:
        """Build the car and its road from the parameters (checked like a parameter file: a bad one
        raises ParameterError, RoadError or FmuError naming it); the car at rest at t0."""
        self.params = load_parameters(overrides=self.overrides())
        self.dt = float(self.setting("dt_s"))
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise FmuError(f"dt_s must be a positive number of seconds, got {self.dt!r}")
        if self.external:
            self.road = Road("external", np.array([-1.0, 0.0]), np.zeros(2), np.zeros(2), 1.0)
            self.roads, spans = road_table([self.road])
            self.S = scenario_vector(self.params, "mr", 0.0, self.road, spans[0])
            self.S[[pk.SPEED, pk.WHEELBASE, pk.IN_PHASE]] = (0.0, 1.0, 0.0)
        else:
            self.road = self._named_road()
            self.roads, spans = road_table([self.road])
            self.S = scenario_vector(self.params, "mr", self.params.speed_kmh, self.road, spans[0])
        self.y = np.zeros(pk.N_STATES)
        self.v = np.zeros(pk.N_CORNERS)
        self.cursor = np.zeros(2, dtype=np.int64)
        self.zr0, self.zr1 = np.zeros(pk.N_CORNERS), np.zeros(pk.N_CORNERS)
        self.w = pk.work_space()
        self.rows = np.zeros((pk.N_SENSORS, pk.N_CORNERS))
        self.k = 0
        self.substeps = 0
        self.fresh = False  # self._now holds the outputs of now
        self._set_road()
        pk.hold_voltage(self.S, self.command, self.v)
        self.started = True

    def _named_road(self):
        seed = int(self.setting("seed"))
        duration = None if self.stop_time is None else max(self.stop_time - self.t0, self.dt)
        return make_road(str(self.setting("road")), speed_kmh=self.params.speed_kmh, duration_s=duration,
                         seed=None if seed < 0 else seed, sine_amplitude_m=float(self.setting("sine_amplitude_m")),
                         sine_frequency_hz=float(self.setting("sine_frequency_hz")),
                         wheelbase_m=self.params.wheelbase_m)

    def _set_road(self) -> None:
        """The road at t_k into zr0: the inputs (external road) or the road table's heights."""
        if self.external:
            zr = self.road_in
            self.roads[1] = (zr[2], zr[0])  # left track: rear (RL) at -1, front (FL) at 0
            self.roads[2] = (zr[3], zr[1])
        pk.start(self.S, self.roads, self.k * self.dt, self.cursor, self.zr0)

    # -- inputs, steps, outputs --------------------------------------------------------------------
    def set_input(self, role: tuple, value: float) -> None:
        (self.command if role[0] == "voltage" else self.road_in)[role[1]] = value
        self.fresh = False
        if self.started and role[0] == "voltage":
            pk.hold_voltage(self.S, self.command, self.v)  # the driver clamps to [0, V_max]
        elif self.started and self.external:
            self._set_road()

    def input_value(self, role: tuple) -> float:
        return float((self.command if role[0] == "voltage" else self.road_in)[role[1]])

    def steps_in(self, current_time: float, step_size: float) -> int:
        """Plant steps in a communication step; FmuError off the plant's grid or not where the car is."""
        n = step_size / self.dt
        if step_size <= 0 or abs(n - round(n)) > GRID_TOLERANCE:
            raise FmuError(f"communication step {step_size:g} s is not a whole multiple of the plant step "
                           f"dt_s = {self.dt:g} s")
        if abs((current_time - self.t0) / self.dt - self.k) > GRID_TOLERANCE * max(1, self.k):
            raise FmuError(f"communication point {current_time:g} s is not where the car is "
                           f"({self.t0 + self.k * self.dt:g} s): the FMU steps forward only")
        return int(round(n))

    def do_step(self, current_time: float, step_size: float) -> None:
        for _ in range(self.steps_in(current_time, step_size)):
            self.substeps += pk.step(self.S, self.roads, self.y, self.v, self.k, self.dt, self.cursor, self.zr0,
                                     self.zr1, self.w)
            self.zr0, self.zr1 = self.zr1, self.zr0  # the road at the new t_k
            self.k += 1
        self.fresh = False

    def outputs_now(self) -> np.ndarray:
        """The real outputs now, in the order of real_outputs: the state at t_k, and the sensors of
        it with the voltage held from t_k. Before start() (a master may ask in initialization mode)
        the car at rest: every state and sensor zero (static equilibrium)."""
        if not self.started:
            return np.zeros(len(self._source))
        if not self.fresh:
            pk.sensors(self.S, self.y, self.zr0, self.v, self.rows, self.w)
            self._now[: pk.N_STATES] = self.y
            self._now[pk.N_STATES :] = self.rows.ravel()
            self.fresh = True
        return self._now[self._source]

    def output(self, role: tuple):
        """One output's value now (outputs_now() for all of them)."""
        if role[0] == "substeps":
            return int(self.substeps) if self.started else 0
        if not self.started:
            return 0.0
        self.outputs_now()
        return float(self._now[role[1] if role[0] == "state" else pk.N_STATES + role[1] * pk.N_CORNERS + role[2]])
