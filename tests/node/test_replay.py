"""Process replay, as openpilot's: a recorded lockstep run fed through the ECU, with no clock and
no bus, and the damper commands compared byte for byte with committed references.

The recording (tests/node/replay/bump1-lockstep.blf) holds the frames the plant sent in a 2 s
lockstep run of bump1 (recorded before the unilateral tyre became the default: a plant with the
paper's linear tyre; the ECU's replay reads only the frames, whichever plant sent them); each law's expected commands are in tests/node/replay/<law>.commands (one
line per tick: the four DamperCmd payloads in hex). A change of any law's numbers, of the
codec, of the fail-safe policy or of the ECU's tick handling shows here as the first tick
that differs. `pytest tests/node/test_replay.py --regen-replay` records a new run and rewrites the
references on purpose.
"""

from pathlib import Path

import can
import pytest
from harness import FakeBus

from mr_hil.canbus.port import BusPort
from mr_hil.controller.config import load_calibration
from mr_hil.controller.laws import LAWS, make_law
from mr_hil.controller.runtime import ECU
from mr_hil.dbc import COMMANDS
from mr_hil.dbc.contract import Contract

HERE = Path(__file__).parent / "replay"
RECORDING = HERE / "bump1-lockstep.blf"
CONTRACT = Contract()
CAL = load_calibration()


def is_marker(msg) -> bool:
    status = CONTRACT["PlantStatus"]
    return msg.arbitration_id == status.frame_id and status.decode_unchecked(bytes(msg.data))["Lockstep"] == 1


def replay(law_name: str, frames) -> list[str]:
    """The ECU over the recording, tick by tick: one line of four command payloads per marker."""
    bus = FakeBus()  # recorded frames delivered on demand; what the ECU sends kept
    ecu = ECU(CONTRACT, make_law(law_name, CAL), CAL, 500.0, port=BusPort(bus, CONTRACT, "ECU"))
    command_ids = {CONTRACT[n].frame_id for n in COMMANDS}
    lines = []
    for msg in frames:
        bus.inbox.append(msg)
        if is_marker(msg):
            now = msg.timestamp
            ecu.read(now)
            ecu.update(now)
            ecu.write(now)
            lines.append(" ".join(bytes(m.data).hex() for m in bus.sent if m.arbitration_id in command_ids))
            bus.sent.clear()
    return lines


def recorded_frames():
    """The plant's frames of the recording (what the ECU received), in order."""
    return [m for m in can.LogReader(str(RECORDING)) if not m.is_rx]


def record(tmp_path) -> None:
    """A new recording: a real lockstep run of the plant against the fuzzy ECU, 2 s of bump1."""
    from harness import Bench

    bench = Bench(tmp_path)
    try:
        bench.run("--lockstep", "--duration", 2, "--quiet", "--can-log", tmp_path / "plant.blf")
    finally:
        bench.kill_all()
    with can.Logger(str(RECORDING)) as out:
        for msg in can.LogReader(str(tmp_path / "plant.blf")):
            if not msg.is_rx:  # what the plant sent
                out(msg)


@pytest.fixture(scope="module")
def frames(request, tmp_path_factory):
    if request.config.getoption("--regen-replay"):
        HERE.mkdir(exist_ok=True)
        record(tmp_path_factory.mktemp("replay"))
        frames = recorded_frames()
        for law in LAWS:
            (HERE / f"{law}.commands").write_text("\n".join(replay(law, frames)) + "\n", encoding="utf-8")
    return recorded_frames()


@pytest.mark.parametrize("law", list(LAWS))
def test_the_ecu_replays_a_recorded_lockstep_run_byte_for_byte(frames, law):
    expected = (HERE / f"{law}.commands").read_text(encoding="utf-8").splitlines()
    got = replay(law, frames)
    assert len(got) == len(expected) >= 1000
    for tick, (a, b) in enumerate(zip(got, expected)):
        assert a == b, f"{law}: tick {tick} differs: {a} (now) vs {b} (reference)"


def test_the_replay_is_not_vacuous(frames):
    """The laws answer the same recording differently, and the bump moves their commands."""
    outputs = {law: replay(law, frames) for law in ("pid", "fuzzy", "skyhook-onoff")}
    assert len({tuple(v) for v in outputs.values()}) == 3
    assert len(set(outputs["pid"])) > 100
