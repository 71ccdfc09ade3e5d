"""`make soak` (python -m bench.soak): a long real-time run of plant and ECU, as a user runs them,
with both rerun recordings and both CAN logs, watched from outside.

Not a test: it takes `--minutes` (default 30) of wall clock. Every `--sample` seconds it records
each process's memory (RSS, and its child's apart: the rerun recorder), the files' sizes; at the end
the plant's timing minute by minute (summary.json's loop.by_minute), the stale episodes and the
verdicts, with the time the hypervisor took from the machine's CPUs (steal) and the load average
beside them: on a virtual machine a late step that no priority prevents is stolen time. Writes DIR/soak.json and prints the table the guide shows (docs/guide/benchmarks.md).
Exit 0 when both runs are clean with no stale episode, else 1.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil

from mr_hil.canbus.bus import free_port
from mr_hil.node.life import steal_ms

BIN = Path(sys.executable).parent
ENV = dict(os.environ, CI="true", PYTHONUNBUFFERED="1")  # CI: rerun sends no usage data


def commands(out: Path, minutes: float, port: int, rt: list[str]) -> dict[str, list[str]]:
    bus = ["--bus", "virtual", "--port", str(port)]
    return {
        "controller": [str(BIN / "controller"), *bus, "--law", "fuzzy", "--once", "--out", str(out),
                       "--can-log", str(out / "controller.blf"), "--save", str(out / "controller.rrd"), *rt],
        "plant": [str(BIN / "plant-emulator"), "--road", "iso8608-C", "--speed", "50", "--seed", "1",
                  "--duration", f"{60 * minutes:g}", *bus, "--out", str(out), "--timeseries", "parquet",
                  "--can-log", str(out / "plant.blf"), "--save", str(out / "plant.rrd"), "--wait", "120", *rt],
    }


def rss_mb(proc: psutil.Process) -> tuple[float, float]:
    """The process's resident memory and its children's (the rerun recorder), in MB; 0 once gone."""
    try:
        children = proc.children(recursive=True)
    except psutil.Error:
        return 0.0, 0.0
    own, theirs = 0, 0
    for p in [proc, *children]:
        try:
            rss = p.memory_info().rss
        except psutil.Error:
            continue
        if p is proc:
            own = rss
        else:
            theirs += rss
    return own / 1e6, theirs / 1e6


def sizes_mb(out: Path) -> dict:
    return {f.name: round(f.stat().st_size / 1e6, 3) for f in sorted(out.glob("*")) if f.suffix in (".rrd", ".blf")}


def sample(procs: dict, out: Path, started: float, steal0: float) -> dict:
    return {"t_s": round(time.monotonic() - started, 1),
            **{f"{name}_{part}_mb": round(mb, 1) for name, p in procs.items()
               for part, mb in zip(("rss", "recorder"), rss_mb(psutil.Process(p.pid)))},
            "files_mb": sizes_mb(out), "steal_ms": round((steal_ms() or 0.0) - steal0, 1), "load1": os.getloadavg()[0]}


def watch(procs: dict, out: Path, every_s: float) -> list[dict]:
    started, samples, said, steal0 = time.monotonic(), [], -1, steal_ms() or 0.0
    while procs["plant"].poll() is None:
        samples.append(sample(procs, out, started, steal0))
        minute = int(samples[-1]["t_s"] // 60)
        if minute != said:
            said = minute
            s = samples[-1]
            print(f"  {s['t_s']:7.0f} s: plant {s['plant_rss_mb']:.0f} + recorder {s['plant_recorder_mb']:.0f} MB, "
                  f"ECU {s['controller_rss_mb']:.0f} + recorder {s['controller_recorder_mb']:.0f} MB, "
                  f"files {sum(s['files_mb'].values()):.1f} MB, steal {s['steal_ms']:.0f} ms, load {s['load1']:.2f}",
                  flush=True)
        time.sleep(every_s)  # sampling from outside the loops: the period is ours, not the run's
    return samples


def report(out: Path, samples: list[dict]) -> tuple[dict, bool]:
    plant = json.loads((out / "summary.json").read_text())
    ecu = json.loads((out / "controller_stats.json").read_text())
    minutes = plant["loop"].get("by_minute", [])
    result = {"plant_verdict": plant["verdict"]["line"], "controller_verdict": ecu["verdict"]["line"],
              "stale_episodes": ecu["stale_episodes"], "samples": samples, "by_minute": minutes,
              "final_files_mb": sizes_mb(out)}
    ok = plant["verdict"]["clean"] and ecu["verdict"]["clean"] and not any(ecu["stale_episodes"].values())
    print("\n| minute | plant RSS MB (+ its recorder) | ECU RSS MB (+ its recorder) | recordings + logs MB | late steps | step lateness p99 / max us "
          "| fail-safe steps | steal ms | load |")
    print("|---|---|---|---|---|---|---|---|---|")
    steal_before = 0.0
    for m in minutes:
        at = [s for s in samples if s["t_s"] <= 60 * (m["minute"] + 1)] or samples[:1]
        s = at[-1]
        lat = m["step_lateness_us"]
        print(f"| {m['minute']} | {s['plant_rss_mb']:.0f} (+ {s['plant_recorder_mb']:.0f}) | "
              f"{s['controller_rss_mb']:.0f} (+ {s['controller_recorder_mb']:.0f}) | "
              f"{sum(s['files_mb'].values()):.1f} | {m['late_steps']} | {lat['p99']:.0f} / {lat['max']:.0f} | "
              f"{m.get('failsafe_steps', 0)} | {s['steal_ms'] - steal_before:.0f} | {s['load1']:.2f} |")
        steal_before = s["steal_ms"]
    print(f"\nplant: {result['plant_verdict']}\ncontroller: {result['controller_verdict']}")
    print(f"stale episodes {result['stale_episodes']}; files at the end {result['final_files_mb']} MB")
    return result, ok


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="length of the run (default 30)")
    ap.add_argument("--out", type=Path, default=Path("results/soak"), help="where the run's files go")
    ap.add_argument("--sample", type=float, default=10.0, metavar="S", help="seconds between samples (default 10)")
    ap.add_argument("--no-rt", action="store_true", help="without SCHED_FIFO (--rt-priority 10 by default)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    cmds = commands(args.out, args.minutes, free_port(), [] if args.no_rt else ["--rt-priority", "10"])
    print(f"soak: {args.minutes:g} min of iso8608-C at 50 km/h, fuzzy ECU, recordings and CAN logs -> {args.out}")
    procs = {}
    try:
        with (args.out / "controller.log").open("w") as c_log, (args.out / "plant.log").open("w") as p_log:
            procs["controller"] = subprocess.Popen(cmds["controller"], stdout=c_log, stderr=subprocess.STDOUT, env=ENV)
            procs["plant"] = subprocess.Popen(cmds["plant"], stdout=p_log, stderr=subprocess.STDOUT, env=ENV)
            samples = watch(procs, args.out, args.sample)
            procs["controller"].wait(timeout=120)
    except KeyboardInterrupt:
        print("soak: interrupted; the processes write their files", file=sys.stderr)
        for p in procs.values():
            p.send_signal(signal.SIGINT)
        for p in procs.values():
            p.wait(timeout=60)
        return 130
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    result, ok = report(args.out, samples)
    (args.out / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
