"""`plant-emulator --bus ...`: the HIL plant process, from options to files."""

from __future__ import annotations

import signal
import time
from pathlib import Path

from dbc import Contract, ContractError
from dbc.bus import BusError, describe, open_bus
from dbc.busload import bus_load, check_bus_load

from .runtime import ControllerAbsent, PlantBus, announce_end, run_lockstep, run_realtime, wait_for_controller
from .simulate import Stepper


def control_every(rate_hz: float, dt_s: float) -> int:
    ratio = 1.0 / (rate_hz * dt_s)
    n = int(round(ratio))
    if n < 1 or abs(ratio - n) > 1e-9:
        raise ValueError(f"--rate {rate_hz:g} Hz must divide the plant rate {1 / dt_s:g} Hz")
    return n


def run_on_bus(ap, args, params, road) -> int:
    from .cli import print_summary, summary_dict, write_outputs

    try:
        contract = Contract(args.dbc)
        load = bus_load(contract)
        check_bus_load(load, args.bus_load_limit / 100)
        every = control_every(args.rate, args.dt) if args.lockstep else 1
    except (ContractError, ValueError) as exc:
        ap.error(str(exc))
    failsafe = params.passive_equal_voltage_v() if args.failsafe_voltage is None else args.failsafe_voltage
    if failsafe > params.lugre.voltage_max_v:
        ap.error(f"--failsafe-voltage {failsafe:g} exceeds the damper's V_max {params.lugre.voltage_max_v:g} V")
    roads = contract.choices("PlantStatus", "RoadId")
    road_id = next((v for v, name in roads.items() if name == road.name), 0)
    duration = args.duration if args.duration is not None else road.default_duration_s
    stepper = Stepper(params, [road], damper="mr", duration_s=duration, dt_s=args.dt, speed_kmh=params.speed_kmh)
    try:
        bus = open_bus(args, contract.bitrate)
    except BusError as exc:
        ap.error(str(exc))
    can_log = None
    if args.can_log:
        import can

        Path(args.can_log).parent.mkdir(parents=True, exist_ok=True)
        can_log = can.Logger(args.can_log)
    pb = PlantBus(contract, bus, failsafe_voltage_v=failsafe, road_id=road_id, lockstep=args.lockstep, can_log=can_log)
    stepper.integ.set_voltage(failsafe)
    out_dir = Path(args.out or f"results/{road.name}-hil")
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))

    def on_sigterm(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_sigterm)
    mode = "lockstep" if args.lockstep else "real time"
    say(f"plant-emulator: {road.name} for {duration:g} s, {mode}, on the {describe(args)}; bus load "
        f"{100 * load.fraction:.1f} %; waiting for the controller (Ctrl-C to stop)")
    started = time.perf_counter()
    loop = {"mode": "lockstep" if args.lockstep else "realtime", "interrupted": True}
    waited = None
    code = 0
    try:
        waited = wait_for_controller(pb, stepper, timeout_s=args.wait)
        say(f"  controller found after {waited:.2f} s; running")
        loop = run_lockstep(pb, stepper, every) if args.lockstep else run_realtime(pb, stepper)
        announce_end(pb, "finished", stepper.time(stepper.completed))
    except ControllerAbsent as exc:
        print(f"plant-emulator: {exc} on the {describe(args)}; is `controller --bus ...` running on the same bus?")
        code = 1
    except KeyboardInterrupt:
        try:
            announce_end(pb, "finished", stepper.time(stepper.completed), repeats=1)
        except Exception:  # the bus may be gone
            pass
    finally:
        if can_log is not None:
            can_log.stop()
        bus.shutdown()
    if code:
        return code
    run = stepper.result(stepper.completed)
    extra = {
        "mode": loop["mode"],
        "bus": describe(args),
        "dbc": contract.path,
        "bus_load_pct": 100 * load.fraction,
        "failsafe_voltage_v": failsafe,
        "controller_wait_s": waited,
        "wall_time_s": time.perf_counter() - started,
        "loop": loop,
        "bus_statistics": pb.statistics(),
        "can_log": args.can_log,
    }
    summary = summary_dict(run, args, extra)
    write_outputs(run, out_dir, summary)
    if not args.quiet:
        print_summary(summary, out_dir)
    return 0
