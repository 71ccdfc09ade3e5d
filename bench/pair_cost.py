"""CPU time and wake-ups a lockstep tick costs each process of a plant/ECU pair, from the kernel's
accounting of each child (os.wait4's rusage): the difference of a 1 s and a 10 s run of bump1, fuzzy
at 500 Hz, over the extra ticks. What other work on the machine takes is not counted, so it is a
steadier figure on a shared machine than a real-time factor (docs/guide/transport.md).

Lockstep's waits poll before they block (node.loop.Follow), and what a process spends polling while
its peer works is CPU time too: with `--no-poll` both processes block at once, and the figures are
the work alone (and the wake-ups it then costs).

    python -m bench.pair_cost --bus virtual
    python -m bench.pair_cost --bus virtual --no-poll
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from mr_hil.canbus.bus import free_port

ROOT = Path(__file__).resolve().parent.parent


# A process of the pair with Follow's poll off (FOLLOW_SPIN_S 0), then the module as `python -m` runs it.
NO_POLL = ("import runpy, sys; import mr_hil.node.loop as loop; loop.FOLLOW_SPIN_S = 0.0; "
           "module = sys.argv[1]; sys.argv = sys.argv[1:]; runpy.run_module(module, run_name='__main__', alter_sys=True)")


def run(bus: str, duration: float, poll: bool = True) -> tuple:
    """(plant rusage, ECU rusage, ticks, real-time factor) of one lockstep pair."""
    port, out = str(free_port()), tempfile.mkdtemp()
    env = dict(os.environ, CI="true")
    common = ["--bus", bus, "--port", port, "--quiet", "--out", out]
    python = [sys.executable, "-m"] if poll else [sys.executable, "-c", NO_POLL]
    ecu = subprocess.Popen([*python, "mr_hil.cli.controller", *common, "--law", "fuzzy", "--once"],
                           env=env, cwd=ROOT, stdout=subprocess.DEVNULL)
    plant = subprocess.Popen([*python, "mr_hil.cli.plant_emulator", *common, "--road", "bump1",
                              "--lockstep", "--duration", str(duration), "--timeseries", "none"],
                             env=env, cwd=ROOT, stdout=subprocess.DEVNULL)
    _, _, r_plant = os.wait4(plant.pid, 0)
    _, _, r_ecu = os.wait4(ecu.pid, 0)
    loop = json.loads((Path(out) / "summary.json").read_text())["loop"]
    return r_plant, r_ecu, loop["ticks"], loop["realtime_factor"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.pair_cost", description=__doc__.split("\n\n")[0])
    ap.add_argument("--bus", default="virtual", help="virtual (default) or unix")
    ap.add_argument("--no-poll", action="store_true", help="both processes block at once (the work alone)")
    args = ap.parse_args(argv)
    short, long_ = run(args.bus, 1.0, not args.no_poll), run(args.bus, 10.0, not args.no_poll)
    n = long_[2] - short[2]
    for who, i in (("plant", 0), ("ECU", 1)):
        a, b = short[i], long_[i]
        cpu = (b.ru_utime + b.ru_stime - a.ru_utime - a.ru_stime) / n * 1e6
        print(f"{args.bus} {who:5s}: CPU {cpu:6.1f} us a tick, wake-ups {(b.ru_nvcsw - a.ru_nvcsw) / n:4.1f} a tick, "
              f"preempted or yielded {(b.ru_nivcsw - a.ru_nivcsw) / n:4.2f} a tick")
    print(f"{args.bus} real-time factor of the 10 s run: {long_[3]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
