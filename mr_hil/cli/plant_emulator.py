"""`plant-emulator`: the full-car plant from the command line.

Offline (no bus): run a road with passive dampers, MR dampers at a constant voltage, or MR
dampers under a control law in the same process (`--law`, at `--rate`, zero-order hold).
On a bus (`--bus`, `--lockstep`): the HIL plant, MR dampers commanded by the `controller`
process over CAN, in real time or in lockstep. Every mode writes DIR/summary.json and the time
series (DIR/timeseries.csv or .parquet, see --timeseries).

Building the parser imports nothing heavy (numba, CAN, rerun load only when a run needs them),
so `--help` answers at once.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path

from mr_hil import __version__

from .options import calibration_override, nonnegative_float, override, positive_float
from mr_hil.plant.faults import HELP as FAULTS_HELP

DEFAULT_DT_S = 1e-3
DEFAULT_RATE_HZ = 500.0
TIMESERIES = ("csv", "parquet", "none")

EPILOG = f"""\
roads: bump1, bump2, step, sine, iso8608-A .. iso8608-H, or a CSV file with header
distance_m,left_m,right_m (distance along the road, left and right track heights).
  bump1  0.10 m 1-cos bump, 1 m long, both tracks, 1 m ahead of the front wheels at t = 0
  bump2  the same bump on the left track only (excites roll)
  step   0.10 m step at 1 m, smoothed over 0.05 m
  sine   --sine-amplitude M at --sine-frequency HZ on both tracks
  iso8608-A..H  ISO 8608 random road of that class (--seed makes it repeatable)

outputs: DIR/summary.json (settings and metrics) and, by --timeseries, DIR/timeseries.csv or
DIR/timeseries.parquet with the same columns: t_s, states x1..x7 [m, rad], rates xd1..7,
accelerations xdd1..7, road zr1..4 [m], applied voltages v1..4 [V], damper forces f1..4 [N],
body point heights zb/zbd/zbdd1..4, deflections s1..4 [m] and rates sd1..4 [m/s], dynamic tyre
loads tyre_dyn1..4 [N], LuGre states z1..4; on a bus also fail-safe flags failsafe1..4 (and in
real time command ages cmd_age_ms1..4). Corners are 1 FL, 2 FR, 3 RL, 4 RR.

examples:
  plant-emulator --road bump1
  plant-emulator --road bump2 --damper mr --voltage 0.76 --out results/bump2-mr
  plant-emulator --road iso8608-C --seed 7 --speed 50 --duration 20
  plant-emulator --road bump1 --law fuzzy --rate 500
  plant-emulator --road bump1 --law fuzzy --quantize      the lockstep run's numbers, offline
  plant-emulator --road iso8608-C --law fuzzy --duration 600 --timeseries parquet

on the bus (start the controller in another terminal, in either order):
  plant-emulator --road bump1 --bus virtual                 real time, 1 kHz physics
  plant-emulator --road bump1 --bus virtual --lockstep      deterministic, bit for bit
  plant-emulator --road bump1 --bus socketcan --channel vcan0 --can-log bus.blf
The plant waits (RunState init, car at rest) until all four dampers are commanded, runs the
road, announces the end (RunState finished) and exits 0. A damper whose command is older than
3 command periods gets --failsafe-voltage. Ctrl-C or SIGTERM writes what was run and exits 0.
Options that do not apply to the chosen mode are refused, not ignored.

The last line says whether the run was clean. Exit status: 0 a clean run (or one stopped by
Ctrl-C/SIGTERM), 3 a run that completed but was degraded (the plant late on more than 1 % of
its steps, dampers in fail-safe, ticks without commands, commands that were not authentic: the
line and summary.json's "verdict" say which), 4 a run stopped as invalid (a second plant or a
second controller on the bench), 1 no controller answered, 2 a usage error.

{FAULTS_HELP}

