"""What the viewer shows: series styling, the 3D car over the road, run summaries, the blueprint.

Runs in the recorder process (mr_hil.recording.recorder), which hands it rows of numbers as the
plant and the controller produced them; this is the only module that draws anything.

The 3D view is drawn in the car's own frame `/world/car`, which moves along the road with the
car: the view's origin is that frame, so one fixed eye position frames the car and follows
it, with no tracking and nothing for the viewer to re-frame. Vertical motion (road, wheels,
body heave, pitch and roll) can be exaggerated by a labelled factor; the plots stay in true
units.
"""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from mr_hil.dbc import CORNERS

CORNER_COLORS = {"FL": (31, 119, 180), "FR": (255, 127, 14), "RL": (44, 160, 44), "RR": (214, 39, 40)}

# Visual geometry (the parameter file gives the axle and track positions; these only draw).
WHEEL_RADIUS_M = 0.30
WHEEL_WIDTH_M = 0.22
BODY_HEIGHT_M = 0.40
RIDE_HEIGHT_M = 0.85  # body centre above the wheel centres at rest: room for exaggerated strokes
TRACK_WIDTH_M = 0.32
ROAD_MARGIN_M = 30.0
SCENE_DT_S = 0.01  # the 3D scene's sample time
STRUT_INBOARD_M = 0.22  # struts drawn inboard of the wheels, so the wheel does not hide them
# The eye, in the car's frame (x forward, y left, z up, origin on the road under the COG):
# ahead and to the left, above the roof, so that both tracks and the road ahead show.
EYE_M = (3.6, 2.7, 1.9)
LOOK_AT_M = (-0.4, -0.3, 0.8)
ECU_MARK_M = (0.0, 0.0, 2.3)  # where the ECU's fail-safe label floats, in the car's frame
NOTE_M = (0.0, 0.0, 2.75)  # ... and the scale's

APPLIED = (255, 178, 90)  # a wide light band: what the plant applied (drawn first: "applied" < "commanded")
COMMANDED = (25, 25, 25)  # a thin dark line on top of it: what the ECU commanded
PLANT_FAILSAFE = (220, 20, 60)
ECU_FAILSAFE = (150, 0, 200)
# Damper colour by voltage: soft (dark blue) to firm (yellow), as viridis; fail-safe is red.
_RAMP = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], dtype=float)


def voltage_colors(voltage_v, voltage_max_v: float, failsafe=None) -> np.ndarray:
    """RGB per sample: the ramp by voltage in [0, V_max], fail-safe samples in PLANT_FAILSAFE."""
    x = np.clip(np.asarray(voltage_v, dtype=float) / voltage_max_v, 0, 1) * (len(_RAMP) - 1)
    i = np.minimum(x.astype(int), len(_RAMP) - 2)
    f = (x - i)[..., None]
    rgb = (_RAMP[i] * (1 - f) + _RAMP[i + 1] * f).astype(np.uint8)
    if failsafe is not None:
        rgb[np.asarray(failsafe, dtype=bool)] = PLANT_FAILSAFE
    return rgb


