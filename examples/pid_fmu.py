"""The bench's PID law as a controller FMU (FMI 2.0 co-simulation), packaged with pythonfmu.

Build it and run it as the ECU's law (docs/guide/fmu-law.md):

    pythonfmu build -f examples/pid_fmu.py -d results/fmu
    plant-emulator --road bump1 --law fmu:results/fmu/PidFmu.fmu

It computes what the built-in `pid` law computes (mr_hil/controller/law_kernel.py), per corner:
e = -body displacement, de = -body velocity, u = P e + I integral(e) + D de, the integral by
forward Euler over the step and only while u is not saturated or e drives it back (conditional
integration, anti-windup), v = |u| (or u with one_sided = 1), clamped to [0, voltage_max_v].
Its variables follow the bench's FMU-law convention: inputs body_disp_m_FL ... (the law inputs
with the corner as suffix; it declares the two it reads), outputs voltage_v_FL ... voltage_v_RR.
Its parameters' start values are the shipped calibration's [pid] and [limits] values; the
calibration file's [fmu_PidFmu] section sets them.

The FMU runs this file inside the host's Python (pythonfmu embeds no interpreter): it uses only
the standard library, and keeps its state per instance.
"""

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real

CORNERS = ("FL", "FR", "RL", "RR")


def _sign(x):
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


class PidFmu(Fmi2Slave):
    """Four corners of the PID: u = P e + I integral(e) + D de, e = -z_body."""

    author = "mr-suspension-hil"
    description = "The bench's PID law (examples/pid_fmu.py)"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.p_v_per_m, self.i_v_per_m_s, self.d_v_s_per_m = 75.0, 0.0, 2.0  # [pid] of controller.toml
        self.voltage_max_v = 2.5  # [limits]
        self.one_sided = 0  # [pid] voltage_map: 0 "abs", 1 "one-sided"
        for name in ("p_v_per_m", "i_v_per_m_s", "d_v_s_per_m", "voltage_max_v"):
            self.register_variable(Real(name, causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable))
        self.register_variable(Integer("one_sided", causality=Fmi2Causality.parameter,
                                       variability=Fmi2Variability.tunable))
        for c in CORNERS:
            for name in (f"body_disp_m_{c}", f"body_vel_m_s_{c}"):
                setattr(self, name, 0.0)
                self.register_variable(Real(name, causality=Fmi2Causality.input))
            setattr(self, f"voltage_v_{c}", 0.0)
            self.register_variable(Real(f"voltage_v_{c}", causality=Fmi2Causality.output))
        self.integral = [0.0] * len(CORNERS)

    def _signed(self, u):
        return u if self.one_sided != 0 else abs(u)

    def do_step(self, current_time, step_size):
        p, i_gain, d, vmax = self.p_v_per_m, self.i_v_per_m_s, self.d_v_s_per_m, self.voltage_max_v
        for k, c in enumerate(CORNERS):
            e, de = -getattr(self, f"body_disp_m_{c}"), -getattr(self, f"body_vel_m_s_{c}")
            u_pd = p * e + d * de
            if i_gain != 0.0:
                u_now = u_pd + i_gain * self.integral[k]
                if self._signed(u_now) < vmax or _sign(e) != _sign(u_now):
                    self.integral[k] += e * step_size
            v = self._signed(u_pd + i_gain * self.integral[k])
            setattr(self, f"voltage_v_{c}", min(max(v, 0.0), vmax))
        return True
