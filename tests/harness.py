"""Starting the real processes in tests: readiness by line, never by sleep; nothing left behind.

A `Bench` (the `bench` fixture) hands out a free port of the host-local bus, starts
`controller` and `plant-emulator` in their own process groups, collects their output in a
thread (so a test can wait for a line and still read everything at the end), and kills every
process it started, children included, when the test ends, however it ends.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

from mr_hil.canbus.bus import free_port
from mr_hil.dbc.contract import Contract

ENV = dict(os.environ, CI="true", PYTHONUNBUFFERED="1")  # CI=true: rerun sends no analytics
START_S = 180.0  # a cold start on a loaded machine (imports, kernels from the cache) can take long


class FakeBus:
    """A bus without a wire: recv() hands out the frames put in `inbox`, send() keeps them in `sent`
    (for the nodes' logic with no clock and no socket)."""

    def __init__(self):
        self.inbox, self.sent = [], []

    def recv(self, timeout=0.0):
        return self.inbox.pop(0) if self.inbox else None

    def send(self, msg):
        self.sent.append(msg)


class Proc:
    """One child process: its output lines as they come, wait_for(text), finish()."""

    def __init__(self, args: list[str], env=None, cwd=None):
        self.args = args
        self.popen = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                      env=env or ENV, cwd=cwd, start_new_session=True)
        self.lines: list[str] = []
        self._changed = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            with self._changed:
                self.lines.append(line)
                self._changed.notify_all()
        with self._changed:
            self._changed.notify_all()

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait_for(self, text: str, timeout: float = START_S) -> str:
        """The first output line containing `text` (a readiness line); fails if the process ends first."""
        end = time.monotonic() + timeout
        seen = 0
        with self._changed:
            while True:
                for line in self.lines[seen:]:
                    if text in line:
                        return line
                seen = len(self.lines)
                if not self._reader.is_alive():
                    raise AssertionError(f"{self.args[2]} ended without a line containing {text!r}:\n{self.output}")
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no line containing {text!r} from {self.args[2]} in {timeout:g} s:\n"
                                         f"{self.output}")
                self._changed.wait(min(left, 1.0))

    def finish(self, timeout: float = START_S) -> tuple[int, str]:
        """Wait for the exit; (exit status, all output)."""
        try:
            code = self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"{self.args[2]} did not exit within {timeout:g} s:\n{self.output}") from None
        self._reader.join(10)
        return code, self.output

    def signal(self, sig: int) -> None:
        if self.popen.poll() is None:
            os.kill(self.popen.pid, sig)

    def kill(self) -> None:
        """SIGKILL to the whole process group (children too)."""
        try:
            os.killpg(self.popen.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        try:
            self.popen.wait(10)
        except subprocess.TimeoutExpired:  # pragma: no cover
            pass


class Bench:
    """The processes of one test on their own free port."""

    def __init__(self, out: Path):
        self.out = Path(out)
        self.port = free_port()
        self.procs: list[Proc] = []

    def start(self, module: str, *args, env=None) -> Proc:
        proc = Proc([sys.executable, "-m", module, *map(str, args)], env=env)
        self.procs.append(proc)
        return proc

    def controller(self, *args, out=None, law="fuzzy") -> Proc:
        return self.start("mr_hil.cli.controller", "--bus", "virtual", "--port", self.port, "--law", law,
                          "--out", out or self.out, *args)

    def plant(self, *args, out=None, road="bump1") -> Proc:
        return self.start("mr_hil.cli.plant_emulator", "--road", road, "--bus", "virtual", "--port", self.port,
                          "--out", out or self.out, *args)

    def run(self, *plant_args, controller_args=(), out=None, plant_codes=(0,), controller_codes=(0,)):
        """A controller (--once) and a plant run to the end; both exit statuses checked; the outputs."""
        out = Path(out or self.out)
        ctrl = self.controller("--once", *controller_args, out=out)
        plant = self.plant(*plant_args, out=out)
        p_code, p_out = plant.finish()
        c_code, c_out = ctrl.finish()
        assert p_code in plant_codes, p_out
        assert c_code in controller_codes, c_out
        return json.loads((out / "summary.json").read_text()), json.loads((out / "controller_stats.json").read_text())

    def kill_all(self) -> None:
        for proc in self.procs:
            proc.kill()


def xcp_master(port: int, ids=(0x7F0, 0x7F1), policy=None, timeout_s: float = 5.0):
    """A pyxcp master on the host-local bus (python-can udp_multicast, hop limit 0) for the ECU's
    XCP slave on `ids` (master -> slave, slave -> master); pyxcp's own configuration classes."""
    from pyxcp.config import General, Transport  # lazy: pyxcp is the diag extra
    from pyxcp.master import Master  # lazy: as above
    from traitlets.config import Config  # lazy: as above

    c = Config()
    c.General.disable_error_handling = True  # an ERR packet raises XcpResponseError (no retry strategies)
    c.Transport.layer = "CAN"
    c.Transport.timeout = timeout_s
    c.Transport.Can.interface = "udp_multicast"
    c.Transport.Can.channel = "239.74.163.2"
    c.Transport.Can.can_id_master, c.Transport.Can.can_id_slave = ids
    c.Transport.Can.Udp_Multicast.port = port
    c.Transport.Can.Udp_Multicast.hop_limit = 0

    class Settings:
        general = General(config=c)
        transport = Transport(config=c)

    return Master("can", config=Settings, policy=policy)


class Listener:
    """A third node on the bus: records every frame with its arrival time."""

    def __init__(self, port):
        self.bus = can.Bus(interface="udp_multicast", channel="239.74.163.2", port=port, hop_limit=0, fd=False)
        self.frames = []

    def poll(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.bus.recv(timeout=0.01)
            if m is not None:
                self.frames.append((time.monotonic(), m.arbitration_id, bytes(m.data)))

    def poll_until_sim_time(self, seconds, timeout=180):
        """Record until the plant announces RunState running at SimTime >= seconds."""
        status = Contract()["PlantStatus"]
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.bus.recv(timeout=0.01)
            if m is None:
                continue
            self.frames.append((time.monotonic(), m.arbitration_id, bytes(m.data)))
            if m.arbitration_id == status.frame_id:
                v = status.decode_unchecked(bytes(m.data))
                if v["RunState"] == 1 and v["SimTime"] >= seconds:
                    return
        raise AssertionError(f"the plant never announced running at {seconds} s")

    def close(self):
        self.bus.shutdown()