def body_quaternion(pitch_rad, roll_rad) -> np.ndarray:
    """Body orientation (x, y, z, w) in the viewer's frame (x forward, y left, z up).

    Positive pitch lifts the front: a rotation about -y; positive roll lifts the right side
    (y < 0): a rotation about -x. The quaternion is Ry(-pitch) * Rx(-roll).
    """
    hp, hr = -np.asarray(pitch_rad) / 2, -np.asarray(roll_rad) / 2
    return np.column_stack([np.sin(hr) * np.cos(hp), np.cos(hr) * np.sin(hp), -np.sin(hr) * np.sin(hp),
                            np.cos(hr) * np.cos(hp)])


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate points v (n, 3) by unit quaternions q (n, 4) as (x, y, z, w)."""
    u, w = q[:, :3], q[:, 3:]
    return v + 2 * np.cross(u, np.cross(u, v) + w * v)


class Streams:
    """One or more recording streams that get the same data (a file and a viewer, say)."""

    def __init__(self, streams):
        self.streams = streams

    def log(self, path, *what, static=False):
        for s in self.streams:
            s.log(path, *what, static=static)

    def send_columns(self, path, indexes, columns):
        for s in self.streams:
            s.send_columns(path, indexes=indexes, columns=columns)


def _series(rec, path: str, names, colors, widths=1.5) -> None:
    names = [names] if isinstance(names, str) else list(names)
    colors = [colors] if isinstance(colors[0], int) else list(colors)
    rec.log(path, rr.SeriesLines(names=names, colors=colors, widths=[widths] * len(names)), static=True)


class _Columns:
    """Rows of a layout (column 0 sim time[, column 1 wall time], then the layout's series)."""

    def __init__(self, layout: list[tuple[str, int]], wall: bool):
        self.layout, self.wall = layout, wall
        self.slices, col = {}, 2 if wall else 1
        for path, width in layout:
            self.slices[path] = slice(col, col + width)
            col += width

    def get(self, rows: np.ndarray, path: str) -> np.ndarray:
        s = self.slices[path]
        return rows[:, s.start] if s.stop - s.start == 1 else rows[:, s]

    def voltages(self, rows: np.ndarray, which: str) -> np.ndarray:
        """(n, 4): the corners' voltages, "applied" or "commanded"."""
        return np.column_stack([self.get(rows, f"/corners/{c}/voltage/{which}") for c in CORNERS])

    def indexes(self, rows: np.ndarray):
        idx = [rr.TimeColumn("sim_time", duration=rows[:, 0])]
        if self.wall:
            idx.append(rr.TimeColumn("wall_time", timestamp=rows[:, 1]))
        return idx

    def send_scalars(self, rec, rows: np.ndarray) -> None:
        indexes = self.indexes(rows)
        for path, _ in self.layout:
            values = self.get(rows, path)
            if path.startswith("/_") or np.isnan(values).all():  # helpers, and optional series not given
                continue
            rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=values))


def _send_overlays(rec, name: str, index, voltages: np.ndarray, flags: np.ndarray) -> None:
    """Per corner, the voltage where its fail-safe flag is set, NaN elsewhere (a gap in the plot); nothing
    for a corner without fail-safe in the chunk (so a clean run's legends do not list it)."""
    for c, v, f in zip(CORNERS, voltages.T, flags.T > 0.5):
        if f.any():
            rec.send_columns(f"/corners/{c}/voltage/{name}", indexes=index,
                             columns=rr.Scalars.columns(scalars=np.where(f, v, np.nan)))


def _count_failsafe(st: dict, flags: np.ndarray) -> None:
    """Fail-safe episodes (rising edges) and samples per corner so far, from 0/1 flags (n, 4)."""
    f = np.vstack([st["fs_last"][None, :], flags]) > 0.5
    st["fs_episodes"] += np.sum(f[1:] & ~f[:-1], axis=0)
    st["fs_samples"] += np.sum(f[1:], axis=0)
    st["fs_last"] = flags[-1].copy()


