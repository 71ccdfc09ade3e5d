"""`python -m bench.recording`: what recording costs a real-time loop, measured.

A 1 kHz loop on absolute deadlines (as the plant's) does a fixed amount of numerical work per
step and hands PlantLog a window of 100 steps every 100 steps; a 500 Hz loop (as the ECU's)
calls ControllerLog.add every tick. Each runs without recording and with a recording to a
file, alternately, and reports the cost of the logging calls on the loop's thread (wall time,
and the thread's CPU time, which a busy machine does not inflate) and the loop's lateness.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road
from mr_hil.recording import rerun_log
from mr_hil.recording.options import RerunOptions, RunContext
from mr_hil.recording.rerun_log import PLANT_LAYOUT, PLANT_OPTIONAL


def _signals(n: int, k0: int, dt: float) -> tuple[np.ndarray, dict]:
    t = (k0 + np.arange(n)) * dt
    s = np.sin(2 * np.pi * t)[:, None]
    return t, {p: np.repeat(s, w, axis=1) * 0.01 for p, w in PLANT_LAYOUT.items() if p not in PLANT_OPTIONAL}


def _work(x: np.ndarray, reps: int) -> np.ndarray:
    for _ in range(reps):  # a stand-in for a step of physics: small numpy operations
        x = np.tanh(x @ x.T * 1e-3)[: len(x)]
    return x


def run_loop(kind: str, record: bool, seconds: float, out: Path) -> dict:
    rate = 1000.0 if kind == "plant" else 500.0
    dt, n = 1 / rate, int(seconds * rate)
    log = None
    if record:
        session = rerun_log.start(RerunOptions(save=str(out / f"{kind}.rrd"), vertical_scale=4.0), f"cost-{kind}",
                                  RunContext(dt_s=dt, duration_s=seconds))
        if kind == "plant":
            p = load_parameters()
            road = make_road("bump1", speed_kmh=p.speed_kmh, duration_s=seconds, seed=None, sine_amplitude_m=0.01,
                             sine_frequency_hz=1.0, wheelbase_m=p.wheelbase_m)
            log = rerun_log.PlantLog(session, p, road, p.speed_kmh / 3.6)
        else:
            log = rerun_log.ControllerLog(session)
    x = np.random.default_rng(0).standard_normal((8, 8))
    late, wall, cpu = np.zeros(n), [], []
    start = time.perf_counter() + 0.2
    for k in range(n):
        target = start + k * dt
        while (remaining := target - time.perf_counter()) > 0:
            time.sleep(remaining)
        late[k] = time.perf_counter() - target
        x = _work(x, 20)
        if log is None:
            continue
        if kind == "plant":
            if (k + 1) % 100:
                continue
            t, sig = _signals(100, k - 99, dt)
            w0, c0 = time.perf_counter(), time.thread_time()
            log.add(t, sig)
        else:
            v, fs, now = [1.0, 1.1, 1.2, 1.3], [0.0] * 4, time.time()
            w0, c0 = time.perf_counter(), time.thread_time()
            log.add(k * dt, now, v, fs, dt, late[k], 1e-4)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.thread_time() - c0)
    if log is not None:
        log.close()

    def pct(v):
        v = np.asarray(v) * 1e6
        return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}

    per_s = [int(np.sum(late[i : i + int(rate)] > dt)) for i in range(0, n, int(rate))]
    return {"kind": kind, "record": record, "steps": n, "late_steps": int(np.sum(late > dt)), "late_per_s": per_s,
            "lateness_us": pct(late), **({"call_wall_us": pct(wall), "call_cpu_us": pct(cpu)} if wall else {})}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.recording", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="length of each loop run (default 5)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds without and with recording (default 3)")
    ap.add_argument("--fifo", type=int, metavar="PRIO", default=None,
                    help="run the loops at SCHED_FIFO priority PRIO (needs the privilege): other load on the "
                         "machine then cannot delay them, and what is left is the cost of recording itself")
    args = ap.parse_args(argv)
    if args.fifo is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
        except (AttributeError, OSError) as exc:
            ap.error(f"--fifo {args.fifo}: {exc}")
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("plant", "controller"):
            for r in range(args.rounds):
                for record in (False, True):
                    m = run_loop(kind, record, args.seconds, Path(tmp))
                    line = (f"{kind:10s} round {r + 1} {'recording' if record else 'no recording':12s} "
                            f"late steps {m['late_steps']:5d}/{m['steps']}, lateness p50/p99/max "
                            "{p50:.0f}/{p99:.0f}/{max:.0f} us".format(**m["lateness_us"]))
                    if record:
                        line += ("; per call wall p50/p99/max {p50:.1f}/{p99:.1f}/{max:.0f} us".format(**m["call_wall_us"])
                                 + ", CPU p50/p99/max {p50:.1f}/{p99:.1f}/{max:.0f} us".format(**m["call_cpu_us"]))
                    print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
