"""`make bench` (python -m bench): the real-time budget and every hot path, as ratios.

Every figure is set against a baseline measured in the same run, because the machines here
are shared and noisy; absolute times drift, ratios much less. Prints a table and writes
bench-results.json at the repository root. `--quick` is a smoke test of seconds (CI runs it).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import can
import numpy as np
from skfuzzy import control as ctrl

from bench import transport
from bench.table import fmt
from mr_hil import jit
from mr_hil.canbus.bus import free_port
from mr_hil.canbus.codec import Packer, Parser
from mr_hil.canbus.port import BusPort, open_can_log
from mr_hil.canbus.secoc import Authenticator
from mr_hil.cli.progress import Progress
from mr_hil.controller import law_kernel as lk
from mr_hil.controller.config import load_calibration
from mr_hil.controller.fuzzy import build_skfuzzy_system, surface_table
from mr_hil.controller.laws import make_law
from mr_hil.controller.runtime import ECU
from mr_hil.dbc import BODY, COMMANDS
from mr_hil.dbc.contract import FD_DBC, FD_SECURED_DBC, SECURED_DBC, Contract
from mr_hil.offline.closed_loop import run_law, run_law_analysed
from mr_hil.plant.params import load_parameters
from mr_hil.plant.reference import radau_reference, rk3_reference
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate
from mr_hil.recording import rerun_log
from mr_hil.recording.options import RerunOptions
from mr_hil.recording.rerun_log import ControllerLog

ROOT = Path(__file__).resolve().parent.parent


ENV = dict(os.environ, CI="true", PYTHONUNBUFFERED="1")


def best_of(fn, repeat: int) -> float:
    """Fastest of `repeat` timings of fn() in s (the least disturbed by other load)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


@dataclass
class Row:
    """One figure of the table, against its baseline measured in the same run."""

    name: str
    value: float
    unit: str
    baseline: float | None
    baseline_unit: str
    ratio: float | None
    target: str
    met: bool
    note: str = ""

    def __post_init__(self):
        self.met = bool(self.met)  # a comparison of numpy numbers gives numpy's bool, which JSON does not take


# 1 -----------------------------------------------------------------------------------------
def fuzzy(quick: bool):
    system, *_ = build_skfuzzy_system()
    sim = ctrl.ControlSystemSimulation(system)
    rng = np.random.default_rng(0)
    e, de = rng.uniform(-1, 1, 4), rng.uniform(-1, 1, 4)

    def skfuzzy_once():
        sim.input["e"], sim.input["de"] = e, de
        sim.compute()

    cal = load_calibration()
    law = make_law("fuzzy", cal)
    inputs, out = np.zeros((4, 4)), np.zeros(4)
    inputs[0], inputs[1] = -e / cal.fuzzy_ke, -de / cal.fuzzy_kde
    n_sk, n_c = (5, 20000) if quick else (30, 200000)
    t_sk = best_of(lambda: [skfuzzy_once() for _ in range(n_sk)], 3) / n_sk
    t_c = best_of(lambda: [law.update_corners(0.002, inputs, out) for _ in range(n_c)], 3) / n_c
    grid = np.linspace(-1, 1, 21 if quick else 61) * 0.997
    ee, dd = np.meshgrid(grid, grid)
    sim = ctrl.ControlSystemSimulation(system)  # a fresh one: inputs of another shape than the timed ones
    sim.input["e"], sim.input["de"] = ee.ravel(), dd.ravel()
    sim.compute()
    ours = np.empty(ee.size)
    lk.fuzzy_surface_many(surface_table()[2], ee.ravel().copy(), dd.ravel().copy(), ours)
    dev = np.max(np.abs(ours - np.asarray(sim.output["u"]))) / 2.0
    ratio = t_sk / t_c
    return [Row("fuzzy law, 4 corners (the ECU's call): compiled vs scikit-fuzzy", t_c * 1e6, "us", t_sk * 1e3, "ms",
                ratio, ">= 1000x", ratio >= 1000, f"max deviation {100 * dev:.3f} % of the output span (target <= 0.5 %)"),
            Row("fuzzy: max deviation from scikit-fuzzy", 100 * dev, "% of span", None, "", None, "<= 0.5 %",
                dev <= 0.005, f"{ee.size} grid points")]


# 2 -----------------------------------------------------------------------------------------
# Floating-point operations of one 1 ms plant step, counted from mr_hil.plant.kernel: a rate
# evaluation is 4 corners x 28 (deflection and rate 12, LuGre force 10, suspension and wheel
# 6) + body sums 12 and 3 accelerations = 127; a road evaluation 2 axles x 2 tracks x 4 = 16 plus
# 2; a step is 3 rates, 2 roads, and 3 x 18 state updates of 3, 4 and 5 flops: 381 + 36 + 216.
FLOPS_PER_STEP = 633