class PlantScene:
    """The plant's part: road, body motion, per-corner signals, applied voltage, the 3D car."""

    def __init__(self, rec, setup: dict):
        self.rec, self.s = rec, setup
        self.cols = _Columns(setup["layout"], wall=False)
        g = setup["geometry"]
        self.k = setup["vertical_scale"]
        self.speed = setup["speed_mps"]
        self.vmax = setup["voltage_max_v"]
        self.wheel_xy = np.array([(g["a_m"], g["c_m"]), (g["a_m"], -g["d_m"]), (-g["b_m"], g["c_m"]),
                                  (-g["b_m"], -g["d_m"])])
        self.a_m = g["a_m"]
        strut_y = self.wheel_xy[:, 1] - np.sign(self.wheel_xy[:, 1]) * STRUT_INBOARD_M
        self.strut_top = np.column_stack([self.wheel_xy[:, 0], strut_y, np.full(4, -BODY_HEIGHT_M / 2)])
        self.stats = {"rows": 0, "t": 0.0, "peak_heave": 0.0, "peak_pitch": 0.0, "peak_roll": 0.0,
                      "fs_samples": np.zeros(4, int), "fs_episodes": np.zeros(4, int),
                      "fs_last": np.zeros(4), "late": 0, "late_max": 0.0}

    # -- once -------------------------------------------------------------------------------------
    def static(self) -> None:
        rec, colors = self.rec, [CORNER_COLORS[c] for c in CORNERS]
        _series(rec, "/body/heave", "heave x5 [m]", (0, 0, 0), 2.0)
        _series(rec, "/body/pitch", "pitch x6 [rad] (+ front up)", (120, 80, 200), 2.0)
        _series(rec, "/body/roll", "roll x7 [rad] (+ right up)", (0, 150, 150), 2.0)
        _series(rec, "/road", [f"road {c} [m]" for c in CORNERS], colors, 2.0)
        for q, unit in self.s["quantities"].items():
            _series(rec, f"/corners/{q}", [f"{c} {q.replace('_', ' ')} [{unit}]" for c in CORNERS], colors, 2.0)
        for c in CORNERS:
            _series(rec, f"/corners/{c}/voltage/applied", "applied by the plant", APPLIED, 7.0)
            _series(rec, f"/corners/{c}/voltage/plant_failsafe", "plant in fail-safe", PLANT_FAILSAFE, 3.5)
        _series(rec, "/failsafe/plant", [f"{c} plant fail-safe" for c in CORNERS], colors)
        _series(rec, "/plant/loop", "plant step lateness [us]", (120, 120, 120))
        self._scene()

    def _scene(self) -> None:
        rec, g, k = self.rec, self.s["geometry"], self.k
        rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        length, width = g["a_m"] + g["b_m"] + 1.2, g["c_m"] + g["d_m"] + 0.3
        cx, cy = (g["a_m"] - g["b_m"]) / 2, (g["c_m"] - g["d_m"]) / 2  # box centre relative to the COG
        rec.log("/world/car/rest", rr.Boxes3D(  # the body at rest, as an outline: its motion shows against it
            centers=[[cx, cy, WHEEL_RADIUS_M + RIDE_HEIGHT_M]], half_sizes=[[length / 2, width / 2, BODY_HEIGHT_M / 2]],
            colors=[(120, 120, 120)], radii=0.006, fill_mode="majorwireframe"), static=True)
        rec.log("/world/car/body/shell", rr.Boxes3D(
            centers=[[cx, cy, 0], [cx - 0.35, cy, BODY_HEIGHT_M / 2 + 0.16]],
            half_sizes=[[length / 2, width / 2, BODY_HEIGHT_M / 2], [1.0, width / 2 - 0.12, 0.16]],
            colors=[(92, 116, 150), (60, 78, 104)], fill_mode="solid"), static=True)
        rec.log("/world/car/wheels", rr.Cylinders3D.from_fields(  # the four wheels; their centres per sample
            lengths=[WHEEL_WIDTH_M] * 4, radii=[WHEEL_RADIUS_M] * 4, colors=[(40, 40, 40)] * 4, fill_mode="solid",
            rotation_axis_angles=[rr.RotationAxisAngle(axis=[1, 0, 0], degrees=90)] * 4), static=True)
        for c in CORNERS:
            rec.log(f"/world/car/damper_{c}", rr.Boxes3D.from_fields(fill_mode="solid", labels=[f"{c} fail-safe"]),
                    static=True)
        note = f"vertical motion ×{k:g}" if k != 1 else "true scale"
        rec.log("/world/car/note", rr.Points3D([NOTE_M], radii=0.001,
                                               labels=[note], colors=[(60, 60, 60)], show_labels=True), static=True)
        road = self.s["road"]
        # the road as given, held flat for ROAD_MARGIN_M either side (before the start, after the end)
        x = np.concatenate([[road["x_m"][0] - ROAD_MARGIN_M], road["x_m"], [road["x_m"][-1] + ROAD_MARGIN_M]])
        left, right = (np.concatenate([[z[0]], z, [z[-1]]]) for z in (road["left_m"], road["right_m"]))
        y_left, y_right = g["c_m"], -g["d_m"]
        span = (x[0], x[-1])
        # the road surface, a little below the tracks, striped every metre so that motion shows
        edge = np.array([y_left + 0.8, y_right - 0.8])
        xs = np.arange(np.floor(span[0]), np.ceil(span[1]) + 1.0, 1.0)
        verts, tris, cols = [], [], []
        for i, (x0, x1) in enumerate(zip(xs[:-1], xs[1:])):
            base = len(verts)
            verts += [(x0, edge[0], -0.01), (x0, edge[1], -0.01), (x1, edge[0], -0.01), (x1, edge[1], -0.01)]
            tris += [(base, base + 1, base + 2), (base + 1, base + 3, base + 2)]
            cols += [(200, 200, 194) if i % 2 else (178, 178, 172)] * 4
        rec.log("/world/road/surface", rr.Mesh3D(vertex_positions=verts, triangle_indices=tris, vertex_colors=cols,
                                                 vertex_normals=[(0, 0, 1)] * len(verts)), static=True)
        for name, y0, z in (("left", y_left, left), ("right", y_right, right)):
            rec.log(f"/world/road/{name}", _track_mesh(x, y0, k * z), static=True)

    # -- per chunk --------------------------------------------------------------------------------
    def send(self, rows: np.ndarray) -> None:
        rec, cols = self.rec, self.cols
        cols.send_scalars(rec, rows)
        applied, failsafe = cols.voltages(rows, "applied"), cols.get(rows, "/failsafe/plant")
        _send_overlays(rec, "plant_failsafe", cols.indexes(rows), applied, failsafe)
        # the 3D scene at SCENE_DT_S (and at every fail-safe change): smooth to the eye, a tenth of the work
        t = rows[:, 0]
        cell = np.floor(t / SCENE_DT_S + 1e-6)
        pick = np.flatnonzero((np.diff(cell, prepend=-1) != 0) | np.any(np.diff(failsafe, axis=0, prepend=-1) != 0, 1))
        self._scene_3d(rows[pick], applied[pick], failsafe[pick])
        self._summarize(rows, failsafe)

    def _scene_3d(self, rows, applied, failsafe) -> None:
        rec, cols, k = self.rec, self.cols, self.k
        t = rows[:, 0]
        n = len(t)
        index = cols.indexes(rows)
        # the car frame moves along the road (the front axle is at road distance V t)
        rec.send_columns("/world/car", indexes=index, columns=rr.Transform3D.columns(
            translation=np.column_stack([self.speed * t - self.a_m, np.zeros(n), np.zeros(n)])))
        heave, pitch, roll = (cols.get(rows, f"/body/{q}") for q in ("heave", "pitch", "roll"))
        body_t = np.column_stack([np.zeros(n), np.zeros(n), WHEEL_RADIUS_M + RIDE_HEIGHT_M + k * heave])
        quat = body_quaternion(k * pitch, k * roll)
        rec.send_columns("/world/car/body", indexes=index,
                         columns=rr.Transform3D.columns(translation=body_t, quaternion=quat))
        wheels_z = WHEEL_RADIUS_M + k * cols.get(rows, "/_wheels")  # (n, 4)
        centres = np.empty((n, 4, 3))
        centres[:, :, :2] = self.wheel_xy
        centres[:, :, 2] = wheels_z
        rec.send_columns("/world/car/wheels", indexes=index,
                         columns=rr.Cylinders3D.columns(centers=centres.reshape(-1, 3)).partition([4] * n))
        for j, c in enumerate(CORNERS):
            wheel_z = wheels_z[:, j]
            top = body_t + rotate(quat, np.repeat(self.strut_top[j][None, :], n, axis=0))
            length = np.maximum(top[:, 2] - wheel_z, 0.02)  # the strut: from the hub up to the body's underside
            centers = np.column_stack([top[:, 0], top[:, 1], wheel_z + length / 2])
            half = np.column_stack([np.full(n, 0.05), np.full(n, 0.05), length / 2])
            fs = failsafe[:, j] > 0.5
            rec.send_columns(f"/world/car/damper_{c}", indexes=index, columns=rr.Boxes3D.columns(
                centers=centers, half_sizes=half, colors=voltage_colors(applied[:, j], self.vmax, fs), show_labels=fs))


    def _summarize(self, rows, failsafe) -> None:
        """The run so far, in a few lines, on the timeline (what the cursor's time has seen)."""
        st, s = self.stats, self.s
        dt = s["dt_s"]
        for q in ("heave", "pitch", "roll"):
            st[f"peak_{q}"] = max(st[f"peak_{q}"], float(np.max(np.abs(self.cols.get(rows, f"/body/{q}")))))
        _count_failsafe(st, failsafe)
        late = self.cols.get(rows, "/plant/loop")
        if not np.isnan(late).all():
            st["late"] += int(np.sum(late > dt * 1e6))
            st["late_max"] = max(st["late_max"], float(np.nanmax(late)))
        st["rows"] += len(rows)
        st["t"] = float(rows[-1, 0])
        lines = [f"**{s['road_name']}** · {3.6 * self.speed:g} km/h · {s['mode']} · up to t = {st['t']:.2f} s "
                 f"of {s['duration_s']:g} s",
                 f"peak heave **{1e3 * st['peak_heave']:.1f} mm** · pitch **{np.degrees(st['peak_pitch']):.2f}°** · "
                 f"roll **{np.degrees(st['peak_roll']):.2f}°**",
                 "plant fail-safe: " + _failsafe_text(st["fs_episodes"], [f"{1e3 * n * dt:.0f} ms" for n in st["fs_samples"]])]
        if st["late_max"]:
            lines.append(f"late steps: {st['late']} of {st['rows']} (max {st['late_max'] / 1e3:.2f} ms)")
        if s.get("dropped"):
            lines.append(f"**the recording dropped {s['dropped']} samples**")
        lines.append((f"3D ×{self.k:g} vertically" if self.k != 1 else "3D at true scale")
                     + f"; outline: body at rest; struts: 0 V dark to {self.vmax:g} V yellow, red: fail-safe")
        _text(self.rec, "/summary/plant", st["t"], lines)


