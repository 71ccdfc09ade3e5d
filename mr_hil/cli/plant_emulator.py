"""`plant-emulator`: the full-car plant from the command line.

Offline (no bus): run a road with passive dampers, MR dampers at a constant voltage, or MR
dampers under a control law in the same process (`--law`, at `--rate`, zero-order hold).
On a bus (`--bus`, `--lockstep`): the HIL plant, MR dampers commanded by the `controller`
process over CAN, in real time or in lockstep. Every mode writes DIR/summary.json and the time
series (DIR/timeseries.csv, .parquet or .mf4, see --timeseries).

Building the parser imports nothing heavy (numba, CAN, rerun load only when a run needs them),
so `--help` answers at once.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from mr_hil import __version__
from mr_hil.plant.columns import help_text as columns_help
from mr_hil.plant.faults import HELP as FAULTS_HELP
from mr_hil.recording.options import RerunOptions, RunContext

from . import options

DEFAULT_DT_S = 1e-3
DEFAULT_RATE_HZ = 500.0
TIMESERIES = ("csv", "parquet", "mf4", "none")

EXIT_STATUS = {
    0: "a clean run (or one stopped by Ctrl-C or SIGTERM, files written)",
    1: "no controller answered within --wait seconds",
    2: "a usage error: one line naming the option or key and what is allowed",
    3: "the run completed, degraded: the plant late on more than 1 % of its steps, dampers in fail-safe, "
       "lockstep ticks without commands, or commands that were not authentic",
    4: "the run was stopped as invalid: a second plant or a second controller on the bench, or commands "
       "that came but none was authentic (the keys differ?)",
}

COLUMNS_HELP = columns_help(96)

EPILOG = f"""\
roads: bump1, bump2, step, sine, iso8608-A .. iso8608-H, or a CSV file with header
distance_m,left_m,right_m (distance along the road, left and right track heights).
  bump1  0.10 m 1-cos bump, 1 m long, both tracks, 1 m ahead of the front wheels at t = 0
  bump2  the same bump on the left track only (excites roll)
  step   0.10 m step at 1 m, smoothed over 0.05 m
  sine   --sine-amplitude M at --sine-frequency HZ on both tracks
  iso8608-A..H  ISO 8608 random road of that class (--seed makes it repeatable)

outputs: DIR/summary.json (settings and metrics) and, by --timeseries, DIR/timeseries.csv,
.parquet or .mf4 (ASAM MDF4 for asammdf or CANape: t_s the master channel, each channel with its
unit and description) with the same columns:
{COLUMNS_HELP}

examples:
  plant-emulator --road bump1
  plant-emulator --road bump2 --damper mr --voltage 0.76 --out results/bump2-mr
  plant-emulator --road iso8608-C --seed 7 --speed 50 --duration 20
  plant-emulator --road bump1 --law fuzzy --rate 500
  plant-emulator --road bump1 --law fuzzy --quantize      the lockstep run's numbers, offline
  plant-emulator --road iso8608-C --law fuzzy --duration 600 --timeseries parquet
  plant-emulator --road bump1 --law fuzzy --timeseries mf4      for asammdf (pip install '.[mdf]')
  plant-emulator --export-fmu car.fmu                       the car as an FMI 2.0 co-simulation FMU
  plant-emulator --export-fmu car.fmu --fmi 3 --road iso8608-C --seed 7 --speed 50

on the bus (start the controller in another terminal, in either order):
  plant-emulator --road bump1 --bus virtual                 real time, 1 kHz physics
  plant-emulator --road bump1 --bus virtual --lockstep      deterministic, bit for bit
  plant-emulator --road bump1 --bus socketcan --channel vcan0 --can-log bus.blf
  plant-emulator --road bump1 --bus virtual --lockstep --can-log bus.mf4   MDF4, the DBC attached
The plant waits (RunState init, car at rest) until all four dampers are commanded, runs the
road, announces the end (RunState finished) and exits 0. A damper whose command is older than
3 command periods gets --failsafe-voltage. Ctrl-C or SIGTERM writes what was run and exits 0.
Options that do not apply to the chosen mode are refused, not ignored.

