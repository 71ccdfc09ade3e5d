"""rerun: one recording from both processes, a 3D car, and a default blueprint.

Both processes use the same application id and a recording id derived from the bench (bus
and port) and the plant's run id (announced in the RunInfo frame), so a plant and a
controller started for the same run land in one recording without anyone typing an id;
`--recording-id` overrides it. Data go on the plant's simulated timeline `sim_time` (carried
over CAN in PlantStatus.SimTime), loop timing also on a wall-clock timeline `wall_time`.

The loop writes one row of numbers per sample into shared memory; a recorder child process
converts and sends them (mr_hil.recording.recorder), so logging costs the loop a row copy and no
viewer can hold up a run. This module imports neither rerun nor the child's code.
"""

from __future__ import annotations

import sys
import uuid
from pathlib import Path

import numpy as np

from mr_hil.dbc import CORNERS

from .options import DEFAULT_URL, RerunOptions, RunContext
from .recorder import Recorder

APPLICATION_ID = "mr_suspension_hil"
_NAMESPACE = uuid.UUID("4d1c3a5e-8f0b-4c1e-9a7d-2b6f0e5c9d31")

# Per-sample series, by entity path: number of values (corners in the order FL, FR, RL, RR).
PLANT_LAYOUT = {
    "/body/heave": 1, "/body/pitch": 1, "/body/roll": 1, "/road": 4,
    "/corners/body_displacement": 4, "/corners/body_velocity": 4, "/corners/body_acceleration": 4,
    "/corners/deflection": 4, "/corners/deflection_rate": 4, "/corners/damper_force": 4,
    **{f"/corners/{c}/voltage/applied": 1 for c in CORNERS}, "/failsafe/plant": 4, "/_wheels": 4,
    "/plant/loop": 1,
}
# Series the plant may leave out (recorded as absent): step lateness [us] in real time.
PLANT_OPTIONAL = {"/plant/loop"}
PLANT_QUANTITIES = {"body_displacement": "m", "body_velocity": "m/s", "body_acceleration": "m/s²",
                    "deflection": "m", "deflection_rate": "m/s", "damper_force": "N"}
CONTROLLER_LAYOUT = {**{f"/corners/{c}/voltage/commanded": 1 for c in CORNERS}, "/failsafe/controller": 4,
                     "/controller/loop": 3}


def recording_id(bench: str, run_id: int) -> str:
    return str(uuid.uuid5(_NAMESPACE, f"{APPLICATION_ID}|{bench}|{run_id}"))


class Session:
    """Where one recording goes (from rerun's options) and what it is about; no rerun here. The recorders
    start when a PlantLog or ControllerLog opens."""

    def __init__(self, options: RerunOptions, rec_id: str, context: RunContext = RunContext(), *,
                 save_suffix: str = ""):
        save = options.save
        if save and save_suffix:
            root, dot, ext = save.rpartition(".")
            save = f"{root}{save_suffix}.{ext}" if dot else save + save_suffix
        if save:
            Path(save).parent.mkdir(parents=True, exist_ok=True)
        url = options.url
        if options.serve:
            # lazy: serve takes SIGTERM from the node's life (cantools, python-can: 0.3 s); only --serve needs it
            from .serve import ensure_server

            try:
                url = ensure_server(options.bind, options.serve_port, options.web_viewer_port)
            except (OSError, RuntimeError) as exc:  # one line; the run goes on (and --save, if given)
                print(f"rerun: --serve: {exc}; no live view for this run", file=sys.stderr, flush=True)
        elif options.connect and url is None:
            url = DEFAULT_URL
        self.sinks = {"save": save, "url": url, "stdout": options.stdout}
        self.recording_id = options.recording_id or rec_id
        self.context = {"law": context.law, "lockstep": context.lockstep, "vertical_scale": options.vertical_scale,
                        "dt_s": context.dt_s, "duration_s": context.duration_s, "bus": context.bus}
        self.recorders: list = []

    def recorder(self, setup: dict, width: int, wait_when_full: bool, prefault: bool = True):
        """The recorder child for one log, or a stand-in that records nothing when no sink is left."""
        if not any(self.sinks.values()):
            return _NoRecorder()
        self.recorders.append(Recorder(setup, width, wait_when_full=wait_when_full, prefault=prefault))
        return self.recorders[-1]

    def setup(self, kind: str, layout: dict, **extra) -> dict:
        return {"kind": kind, "application_id": APPLICATION_ID, "recording_id": self.recording_id,
                "sinks": self.sinks, "layout": list(layout.items()), **self.context, **extra}


