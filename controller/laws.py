"""Control laws (SPEC 6): pure, vectorized functions of measured signals and their own state.

A law sees only what the ECU measures, per corner, as arrays of shape (B, 4):
    body_disp_m, body_vel_m_s, body_accel_m_s2  (the body point above the wheel)
    deflection_rate_m_s                           (damper stroke rate, extension positive)
and the controller period dt_s. It returns one voltage per corner in [0, V_max]. A corner
whose inputs are not finite gets the fail-safe voltage and its law state is left untouched,
so NaN never reaches a damper. Nothing here knows about CAN, the clock or the plant.
"""

from __future__ import annotations

import numpy as np

from .config import Calibration, DamperModel
from .fuzzy import CompiledFuzzy

N_CORNERS = 4
INPUTS = ("body_disp_m", "body_vel_m_s", "body_accel_m_s2", "deflection_rate_m_s")


class Law:
    """Base: input sanitizing, the voltage clamp and the fail-safe substitution."""

    name = "law"
    uses = INPUTS

    def __init__(self, cal: Calibration, batch: int = 1):
        self.cal = cal
        self.batch = batch
        self.reset()

    def reset(self) -> None:
        """Forget all internal state (integrators, observers)."""

    def gains(self) -> dict:
        return {}

    def describe(self) -> dict:
        return {"name": self.name, "gains": self.gains()}

    def update(self, dt_s: float, m: dict) -> np.ndarray:
        """Voltages (B, 4) for one controller period from measurements m."""
        ok = np.ones((self.batch, N_CORNERS), dtype=bool)
        clean = {}
        for key in self.uses:
            x = np.asarray(m[key], dtype=float)
            finite = np.isfinite(x)
            ok &= finite
            clean[key] = np.where(finite, x, 0.0)
        with np.errstate(all="ignore"):  # absurd magnitudes overflow to inf -> fail-safe below
            v = self._voltage(dt_s, clean, ok)
        v = np.clip(v, 0.0, self.cal.voltage_max_v)
        return np.where(ok & np.isfinite(v), v, self.cal.failsafe_voltage_v)

    def _voltage(self, dt_s: float, m: dict, ok: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _map(self, u, voltage_map: str):
        """Signed command -> voltage: |u| (default) or the one-sided clamp(u) (SPEC 6)."""
        return np.abs(u) if voltage_map == "abs" else u


class PassiveMR(Law):
    """Constant voltage (default: the passive-equal 0.76 V)."""

    name = "passive-mr"
    uses = ()

    def gains(self):
        return {"voltage_v": self.cal.passive_mr_voltage_v}

    def _voltage(self, dt_s, m, ok):
        return np.full((self.batch, N_CORNERS), self.cal.passive_mr_voltage_v)


class PID(Law):
    """u = P·e + I·∫e + D·ė with e = -z_b, ė = -ż_b (measured); anti-windup by clamping."""

    name = "pid"
    uses = ("body_disp_m", "body_vel_m_s")

    def reset(self):
        self.integral = np.zeros((self.batch, N_CORNERS))

    def gains(self):
        c = self.cal
        return {"p_v_per_m": c.pid_p, "i_v_per_m_s": c.pid_i, "d_v_s_per_m": c.pid_d, "voltage_map": c.pid_voltage_map}

    def _voltage(self, dt_s, m, ok):
        c = self.cal
        e, de = -m["body_disp_m"], -m["body_vel_m_s"]
        u_pd = c.pid_p * e + c.pid_d * de
        if np.any(c.pid_i):
            # Conditional integration (anti-windup): integrate only while the output is not
            # saturated, or when the error would drive it back out of saturation.
            u_now = u_pd + c.pid_i * self.integral
            free = (self._map(u_now, c.pid_voltage_map) < c.voltage_max_v) | (np.sign(e) != np.sign(u_now))
            self.integral = np.where(ok & free, self.integral + e * dt_s, self.integral)
        return self._map(u_pd + c.pid_i * self.integral, c.pid_voltage_map)


class Fuzzy(Law):
    """The paper's PID-type Mamdani controller (controller.fuzzy), compiled form."""

    name = "fuzzy"
    uses = ("body_disp_m", "body_vel_m_s")
    _surface = None

    def reset(self):
        if Fuzzy._surface is None:
            Fuzzy._surface = CompiledFuzzy()

    def gains(self):
        c = self.cal
        return {"ke_per_m": c.fuzzy_ke, "kde_s_per_m": c.fuzzy_kde, "kf_v": c.fuzzy_kf, "voltage_map": c.fuzzy_voltage_map}

    def _voltage(self, dt_s, m, ok):
        c = self.cal
        u = c.fuzzy_kf * self._surface(-m["body_disp_m"] * c.fuzzy_ke, -m["body_vel_m_s"] * c.fuzzy_kde)
        return self._map(u, c.fuzzy_voltage_map)


class SkyhookOnOff(Law):
    """Karnopp on-off skyhook: V_max when body velocity and stroke rate agree in sign, else 0."""

    name = "skyhook-onoff"
    uses = ("body_vel_m_s", "deflection_rate_m_s")

    def _voltage(self, dt_s, m, ok):
        return np.where(m["body_vel_m_s"] * m["deflection_rate_m_s"] > 0, self.cal.voltage_max_v, 0.0)


class SHADD(Law):
    """Mixed skyhook / acceleration-driven damper (Savaresi & Spelta 2007), on-off.

    High damping when (z̈² <= α² ż² and ż·ṡ > 0) or (z̈² > α² ż² and z̈·ṡ > 0).
    """

    name = "sh-add"
    uses = ("body_vel_m_s", "body_accel_m_s2", "deflection_rate_m_s")

    def gains(self):
        return {"alpha_rad_s": self.cal.sh_add_alpha_rad_s}

    def _voltage(self, dt_s, m, ok):
        zd, zdd, sd = m["body_vel_m_s"], m["body_accel_m_s2"], m["deflection_rate_m_s"]
        sky_regime = zdd**2 <= (self.cal.sh_add_alpha_rad_s * zd) ** 2
        high = np.where(sky_regime, zd * sd > 0, zdd * sd > 0)
        return np.where(high, self.cal.voltage_max_v, 0.0)


class InverseLuGre:
    """The ECU's damper observer and force-to-voltage map (SPEC 6).

    z is propagated from the measured stroke rate with the exact solution of
    ż = ṡ - a0|ṡ|z for ṡ held over the period (stable at any a0|ṡ|dt), then
    v = (f* - σa z - σ1 ż - σ2 ṡ) / (σ0 z + σb ṡ), clamped; 0 where f*·ṡ < 0 (not dissipative).
    """

    def __init__(self, model: DamperModel, voltage_max_v: float, shape):
        self.model = model
        self.voltage_max_v = voltage_max_v
        self.z = np.zeros(shape)

    def observe(self, sd, dt_s, ok=None):
        m = self.model
        rate = m.a0 * np.abs(sd)
        z_ss = np.sign(sd) / m.a0
        z_new = z_ss + (self.z - z_ss) * np.exp(-rate * dt_s)
        self.z = z_new if ok is None else np.where(ok, z_new, self.z)
        return self.z

    def voltage(self, force_n, sd, z=None):
        m = self.model
        z = self.z if z is None else z
        zdot = sd - m.a0 * np.abs(sd) * z
        num = force_n - m.sigma_a * z - m.sigma_1 * zdot - m.sigma_2 * sd
        den = m.sigma_0 * z + m.sigma_b * sd
        with np.errstate(divide="ignore", invalid="ignore"):
            v = np.where(np.abs(den) > 1e-9, num / den, 0.0)
        v = np.where(force_n * sd > 0, v, 0.0)
        return np.clip(np.nan_to_num(v, nan=0.0, posinf=self.voltage_max_v, neginf=0.0), 0.0, self.voltage_max_v)

    def force(self, voltage_v, sd, z=None):
        """Forward LuGre force (eq. 12) for the observer's z: the map's own check."""
        m = self.model
        z = self.z if z is None else z
        zdot = sd - m.a0 * np.abs(sd) * z
        return (m.sigma_a + m.sigma_0 * voltage_v) * z + m.sigma_1 * zdot + (m.sigma_2 + m.sigma_b * voltage_v) * sd


class ForceDemandLaw(Law):
    """A law that asks for a damper force, realized through the inverse LuGre map."""

    def reset(self):
        self.damper = InverseLuGre(self.cal.damper, self.cal.voltage_max_v, (self.batch, N_CORNERS))

    def _force(self, m):
        raise NotImplementedError

    def _voltage(self, dt_s, m, ok):
        sd = m["deflection_rate_m_s"]
        self.damper.observe(sd, dt_s, ok)
        return self.damper.voltage(self._force(m), sd)


class Skyhook(ForceDemandLaw):
    """Continuous (clipped) skyhook: f* = c_sky·ż_b where ż_b·ṡ > 0 (the damper can give it)."""

    name = "skyhook"
    uses = ("body_vel_m_s", "deflection_rate_m_s")

    def gains(self):
        return {"c_sky_n_s_per_m": self.cal.c_sky}

    def _force(self, m):
        return self.cal.c_sky * m["body_vel_m_s"]


class Groundhook(ForceDemandLaw):
    """Groundhook: f* = -c_ground·ẋ_w, wheel velocity ẋ_w = ż_b - ṡ, where it is dissipative."""

    name = "groundhook"
    uses = ("body_vel_m_s", "deflection_rate_m_s")

    def gains(self):
        return {"c_ground_n_s_per_m": self.cal.c_ground}

    def _force(self, m):
        return -self.cal.c_ground * (m["body_vel_m_s"] - m["deflection_rate_m_s"])


LAWS = {cls.name: cls for cls in (PassiveMR, PID, Fuzzy, Skyhook, SkyhookOnOff, Groundhook, SHADD)}


def make_law(name: str, cal: Calibration, batch: int = 1) -> Law:
    try:
        return LAWS[name](cal, batch)
    except KeyError:
        raise ValueError(f"unknown law {name!r}; allowed: {', '.join(LAWS)}") from None