def integrator(quick: bool):
    p, road = load_parameters(), make_road("bump1")
    ours = {}
    t_ours = best_of(lambda: ours.setdefault("r", simulate(p, road, damper="mr", voltage_v=0.76)), 5)
    run = ours["r"]
    t0 = time.perf_counter()
    numpy_path = rk3_reference(p, road, damper="mr", voltage_v=0.76)
    t_numpy = time.perf_counter() - t0
    agree = np.max(np.abs(run.states[0] - numpy_path)) / np.max(np.abs(numpy_path[:, 4]))
    rows = [Row("plant kernel vs the numpy RK3 on the matrix form (MR, bump1 5 s): time, agreement", t_ours, "s",
                t_numpy, "s", t_numpy / t_ours, "agree <= 1e-12 of peak heave", agree <= 1e-12,
                f"largest state difference {agree:.1e} of the peak heave"),
            Row("plant kernel: ns per 1 ms step (MR, bump1)", 1e9 * t_ours / 5000, "ns", FLOPS_PER_STEP, "flops",
                None, "the arithmetic floor", True,
                f"{FLOPS_PER_STEP * 5000 / t_ours / 1e9:.2f} Gflop/s; {5.0 / t_ours:,.0f}x real time")]
    if quick:
        return rows
    t0 = time.perf_counter()
    ref = radau_reference(p, road, damper="mr", voltage_v=0.76, t_eval=run.t, method="Radau", rtol=1e-9)
    t_ref = time.perf_counter() - t0
    peak, peak_ref = np.max(np.abs(run.q[:, 0, 4])), np.max(np.abs(ref.y[4]))
    err = abs(peak - peak_ref) / peak_ref
    ratio = t_ref / t_ours
    return rows + [Row("plant: RK3 1 ms vs solve_ivp Radau rtol 1e-9 (MR, bump1, 5 s)", t_ours, "s", t_ref, "s", ratio,
                       ">= 50x, peak-heave error <= 0.1 %", ratio >= 50 and err <= 1e-3,
                       f"peak-heave error {100 * err:.2e} %")]


