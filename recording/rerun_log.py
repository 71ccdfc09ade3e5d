"""rerun: one recording from both processes, a 3D car, and a default blueprint.

Both processes use the same application id and a recording id derived from the bench (bus
and port) and the plant's run id (announced in the RunInfo frame), so a plant and a
controller started for the same run land in one recording without anyone typing an id;
`--recording-id` overrides it. Data go on the plant's simulated timeline `sim_time` (carried
over CAN in PlantStatus.SimTime), loop timing also on a wall-clock timeline `wall_time`.

Logging is columnar: each process writes one row of per-tick values into a preallocated
buffer; every FLUSH_S of simulated time the rows go, as one chunk per entity
(`rr.send_columns`), to a background thread that converts and sends them. The loop pays a row
copy per tick; the ~0.1-0.3 ms per send is off the loop's thread.
Nothing here knows CAN or the plant's internals: it is given numbers.
"""

from __future__ import annotations

import argparse
import math
import uuid

import numpy as np

APPLICATION_ID = "mr_suspension_hil"
CORNERS = ("FL", "FR", "RL", "RR")
CORNER_COLORS = {"FL": (31, 119, 180), "FR": (255, 127, 14), "RL": (44, 160, 44), "RR": (214, 39, 40)}
FLUSH_S = 0.25
_NAMESPACE = uuid.UUID("4d1c3a5e-8f0b-4c1e-9a7d-2b6f0e5c9d31")
WHEEL_RADIUS_M = 0.30
BODY_HEIGHT_M = 0.45
RIDE_HEIGHT_M = 0.65  # body centre above the wheel centres at rest


def add_rerun_arguments(ap: argparse.ArgumentParser) -> None:
    """rerun's standard flags (rr.script_add_args) plus the shared recording id."""
    import rerun as rr

    group = ap.add_argument_group("rerun (off unless one of --save, --connect, --serve, --url, --stdout is given)")
    rr.script_add_args(group)
    group.add_argument("--recording-id", metavar="ID", default=None,
                       help="rerun recording id (default: derived from the bus and the plant's run id, "
                            "so both processes of one run share it)")


def enabled(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "save", None) or getattr(args, "connect", False) or getattr(args, "serve", False)
                or getattr(args, "stdout", False) or getattr(args, "url", None))


def recording_id(bench: str, run_id: int) -> str:
    return str(uuid.uuid5(_NAMESPACE, f"{APPLICATION_ID}|{bench}|{run_id}"))


def start(args: argparse.Namespace, rec_id: str, *, save_suffix: str = ""):
    """Open the recording with rerun's script helpers; returns the RecordingStream."""
    import rerun as rr

    if save_suffix and getattr(args, "save", None):
        root, dot, ext = args.save.rpartition(".")
        args = argparse.Namespace(**{**vars(args), "save": f"{root}{save_suffix}.{ext}" if dot else args.save + save_suffix})
    if getattr(args, "save", None):
        from pathlib import Path

        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
    rec = rr.script_setup(args, APPLICATION_ID, recording_id=args.recording_id or rec_id,
                          default_blueprint=blueprint())
    return rec


def stop(args: argparse.Namespace, rec) -> None:
    import rerun as rr

    if rec is not None:
        rec.flush()
        rr.script_teardown(args)