laws (MR dampers, gains from the ECU calibration file, see --calibration):
  passive-mr     constant voltage (passive-equal 0.76 V)
  pid            P e + I int(e) + D de/dt on the corner's body displacement (paper: P 75, D 2)
  fuzzy          the paper's PID-type Mamdani controller (Ke 5, Kde 14, Kf 20)
  skyhook        continuous skyhook through the inverse LuGre map (c_sky 3000 N s/m)
  skyhook-onoff  Karnopp on-off skyhook
  groundhook     groundhook through the inverse LuGre map (c_ground 2000 N s/m)
  sh-add         Savaresi & Spelta mixed skyhook / acceleration-driven damper

The first run on a machine compiles the numerical kernels (tens of seconds, said on stderr);
later runs load them from the cache.
"""


def build_parser() -> argparse.ArgumentParser:
    from mr_hil.canbus.bus import add_bus_arguments
    from mr_hil.recording.flags import add_rerun_arguments

    ap = argparse.ArgumentParser(
        prog="plant-emulator",
        description="7-DOF full-car plant with passive or MR (LuGre) dampers.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    ap.add_argument("--road", required=True, metavar="NAME", help="road name or CSV file (see below)")
    ap.add_argument("--damper", choices=("passive", "mr"), default=None,
                    help="offline: damper type (default passive; MR with --law and on a bus)")
    ap.add_argument("--law", metavar="LAW", default=None,
                    help="offline: run MR dampers under this control law in the same process: a built-in name "
                         "(below), MODULE:CLASS or path/to/file.py:CLASS (a plug-in law), or a registered name")
    ap.add_argument("--rate", type=positive_float, metavar="HZ", default=None,
                    help=f"controller rate of --law (default {DEFAULT_RATE_HZ:g}), or the tick of --lockstep (default: the "
                         "contract's command cycle, 500 Hz; 250 Hz with --key), in Hz; must divide the plant rate")
    ap.add_argument("--calibration", metavar="FILE", default=None,
                    help="ECU calibration file for --law (TOML; default: the shipped controller.toml)")
    ap.add_argument("--quantize", action="store_true",
                    help="with --law: pass sensors and commands through the DBC's scaling, as over CAN, so the run "
                         "equals the lockstep run bit for bit (same states_sha256)")
    ap.add_argument("--voltage", type=nonnegative_float, metavar="V", default=None,
                    help="offline, --damper mr: constant voltage (default: the passive-equal voltage, about 0.76 V)")
    ap.add_argument("--speed", type=positive_float, metavar="KMH", default=None,
                    help="vehicle speed in km/h (default from the parameter file: 10)")
    ap.add_argument("--duration", type=positive_float, metavar="S", default=None,
                    help="simulated time in s (default: 5 for bumps and step, 10 for sine and ISO roads, and for a "
                         "CSV road the time until the rear axle reaches its end)")
    ap.add_argument("--dt", type=positive_float, metavar="S", default=DEFAULT_DT_S,
                    help=f"integration step in s (default {DEFAULT_DT_S:g})")
    ap.add_argument("--seed", type=int, default=None, help="random seed for ISO 8608 roads and --fault")
    ap.add_argument("--sine-amplitude", type=positive_float, metavar="M", default=0.01,
                    help="sine road amplitude in m (default 0.01)")
    ap.add_argument("--sine-frequency", type=positive_float, metavar="HZ", default=1.0,
                    help="sine road frequency in Hz (default 1)")
    ap.add_argument("--params", metavar="FILE", default=None,
                    help="parameter file (TOML; default: the shipped Table 1 file, parameters.toml)")
    ap.add_argument("--set", dest="overrides", type=override, action="append", metavar="SECTION.KEY=VALUE",
                    default=None, help="override one key of the parameter file, checked like the file (repeatable), "
                                       "e.g. --set body.mass_kg=1300 --set corners.wheel_mass_kg=[30,30,30,30]")
    ap.add_argument("--set-calibration", dest="calibration_overrides", type=calibration_override, action="append",
                    metavar="SECTION.KEY=VALUE", default=None,
                    help="with --law: override one key of the calibration file (repeatable), e.g. pid.p_v_per_m=50")
    ap.add_argument("--out", metavar="DIR", default=None, help="output folder (default results/ROAD-WHAT)")
    ap.add_argument("--timeseries", choices=TIMESERIES, default="csv",
                    help="time-series output: csv (default), parquet (same columns, much faster for long runs), "
                         "or none (summary.json only)")
    ap.add_argument("--quiet", action="store_true", help="print nothing but errors")
    hil = ap.add_argument_group("HIL on a bus")
    hil.add_argument("--lockstep", action="store_true",
                     help="wait for the four commands of each tick before advancing (tick = 1/--rate)")
    hil.add_argument("--dbc", metavar="FILE", default=None,
                     help="bus contract (default: the shipped DBC); also the scaling of --quantize")
    hil.add_argument("--failsafe-voltage", type=nonnegative_float, metavar="V", default=None,
                     help="voltage for a damper with a stale or missing command (default: passive-equal)")
    hil.add_argument("--wait", type=positive_float, metavar="S", default=None,
                     help="how long to wait for the controller before giving up (default 60)")
    hil.add_argument("--can-log", metavar="FILE", default=None,
                     help="log all frames with python-can (.blf, .asc, .log, ...; by extension)")
    hil.add_argument("--fault", metavar="SPEC", default=None,
                     help="inject faults into the sensor stream, e.g. loss=0.05,corrupt=0.01 (kinds below; "
                          "--seed makes it repeatable)")
    hil.add_argument("--bus-load-limit", type=positive_float, metavar="PCT", default=None,
                     help="refuse to start above this bus load, worst-case stuffing (default 50)")
    hil.add_argument("--key", metavar="FILE", default=None,
                     help="accept only authenticated damper commands (AES-CMAC, SecOC; the same key file as the "
                          "controller's; contract: suspension_secoc.dbc unless --dbc). Make one with: "
                          "python -m mr_hil.canbus.secoc --new-key FILE")
    hil.add_argument("--rt-priority", type=int, metavar="N", default=None,
                     help="SCHED_FIFO priority for the physics loop where the OS allows (skipped quietly where not)")
    hil.add_argument("--cpu", type=int, metavar="N", default=None, help="pin to this CPU where the OS allows")
    add_bus_arguments(ap, "; without --bus (and --lockstep) the plant runs offline")
    add_rerun_arguments(ap, scene=True)
    return ap


# Options that only some modes take: (attribute, flag, modes). A mode is offline, law (offline
# with --law), realtime or lockstep; an option given outside its modes is refused.
MODE_OPTIONS = (
    ("damper", "--damper", {"offline", "law"}),
    ("voltage", "--voltage", {"offline"}),
    ("calibration", "--calibration", {"law"}),
    ("calibration_overrides", "--set-calibration", {"law"}),
    ("quantize", "--quantize", {"law"}),
    ("rate", "--rate", {"law", "lockstep"}),
    ("failsafe_voltage", "--failsafe-voltage", {"realtime", "lockstep"}),
    ("wait", "--wait", {"realtime", "lockstep"}),
    ("can_log", "--can-log", {"realtime", "lockstep"}),
    ("fault", "--fault", {"realtime", "lockstep"}),
    ("bus_load_limit", "--bus-load-limit", {"realtime", "lockstep"}),
    ("key", "--key", {"realtime", "lockstep"}),
    ("rt_priority", "--rt-priority", {"realtime", "lockstep"}),
    ("cpu", "--cpu", {"realtime", "lockstep"}),
)
MODE_NAMES = {"offline": "an offline run without --law", "law": "an offline --law run",
              "realtime": "a real-time run on a bus", "lockstep": "a --lockstep run"}


def run_mode(args) -> str:
    if args.bus is not None or args.lockstep:
        return "lockstep" if args.lockstep else "realtime"
    return "law" if args.law is not None else "offline"


def check_mode_options(ap, args, mode: str) -> None:
    """Refuse options that do not apply to this mode (a typo or a misunderstanding, never ignored)."""
    for attr, flag, modes in MODE_OPTIONS:
        value = getattr(args, attr)
        if value not in (None, False) and mode not in modes:
            where = " or ".join(MODE_NAMES[m] for m in sorted(modes))
            ap.error(f"{flag} does not apply to {MODE_NAMES[mode]}; it is for {where}")
    if mode in ("realtime", "lockstep") and args.law is not None:
        ap.error("--law runs the law in this process; on a bus the controller process runs it")
    if mode in ("realtime", "lockstep") and args.damper == "passive":
        ap.error("--damper passive: the HIL plant has MR dampers, commanded by the controller over CAN")
    if mode == "law" and args.damper == "passive":
        ap.error("--law drives MR dampers; drop --damper passive")
    if args.voltage is not None and args.damper != "mr":
        ap.error("--voltage applies to --damper mr only")


def summary_dict(run, args, extra: dict | None = None) -> dict:
    road = run.roads[0]
    out = {
        "tool": "plant-emulator",
        "version": __version__,
        "mode": "offline",
        "road": {"name": road.name, "description": road.description, "seed": args.seed},
        "damper": run.damper,
        "speed_kmh": float(run.speed_kmh[0]),
        "duration_s": float(run.t[-1]),
        "dt_s": run.dt_s,
        "integrator": {"method": "rk3 (Kutta), fixed step, compiled kernel", "steps": len(run.t) - 1,
                       "substeps": run.substeps},
        "parameters": run.params[0].source,
        "interrupted": run.interrupted,
        "states_sha256": run.fingerprint(),
        "metrics": run.metrics(),
        "timeseries": args.timeseries,
    }
    out.update(extra or {})
    return out


def write_outputs(run, out_dir: Path, summary: dict, args=None) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    recording = record_offline(run, args, summary) if args is not None and summary.get("mode") == "offline" else None
    kind = summary.get("timeseries", "csv")
    if kind != "none":
        run.write_timeseries(out_dir / f"timeseries.{kind}", kind)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    if recording is not None:  # the outputs first: a viewer that does not answer cannot cost them
        from mr_hil.recording import rerun_log

        rerun_log.stop(args, recording, hurry=run.interrupted)


def record_offline(run, args, summary: dict):
    """An offline run handed to rerun (when a rerun flag is given), whole; returns the recording."""
    import secrets

    from mr_hil.recording import rerun_log

    if not rerun_log.enabled(args):
        return None
    rec_id = args.recording_id or rerun_log.recording_id("offline", secrets.randbits(32))
    rec = rerun_log.start(args, rec_id)
    log = rerun_log.PlantLog(rec, run.params[0], run.roads[0], float(run.speed_kmh[0]) / 3.6,
                             wait_when_full=not run.interrupted)
    log.add(run.t, run.signals())
    summary["rerun_recording_id"] = rec.recording_id
    return rec


def print_summary(summary: dict, out_dir: Path) -> None:
    m = summary["metrics"]
    what = summary["damper"] + (f" at {summary['voltage_v']:.2f} V" if "voltage_v" in summary else "")
    if "law" in summary:
        what = summary["law"]["name"]
    print(f"{summary['road']['name']}, {what}, {summary['speed_kmh']:g} km/h, {summary['duration_s']:g} s"
          + (" (interrupted)" if summary["interrupted"] else ""))
    settle = m["settling_time_s"]
    print(f"  peak heave {m['peak_heave_m'] * 1000:.2f} mm, pitch {math.degrees(m['peak_pitch_rad']):.3f} deg, "
          f"roll {math.degrees(m['peak_roll_rad']):.3f} deg")
    print(f"  RMS heave accel {m['rms_heave_accel_m_s2']:.3f} m/s2, Wk RMS {m['wk_rms_heave_accel_m_s2']:.3f} m/s2, "
          f"VDV {m['wk_vdv_heave_m_s1_75']:.3f} m/s1.75, settling "
          + (f"{settle:.2f} s" if settle is not None else "n/a"))
    files = ([f"timeseries.{summary['timeseries']}"] if summary.get("timeseries", "csv") != "none" else []) + ["summary.json"]
    print("  wrote " + " and ".join(str(out_dir / f) for f in files))


def main(argv: list[str] | None = None) -> int:
    from mr_hil.recording.flags import check_arguments as check_rerun_arguments

    ap = build_parser()
    args = ap.parse_args(argv)
    check_rerun_arguments(ap, args)
    mode = run_mode(args)
    check_mode_options(ap, args, mode)
    from mr_hil.plant.params import ParameterError, load_parameters
    from mr_hil.plant.roads import RoadError, make_road

    try:
        params = load_parameters(args.params, overrides=dict(args.overrides or ()))
        if args.speed is not None:
            params = params.replace(speed_kmh=args.speed)
        road = make_road(
            args.road, speed_kmh=params.speed_kmh, duration_s=args.duration, seed=args.seed,
            sine_amplitude_m=args.sine_amplitude, sine_frequency_hz=args.sine_frequency,
            wheelbase_m=params.wheelbase_m,
        )
    except (ParameterError, RoadError) as exc:
        ap.error(str(exc))
    warm_kernels(mode)
    if mode in ("realtime", "lockstep"):
        from mr_hil.plant.on_bus import run_on_bus

        return run_on_bus(ap, args, params, road)
    if mode == "law":
        return run_law_offline(ap, args, params, road)
    return run_offline(ap, args, params, road)


def warm_kernels(mode: str) -> None:
    """Compile (first run on a machine) or load the kernels this mode needs, before any timing."""
    from mr_hil import jit
    from mr_hil.plant import simulate

    if mode == "law":
        from mr_hil.offline import closed_loop

        jit.warm(closed_loop.warm, "plant-emulator")
    else:
        jit.warm(simulate.warm, "plant-emulator")


def run_offline(ap, args, params, road) -> int:
    from mr_hil.plant.simulate import simulate

    damper = args.damper or "passive"
    voltage = params.passive_equal_voltage_v() if args.voltage is None else args.voltage
    if damper == "mr" and voltage > params.lugre.voltage_max_v:
        ap.error(f"--voltage {voltage:g} exceeds the damper's V_max {params.lugre.voltage_max_v:g} V")
    out_dir = Path(args.out or f"results/{road.name}-{damper}")
    signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM as Ctrl-C: what was computed is written
    started = time.perf_counter()
    run = simulate(params, road, damper=damper, voltage_v=voltage if damper == "mr" else 0.0,
                   duration_s=args.duration, dt_s=args.dt)
    extra = {"voltage_v": voltage} if damper == "mr" else {}
    extra["wall_time_s"] = time.perf_counter() - started
    summary = summary_dict(run, args, extra)
    write_outputs(run, out_dir, summary, args)
    if not args.quiet:
        print_summary(summary, out_dir)
    return 0  # Ctrl-C is a clean stop: what was computed is written


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run_law_offline(ap, args, params, road) -> int:
    """The closed loop in one process: plant and law, the law at --rate with ZOH."""
    from mr_hil.offline.closed_loop import run_law
    from mr_hil.controller.config import CalibrationError, load_calibration
    from mr_hil.controller.laws import LawError, calibration_sections

    rate = args.rate or DEFAULT_RATE_HZ
    try:
        cal = load_calibration(args.calibration, overrides=dict(args.calibration_overrides or ()),
                               extra=calibration_sections(args.law))
        contract = None
        if args.quantize:
            from mr_hil.dbc.contract import Contract

            contract = Contract(args.dbc)
    except (CalibrationError, LawError, ValueError) as exc:
        ap.error(str(exc))
    out_dir = Path(args.out or f"results/{road.name}-{Path(args.law.rpartition(':')[2]).stem or 'law'}")
    signal.signal(signal.SIGTERM, _interrupt)
    started = time.perf_counter()
    try:
        run, law = run_law(params, road, args.law, cal, rate_hz=rate, duration_s=args.duration, dt_s=args.dt,
                           contract=contract)
    except ValueError as exc:  # a rate that does not divide the plant rate
        ap.error(str(exc))
    extra = {"law": {**law.describe(), "spec": args.law, "rate_hz": rate, "calibration": cal.source,
                     "failed_ticks": getattr(law, "faults", 0) + law.nonfinite_ticks},
             "quantized": contract.path if contract is not None else None,
             "wall_time_s": time.perf_counter() - started}
    summary = summary_dict(run, args, extra)
    write_outputs(run, out_dir, summary, args)
    if not args.quiet:
        print_summary(summary, out_dir)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
