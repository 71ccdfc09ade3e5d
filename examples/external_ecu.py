"""Your own ECU on the bench's bus: on-off skyhook with python-can, cantools and the DBC only.

Nothing from this project is imported; counters and CRC are done as docs/contract.md says
(AUTOSAR E2E Profile 1). Start the plant in lockstep on a port of your own, then this:
    plant-emulator --road bump1 --bus virtual --port 47001 --lockstep
    python examples/external_ecu.py --port 47001
"""
import argparse
from pathlib import Path

import can
import cantools

CORNERS = ("FL", "FR", "RL", "RR")
V_HIGH, V_LOW, V_FAILSAFE = 2.5, 0.0, 0.76  # the dampers take 0..2.5 V; 0.76 V is passive-equal


def crc8_p01(data_id: int, data: bytes) -> int:
    """E2E Profile 1 CRC: poly 0x1D, start 0x00, no final XOR, over DataId low, high, bytes 1.."""
    crc = 0
    for byte in (data_id & 0xFF, data_id >> 8, *data):
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, default=43113, help="UDP port of the plant's virtual bus")
    ap.add_argument("--channel", default="239.74.163.2", help="its IPv4 multicast group")
    ap.add_argument("--dbc", default=Path(__file__).resolve().parents[1] / "mr_hil" / "dbc" / "suspension.dbc")
    ap.add_argument("--wait", type=float, default=60.0, help="give up after this many seconds without a frame")
    args = ap.parse_args()
    db = cantools.database.load_file(str(args.dbc))
    data_id = {m.frame_id: int(m.dbc.attributes["DataId"].value) for m in db.messages}
    sensor_ids = {db.get_message_by_name(f"BodySensor_{c}").frame_id: c for c in CORNERS}
    status_id = db.get_message_by_name("PlantStatus").frame_id
    commands = [db.get_message_by_name(f"DamperCmd_{c}") for c in CORNERS]
    sent, last_rx, sensors, answered, ran, lockstep = [0] * 4, {}, {}, 0, False, False
    # hop_limit=0: the frames never leave this host (python-can's own default would be 1)
    with can.Bus(interface="udp_multicast", channel=args.channel, port=args.port, hop_limit=0, fd=False) as bus:
        while True:
            msg = bus.recv(timeout=args.wait)
            if msg is None:
                print(f"no plant on port {args.port} for {args.wait:g} s")
                return 1
            fid, data = msg.arbitration_id, bytes(msg.data)
            if fid not in sensor_ids and fid != status_id:
                continue  # our own commands (the bus echoes them) and whatever else is on the bus
            counter = data[1] & 0x0F
            if data[0] != crc8_p01(data_id[fid], data[1:]) or counter > 14 or last_rx.get(fid) == counter:
                continue  # rejected whole: bad CRC, invalid or repeated alive counter
            last_rx[fid] = counter
            values = db.decode_message(fid, data, decode_choices=False)
            if fid == status_id:
                lockstep, ran = bool(values["Lockstep"]), ran or values["RunState"] == 1
                if ran and values["RunState"] >= 2:  # finished or fault
                    print(f"plant finished; {answered} ticks answered")
                    return 0
                if not lockstep:
                    continue
            else:
                sensors[sensor_ids[fid]] = (values, counter)
                if lockstep or sensor_ids[fid] != "RR":
                    continue  # lockstep: answer the tick marker; real time: each round of sensors
            for i, (c, cmd) in enumerate(zip(CORNERS, commands)):
                meas, echo = sensors.get(c, (None, 0))
                volts = V_FAILSAFE if meas is None else \
                    V_HIGH if meas["BodyVelocity"] * meas["DeflectionRate"] > 0 else V_LOW
                frame = bytearray(cmd.encode({"Crc": 0, "AliveCounter": sent[i], "Voltage": volts,
                                              "SensorCounterEcho": echo, "FailSafe": int(meas is None)}))
                frame[0] = crc8_p01(data_id[cmd.frame_id], frame[1:])
                bus.send(can.Message(arbitration_id=cmd.frame_id, data=frame, is_extended_id=False))
                sent[i] = (sent[i] + 1) % 15  # E2E Profile 1 counter: 0..14
            answered += 1


if __name__ == "__main__":
    raise SystemExit(main())
