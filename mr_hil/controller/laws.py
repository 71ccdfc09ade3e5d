"""Control laws: what a law is to the ECU and to the offline loop, and the built-in laws.

A law sees only what the ECU measures, per corner, as arrays of shape (B, 4) for a batch of B
scenarios (B = 1 in the ECU), keyed by INPUTS:
    body_disp_m, body_vel_m_s, body_accel_m_s2  (the body point above the wheel)
    deflection_rate_m_s                           (damper stroke rate, extension positive)
and the controller period dt_s. `update(dt_s, m)` returns one voltage per corner in [0, V_max].
A corner whose inputs are not finite gets the fail-safe voltage and its law state is left
untouched, so NaN never reaches a damper. Nothing here knows about CAN, the clock or the plant.

The built-in laws run compiled (mr_hil.controller.law_kernel): their arithmetic is one kernel that the
ECU calls per tick and the offline closed loop calls inside its compiled loop. A law written in
plain Python subclasses `Law` and implements `voltage(dt_s, m, ok)` with numpy; it runs through
the same interface, slower. Such a plug-in law is named on the command line as MODULE:CLASS or
path/to/file.py:CLASS, or by the name an installed package registers in the entry-point group
"mr_suspension_hil.laws"; it may declare its own calibration section (`section`, `defaults`),
read from the calibration file like the built-in ones (examples/plugin_law.py). A controller FMU
(FMI co-simulation) is a law too: fmu:PATH.fmu (mr_hil.controller.fmu_law, docs/guide/fmu-law.md).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

import numpy as np

from mr_hil.dbc import LAW_INPUTS
from mr_hil.settings import closest

from . import fmu_law
from . import law_kernel as lk
from .config import CALIBRATION_KEYS, Calibration, load_calibration, with_key
from .fuzzy import surface_table

N_CORNERS = 4
INPUTS = LAW_INPUTS  # the keys of m: the signal map's law inputs, in the kernel's row order


class Law:
    """A control law: calibration, state, and update(dt_s, m) -> voltages (B, 4).

    Subclass and implement `voltage()` (numpy, vectorized over (B, 4)) for a law of your own;
    `reset()` to clear its state; `uses` to name the inputs it reads (only those are checked);
    `section` and `defaults` for its own keys in the calibration file ([section] key = value),
    which it reads as `self.settings` (the file's values over the defaults).
    """

    name = "law"
    uses: tuple[str, ...] = INPUTS
    kernel_id: int | None = None  # built-in laws: their id in mr_hil.controller.law_kernel
    section: str | None = None  # a plug-in law's calibration section
    defaults: dict[str, float] = {}  # its keys and their defaults
    source_file: str | None = None  # a file that defines the law besides its module (an FMU), hashed by hil-sweep

    @property
    def settings(self) -> dict[str, float]:
        return self.cal.section(self.section) if self.section else {}

    def __init__(self, cal: Calibration, batch: int = 1):
        self.cal = cal
        self.batch = batch
        self.nonfinite_ticks = 0  # updates whose voltage was not finite somewhere (fail-safe there)
        self.clear_health()
        self.reset()

    def clear_health(self) -> None:
        """Per scenario, the ticks the law failed (raised, or gave a non-finite voltage where its
        inputs were fine) and per corner the ticks it left in fail-safe: the run's health."""
        self.failed_ticks = np.zeros(self.batch, dtype=int)
        self.failsafe_ticks = np.zeros((self.batch, N_CORNERS), dtype=int)

    def count_failure(self, failsafe: np.ndarray) -> None:
        """One tick's health: `failsafe` (B, 4) the corners it left in fail-safe because it failed."""
        self.failed_ticks += failsafe.any(axis=1)
        self.failsafe_ticks += failsafe

    def reset(self) -> None:
        """Forget all internal state (integrators, observers)."""

    def gains(self) -> dict:
        return {}

    def describe(self) -> dict:
        out = {"name": self.name, "gains": self.gains()}
        if self.section:
            out["settings"] = {self.section: self.settings}
        return out

    def update(self, dt_s: float, m: dict) -> np.ndarray:
        """Voltages (B, 4) for one controller period from measurements m."""
        ok = np.ones((self.batch, N_CORNERS), dtype=bool)
        clean = {}
        for key in INPUTS:
            x = np.asarray(m[key], dtype=float)
            if key in self.uses:
                finite = np.isfinite(x)
                ok &= finite
                x = np.where(finite, x, 0.0)
            clean[key] = x
        with np.errstate(all="ignore"):  # absurd magnitudes overflow to inf -> fail-safe below
            v = np.asarray(self.voltage(dt_s, clean, ok), dtype=float)
        finite = np.isfinite(v)
        if not np.all(finite | ~ok):
            self.nonfinite_ticks += 1
            self.count_failure(ok & ~finite)
        v = np.clip(v, 0.0, self.cal.voltage_max_v)
        return np.where(ok & finite, v, self.cal.failsafe_voltage_v)

    def voltage(self, dt_s: float, m: dict, ok: np.ndarray) -> np.ndarray:
        """The law itself: voltages (B, 4) before the clamp; update state only where ok."""
        raise NotImplementedError


class CompiledLaw(Law):
    """A built-in law: its calibration and state as the vectors mr_hil.controller.law_kernel works on."""

    gains_section: str | None = None  # the calibration file's section of its gains

    def __init__(self, cal: Calibration, batch: int = 1):
        self.cal_vector = calibration_vector(cal, batch)
        self.table = surface_table()[2] if self.kernel_id == lk.FUZZY else _NO_TABLE
        self._inputs = np.zeros((batch, 4, N_CORNERS))
        self._out = np.zeros((batch, N_CORNERS))
        super().__init__(cal, batch)

    def reset(self) -> None:
        self.state = np.zeros((self.batch, lk.N_STATE))

    def update(self, dt_s: float, m: dict) -> np.ndarray:
        for j, key in enumerate(INPUTS):
            self._inputs[:, j, :] = m[key]
        lk.update_batch(self.kernel_id, self.cal_vector, self.state, self._inputs, float(dt_s), self.table, self._out)
        return self._out.copy()

    def update_corners(self, dt_s: float, inputs: np.ndarray, out: np.ndarray) -> None:
        """The ECU's per-tick path: inputs (4, 4) [input, corner] -> out (4,), no allocation."""
        lk.update(self.kernel_id, self.cal_vector[0], self.state[0], inputs, dt_s, self.table, out)

    def set_calibration(self, key: str, value) -> None:
        """One key of the calibration ("pid.p_v_per_m") changed from the next update on: the ECU's XCP
        writes (mr_hil.controller.xcp_ecu) and the offline run's changes at a tick (run_law's changes)."""
        self.cal = with_key(self.cal, key, value)
        self.cal_vector[:] = calibration_vector(self.cal, self.batch)

    def gains(self):
        """Its section's keys of the calibration file and their values."""
        section = f"{self.gains_section}."
        return {dotted.removeprefix(section): getattr(self.cal, name) for name, dotted in CALIBRATION_KEYS.items()
                if dotted.startswith(section)}


_NO_TABLE = np.zeros((2, 2))


def calibration_vector(cal: Calibration, batch: int = 1) -> np.ndarray:
    """The calibration as law_kernel's vector C, one row per scenario (fields may be (B, 1) arrays)."""
    d = cal.damper
    fields = {
        lk.V_MAX: cal.voltage_max_v, lk.FAILSAFE_V: cal.failsafe_voltage_v, lk.PASSIVE_V: cal.passive_mr_voltage_v,
        lk.PID_P: cal.pid_p, lk.PID_I: cal.pid_i, lk.PID_D: cal.pid_d,
        lk.PID_ONE_SIDED: float(cal.pid_voltage_map == "one-sided"),
        lk.FZ_KE: cal.fuzzy_ke, lk.FZ_KDE: cal.fuzzy_kde, lk.FZ_KF: cal.fuzzy_kf,
        lk.FZ_ONE_SIDED: float(cal.fuzzy_voltage_map == "one-sided"),
        lk.C_SKY: cal.c_sky, lk.C_GROUND: cal.c_ground, lk.SH_ADD_ALPHA: cal.sh_add_alpha_rad_s,
        lk.SIGMA_A: d.sigma_a, lk.SIGMA_0: d.sigma_0, lk.SIGMA_1: d.sigma_1, lk.SIGMA_2: d.sigma_2,
        lk.SIGMA_B: d.sigma_b, lk.A0: d.a0,
    }
    out = np.empty((batch, lk.N_C))
    for index, value in fields.items():
        out[:, index] = np.broadcast_to(np.asarray(value, dtype=float).reshape(-1), (batch,))
    return out


class PassiveMR(CompiledLaw):
    """Constant voltage (default: the passive-equal 0.76 V)."""

    name, kernel_id, uses = "passive-mr", lk.PASSIVE_MR, ()
    gains_section = "passive_mr"


class PID(CompiledLaw):
    """u = P·e + I·∫e + D·ė with e = -z_b, ė = -ż_b (measured); anti-windup by conditional integration."""

    name, kernel_id, uses = "pid", lk.PID, ("body_disp_m", "body_vel_m_s")
    gains_section = "pid"

    @property
    def integral(self) -> np.ndarray:
        return self.state[:, lk.ST_INTEGRAL : lk.ST_INTEGRAL + N_CORNERS]


class Fuzzy(CompiledLaw):
    """The paper's PID-type Mamdani controller (mr_hil.controller.fuzzy), as its compiled table."""

    name, kernel_id, uses = "fuzzy", lk.FUZZY, ("body_disp_m", "body_vel_m_s")
    gains_section = "fuzzy"


class SkyhookOnOff(CompiledLaw):
    """Karnopp on-off skyhook: V_max when body velocity and stroke rate agree in sign, else 0."""

    name, kernel_id, uses = "skyhook-onoff", lk.SKYHOOK_ONOFF, ("body_vel_m_s", "deflection_rate_m_s")


class SHADD(CompiledLaw):
    """Mixed skyhook / acceleration-driven damper (Savaresi & Spelta 2007), on-off."""

    name, kernel_id, uses = "sh-add", lk.SH_ADD, ("body_vel_m_s", "body_accel_m_s2", "deflection_rate_m_s")
    gains_section = "sh_add"


class Skyhook(CompiledLaw):
    """Continuous (clipped) skyhook through the inverse LuGre map: f* = c_sky·ż_b where ż_b·ṡ > 0."""

    name, kernel_id, uses = "skyhook", lk.SKYHOOK, ("body_vel_m_s", "deflection_rate_m_s")
    gains_section = "skyhook"


class Groundhook(CompiledLaw):
    """Groundhook through the inverse LuGre map: f* = -c_ground·ẋ_w, ẋ_w = ż_b - ṡ, where dissipative."""

    name, kernel_id, uses = "groundhook", lk.GROUNDHOOK, ("body_vel_m_s", "deflection_rate_m_s")
    gains_section = "groundhook"


PREFIX_FMU = fmu_law.PREFIX  # --law fmu:PATH.fmu


class FmuLaw(Law):
    """A controller FMU (mr_hil.controller.fmu_law): one instance per scenario, one doStep per tick with the
    law's time t (0 at reset, + dt_s per update); its parameters from its calibration section. A corner
    whose inputs are not finite is stepped with 0.0 there (the FMU runs all four corners; that corner
    gets the fail-safe voltage)."""

    fmu: fmu_law.FmuDescription  # set on the class law_class makes for one FMU file

    def __init__(self, cal: Calibration, batch: int = 1):
        try:
            values = fmu_law.parameter_values(self.fmu, cal.section(self.section), cal.source, batch)
            self.runner = fmu_law.FmuRunner(self.fmu, batch, values)
        except fmu_law.FmuError as exc:
            raise LawError(f"law '{PREFIX_FMU}{self.fmu.path}': {exc}") from None
        super().__init__(cal, batch)

    def reset(self) -> None:
        self.runner.start()

    def voltage(self, dt_s: float, m: dict, ok: np.ndarray) -> np.ndarray:
        return self.runner.step(dt_s, np.concatenate([m[key] for key in self.uses], axis=1))

    def describe(self) -> dict:
        return {**super().describe(), "fmu": self.fmu.summary()}


def _fmu_law_class(spec: str) -> type[Law]:
    try:
        desc = fmu_law.describe(spec.removeprefix(PREFIX_FMU))
    except fmu_law.FmuError as exc:
        raise LawError(f"law {spec!r}: {exc}") from None
    return type(f"Fmu_{desc.model_identifier}", (FmuLaw,), {
        "name": f"{PREFIX_FMU}{desc.model_name}", "uses": desc.uses, "section": desc.section,
        "defaults": desc.defaults, "fmu": desc, "source_file": desc.path})


LAWS = {cls.name: cls for cls in (PassiveMR, PID, Fuzzy, Skyhook, SkyhookOnOff, Groundhook, SHADD)}
ENTRY_POINTS = "mr_suspension_hil.laws"  # installed packages register plug-in laws here by name
LAW_FORMS = "a built-in name, MODULE:CLASS, path/to/file.py:CLASS, fmu:PATH.fmu (a controller FMU), or a " \
            f"name registered in the '{ENTRY_POINTS}' entry-point group"


class LawError(ValueError):
    """A law that cannot be found or used (the message says which and what is allowed)."""


def _registered() -> dict:
    from importlib.metadata import entry_points  # lazy: 40 ms at start-up, only for a law named by entry point

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINTS)}