class _NoRecorder:
    dropped = 0

    def put(self, rows) -> None:
        pass

    def put_row(self, *values) -> None:
        pass

    def close(self, hurry: bool = False, wait: bool = True) -> None:
        pass


start = Session  # a recording from rerun's options


def stop(session: Session | None, *, hurry: bool = False) -> None:
    """Close every log of the session, bounded (see mr_hil.recording.recorder); hurry after Ctrl-C / SIGTERM."""
    for rec in session.recorders if session is not None else ():
        rec.close(hurry=hurry)


class _Log:
    recorder: Recorder | _NoRecorder

    def close(self, hurry: bool = False, wait: bool = True) -> None:
        """hurry: after Ctrl-C / SIGTERM; wait=False: return now, the process waits at its exit."""
        self.recorder.close(hurry, wait)


class PlantLog(_Log):
    """What the plant streams: road, body motion, per-corner signals, applied voltage, 3D car."""

    def __init__(self, session: Session, params, road, speed_mps: float, *, wait_when_full: bool = False):
        x = road.distance_m[:: max(1, len(road.distance_m) // 4000)]
        left, right = road.tracks(x)
        context = session.context
        setup = session.setup(
            "plant", PLANT_LAYOUT, speed_mps=speed_mps, road_name=road.name, quantities=PLANT_QUANTITIES,
            voltage_max_v=params.lugre.voltage_max_v,
            geometry={"a_m": params.a_m, "b_m": params.b_m, "c_m": params.c_m, "d_m": params.d_m},
            road={"x_m": np.asarray(x, float), "left_m": np.asarray(left, float), "right_m": np.asarray(right, float)},
            mode="lockstep" if context["lockstep"] else "real time" if context["bus"] else "offline",
            vertical_scale=context["vertical_scale"] or 1.0, dt_s=context["dt_s"] or 0.001,
            duration_s=context["duration_s"] or road.default_duration_s,
        )
        width = 1 + sum(PLANT_LAYOUT.values())
        self.recorder = session.recorder(setup, width, wait_when_full)
        self._block = np.empty((256, width))  # reused: no allocation per window

    def add(self, t, signals: dict) -> None:
        """Samples at sim times t (n,): signals maps each PLANT_LAYOUT path to an (n,) or (n, 4) array
        (a path of PLANT_OPTIONAL may be missing)."""
        n = len(t)
        cols = [np.asarray(t, dtype=float).reshape(n, 1)]
        for path, width in PLANT_LAYOUT.items():
            v = signals.get(path)
            if v is None:
                if path not in PLANT_OPTIONAL:
                    raise KeyError(f"PlantLog.add: no signal {path!r}")
                cols.append(np.full((n, width), np.nan))
            else:
                cols.append(np.asarray(v, dtype=float).reshape(n, width))  # methods: np.reshape() costs more
        block = np.concatenate(cols, axis=1, out=self._block[:n] if n <= len(self._block) else None)
        self.recorder.put(block)


class ControllerLog(_Log):
    """What the ECU streams: commanded voltages, fail-safe flags, loop timing (sim and wall time)."""

    def __init__(self, session: Session, *, wait_when_full: bool = False):
        setup = session.setup("controller", CONTROLLER_LAYOUT)
        # Opened inside the ECU's loop (when the plant's run id arrives): no 2 ms of page touching in one tick
        self.recorder = session.recorder(setup, 2 + sum(CONTROLLER_LAYOUT.values()), wait_when_full, prefault=False)

    def add(self, sim_time_s: float, wall_time_s: float, voltages, failsafe, period_s, lateness_s, compute_s) -> None:
        if hasattr(voltages, "tolist"):  # numpy arrays: a list unpacks into the struct twice as fast
            voltages, failsafe = voltages.tolist(), np.asarray(failsafe, dtype=float).tolist()
        self.recorder.put_row(sim_time_s, wall_time_s, *voltages, *failsafe, period_s * 1e6, lateness_s * 1e6,
                              compute_s * 1e6)