# 3 -----------------------------------------------------------------------------------------
def offline_loop(quick: bool):
    p, cal = load_parameters(), load_calibration()
    road = make_road("bump1")
    single = {}
    t1 = best_of(lambda: single.setdefault("r", run_law(p, road, "fuzzy", cal)[0]), 3 if quick else 10)
    n = 32 if quick else 256
    roads = [make_road(name, seed=i) for i, name in zip(range(n), ["bump1", "bump2", "iso8608-C", "step"] * n)]
    batch, times = {}, []
    for _ in range(1 if quick else 3):  # the first in fresh memory, the others in the memory of a result let go
        t0 = time.perf_counter()
        batch.setdefault("r", run_law(p, roads, "fuzzy", cal, duration_s=5.0)[0])
        times.append(time.perf_counter() - t0)
    tb = min(times)
    code = f"ahead of time for this CPU ({jit.CPU_KEY})" if jit.AOT is not None else "the JIT"
    worst = 0.0
    for b in range(0, n, max(1, n // 16)):  # a scenario in the batch against its own single run
        one, _ = run_law(p, roads[b], "fuzzy", cal, duration_s=5.0)
        diff = np.abs(batch["r"].states[b] - one.states[0]) / np.maximum(np.max(np.abs(one.states[0]), axis=0), 1e-300)
        worst = max(worst, float(diff.max()))
    rtf1, rtfb = 5.0 / t1, n * 5.0 / tb
    return [Row("offline closed loop, fuzzy, bump1 5 s, 500 Hz: one scenario", rtf1, "x real time", 1.0,
                "real time", rtf1, ">= 2000x", rtf1 >= 2000, f"{1e3 * t1:.2f} ms wall, {1e9 * t1 / 5000:.0f} ns per step"),
            Row(f"offline closed loop: batch of {n} scenarios (aggregate, {os.cpu_count()} CPUs)", rtfb, "x real time",
                1.0, "real time", rtfb, ">= 10000x (256)", rtfb >= 10000 and n == 256,
                f"{tb:.3f} s wall (the first call {times[0]:.3f} s), {1e3 * tb / n:.2f} ms per scenario; kernels {code}"),
            Row("a scenario in the batch vs its single run: largest state difference", worst, "of the state's peak",
                None, "", None, "<= 1e-12", worst <= 1e-12, f"{len(range(0, n, max(1, n // 16)))} scenarios compared")]


def command_time(args, repeat: int, env=None) -> float:
    """Best wall time of a whole command (a new process each time)."""
    return best_of(lambda: subprocess.run(args, capture_output=True, env=env or ENV, cwd=ROOT, check=True), repeat)


def startup(quick: bool, tmp: Path):
    """Whole commands as a user runs them: --help, a bump1 run, first run (compile) vs cached."""
    bin_ = Path(sys.executable).parent
    py = [sys.executable, "-c", "pass"]
    t_py = command_time(py, 5)
    rows = []
    for tool in ("plant-emulator", "controller"):
        t = command_time([str(bin_ / tool), "--help"], 5)
        rows.append(Row(f"`{tool} --help`", t, "s", t_py, "s (python -c pass)", t / t_py, "<= 0.3 s", t <= 0.3))
    t_run = command_time([str(bin_ / "plant-emulator"), "--road", "bump1", "--out", str(tmp / "b1"), "--quiet"], 5)
    rows.append(Row("`plant-emulator --road bump1` (5 s passive, CSV), whole process, warm cache", t_run, "s", t_py,
                    "s (python -c pass)", t_run / t_py, "<= 1 s", t_run <= 1.0))
    if quick:
        return rows
    fresh = dict(ENV, MR_HIL_CACHE_DIR=str(tmp / "fresh-cache"))
    warm_code = "from mr_hil import jit; from mr_hil.offline import closed_loop; from mr_hil.plant import simulate; " \
                "from mr_hil.controller import laws; jit.warm(lambda: (simulate.warm(), laws.warm(), closed_loop.warm()))"
    t_compile = command_time([sys.executable, "-c", warm_code], 1, fresh)
    t_cached = command_time([sys.executable, "-c", warm_code], 3, fresh)
    rows.append(Row("kernels: first run on a machine (compile) vs later runs (load from the cache)", t_compile, "s",
                    t_cached, "s (cached)", t_compile / t_cached, "reported", True))
    t_long = command_time([str(bin_ / "plant-emulator"), "--road", "iso8608-C", "--law", "fuzzy", "--duration", "600",
                           "--timeseries", "parquet", "--out", str(tmp / "long"), "--quiet"], 1)
    rows.append(Row("`plant-emulator --road iso8608-C --law fuzzy --duration 600 --timeseries parquet`", t_long, "s",
                    600.0, "s simulated", 600.0 / t_long, "<= 5 s", t_long <= 5.0))
    t_report = command_time([str(bin_ / "hil-report"), "--out", str(tmp / "report"), "--quiet"], 1)
    rows.append(Row("`hil-report` (make report): tuning, every law, sine dwell, figures", t_report, "s", None, "", None,
                    "<= 10 s", t_report <= 10.0))
    return rows


def long_run(quick: bool, tmp: Path):
    """The long run (#23): the whole command against the same closed loop called in this process (the
    floor: no start, no road, no hash, no metrics), both the same seed; in the note, the loop as the
    command runs it, its hash and metrics taken meanwhile (what is left after the loop: the hash's tail)."""
    duration = 120.0 if quick else 1800.0
    p, cal = load_parameters(), load_calibration()
    road = make_road("iso8608-C", speed_kmh=p.speed_kmh, duration_s=duration, seed=1, wheelbase_m=p.wheelbase_m)
    t_loop = best_of(lambda: run_law(p, road, "fuzzy", cal, duration_s=duration), 1 if quick else 3)
    # as the command runs it: the loop in spans, the hash and the metrics following it on other threads
    t_followed = best_of(lambda: run_law_analysed(p, road, "fuzzy", cal, duration_s=duration), 1 if quick else 3)
    argv = [str(Path(sys.executable).parent / "plant-emulator"), "--road", "iso8608-C", "--seed", "1", "--law", "fuzzy",
            "--duration", f"{duration:g}", "--timeseries", "none", "--out", str(tmp / "long-none"), "--quiet"]
    t_cmd = command_time(argv, 1 if quick else 3)
    rtf, floor = duration / t_cmd, duration / t_loop
    return [Row(f"`plant-emulator --road iso8608-C --law fuzzy --duration {duration:g} --timeseries none`, whole process",
                rtf, "x real time", floor, "x (the loop in-process)", rtf / floor, ">= 1500x (1800 s)",
                rtf >= 1500 and not quick, f"{t_cmd:.2f} s wall, the loop alone {t_loop:.2f} s, with the hash and "
                f"metrics following it {t_followed:.2f} s")]


def sweep_command(quick: bool, tmp: Path):
    """The 1,000-row sweep of 5 s scenarios (#23), whole `hil-sweep` command with default options (in this
    process by the size rule) and on the local Dask cluster (--workers), against the same chunks
    called here two at a time on 2 threads, as hil-sweep runs them (the floor: no start, no sweep
    file, no summary or figures)."""
    from bench.sweep import direct, whole_command, write_sweep  # lazy: pyarrow and the sweep package

    scenarios = 64 if quick else 1024
    path = write_sweep(tmp, scenarios)
    floor = min((direct(path, tmp / f"sweep-direct-{i}", pool=2) for i in range(1 if quick else 2)),
                key=lambda r: r["compute_s"])
    runs = [whole_command(path, tmp / f"sweep-{i}", workers=None) for i in range(1 if quick else 2)]
    best = min(runs, key=lambda r: r["command_wall_s"])
    simulated, wall = best["simulated_s"], best["command_wall_s"]
    fixed = wall - best["compute_s"]
    rows = [Row(f"`hil-sweep` {scenarios} scenarios of 5 s, default options ({best['engine']}), whole command",
                simulated / wall, "x real time", simulated / floor["compute_s"], "x (the chunks in-process)",
                floor["compute_s"] / wall, ">= 2500x, fixed <= 1.5 s", simulated / wall >= 2500 and fixed <= 1.5
                and not quick, f"{wall:.2f} s wall, fixed costs {fixed:.2f} s (start, load, warm, summary, figures)")]
    if not quick:
        dask = whole_command(path, tmp / "sweep-dask", workers=2)
        rows.append(Row(f"`hil-sweep` {scenarios} scenarios of 5 s, --workers 2 (local Dask cluster), whole command",
                        dask["simulated_s"] / dask["command_wall_s"], "x real time", simulated / wall,
                        "x (default options)", wall / dask["command_wall_s"], "reported", True,
                        f"{dask['command_wall_s']:.2f} s wall, cluster start {dask['engine_start_s']:.2f} s, "
                        f"warm {dask['warm_s']:.2f} s"))
    return rows


def ecu_ready_s(env: dict, repeat: int, out: Path) -> float:
    """Best time from starting `controller` to its 'waiting for the plant' line: bus open, kernels
    loaded, ready for its first tick."""
    port, times, said = free_port(), [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        p = subprocess.Popen([sys.executable, "-m", "mr_hil.cli.controller", "--bus", "virtual", "--port", str(port), "--law", "fuzzy",
                              "--once", "--wait", "30", "--out", str(out)], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
        try:
            for line in p.stdout:
                said.append(line)
                if "waiting for the plant" in line:
                    times.append(time.perf_counter() - t0)
                    break
        finally:
            p.kill()
            p.communicate()
    if len(times) < repeat:
        raise RuntimeError("the controller did not say it was waiting for the plant:\n" + "".join(said))
    return min(times)


def aot_startup(quick: bool, tmp: Path):
    """Start-up with the kernels compiled ahead of time (docs/guide/startup.md) against the JIT's
    cache (MR_HIL_AOT=0), both warm: the offline bump1 run, the kernels alone, the ECU's readiness."""
    subprocess.run([sys.executable, "-m", "mr_hil.cli.kernels", "--build"], env=ENV, cwd=ROOT, check=True,
                   capture_output=True)  # nothing to do when it is built; the JIT's cache fills on the way
    jit_env, repeat = dict(ENV, MR_HIL_AOT="0"), 3 if quick else 7
    bump1 = [str(Path(sys.executable).parent / "plant-emulator"), "--road", "bump1", "--out", str(tmp / "b1"),
             "--quiet"]
    command_time(bump1, 1, jit_env)  # the JIT's cache filled for the CLI's own signatures
    t_py = command_time([sys.executable, "-c", "pass"], repeat)
    t_aot, t_jit = command_time(bump1, repeat), command_time(bump1, repeat, jit_env)
    load = ("import time; t = time.perf_counter(); from mr_hil import jit; from mr_hil.plant import simulate; "
            "jit.warm(simulate.warm); print(time.perf_counter() - t, jit.AOT is not None)")
    k_aot, k_jit = (best_of(lambda: subprocess.run([sys.executable, "-c", load], env=e, cwd=ROOT, check=True,
                                                   capture_output=True), repeat) for e in (ENV, jit_env))
    e_aot, e_jit = ecu_ready_s(ENV, repeat, tmp / "ecu"), ecu_ready_s(jit_env, repeat, tmp / "ecu")
    return [Row("`plant-emulator --road bump1`, whole process: kernels compiled ahead of time vs the JIT's cache",
                t_aot, "s", t_jit, "s (JIT, cached)", t_aot / t_jit, "<= 0.25 s", t_aot <= 0.25,
                f"python -c pass {t_py:.3f} s"),
            Row("a process with the plant's kernels ready (import, load, warm): ahead of time vs the JIT's cache",
                k_aot, "s", k_jit, "s (JIT, cached)", k_aot / k_jit, "reported", True, f"python -c pass {t_py:.3f} s"),
            Row("`controller --law fuzzy` ready for its first tick (bus open, kernels loaded): ahead of time vs JIT",
                e_aot, "s", e_jit, "s (JIT, cached)", e_aot / e_jit, "<= 0.3 s", e_aot <= 0.3,
                f"python -c pass {t_py:.3f} s")]


# 4, 5, 6: processes on the virtual bus -------------------------------------------------------
def start(*args):
    return subprocess.Popen([sys.executable, "-m", *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=ENV, cwd=ROOT)


def pair(out: Path, rate: float, plant_args, controller_args=(), bus: str = "virtual"):
    port = free_port()  # a free port for each bench run
    ctrl = start("mr_hil.cli.controller", "--bus", bus, "--port", port, "--rate", rate, "--once", "--out", out,
                 "--bus-load-limit", 75, "--quiet", *controller_args)
    plant = start("mr_hil.cli.plant_emulator", "--bus", bus, "--port", port, "--out", out, "--quiet",
                  "--bus-load-limit", 75, *plant_args)
    p_out, _ = plant.communicate(timeout=600)
    c_out, _ = ctrl.communicate(timeout=120)
    if plant.returncode not in (0, 3) or ctrl.returncode not in (0, 3):  # 3: degraded, measured all the same
        raise RuntimeError(p_out + c_out)
    return json.loads((out / "summary.json").read_text()), json.loads((out / "controller_stats.json").read_text())


def empty_loop(rate: float, seconds: float) -> dict:
    """The baseline: the same fixed-rate loop with no work, in a process of its own."""
    code = ("import json,time;from mr_hil.node.loop import SkipMissed;import numpy as np\n"
            f"k=SkipMissed({rate});k.start(time.perf_counter());n=int({seconds}*{rate})\n"
            "late=np.array([(k.wait(), k.lateness())[1] for _ in range(n)])*1e6\n"
            "print(json.dumps({'p50':float(np.percentile(late,50)),'p99':float(np.percentile(late,99)),"
            "'skipped':k.skipped,'ticks':n}))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=600)
    return json.loads(done.stdout)


def controller_1khz(quick: bool, tmp: Path):
    """The ECU at 1 kHz against a real-time plant, with the default scheduling and with SCHED_FIFO
    (--rt-priority, as make demo asks; where the OS refuses it, the row says so)."""
    seconds = 5 if quick else 60
    base = empty_loop(1000, seconds)
    rows = []
    for label, extra in (("", []), (", SCHED_FIFO", ["--rt-priority", 10])):
        summary, ctrl = pair(tmp / f"c1k{len(rows)}", 1000, ["--road", "iso8608-C", "--duration", seconds, "--seed", 1,
                                                             *extra], ["--law", "fuzzy", *extra])
        fixed = ctrl["loops"]["fixed_rate"]
        t = fixed["timing"]
        p99 = t["lateness"]["p99_us"]
        ticks, overruns = fixed["ticks_while_running"], fixed["overruns_while_running"]
        over = overruns / max(ticks, 1)
        parts = ", ".join(f"{k} {t[k]['mean_us']:.0f}" for k in ("read", "update", "write", "log"))
        plant, fifo = summary["loop"], summary.get("realtime_tuning", {}).get("sched_fifo")
        late = plant["step_lateness_us"]
        note = "" if not extra else f"; SCHED_FIFO {'applied' if fifo else 'refused by the OS'}"
        rows += [Row(f"controller 1 kHz{label}, {seconds} s vs a running plant: p99 wake-up lateness", p99, "us",
                     base["p99"], "us (empty loop)", None, "<= 50 us (5 % of the period)", p99 <= 50,
                     f"mean us per tick: {parts}; CPU {ctrl['cpu_us_per_tick']:.0f} us/tick{note}"),
                 Row(f"controller 1 kHz{label}: overruns during the run", 100 * over, "% of ticks", None, "", None,
                     "<= 0.05 %", over <= 5e-4, f"{overruns} of {ticks} ticks, {fixed['skipped_ticks']} skipped"),
                 Row(f"plant 1 kHz in that run{label}: step lateness p99 / max", late["p99"], "us", late["max"],
                     "us (max)", None, "p99 <= 300 us, max <= 2000 us", late["p99"] <= 300 and late["max"] <= 2000,
                     f"{plant['late_steps']} of {plant['steps']} steps a whole step late; verdict: "
                     f"{summary['verdict']['line']}")]
    return rows


def echo_round_trip(n: int) -> np.ndarray:
    """The baseline: a bare python-can echo (one frame out, one back) on the same virtual bus."""
    port = free_port()
    code = ("import can\nb=can.Bus(interface='udp_multicast',channel='239.74.163.2',port=%d,hop_limit=0,fd=False)\n"
            "while True:\n m=b.recv()\n if m.arbitration_id==0x7F0: b.send(can.Message(arbitration_id=0x7F1,data=m.data,"
            "is_extended_id=False))\n elif m.arbitration_id==0x7FF: break\nb.shutdown()\n" % port)
    echo = subprocess.Popen([sys.executable, "-c", code], env=ENV)
    bus = can.Bus(interface="udp_multicast", channel="239.74.163.2", port=port, hop_limit=0, fd=False)
    time.sleep(1.0)
    rtt = []
    try:
        for _ in range(n):
            t0 = time.perf_counter()
            bus.send(can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False))
            while True:
                m = bus.recv(timeout=1.0)
                if m is None or m.arbitration_id == 0x7F1:
                    break
            rtt.append(time.perf_counter() - t0)
    finally:
        bus.send(can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False))
        echo.wait(10)
        bus.shutdown()
    return np.array(rtt) * 1e3


def lockstep(quick: bool, tmp: Path):
    """Lockstep over the host-local bus (python-can's udp_multicast format: an ECU of python-can alone can
    take the plant's place) and over the opt-in --bus unix, against the floors measured in this run: a
    two-process ping-pong of a tick's frames and nothing else (bench/transport.py), and python-can's echo."""
    duration = 2 if quick else 5
    echo = echo_round_trip(300 if quick else 3000)
    floor = transport.floors(300 if quick else 2000)
    args = ["--road", "bump1", "--lockstep", "--duration", duration]
    runs = {bus: pair(tmp / f"ls-{bus}", 500, args, ["--law", "fuzzy"], bus=bus)[0]["loop"] for bus in ("virtual", "unix")}
    rt = ["--rt-priority", 10]  # SCHED_FIFO on both ends, as make demo runs them (skipped where the OS refuses)
    fifo = pair(tmp / "ls-fifo", 500, args + rt, ["--law", "fuzzy", *rt])[0]
    loop = runs["virtual"]
    lat = loop["tick_wait_ms"]
    e50, e99 = float(np.percentile(echo, 50)), float(np.percentile(echo, 99))
    floors = ", ".join(f"{k} {v:.1f}x" for k, v in floor.items())
    rows = [Row("sensor-to-command latency p50 (lockstep tick: 5 frames out, 4 commands back)", lat["p50"], "ms", e50,
                "ms (echo p50)", lat["p50"] / e50, "", True),
            Row("sensor-to-command latency p99", lat["p99"], "ms", e99, "ms (echo p99)", lat["p99"] / e99,
                "<= 1.5x the echo", lat["p99"] <= 1.5 * e99)]
    for bus, what, kind, target in (("virtual", "the virtual bus (python-can's udp_multicast format)", "wire", 10),
                                    ("unix", "--bus unix (opt-in, this project's processes only)", "unix", 20)):
        run = runs[bus]
        rtf, compute = run["realtime_factor"], run["tick_compute_us"]
        rows.append(Row(f"lockstep over {what}, bump1 {duration} s, fuzzy 500 Hz", rtf, "x real time", floor[kind],
                        f"x ({kind} ping-pong floor)", rtf / floor[kind], f">= {target}x", rtf >= target,
                        f"{run['ticks']} ticks in {run['wall_s']:.2f} s; plant compute per tick p50 {compute['p50']:.0f} us;"
                        f" floors this run: {floors}"))
    run, applied = fifo["loop"], fifo["realtime_tuning"]["sched_fifo"]
    rows.append(Row(f"lockstep over the virtual bus, both ends --rt-priority 10 (as make demo runs), bump1 {duration} s",
                    run["realtime_factor"], "x real time", runs["virtual"]["realtime_factor"], "x (normal priority)",
                    run["realtime_factor"] / runs["virtual"]["realtime_factor"], "reported", True,
                    f"SCHED_FIFO {'applied' if applied else 'refused by the OS: normal priority'}; the other load on "
                    "the machine waits while both ends poll"))
    for kind in transport.KINDS[1:]:
        rows.append(Row(f"floor: two-process ping-pong of a lockstep tick over {transport.LABELS[kind]}", floor[kind],
                        "x real time", floor["python-can"], "x (python-can's bus)", floor[kind] / floor["python-can"],
                        "reported", True))
    return rows


# 7 -----------------------------------------------------------------------------------------
def _inside(s) -> float:
    """A value inside the signal's range, whole where its scale is 1."""
    v = (s.minimum + s.maximum) / 3 if s.minimum is not None else 0.0
    return round(v) if s.scale == 1 else v


def codec(quick: bool):
    contract = Contract()
    db = contract.db
    per_tick = [*BODY, *COMMANDS, "PlantStatus", "ControllerStatus", "SuspensionDeflection", "RunInfo"]
    values = {name: {s.name: _inside(s) for s in contract[name].data_signals} for name in per_tick}
    packer, parser = Packer(contract), Parser(contract)

    def ours():
        for name in per_tick:
            parser.check(*packer.pack(name, values[name]))

    full = {name: {**values[name], "Crc": 0, "AliveCounter": 0} for name in per_tick}
    messages = {name: db.get_message_by_name(name) for name in per_tick}

    def cantools_default():
        for name in per_tick:
            data = db.encode_message(name, full[name])  # strict=True, scaling, choices: the default path
            db.decode_message(messages[name].frame_id, data)

    n = 200 if quick else 2000
    t_ours = best_of(lambda: [ours() for _ in range(n)], 3) / n
    t_ct = best_of(lambda: [cantools_default() for _ in range(n)], 3) / n
    return [Row(f"DBC codec: encode + check + decode of {len(per_tick)} frames (one tick)", t_ours * 1e6, "us",
                t_ct * 1e6, "us (cantools default, no E2E)", t_ct / t_ours, "faster than cantools", t_ours < t_ct,
                "ours includes the CRC-8 and counter work cantools does not do")]


def _authenticated_tick(contract: Contract, repeat: int, n: int) -> float:
    """Seconds to pack (ECU, with the MAC) and parse (plant, MAC verified) one tick's damper commands."""
    plant, ecu = Authenticator(bytes(range(16))), Authenticator(bytes(range(16)))
    plant.start_trip(0x0A1B2C3D)
    ecu.on_sync(plant.sync_values())
    names = contract.signal_map.command_messages
    values = {name: {s.name: _inside(s) for s in contract[name].data_signals} for name in names}
    packer = Packer(contract, authenticator=ecu)
    parser = Parser(contract, accept=contract.receives("PLANT"), authenticator=plant)

    def tick():
        for name in names:
            if parser.parse(*packer.pack(name, values[name])) is None:
                raise RuntimeError(f"{name}: an authenticated command was rejected: {dict(parser.rejected)}")

    return best_of(lambda: [tick() for _ in range(n)], repeat) / n


def canfd(quick: bool):
    """The CAN FD contract against the classic one: bus load (worst-case stuffing, the DBCs' bit rates)
    and the cost of one tick's authenticated damper commands."""
    classic, fd = Contract(), Contract(FD_DBC)
    classic_auth, fd_auth = Contract(SECURED_DBC).bus_load(500.0), Contract(FD_SECURED_DBC).bus_load()
    slow = Contract(FD_SECURED_DBC).bus_load(bitrate=500_000, data_bitrate=2_000_000)
    rows = [Row("CAN FD bus load, 500 Hz (suspension_fd.dbc, 1 Mbit/s arbitration, 2 Mbit/s data)",
                100 * fd.bus_load().fraction, "%", 100 * classic.bus_load().fraction, "% (classic, 1 Mbit/s)",
                classic.bus_load().fraction / fd.bus_load().fraction, "<= classic, <= 50 %",
                fd.bus_load().fraction <= min(classic.bus_load().fraction, 0.5),
                "worst-case stuffing; the deflections ride in the corner frames, the four commands in one frame"),
            Row("CAN FD bus load, authenticated commands at 500 Hz (64-bit MAC)", 100 * fd_auth.fraction, "%",
                100 * classic_auth.fraction, "% (classic 24-bit MAC)", classic_auth.fraction / fd_auth.fraction,
                "<= 50 %", fd_auth.fraction <= 0.5,
                f"classic at 500 Hz is over the 50 % limit (its DBC sends 250 Hz); FD at 500 kbit/s / 2 Mbit/s "
                f"would be {100 * slow.fraction:.1f} %")]
    n, repeat = (200, 2) if quick else (2000, 3)
    t_fd = _authenticated_tick(Contract(FD_SECURED_DBC), repeat, n)
    t_classic = _authenticated_tick(Contract(SECURED_DBC), repeat, n)
    rows.append(Row("authenticated commands of one tick: pack + parse, CAN FD (1 frame, 64-bit MAC)", t_fd * 1e6,
                    "us", t_classic * 1e6, "us (classic: 4 frames, 24-bit MAC)", t_classic / t_fd, "faster than classic",
                    t_fd < t_classic, "E2E Profile 4 and the MAC once for the four corners; the receiver verifies "
                                      "the MAC of the one freshness value it is sent"))
    return rows


def rerun_cost(quick: bool):
    """Per-tick cost of the controller's rerun logging on the loop thread, with and without (in process)."""
    class Inbox:
        def __init__(self):
            self.frames = []

        def recv(self, timeout=0.0):
            return self.frames.pop(0) if self.frames else None

        def send(self, msg):
            pass

    contract, cal = Contract(), load_calibration()
    bus = Inbox()
    ecu = ECU(contract, make_law("fuzzy", cal), cal, 500.0, port=BusPort(bus, contract, "ECU"))
    packer = Packer(contract)
    body = {"BodyAccel": 0.5, "BodyVelocity": 0.1, "BodyDisplacement": 0.01, "DeflectionRate": 0.05}
    log = ControllerLog(rerun_log.start(RerunOptions(save=f"{tempfile.mkdtemp()}/bench.rrd"), "bench"))
    n = 2000 if quick else 20000
    t = [0.0]

    def tick(with_log: bool):
        for name in BODY:
            frame_id, data = packer.pack(name, body)
            bus.frames.append(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        ecu.read(t[0])
        ecu.update(t[0])
        ecu.write(t[0])
        if with_log:
            log.add(t[0], t[0], ecu.voltages, ecu.failsafe_mask, 0.002, 1e-5, 2e-4)
        t[0] += 0.002

    t_without = best_of(lambda: [tick(False) for _ in range(n)], 3) / n
    t_with = best_of(lambda: [tick(True) for _ in range(n)], 3) / n
    log.close()
    return [Row("controller tick (read, update, write) with rerun logging", t_with * 1e6, "us", t_without * 1e6,
                "us without", t_with / t_without, "small against the 2 ms period", (t_with - t_without) < 200e-6,
                f"logging adds {1e6 * (t_with - t_without):.1f} us per tick (the recorder child does the rest)")]


def mdf4_cost(quick: bool, tmp: Path):
    """MDF4 files against what the bench writes otherwise: a run's time series against Parquet (the
    same run's columns), and a frame of an .mf4 CAN log against a frame of a .blf one."""
    seconds = 10 if quick else 60
    run = simulate(load_parameters(), make_road("iso8608-C", seed=1), damper="mr", voltage_v=0.76, duration_s=seconds)
    shape = (len(run.t), len(run.columns()))  # the derived signals computed once, before the timings
    t_pq, t_mf4 = float("inf"), float("inf")
    for _ in range(5):  # in turns: a neighbour's burst of load falls on both
        t_pq = min(t_pq, best_of(lambda: run.write_timeseries(tmp / "bench.parquet", "parquet"), 1))
        t_mf4 = min(t_mf4, best_of(lambda: run.write_timeseries(tmp / "bench.mf4", "mf4"), 1))
    mb = [(tmp / f"bench.{k}").stat().st_size / 1e6 for k in ("mf4", "parquet")]
    frame = can.Message(arbitration_id=0x110, data=bytes(range(8)), is_extended_id=False, is_rx=False)
    n = 20000 if quick else 100000

    def per_frame(log, frames: int) -> float:
        t = best_of(lambda: [log(frame) for _ in range(frames)], 3) / frames
        log.stop()
        return t

    t_blf, t_log = per_frame(open_can_log(tmp / "bench.blf"), n), per_frame(open_can_log(tmp / "bench.mf4"), n)
    t_stock = per_frame(can.Logger(tmp / "stock.mf4"), n // 20)  # python-can's own MF4 writer, a frame at a time
    return [Row(f"time series of a {seconds} s run ({shape[0]} rows x {shape[1]} columns): MDF4 (asammdf) vs Parquet",
                1e3 * t_mf4, "ms", 1e3 * t_pq, "ms (Parquet)", t_mf4 / t_pq, "<= 5x Parquet", t_mf4 <= 5 * t_pq,
                f"{mb[0]:.1f} MB vs {mb[1]:.1f} MB"),
            Row("CAN log, one frame: .mf4 (blocks of 512 to asammdf) vs .blf", 1e6 * t_log, "us", 1e6 * t_blf,
                "us (.blf)", t_log / t_blf, "<= 4x .blf", t_log <= 4 * t_blf,
                f"python-can's own MF4 writer: {1e6 * t_stock:.0f} us a frame")]


# 8 -----------------------------------------------------------------------------------------
def fmu(quick: bool, tmp: Path):
    """The car exported as an FMU (FMI 2.0, pythonfmu) and run by FMPy's simulate_fmu, against the
    in-process kernel on the same scenario (MR at 0.76 V, bump1): real-time factors."""
    import fmpy  # lazy: FMPy and the exporter (pythonfmu) only for this case

    from mr_hil.fmi.export import export_fmu

    duration = 1.0 if quick else 5.0
    p, road = load_parameters(), make_road("bump1", duration_s=duration)
    t_kernel = best_of(lambda: simulate(p, road, damper="mr", voltage_v=0.76, duration_s=duration), 3)
    t0 = time.perf_counter()
    path = export_fmu(tmp / "car.fmu", duration_s=duration)
    t_export = time.perf_counter() - t0
    rows = []
    for step in (1e-3, 1e-2):
        volts = {f"{c}.Voltage": 0.76 for c in COMMANDS}
        t_fmu = best_of(lambda: fmpy.simulate_fmu(str(path), stop_time=duration, output_interval=step,
                                                  start_values=volts), 1 if quick else 3)
        rtf, rtf_kernel = duration / t_fmu, duration / t_kernel
        rows.append(Row(f"car FMU in FMPy, {step * 1e3:g} ms communication step (MR, bump1 {duration:g} s, all outputs)",
                        rtf, "x real time", rtf_kernel, "x real time (kernel)", rtf_kernel / rtf, ">= 1x real time",
                        rtf >= 1, f"load and {duration / step:.0f} steps in {t_fmu:.2f} s; ratio: how many times the "
                                  f"in-process kernel is faster (FMI's per-step calls); export {t_export:.2f} s"))
    return rows


def xcp_cost(quick: bool, tmp: Path):
    """The ECU's tick (lockstep, as the controller times it) with a pyxcp master connected and DAQ of every
    measurement of its A2L running at the tick, against a run of the same ECU without XCP."""
    duration = 2 if quick else 10
    plant_args = ["--road", "bump1", "--lockstep", "--duration", duration]
    _, without = pair(tmp / "xcp0", 500, plant_args, ["--law", "pid"])
    with_xcp, daq_samples, odts = xcp_run(tmp / "xcp1", plant_args)
    a, b = without["loops"]["lockstep"]["timing"]["step"], with_xcp["loops"]["lockstep"]["timing"]["step"]
    return [Row("ECU lockstep tick with XCP DAQ of all 32 measurements (pyxcp master): compute p50", b["p50_us"], "us",
                a["p50_us"], "us without XCP", b["p50_us"] / a["p50_us"], "<= 1000 us (half the 2 ms period)",
                b["p50_us"] <= 1000,
                f"p99 {b['p99_us']:.0f} us against {a['p99_us']:.0f} us; {odts} DAQ frames per tick (a classic CAN "
                f"frame carries 7 bytes), {daq_samples} samples decoded by pyxcp")]


def xcp_run(out: Path, plant_args) -> tuple[dict, int, int]:
    """controller --xcp and a lockstep plant, a pyxcp master running DAQ through the run; the ECU's stats,
    the samples pyxcp decoded, the ODTs (frames) per sample."""
    import pya2l  # lazy: the diag extra, only for this case
    from pya2l import model  # lazy: as above
    from pyxcp.daq_stim import DaqList, DaqOnlinePolicy  # lazy: as above

    sys.path.insert(0, str(ROOT / "tests"))
    from harness import xcp_master  # lazy: tests/ is on the path for this case only (the tests' pyxcp set-up)

    class Count(DaqOnlinePolicy):
        samples = 0

        def on_daq_list(self, daq_list, timestamp0, timestamp1, payload):
            Count.samples += 1

    port = free_port()
    ctrl = start("mr_hil.cli.controller", "--bus", "virtual", "--port", port, "--once", "--out", out, "--law", "pid",
                 "--xcp", "--bus-load-limit", 75)
    while "waiting for the plant" not in (line := ctrl.stdout.readline()):
        if not line:
            raise RuntimeError("controller --xcp ended before it was ready")
    db = pya2l.import_a2l(str(out / "ecu.a2l"), in_memory=True, progress_bar=False, remove_existing=True,
                          loglevel="ERROR")
    kinds = {"ULONG": "U32", "FLOAT32_IEEE": "F32", "UBYTE": "U8"}
    daq = Count([DaqList(name="all", event_num=0, stim=False, enable_timestamps=True, priority=0, prescaler=1,
                         measurements=[(m.name, m.ecu_address.address, 0, kinds[m.datatype])
                                       for m in db.query(model.Measurement)])], logger=logging.getLogger("bench"))
    daq.pid_off = False  # pyxcp 0.29 leaves it unset when given a logger
    with xcp_master(port, policy=daq) as x:  # leaving it closes the transport only: the ECU has gone (--once)
        x.connect()
        daq.setup()
        daq.start()
        plant = start("mr_hil.cli.plant_emulator", "--bus", "virtual", "--port", port, "--out", out, "--quiet",
                      "--bus-load-limit", 75, *plant_args)
        plant.communicate(timeout=600)
        ctrl.communicate(timeout=120)
    odts = len(daq.daq_lists[0].measurements_opt)
    return json.loads((out / "controller_stats.json").read_text()), Count.samples, odts


CASES = [("fuzzy", fuzzy), ("integrator", integrator), ("offline", offline_loop), ("startup", startup),
         ("aot", aot_startup), ("long-run", long_run), ("sweep", sweep_command),
         ("codec", codec), ("rerun", rerun_cost), ("controller-1khz", controller_1khz), ("lockstep", lockstep),
         ("mdf4", mdf4_cost), ("fmu", fmu), ("xcp", xcp_cost), ("canfd", canfd)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="seconds, not minutes: a smoke test")
    ap.add_argument("--only", nargs="*", choices=[n for n, _ in CASES], help="run only these cases")
    ap.add_argument("--out", default=str(ROOT / "bench-results.json"), help="JSON output (default: repo root)")
    args = ap.parse_args(argv)
    rows, started = [], time.perf_counter()
    cases = [(name, fn) for name, fn in CASES if not args.only or name in args.only]
    progress = Progress(len(cases), "cases", every_s=0.0)
    with tempfile.TemporaryDirectory() as tmp:
        for name, fn in cases:
            progress.message(f"{name} ...")
            with_tmp = (controller_1khz, lockstep, startup, aot_startup, mdf4_cost, fmu, xcp_cost, long_run, sweep_command)
            params = (args.quick, Path(tmp)) if fn in with_tmp else (args.quick,)
            rows += fn(*params)
            progress.advance(1, f"{name} done")
        progress.finish()
    width = max(len(r.name) for r in rows)
    print(f"{'benchmark':<{width}}  {'value':>10} {'unit':<12} {'baseline':>10} {'unit':<22} {'ratio':>8}  target / met")
    for r in rows:
        print(f"{r.name:<{width}}  {fmt(r.value):>10} {r.unit:<12} {fmt(r.baseline):>10} "
              f"{r.baseline_unit:<22} {fmt(r.ratio):>8}  {r.target} {'yes' if r.met else 'NO'}"
              + (f"  ({r.note})" if r.note else ""))
    result = {"quick": args.quick, "python": sys.version.split()[0], "cpus": os.cpu_count(),
              "seconds": time.perf_counter() - started, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
              "rows": [asdict(r) for r in rows]}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out} in {result['seconds']:.0f} s; {sum(not r.met for r in rows)} target(s) not met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