def _failsafe_text(episodes, durations) -> str:
    if not np.any(episodes):
        return "none"
    if len(set(episodes)) == 1 and len(set(durations)) == 1:
        return f"**all corners {episodes[0]}× ({durations[0]})**"
    return "**" + ", ".join(f"{c} {e}× ({d})" for c, e, d in zip(CORNERS, episodes, durations) if e) + "**"


def _text(rec, path: str, t: float, lines: list[str]) -> None:
    rec.send_columns(path, indexes=[rr.TimeColumn("sim_time", duration=[t])],
                     columns=rr.TextDocument.columns(text=["  \n".join(lines)], media_type=["text/markdown"]))


def _track_mesh(x: np.ndarray, y0: float, z: np.ndarray) -> rr.Mesh3D:
    """One wheel track as a ribbon following the road profile, tinted where it rises."""
    n = len(x)
    verts = np.repeat(np.column_stack([x, np.full(n, y0), z]), 2, axis=0)  # each point twice: one per edge
    verts[:, 1] += np.tile([-TRACK_WIDTH_M / 2, TRACK_WIDTH_M / 2], n)
    slope = np.gradient(z, x)
    normal = np.column_stack([-slope, np.zeros(n), np.ones(n)])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    normals = np.repeat(normal, 2, axis=0)
    i = np.arange(n - 1) * 2
    tris = np.concatenate([np.column_stack([i, i + 1, i + 2]), np.column_stack([i + 1, i + 3, i + 2])])
    stripe = (np.floor(x) % 2 == 0)
    base = np.where(stripe[:, None], [70, 70, 76], [95, 95, 102]).astype(float)
    rise = np.clip(np.abs(z) / 0.04, 0, 1)[:, None]
    rgb = (base * (1 - rise) + np.array([230, 120, 30]) * rise).astype(np.uint8)
    return rr.Mesh3D(vertex_positions=verts, triangle_indices=tris, vertex_normals=normals,
                     vertex_colors=np.repeat(rgb, 2, axis=0))