def blueprint():
    """The default layout: the car in 3D, body motion, voltages per corner, deflections, timing."""
    import rerun.blueprint as rrb

    voltage_views = [rrb.TimeSeriesView(name=f"{c} voltage: commanded / applied [V]", origin=f"/corners/{c}/voltage")
                     for c in CORNERS]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="Car over the road", origin="/world",
                                  eye_controls=rrb.EyeControls3D(position=[-6.0, 7.0, 3.0], look_target=[0.0, 0.0, 0.8],
                                                                 eye_up=[0, 0, 1], tracking_entity="/world/car/body")),
                rrb.TimeSeriesView(name="Body: heave [m], pitch and roll [rad]", origin="/body"),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.Grid(*voltage_views, grid_columns=2),
                rrb.TimeSeriesView(name="Suspension deflection [m]", origin="/corners/deflection"),
                rrb.Tabs(
                    rrb.TimeSeriesView(name="Road under each wheel [m]", origin="/road"),
                    rrb.TimeSeriesView(name="Damper force [N]", origin="/corners/damper_force"),
                    rrb.TimeSeriesView(name="Body acceleration [m/s²]", origin="/corners/body_acceleration"),
                    rrb.TimeSeriesView(name="Fail-safe flags (plant, ECU)", origin="/failsafe"),
                    rrb.TimeSeriesView(name="Controller loop [us]", origin="/controller/loop"),
                ),
                row_shares=[3, 2, 2],
            ),
            column_shares=[1, 1],
        ),
        collapse_panels=True,
    )


def body_quaternion(pitch_rad, roll_rad) -> np.ndarray:
    """Body orientation (x, y, z, w) in the viewer's frame (x forward, y left, z up).

    Positive pitch lifts the front: a rotation about -y; positive roll lifts the right side
    (y < 0): a rotation about -x. The quaternion is Ry(-pitch) * Rx(-roll).
    """
    hp, hr = -np.asarray(pitch_rad) / 2, -np.asarray(roll_rad) / 2
    return np.column_stack([np.sin(hr) * np.cos(hp), np.cos(hr) * np.sin(hp), -np.sin(hr) * np.sin(hp),
                            np.cos(hr) * np.cos(hp)])


def _series(rec, path: str, names, colors, width: float = 1.5) -> None:
    import rerun as rr

    names = [names] if isinstance(names, str) else list(names)
    colors = [colors] if isinstance(colors[0], int) else list(colors)
    rec.log(path, rr.SeriesLines(names=names, colors=colors, widths=[width] * len(names)), static=True)


class _Sender:
    """Sends columns from a background thread, so the loop only copies arrays into a queue."""

    def __init__(self, rec):
        import queue
        import sys
        import threading

        self.rec = rec
        self.queue: queue.Queue = queue.Queue()
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))  # the loop thread gets the GIL back fast
        self.thread = threading.Thread(target=self._run, name="rerun-sender", daemon=True)
        self.thread.start()

    def put(self, job) -> None:
        self.queue.put(job)

    def _run(self) -> None:
        while True:
            job = self.queue.get()
            if job is None:
                return
            job(self.rec)

    def close(self) -> None:
        self.queue.put(None)
        self.thread.join(timeout=30)


class _Buffer:
    """Rows of per-tick values; full or due buffers go to the sender as one chunk per entity."""

    def __init__(self, sender: _Sender, layout: dict[str, int], capacity: int = 4096, wall: bool = False):
        self.sender, self.capacity, self.wall = sender, capacity, wall
        self.layout = layout  # entity path -> number of series
        self.width = sum(layout.values())
        self.rows = np.zeros((capacity, self.width))
        self.time = np.zeros(capacity)
        self.wall_time = np.zeros(capacity)
        self.n = 0
        self.last_flush_t = -math.inf

    def flush(self, extra=None) -> None:
        if self.n == 0:
            return
        n = self.n
        rows, t = self.rows[:n].copy(), self.time[:n].copy()
        wall = self.wall_time[:n].copy() if self.wall else None
        layout = self.layout
        self.n = 0

        def job(rec):
            import rerun as rr

            indexes = [rr.TimeColumn("sim_time", duration=t)]
            if wall is not None:
                indexes.append(rr.TimeColumn("wall_time", timestamp=wall))
            col = 0
            for path, width in layout.items():
                values = rows[:, col] if width == 1 else rows[:, col : col + width]
                if not path.startswith("/_"):  # "/_..." columns are helpers (e.g. wheel heights for 3D)
                    rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=values))
                col += width
            if extra is not None:
                extra(rec, t, rows)

        self.sender.put(job)