The last line says whether the run was clean (summary.json's "verdict" says why).
{options.exit_status(EXIT_STATUS)}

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
    ap = options.Parser(
        prog="plant-emulator",
        description="7-DOF full-car plant with passive or MR (LuGre) dampers.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    add_run_arguments(ap)
    add_car_arguments(ap)
    add_output_arguments(ap)
    add_hil_arguments(ap.add_argument_group("HIL on a bus"))
    add_fmu_arguments(ap.add_argument_group("FMU export (docs/guide/fmu-plant.md)"))
    options.add_bus_arguments(ap, "; without --bus (and --lockstep) the plant runs offline")
    options.add_rerun_arguments(ap, scene=True)
    return ap


def add_run_arguments(ap: argparse.ArgumentParser) -> None:
    """The road, the dampers and the law of an offline run."""
    ap.add_argument("--road", metavar="NAME", default=None,
                    help="road name or CSV file (see below); required but with --export-fmu (default bump1 there)")
    ap.add_argument("--damper", choices=("passive", "mr"), default=None,
                    help="offline: damper type (default passive; MR with --law and on a bus)")
    ap.add_argument("--law", metavar="LAW", default=None,
                    help="offline: run MR dampers under this control law in the same process: a built-in name "
                         "(below), MODULE:CLASS or path/to/file.py:CLASS (a plug-in law), fmu:PATH.fmu (a "
                         "controller FMU, docs/guide/fmu-law.md), or a registered name")
    ap.add_argument("--rate", type=options.positive_float, metavar="HZ", default=None,
                    help=f"controller rate of --law (default {DEFAULT_RATE_HZ:g}), or the tick of --lockstep "
                         "(default: the "
                         "contract's command cycle, 500 Hz; 250 Hz with --key), in Hz; must divide the plant rate")
    ap.add_argument("--calibration", metavar="FILE", default=None,
                    help="ECU calibration file for --law (TOML; default: the shipped controller.toml)")
    ap.add_argument("--quantize", action="store_true",
                    help="with --law: pass sensors and commands through the DBC's scaling, as over CAN, so the run "
                         "equals the lockstep run bit for bit (same states_sha256)")
    ap.add_argument("--voltage", type=options.nonnegative_float, metavar="V", default=None,
                    help="offline, --damper mr: constant voltage (default: the passive-equal voltage, about 0.76 V)")


def add_car_arguments(ap: argparse.ArgumentParser) -> None:
    """The car, the drive and the integration."""
    ap.add_argument("--speed", type=options.positive_float, metavar="KMH", default=None,
                    help="vehicle speed in km/h (default from the parameter file: 10)")
    ap.add_argument("--duration", type=options.positive_float, metavar="S", default=None,
                    help="simulated time in s (default: 5 for bumps and step, 10 for sine and ISO roads, and for a "
                         "CSV road the time until the rear axle reaches its end)")
    ap.add_argument("--dt", type=options.positive_float, metavar="S", default=DEFAULT_DT_S,
                    help=f"integration step in s (default {DEFAULT_DT_S:g})")
    ap.add_argument("--seed", type=int, default=None, help="random seed for ISO 8608 roads and --fault")
    ap.add_argument("--sine-amplitude", type=options.positive_float, metavar="M", default=0.01,
                    help="sine road amplitude in m (default 0.01)")
    ap.add_argument("--sine-frequency", type=options.positive_float, metavar="HZ", default=1.0,
                    help="sine road frequency in Hz (default 1)")
    ap.add_argument("--params", metavar="FILE", default=None,
                    help="parameter file (TOML; default: the shipped Table 1 file, parameters.toml)")
    ap.add_argument("--set", dest="overrides", type=options.override, action="append", metavar="SECTION.KEY=VALUE",
                    default=None, help="override one key of the parameter file, checked like the file (repeatable), "
                                       "e.g. --set body.mass_kg=1300 --set corners.wheel_mass_kg=[30,30,30,30]")
    ap.add_argument("--set-calibration", dest="calibration_overrides", type=options.calibration_override,
                    action="append",
                    metavar="SECTION.KEY=VALUE", default=None,
                    help="with --law: override one key of the calibration file (repeatable), e.g. pid.p_v_per_m=50")


def add_output_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--out", metavar="DIR", default=None, help="output folder (default results/ROAD-WHAT)")
    ap.add_argument("--timeseries", choices=TIMESERIES, default="csv",
                    help="time-series output: csv (default), parquet (same columns, much faster for long runs), "
                         "mf4 (ASAM MDF4, needs asammdf), or none (summary.json only)")
    ap.add_argument("--quiet", action="store_true", help="print nothing but errors")


def add_hil_arguments(hil) -> None:
    """The plant on a bus: lockstep, contract, fail-safe, faults, key, real-time tuning."""
    hil.add_argument("--lockstep", action="store_true",
                     help="wait for the four commands of each tick before advancing (tick = 1/--rate)")
    hil.add_argument("--dbc", metavar="FILE", default=None,
                     help="bus contract (default: the shipped DBC); also the scaling of --quantize")
    hil.add_argument("--failsafe-voltage", type=options.nonnegative_float, metavar="V", default=None,
                     help="voltage for a damper with a stale or missing command (default: passive-equal)")
    hil.add_argument("--wait", type=options.positive_float, metavar="S", default=None,
                     help="how long to wait for the controller before giving up (default 60)")
    hil.add_argument("--can-log", metavar="FILE", default=None,
                     help="log all frames with python-can (.blf, .asc, .log, ... by extension; .mf4: ASAM "
                          "MDF4, the DBC attached, needs asammdf)")
    hil.add_argument("--fault", metavar="SPEC", default=None,
                     help="inject faults into the sensor stream, e.g. loss=0.05,corrupt=0.01 (kinds below; "
                          "--seed makes it repeatable)")
    hil.add_argument("--bus-load-limit", type=options.positive_float, metavar="PCT", default=None,
                     help="refuse to start above this bus load, worst-case stuffing (default 50)")
    hil.add_argument("--key", metavar="FILE", default=None,
                     help="accept only authenticated damper commands (AES-CMAC, SecOC; the same key file as the "
                          "controller's; contract: suspension_secoc.dbc unless --dbc). Make one with: "
                          "python -m mr_hil.cli.key --new-key FILE")
    hil.add_argument("--rt-priority", type=int, metavar="N", default=None,
                     help="SCHED_FIFO priority for the physics loop where the OS allows (skipped quietly where not)")
    hil.add_argument("--cpu", type=int, metavar="N", default=None, help="pin to this CPU where the OS allows")


def add_fmu_arguments(fmu) -> None:
    fmu.add_argument("--export-fmu", metavar="FILE.fmu", default=None,
                     help="write the car as an FMI co-simulation FMU and exit: inputs the damper voltages "
                          "(DamperCmd_XX.Voltage), outputs the DBC sensors and the states; --road, --speed, --seed, "
                          "--sine-*, --dt, --duration (the default stop time), --params and --set give its parameters' "
                          "start values; --road external: the road heights under the wheels are inputs zr1..zr4. "
                          "It runs in the master's Python (or the one it loads), which needs numpy, numba and scipy")
    fmu.add_argument("--fmi", type=int, choices=(2, 3), default=None,
                     help="FMI version of --export-fmu: 2 (FMI 2.0, pythonfmu; the default) or 3 (FMI 3.0, pythonfmu3)")


# Options that only some modes take: (attribute, flag, modes). A mode is offline, law (offline
# with --law), realtime, lockstep or export (--export-fmu); an option given outside its modes is refused.
MODE_OPTIONS = (
    ("damper", "--damper", {"offline", "law"}),
    ("voltage", "--voltage", {"offline"}),
    ("calibration", "--calibration", {"law"}),
    ("calibration_overrides", "--set-calibration", {"law"}),
    ("quantize", "--quantize", {"law"}),
    ("rate", "--rate", {"law", "lockstep"}),
    ("fmi", "--fmi", {"export"}),
    ("out", "--out", {"offline", "law", "realtime", "lockstep"}),
) + tuple((name, "--" + name.replace("_", "-"), {"realtime", "lockstep"}) for name in (  # on a bus only
    "failsafe_voltage", "wait", "can_log", "fault", "channel", "port", "hop_limit", "bus_load_limit", "key",
    "rt_priority", "cpu"))
MODE_NAMES = {"offline": "an offline run without --law", "law": "an offline --law run",
              "realtime": "a real-time run on a bus", "lockstep": "a --lockstep run", "export": "--export-fmu"}


def run_mode(args) -> str:
    if args.export_fmu is not None:
        return "export"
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


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    rerun = options.rerun_options(ap, args)
    mode = run_mode(args)
    check_mode_options(ap, args, mode)
    if mode == "export":
        if rerun.enabled:
            ap.error("--export-fmu records nothing: drop the rerun options (--save, --connect, --serve, ...)")
        return export_fmu(ap, args)
    if args.road is None:
        ap.error("the following arguments are required: --road")
    options.check_outputs(ap, {"--out": args.out or "results"}, {"--can-log": args.can_log, "--save": args.save})
    if args.timeseries == "mf4":
        options.require_asammdf(ap, "--timeseries mf4")
    # lazy: the model, numba and (on a bus) cantools and python-can cost seconds; --help must not wait
    from mr_hil.node.life import SetupError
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
    try:
        if mode in ("realtime", "lockstep"):
            from mr_hil.plant.on_bus import run_on_bus  # lazy: cantools and python-can (0.2 s), only on a bus

            return run_on_bus(bus_run(ap, args, road.name, rerun), params, road)
        if mode == "law":
            return run_law_offline(args, params, road, rerun)
        return run_offline(args, params, road, rerun)
    except SetupError as exc:
        ap.error(str(exc))


def export_fmu(ap, args) -> int:
    """--export-fmu: the FMU, its parameters' start values from the car and road options."""
    if not args.export_fmu.endswith(".fmu"):
        ap.error(f"--export-fmu {args.export_fmu}: the file name must end in .fmu")
    options.check_outputs(ap, {}, {"--export-fmu": args.export_fmu})
    if args.lockstep or args.bus is not None or args.law is not None:
        ap.error("--export-fmu writes the plant for another master; drop --bus, --lockstep and --law")
    # lazy: the exporter loads cantools, numba and pythonfmu (seconds); --help must not wait
    from mr_hil.fmi.export import export_fmu as write_fmu
    from mr_hil.fmi.variables import RoadSettings
    from mr_hil.plant.params import ParameterError
    from mr_hil.plant.roads import RoadError, make_road

    overrides = dict(args.overrides or ())
    if args.speed is not None:
        overrides["vehicle.speed_kmh"] = args.speed
    external = args.road == "external"
    if external and args.seed is not None:
        ap.error("--seed does not apply to --road external: the master owns the road")
    road_name = "bump1" if external or args.road is None else args.road
    if Path(road_name).suffix.lower() == ".csv":  # the FMU reads the file where it runs: by its full path
        road_name = str(Path(road_name).resolve())
    settings = RoadSettings(road=road_name, external_road=external,
                            seed=-1 if args.seed is None else args.seed, sine_amplitude_m=args.sine_amplitude,
                            sine_frequency_hz=args.sine_frequency, dt_s=args.dt)
    try:
        road = make_road(settings.road, duration_s=args.duration, seed=args.seed, sine_amplitude_m=args.sine_amplitude,
                         sine_frequency_hz=args.sine_frequency)  # checked now, built again by the FMU
        path = write_fmu(args.export_fmu, fmi=args.fmi or 2, params_path=args.params, overrides=overrides,
                         settings=settings, duration_s=args.duration or road.default_duration_s, dbc=args.dbc)
    except (ParameterError, RoadError, ValueError) as exc:
        ap.error(str(exc))
    if not args.quiet:
        print(f"plant-emulator: wrote {path} (FMI {args.fmi or 2}.0 co-simulation; see docs/guide/fmu-plant.md)")
    return 0


def bus_run(ap: argparse.ArgumentParser, args: argparse.Namespace, road_name: str, rerun: RerunOptions):
    """The options of a run on a bus, typed."""
    from mr_hil.plant.on_bus import BusRun  # lazy: cantools and python-can (0.2 s); --help, offline runs must not wait

    return BusRun(options.node_settings(ap, "PLANT", args), Path(args.out or f"results/{road_name}-hil"),
                  lockstep=args.lockstep,
                  rate_hz=args.rate, dt_s=args.dt, duration_s=args.duration, seed=args.seed, fault=args.fault,
                  failsafe_voltage_v=args.failsafe_voltage, wait_s=args.wait, timeseries=args.timeseries,
                  quiet=args.quiet, rerun=rerun)


def warm_kernels(mode: str) -> None:
    """Compile (first run on a machine) or load the kernels this mode needs, before any timing."""
    # lazy: numba and the cache load cost about 0.8 s; --help must not wait
    from mr_hil import jit
    from mr_hil.plant import simulate

    if mode == "law":
        from mr_hil.offline import closed_loop

        jit.warm(closed_loop.warm, "plant-emulator")
    else:
        jit.warm(simulate.warm, "plant-emulator")


def run_offline(args: argparse.Namespace, params, road, rerun: RerunOptions) -> int:
    # lazy: numba (through the plant's kernels) costs 0.3 s; --help must not wait
    from mr_hil.node.life import SetupError, interrupt_on_sigterm
    from mr_hil.plant.simulate import simulate

    damper = args.damper or "passive"
    voltage = params.passive_equal_voltage_v() if args.voltage is None else args.voltage
    if damper == "mr" and voltage > params.lugre.voltage_max_v:
        raise SetupError(f"--voltage {voltage:g} exceeds the damper's V_max {params.lugre.voltage_max_v:g} V")
    out_dir = Path(args.out or f"results/{road.name}-{damper}")
    interrupt_on_sigterm()  # SIGTERM as Ctrl-C: what was computed is written
    started = time.perf_counter()
    run = simulate(params, road, damper=damper, voltage_v=voltage if damper == "mr" else 0.0,
                   duration_s=args.duration, dt_s=args.dt)
    extra = {"voltage_v": voltage} if damper == "mr" else {}
    extra["wall_time_s"] = time.perf_counter() - started
    return write_offline(args, run, out_dir, extra, rerun, RunContext(dt_s=args.dt, duration_s=args.duration))


def run_law_offline(args: argparse.Namespace, params, road, rerun: RerunOptions) -> int:
    """The closed loop in one process: plant and law, the law at --rate with ZOH."""
    # lazy: numba (kernels), cantools (--quantize's contract) and skfuzzy (the fuzzy table) cost about a second
    from mr_hil.controller.config import CalibrationError, load_calibration
    from mr_hil.controller.laws import LawError, calibration_sections
    from mr_hil.node.life import SetupError, interrupt_on_sigterm
    from mr_hil.offline.closed_loop import law_health, run_law_analysed

    rate = args.rate or DEFAULT_RATE_HZ
    try:
        cal = load_calibration(args.calibration, overrides=dict(args.calibration_overrides or ()),
                               extra=calibration_sections(args.law))
        contract = None
        if args.quantize:
            from mr_hil.dbc.contract import Contract  # lazy: cantools and python-can (0.4 s), only to quantize

            contract = Contract(args.dbc)
    except (CalibrationError, LawError, ValueError) as exc:
        raise SetupError(str(exc)) from None
    out_dir = Path(args.out or f"results/{road.name}-{Path(args.law.rpartition(':')[2]).stem or 'law'}")
    interrupt_on_sigterm()
    started = time.perf_counter()
    try:
        run, law = run_law_analysed(params, road, args.law, cal, rate_hz=rate, duration_s=args.duration, dt_s=args.dt,
                                    contract=contract)  # the summary's hash and metrics while it runs
    except ValueError as exc:  # a rate that does not divide the plant rate
        raise SetupError(str(exc)) from None
    extra = {"law": {**law.describe(), "spec": args.law, "rate_hz": rate, "calibration": cal.source,
                     **law_health(law)},
             "quantized": contract.path if contract is not None else None,
             "wall_time_s": time.perf_counter() - started}
    context = RunContext(law=args.law, dt_s=args.dt, duration_s=args.duration)
    return write_offline(args, run, out_dir, extra, rerun, context)


def write_offline(args: argparse.Namespace, run, out_dir: Path, extra: dict, rerun: RerunOptions,
                  context: RunContext) -> int:
    """An offline run's files (and rerun, when asked), then its summary and verdict on the terminal;
    the exit code of the verdict (a law that failed on some ticks: degraded, 3)."""
    # lazy: numpy (0.2 s); --help must not wait
    from mr_hil.node.life import exit_code
    from mr_hil.plant.outputs import offline_verdict, print_summary, summary_dict, write_outputs

    summary = summary_dict(run, args.seed, args.timeseries, extra)
    summary["verdict"] = offline_verdict(extra.get("law", {}).get("failed_ticks", 0), run.interrupted)
    write_outputs(run, out_dir, summary, rerun, context)
    if not args.quiet:
        print_summary(summary, out_dir)
    print(f"plant-emulator: {summary['verdict']['line']}", flush=True)  # as on the bus, also with --quiet
    # Ctrl-C: a clean stop, what was computed is written
    return exit_code(summary["verdict"], interrupted=run.interrupted)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
