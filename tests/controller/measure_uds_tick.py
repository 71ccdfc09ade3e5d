"""Not a test (run by hand): the ECU's tick compute time with and without UDS and a tester.

    PYTHONPATH=. .venv/bin/python tests/controller/measure_uds_tick.py [realtime|lockstep] [REPEATS]
    PYTHONPATH=. .venv/bin/python tests/controller/measure_uds_tick.py serve

`serve`: the CPU and wall time of serving one request in the ECU's tick, in this process, the
responses sent on a host-local bus of its own (FF, FC and CFs as on the bench).

Each configuration runs `controller --once` and a plant on iso8608-C for 6 s on a port of its own
and prints the ECU's step time (read + update + write, which includes serving UDS) from
controller_stats.json: `plain` without --uds; `uds` with --uds, no tester; `tester` a tester
polling at 10 Hz (DTCs by mask 0xFF and a DID every 100 ms, TesterPresent every second);
`listener` no --uds, a python-can bus reading every frame (a third node, as candump);
`present` a tester sending only TesterPresent every second; `hammer` a tester sending requests
back to back.
"""

import json
import sys
import tempfile
import time
from pathlib import Path

sys.path[:0] = [str(Path(__file__).parent), str(Path(__file__).parents[1])]
import udsoncan  # noqa: E402
from harness import Bench, Listener  # noqa: E402
from test_uds_processes import DID_SOFTWARE_VERSION, uds_tester  # noqa: E402

LATE = (udsoncan.exceptions.TimeoutException, udsoncan.exceptions.UnexpectedResponseException)


def poll(client, plant, pause_s, reads=True):
    n, last_present = 0, time.monotonic()
    while plant.popen.poll() is None:
        try:
            if not reads:
                client.tester_present()
                n += 1
                time.sleep(1.0)
                continue
            client.get_dtc_by_status_mask(0xFF)
            client.read_data_by_identifier([DID_SOFTWARE_VERSION])
            n += 2
            if time.monotonic() - last_present > 1.0:
                client.tester_present()
                n, last_present = n + 1, time.monotonic()
        except LATE:
            pass
        time.sleep(pause_s)
    return n


def one(config, mode):
    out = Path(tempfile.mkdtemp())
    bench = Bench(out)
    try:
        ctrl = bench.controller("--once", *(["--uds"] if config not in ("plain", "listener") else []), law="fuzzy")
        ctrl.wait_for("waiting for the plant")
        plant = bench.plant("--duration", "6", *(["--lockstep"] if mode == "lockstep" else []), road="iso8608-C")
        if config == "listener":
            listener = Listener(bench.port)
            while plant.popen.poll() is None:
                listener.poll(0.5)
            listener.close()
        if config in ("present", "tester", "hammer"):
            with uds_tester(bench.port) as client:
                client.change_session(3)
                poll(client, plant, 0.1 if config == "tester" else 0.0, reads=config != "present")
                client.change_session(1)
        plant.finish()
        ctrl.finish()
        stats = json.loads((out / "controller_stats.json").read_text())
    finally:
        bench.kill_all()
    loop = stats["loops"]["lockstep" if mode == "lockstep" else "fixed_rate"]
    step, diag = loop["timing"]["step"], stats.get("diagnostics", {})
    return {"config": config, "mode": mode, "ticks": loop["ticks"], "step_p50_us": round(step["p50_us"]),
            "step_p99_us": round(step["p99_us"]), "step_max_us": round(step["max_us"]),
            "overruns": stats["loops"]["fixed_rate"]["overruns"], "requests": sum(diag.get("requests", {}).values()),
            "serve_us_per_request": round(1e6 * diag["serve_s"] / max(1, diag["serves"])) if diag else None,
            "serve_max_us": round(1e6 * diag["serve_max_s"]) if diag else None,
            "gc": stats.get("gc")}


def serve_cost(n=1000):
    import can
    from test_diagnostics import Bench as EcuBench
    from test_diagnostics import isotp_single_frame

    from mr_hil.canbus.bus import BusOptions, free_port, open_bus
    from mr_hil.dbc.contract import Contract

    bench = EcuBench(Contract())
    bench.ecu.port.bus = bus = open_bus(BusOptions(interface="virtual", port=free_port()))
    diag = bench.ecu.diag
    flow_control = can.Message(arbitration_id=0x7E0, data=b"\x30\x00\x00" + b"\xCC" * 5, is_extended_id=False)
    for label, request in (("TesterPresent", b"\x3E\x00"), ("DTCs by mask 0xFF", b"\x19\x02\xFF"),
                           ("DID F189", b"\x22\xF1\x89")):
        wall = cpu = worst = 0.0
        for i in range(n):
            diag.link.take(isotp_single_frame(request))
            while True:
                t0, c0 = time.perf_counter(), time.process_time()
                diag.serve(i * 0.002)
                took = time.perf_counter() - t0
                wall, cpu, worst = wall + took, cpu + time.process_time() - c0, max(worst, took)
                if not diag.link.busy:
                    break
                diag.link.take(flow_control)  # the tester's flow control: the consecutive frames next
        print(f"{label}: cpu {1e6 * cpu / n:.0f} us, wall {1e6 * wall / n:.0f} us (max {1e6 * worst:.0f} us) per request")
    bus.shutdown()


if __name__ == "__main__":
    mode = sys.argv[1] if len(sys.argv) > 1 else "realtime"
    if mode == "serve":
        serve_cost()
        sys.exit(0)
    for _ in range(int(sys.argv[2]) if len(sys.argv) > 2 else 1):
        for config in ("plain", "listener", "uds", "present", "tester", "hammer"):
            print(json.dumps(one(config, mode)), flush=True)