PLANT_LAYOUT = {
    "/body/heave": 1, "/body/pitch": 1, "/body/roll": 1, "/road": 4,
    "/corners/body_displacement": 4, "/corners/body_velocity": 4, "/corners/body_acceleration": 4,
    "/corners/deflection": 4, "/corners/deflection_rate": 4, "/corners/damper_force": 4,
    **{f"/corners/{c}/voltage/applied": 1 for c in CORNERS}, "/failsafe/plant": 4, "/_wheels": 4,
}
PLANT_QUANTITIES = {"body_displacement": "m", "body_velocity": "m/s", "body_acceleration": "m/s²",
                    "deflection": "m", "deflection_rate": "m/s", "damper_force": "N"}
CONTROLLER_LAYOUT = {**{f"/corners/{c}/voltage/commanded": 1 for c in CORNERS}, "/failsafe/controller": 4,
                     "/controller/loop": 3}


class PlantLog:
    """What the plant streams: road, body motion, per-corner signals, applied voltage, 3D car."""

    def __init__(self, rec, params, road, speed_mps: float):
        import rerun as rr

        self.rec, self.p, self.speed = rec, params, speed_mps
        colors = [CORNER_COLORS[c] for c in CORNERS]
        rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        _series(rec, "/body/heave", "heave x5 [m]", (0, 0, 0))
        _series(rec, "/body/pitch", "pitch x6 [rad] (+ front up)", (120, 80, 200))
        _series(rec, "/body/roll", "roll x7 [rad] (+ right up)", (0, 150, 150))
        _series(rec, "/road", [f"road {c} [m]" for c in CORNERS], colors)
        for q, unit in PLANT_QUANTITIES.items():
            _series(rec, f"/corners/{q}", [f"{c} {q.replace('_', ' ')} [{unit}]" for c in CORNERS], colors)
        for c in CORNERS:
            _series(rec, f"/corners/{c}/voltage/applied", f"{c} applied by the plant [V]", CORNER_COLORS[c], 2.5)
        _series(rec, "/failsafe/plant", [f"{c} plant fail-safe" for c in CORNERS], colors)
        self._static_scene(road)
        self.sender = _Sender(rec)
        self.buf = _Buffer(self.sender, PLANT_LAYOUT)

    def _static_scene(self, road) -> None:
        import rerun as rr

        p = self.p
        length = p.a_m + p.b_m + 1.2
        width = p.c_m + p.d_m + 0.3
        centre_x = (p.a_m - p.b_m) / 2  # box centre relative to the COG
        centre_y = (p.c_m - p.d_m) / 2  # left track at +c, right at -d (x forward, y left)
        self.rec.log("/world/car/body", rr.Boxes3D(centers=[[centre_x, centre_y, 0]], half_sizes=[[length / 2, width / 2,
                     BODY_HEIGHT_M / 2]], colors=[(90, 110, 140)], fill_mode="solid"), static=True)
        for c in CORNERS:
            self.rec.log(f"/world/car/wheel_{c}", rr.Cylinders3D(lengths=[0.22], radii=[WHEEL_RADIUS_M],
                         rotation_axis_angles=[rr.RotationAxisAngle(axis=[1, 0, 0], degrees=90)],
                         colors=[CORNER_COLORS[c]]), static=True)
        x = road.distance_m[:: max(1, len(road.distance_m) // 4000)]
        left, right = road.tracks(x)
        self.rec.log("/world/road", rr.LineStrips3D([np.column_stack([x, np.full_like(x, p.c_m), left]),
                                                    np.column_stack([x, np.full_like(x, -p.d_m), right])],
                                                   colors=[(120, 120, 120)], radii=0.02), static=True)

    def _wheel_xy(self):
        p = self.p
        return [(p.a_m, p.c_m), (p.a_m, -p.d_m), (-p.b_m, p.c_m), (-p.b_m, -p.d_m)]

    def add(self, t, signals: dict) -> None:
        """Samples at sim times t (n,): signals maps each PLANT_LAYOUT path to an (n,) or (n, 4) array."""
        cols = [np.asarray(signals[path], dtype=float).reshape(len(t), -1) for path in PLANT_LAYOUT]
        self.add_rows(np.asarray(t, dtype=float), np.hstack(cols))

    def add_rows(self, t, rows) -> None:
        """Samples of PLANT_LAYOUT columns (n, width) at sim times t (n,)."""
        b = self.buf
        for start in range(0, len(t), b.capacity):
            chunk_t, chunk = t[start : start + b.capacity], rows[start : start + b.capacity]
            n = len(chunk_t)
            if b.n + n > b.capacity:
                self.flush()
            b.time[b.n : b.n + n], b.rows[b.n : b.n + n] = chunk_t, chunk
            b.n += n
            if chunk_t[-1] - b.last_flush_t >= FLUSH_S:
                self.flush()
                b.last_flush_t = chunk_t[-1]

    def flush(self) -> None:
        speed, a_m, wheel_xy = self.speed, self.p.a_m, self._wheel_xy()
        layout = list(PLANT_LAYOUT)
        i_heave, i_pitch, i_roll = (layout.index(k) for k in ("/body/heave", "/body/pitch", "/body/roll"))
        i_wheels = sum(PLANT_LAYOUT[k] for k in layout[: layout.index("/_wheels")])

        def transforms(rec, t, rows):
            import rerun as rr

            n = len(t)
            heave, pitch, roll = rows[:, i_heave], rows[:, i_pitch], rows[:, i_roll]
            index = [rr.TimeColumn("sim_time", duration=t)]
            quat = body_quaternion(pitch, roll)
            x = speed * t - a_m  # the front axle is at road distance V t
            rec.send_columns("/world/car/body", indexes=index, columns=rr.Transform3D.columns(
                translation=np.column_stack([x, np.zeros(n), WHEEL_RADIUS_M + RIDE_HEIGHT_M + heave]), quaternion=quat))
            for j, ((wx, wy), c) in enumerate(zip(wheel_xy, CORNERS)):
                rec.send_columns(f"/world/car/wheel_{c}", indexes=index, columns=rr.Transform3D.columns(
                    translation=np.column_stack([x + wx, np.full(n, wy), WHEEL_RADIUS_M + rows[:, i_wheels + j]])))

        self.buf.flush(extra=transforms)

    def close(self) -> None:
        self.flush()
        self.sender.close()


class ControllerLog:
    """What the ECU streams: commanded voltages, fail-safe flags, loop timing (sim and wall time)."""

    def __init__(self, rec):
        for c in CORNERS:
            _series(rec, f"/corners/{c}/voltage/commanded", f"{c} commanded by the ECU [V]",
                    tuple(v // 2 for v in CORNER_COLORS[c]), 1.0)
        _series(rec, "/failsafe/controller", [f"{c} ECU fail-safe" for c in CORNERS],
                [tuple(v // 2 for v in CORNER_COLORS[c]) for c in CORNERS])
        _series(rec, "/controller/loop", ["period [us]", "wake-up lateness [us]", "compute [us]"],
                [(0, 0, 0), (214, 39, 40), (31, 119, 180)])
        self.sender = _Sender(rec)
        self.buf = _Buffer(self.sender, CONTROLLER_LAYOUT, wall=True)

    def add(self, sim_time_s: float, wall_time_s: float, voltages, failsafe, period_s, lateness_s, compute_s) -> None:
        b = self.buf
        i = b.n
        b.time[i], b.wall_time[i] = sim_time_s, wall_time_s
        row = b.rows[i]
        row[0:4] = voltages
        row[4:8] = failsafe
        row[8], row[9], row[10] = period_s * 1e6, lateness_s * 1e6, compute_s * 1e6
        b.n += 1
        if b.n == b.capacity or sim_time_s - b.last_flush_t >= FLUSH_S or sim_time_s < b.last_flush_t:
            b.flush()
            b.last_flush_t = sim_time_s

    def close(self) -> None:
        self.buf.flush()
        self.sender.close()