def _from_file(path: str, cls: str):
    file = Path(path)
    if not file.is_file():
        raise LawError(f"law file {path!r}: no such file")
    module_name = f"mr_suspension_hil_plugin_{abs(hash(str(file.resolve())))}"
    spec = importlib.util.spec_from_file_location(module_name, file)
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # dataclasses and pickling look modules up here
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        raise LawError(f"law file {path!r} failed to import: {exc!r}") from None
    return module


def law_class(spec: str) -> type[Law]:
    """The Law subclass a --law value names (see LAW_FORMS); LawError with what is allowed."""
    if spec in LAWS:
        return LAWS[spec]
    if spec.startswith(PREFIX_FMU):
        return _fmu_law_class(spec)
    registered = _registered() if ":" not in spec else {}
    if spec in registered:
        try:
            cls = registered[spec].load()
        except Exception as exc:
            raise LawError(f"law {spec!r} (entry point {registered[spec].value}) failed to load: {exc!r}") from None
        where = f"entry point {spec!r}"
    elif ":" in spec:
        source, _, name = spec.rpartition(":")
        if source.endswith(".py"):
            module = _from_file(source, name)
        else:
            try:
                module = importlib.import_module(source)
            except Exception as exc:
                raise LawError(f"law {spec!r}: module {source!r} failed to import: {exc!r}") from None
        cls = getattr(module, name, None)
        if cls is None:
            raise LawError(f"law {spec!r}: {source} has no {name!r}")
        where = spec
    else:
        known = ", ".join([*LAWS, *registered])
        near = closest(spec, [*LAWS, *registered])
        hint = f"did you mean {near!r}? " if near else ""
        raise LawError(f"unknown law {spec!r}; {hint}allowed: {known}; or {LAW_FORMS}")
    if not (isinstance(cls, type) and issubclass(cls, Law)):
        raise LawError(f"law {where}: {cls!r} is not a subclass of mr_hil.controller.laws.Law")
    return cls