class ControllerScene:
    """The ECU's part: commanded voltages, its fail-safe flags, loop timing (sim and wall time)."""

    def __init__(self, rec, setup: dict):
        self.rec, self.s = rec, setup
        self.cols = _Columns(setup["layout"], wall=True)
        self.stats = {"ticks": 0, "t": 0.0, "fs_episodes": np.zeros(4, int), "fs_samples": np.zeros(4, int),
                      "fs_last": np.zeros(4), "first": None}
        self.timing = {k: _Histogram() for k in ("period", "lateness", "compute")}

    def static(self) -> None:
        rec = self.rec
        for c in CORNERS:
            _series(rec, f"/corners/{c}/voltage/commanded", "commanded by the ECU", COMMANDED, 1.5)
            _series(rec, f"/corners/{c}/voltage/ecu_failsafe", "ECU in fail-safe", ECU_FAILSAFE, 3.5)
        _series(rec, "/failsafe/controller", [f"{c} ECU fail-safe" for c in CORNERS],
                [tuple(v // 2 for v in CORNER_COLORS[c]) for c in CORNERS])
        _series(rec, "/controller/loop", ["ECU period [us]", "ECU wake-up lateness [us]", "ECU compute [us]"],
                [(0, 0, 0), (214, 39, 40), (31, 119, 180)])

    def _marker(self, t, index, failsafe) -> None:
        """In the 3D view, above the car (in its frame): which corners the ECU has in fail-safe;
        sent only when that changes (the viewer holds the latest)."""
        at = _changes(failsafe, self.stats["fs_last"])
        if not len(at):
            return
        labels = ["ECU fail-safe: " + " ".join(c for c, f in zip(CORNERS, row > 0.5) if f) for row in failsafe[at]]
        self.rec.send_columns("/world/car/ecu", indexes=[rr.TimeColumn("sim_time", duration=t[at])],
                              columns=rr.Points3D.columns(positions=np.tile(ECU_MARK_M, (len(at), 1)),
                                                          labels=labels, show_labels=np.any(failsafe[at] > 0.5, axis=1),
                                                          colors=np.tile(ECU_FAILSAFE, (len(at), 1)),
                                                          radii=np.full(len(at), 0.06)))

    def send(self, rows: np.ndarray) -> None:
        rec, cols = self.rec, self.cols
        loop = cols.get(rows, "/controller/loop")
        lockstep = (loop[:, 0] == 0) & (loop[:, 1] == 0)  # the plant's ticks set the pace: no period, no lateness
        loop[lockstep, :2] = np.nan
        cols.send_scalars(rec, rows)
        index = cols.indexes(rows)
        failsafe = cols.get(rows, "/failsafe/controller")
        _send_overlays(rec, "ecu_failsafe", index, cols.voltages(rows, "commanded"), failsafe)
        self._marker(rows[:, 0], index, failsafe)
        st = self.stats
        _count_failsafe(st, failsafe)
        for i, k in enumerate(("period", "lateness", "compute")):
            self.timing[k].add(loop[:, i])
        st["ticks"] += len(rows)
        st["t"] = float(rows[-1, 0])
        if st["first"] is None:
            st["first"] = rows[0, :2].copy()
        h = self.timing
        if lockstep.all():
            wall = rows[-1, 1] - st["first"][1]
            pace = f", {(rows[-1, 0] - st['first'][0]) / wall:.1f}× real time" if wall > 0 else ""
            timing = f"lockstep: one update per plant tick{pace}"
        else:
            timing = (f"period mean {h['period'].mean():.0f} µs · wake-up lateness p99 {h['lateness'].p(99):.0f} µs "
                      f"(max {h['lateness'].max:.0f}) · compute p99 {h['compute'].p(99):.0f} µs")
        _text(rec, "/summary/controller", st["t"], [
            f"**ECU {self.s.get('law') or ''}** · {st['ticks']} ticks up to t = {st['t']:.2f} s",
            "ECU fail-safe: " + _failsafe_text(st["fs_episodes"], [f"{n} ticks" for n in st["fs_samples"]]),
            timing])


class _Histogram:
    """Running percentiles of µs figures in log bins (2 % wide), so a long run costs no memory."""

    EDGES = np.geomspace(0.1, 1e7, 921)

    def __init__(self):
        self.counts = np.zeros(len(self.EDGES) + 1, dtype=np.int64)
        self.n, self.total, self.max = 0, 0.0, 0.0

    def add(self, values) -> None:
        v = np.asarray(values, dtype=float)
        v = v[np.isfinite(v)]
        if len(v):
            np.add.at(self.counts, np.searchsorted(self.EDGES, v), 1)
            self.n += len(v)
            self.total += float(v.sum())
            self.max = max(self.max, float(v.max()))

    def mean(self) -> float:
        return self.total / self.n if self.n else float("nan")

    def p(self, q: float) -> float:
        """The q-th percentile (upper edge of its bin)."""
        if not self.n:
            return float("nan")
        i = int(np.searchsorted(np.cumsum(self.counts), q / 100 * self.n))
        return float(self.EDGES[min(i, len(self.EDGES) - 1)])


def _changes(flags: np.ndarray, before: np.ndarray) -> np.ndarray:
    """Row indexes where any column of 0/1 flags differs from the row before."""
    f = np.vstack([before[None, :], flags]) > 0.5
    return np.flatnonzero(np.any(f[1:] != f[:-1], axis=1))


def blueprint():
    """The default layout: answers what the car did, what the ECU commanded and the plant applied,
    whether anything fell back to fail-safe, and how the loop kept time, without a click.
    Both processes send the same one (the 3D scale is a label in the scene, not in a title)."""
    car = rrb.Spatial3DView(
        name="Car over the road", origin="/world/car", contents="/world/**",
        line_grid=rrb.LineGrid3D(visible=False),
        eye_controls=rrb.EyeControls3D(position=EYE_M, look_target=LOOK_AT_M, eye_up=[0, 0, 1]),
    )
    voltages = [rrb.TimeSeriesView(name=f"{c} damper [V]", origin=f"/corners/{c}/voltage",
                                   plot_legend=rrb.PlotLegend("RightTop", visible=(c == "FL")))  # one legend for four
                for c in CORNERS]
    # legends where bump runs have settled (the right), away from the curves
    top, bottom = rrb.PlotLegend("RightTop"), rrb.PlotLegend("RightBottom")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                car,
                rrb.TimeSeriesView(name="Body: heave [m], pitch and roll [rad]", origin="/body", plot_legend=bottom),
                # a fixed range of about a car's stroke: with an automatic one, egui's decade ticks can leave
                # the axis a lone "0" for strokes under 0.1 m (zoom and double-click as usual)
                rrb.TimeSeriesView(name="Suspension deflection [m]", origin="/corners/deflection", plot_legend=bottom,
                                   axis_y=rrb.ScalarAxis(range=(-0.12, 0.12))),
                row_shares=[4.4, 2.9, 3.7],
            ),
            rrb.Vertical(
                rrb.Horizontal(rrb.TextDocumentView(name="Plant", origin="/summary/plant"),
                               rrb.TextDocumentView(name="ECU", origin="/summary/controller")),
                rrb.Grid(*voltages, grid_columns=2),
                rrb.Tabs(
                    rrb.TimeSeriesView(name="Loop timing [µs]", origin="/", plot_legend=top,
                                       contents=["/controller/loop", "/plant/loop"]),
                    rrb.TimeSeriesView(name="Road [m]", origin="/road", plot_legend=top),
                    rrb.TimeSeriesView(name="Force [N]", origin="/corners/damper_force"),
                    rrb.TimeSeriesView(name="Accel. [m/s²]", origin="/corners/body_acceleration"),
                    active_tab=0,  # fail-safe shows in the damper plots, the summaries and the 3D view
                ),
                row_shares=[1.4, 5.0, 2.8],
            ),
            column_shares=[1.1, 1],
        ),
        collapse_panels=True,
    )