def relative_to(spec: str, base: Path) -> str:
    """A --law value with its file (path/to/file.py:CLASS, fmu:PATH.fmu) made absolute, relative to `base`
    (the folder of the campaign or sweep file that names it)."""
    if spec.startswith(PREFIX_FMU):
        path = spec.removeprefix(PREFIX_FMU)
        return spec if Path(path).is_absolute() else f"{PREFIX_FMU}{(base / path).resolve()}"
    source, sep, name = spec.rpartition(":")
    if sep and source.endswith(".py") and not Path(source).is_absolute():
        return f"{(base / source).resolve()}:{name}"
    return spec


def calibration_sections(spec: str) -> dict:
    """What load_calibration(extra=...) needs for this law: its own section and defaults."""
    cls = law_class(spec)
    return {cls.section: dict(cls.defaults)} if cls.section else {}


def make_law(spec: str, cal: Calibration, batch: int = 1) -> Law:
    """An instance of the law a --law value names (a built-in name or a plug-in, see law_class)."""
    return law_class(spec)(cal, batch)


def warm() -> None:
    """Compile (or load from the cache) the law kernel, for jit.warm()."""
    law = make_law("pid", load_calibration())
    law.update(0.002, {k: np.zeros((1, N_CORNERS)) for k in INPUTS})
    law.update_corners(0.002, np.zeros((4, N_CORNERS)), np.zeros(N_CORNERS))
