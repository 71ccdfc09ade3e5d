"""The slave's A2L file (ASAM MCD-2 MC, ASAP2 1.71): its memory, its XCP on CAN interface.

Every characteristic is a VALUE (one number) with its unit (a COMPU_METHOD per unit, or a verbal
table for an enumeration), its limits (LowerLimit, UpperLimit: the slave refuses writes outside
them) and the FUNCTION it belongs to (a control law); every measurement has its data type, unit,
limits, ECU_ADDRESS and a GROUP. IF_DATA XCP describes the protocol layer, the DAQ processor and
event channel, and the CAN ids; the A2ML that declares it is a subset of ASAM's XCP A2ML.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .memory import CALIBRATION_BASE, MEASUREMENT_BASE
from .slave import Slave

A2ML = """\
    /begin A2ML
        struct Protocol_Layer {
            uint; uint; uint; uint; uint; uint; uint; uint;
            uchar; uint;
            enum { "BYTE_ORDER_MSB_LAST" = 0, "BYTE_ORDER_MSB_FIRST" = 1 };
            enum { "ADDRESS_GRANULARITY_BYTE" = 1, "ADDRESS_GRANULARITY_WORD" = 2, "ADDRESS_GRANULARITY_DWORD" = 4 };
            taggedstruct {
                ("OPTIONAL_CMD" enum { "GET_COMM_MODE_INFO" = 0xFB, "GET_ID" = 0xFA, "SHORT_UPLOAD" = 0xF4,
                    "SET_CAL_PAGE" = 0xEB, "GET_CAL_PAGE" = 0xEA, "CLEAR_DAQ_LIST" = 0xE3, "GET_DAQ_CLOCK" = 0xDC,
                    "GET_DAQ_PROCESSOR_INFO" = 0xDA, "GET_DAQ_RESOLUTION_INFO" = 0xD9, "GET_DAQ_EVENT_INFO" = 0xD7,
                    "FREE_DAQ" = 0xD6, "ALLOC_DAQ" = 0xD5, "ALLOC_ODT" = 0xD4, "ALLOC_ODT_ENTRY" = 0xD3 })*;
                "COMMUNICATION_MODE_SUPPORTED" taggedunion { "BLOCK" taggedstruct { "SLAVE"; }; };
            };
        };
        struct Daq {
            enum { "STATIC" = 0, "DYNAMIC" = 1 };
            uint; uint; uchar;
            enum { "OPTIMISATION_TYPE_DEFAULT" = 0 };
            enum { "ADDRESS_EXTENSION_FREE" = 0, "ADDRESS_EXTENSION_ODT" = 1, "ADDRESS_EXTENSION_DAQ" = 3 };
            enum { "IDENTIFICATION_FIELD_TYPE_ABSOLUTE" = 0 };
            enum { "GRANULARITY_ODT_ENTRY_SIZE_DAQ_BYTE" = 1 };
            uchar;
            enum { "NO_OVERLOAD_INDICATION" = 0 };
            taggedstruct {
                "PRESCALER_SUPPORTED";
                block "TIMESTAMP_SUPPORTED" struct {
                    uint;
                    enum { "NO_TIME_STAMP" = 0, "SIZE_BYTE" = 1, "SIZE_WORD" = 2, "SIZE_DWORD" = 4 };
                    enum { "UNIT_1NS" = 0, "UNIT_10NS" = 1, "UNIT_100NS" = 2, "UNIT_1US" = 3, "UNIT_10US" = 4,
                           "UNIT_100US" = 5, "UNIT_1MS" = 6, "UNIT_10MS" = 7, "UNIT_100MS" = 8, "UNIT_1S" = 9 };
                    taggedstruct { "TIMESTAMP_FIXED"; };
                };
                (block "EVENT" struct {
                    char[101]; char[9]; uint;
                    enum { "DAQ" = 1, "STIM" = 2, "DAQ_STIM" = 3 };
                    uchar; uchar; uchar; uchar;
                })*;
            };
        };
        struct CAN_Parameters {
            uint;
            taggedstruct { "CAN_ID_MASTER" ulong; "CAN_ID_SLAVE" ulong; "BAUDRATE" ulong; };
        };
        block "IF_DATA" taggedunion if_data {
            "XCP" struct {
                taggedstruct {
                    block "PROTOCOL_LAYER" struct Protocol_Layer;
                    block "DAQ" struct Daq;
                    block "XCP_ON_CAN" struct CAN_Parameters;
                };
            };
        };
    /end A2ML
"""


@dataclass(frozen=True)
class CanIds:
    """XCP on CAN identifiers: master -> slave (CMD), slave -> master (RES, ERR, DAQ)."""

    master: int
    slave: int


def _text(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _ident(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", s)


def _compu_methods(variables) -> tuple[list[str], dict[str, str]]:
    """One COMPU_METHOD per unit (IDENTICAL) and per enumeration (TAB_VERB); which each variable uses."""
    lines, used, names = [], {}, {}
    for v in variables:
        if v.choices:
            key = "VT_" + _ident(v.name)
            pairs = " ".join(f"{i} {_text(c)}" for i, c in enumerate(v.choices))
            lines += [f"    /begin COMPU_METHOD CM_{_ident(v.name)} {_text('choices of ' + v.name)} TAB_VERB \"%.0\" \"\""
                      f" COMPU_TAB_REF {key} /end COMPU_METHOD",
                      f"    /begin COMPU_VTAB {key} \"\" TAB_VERB {len(v.choices)} {pairs} /end COMPU_VTAB"]
            names[v.name] = f"CM_{_ident(v.name)}"
            continue
        unit = v.unit or "-"
        if unit not in used:
            used[unit] = f"CM_{len(used)}_{_ident(unit)}"
            lines.append(f"    /begin COMPU_METHOD {used[unit]} {_text('unit ' + unit)} IDENTICAL \"%.6\" "
                         f"{_text(v.unit)} /end COMPU_METHOD")
        names[v.name] = used[unit]
    return lines, names


def _if_data(slave: Slave, ids: CanIds, bitrate: int) -> list[str]:
    events = [f"        /begin EVENT {_text(n)} {_text(n[:8])} {i} DAQ 0xFF {c} 5 0 /end EVENT"
              for i, (n, c) in enumerate(slave.event_channels)]
    optional = " ".join(f"OPTIONAL_CMD {c}" for c in (
        "GET_COMM_MODE_INFO", "GET_ID", "SHORT_UPLOAD", "SET_CAL_PAGE", "GET_CAL_PAGE", "CLEAR_DAQ_LIST",
        "GET_DAQ_CLOCK", "GET_DAQ_PROCESSOR_INFO", "GET_DAQ_RESOLUTION_INFO", "GET_DAQ_EVENT_INFO", "FREE_DAQ",
        "ALLOC_DAQ", "ALLOC_ODT", "ALLOC_ODT_ENTRY"))
    return [
        "    /begin IF_DATA XCP",
        f"      /begin PROTOCOL_LAYER 0x0100 2000 2000 2000 2000 2000 2000 2000 {slave.max_cto} {slave.max_dto}"
        f" BYTE_ORDER_MSB_LAST ADDRESS_GRANULARITY_BYTE {optional}",
        "        COMMUNICATION_MODE_SUPPORTED BLOCK SLAVE",
        "      /end PROTOCOL_LAYER",
        f"      /begin DAQ DYNAMIC {16} {len(slave.event_channels)} 0 OPTIMISATION_TYPE_DEFAULT ADDRESS_EXTENSION_FREE"
        f" IDENTIFICATION_FIELD_TYPE_ABSOLUTE GRANULARITY_ODT_ENTRY_SIZE_DAQ_BYTE {slave.max_dto - 1}"
        " NO_OVERLOAD_INDICATION PRESCALER_SUPPORTED",
        "        /begin TIMESTAMP_SUPPORTED 1 SIZE_DWORD UNIT_1US TIMESTAMP_FIXED /end TIMESTAMP_SUPPORTED",
        *events,
        "      /end DAQ",
        f"      /begin XCP_ON_CAN 0x0100 CAN_ID_MASTER 0x{ids.master:X} CAN_ID_SLAVE 0x{ids.slave:X} "
        f"BAUDRATE {bitrate} /end XCP_ON_CAN",
        "    /end IF_DATA",
    ]


def _characteristic(v, cm: str) -> list[str]:
    layout = f"RL_{v.datatype}"
    return [f"    /begin CHARACTERISTIC {v.name} {_text(v.description)} VALUE 0x{v.address:X} {layout} 0 {cm}"
            f" {v.lower!r} {v.upper!r}",
            f"      PHYS_UNIT {_text(v.unit)}" if v.unit else "      FORMAT \"%.0\"",
            "    /end CHARACTERISTIC"]


def _measurement(v, cm: str) -> list[str]:
    return [f"    /begin MEASUREMENT {v.name} {_text(v.description)} {v.datatype} {cm} 0 0 {v.lower!r} {v.upper!r}",
            f"      ECU_ADDRESS 0x{v.address:X}",
            *([f"      PHYS_UNIT {_text(v.unit)}"] if v.unit else []),
            "    /end MEASUREMENT"]


def _groups(variables, kind: str) -> list[str]:
    groups: dict[str, list[str]] = {}
    for v in variables:
        if v.group:
            groups.setdefault(v.group, []).append(v.name)
    out = []
    for group, names in groups.items():
        block = "FUNCTION" if kind == "DEF_CHARACTERISTIC" else "GROUP"
        what = f"law {group}" if block == "FUNCTION" else group
        out += [f"    /begin {block} {_ident(group)} {_text(what)}",
                f"      /begin {'DEF_CHARACTERISTIC' if block == 'FUNCTION' else 'REF_MEASUREMENT'} {' '.join(names)}",
                f"      /end {'DEF_CHARACTERISTIC' if block == 'FUNCTION' else 'REF_MEASUREMENT'}",
                f"    /end {block}"]
    return out


def a2l_text(slave: Slave, ids: CanIds, *, project: str, module: str, version: str, bitrate: int) -> str:
    """The whole A2L file for this slave."""
    mem = slave.memory
    cms, cm_of = _compu_methods(mem.characteristics + mem.measurements)
    layouts = sorted({v.datatype for v in mem.characteristics})
    lines = [
        "ASAP2_VERSION 1 71",
        f"/begin PROJECT {_ident(project)} {_text(project)}",
        f"  /begin HEADER {_text(project + ' ECU')} VERSION {_text(version)} /end HEADER",
        f"  /begin MODULE {_ident(module)} {_text(module)}",
        A2ML.rstrip("\n"),
        "    /begin MOD_COMMON \"\" BYTE_ORDER MSB_LAST ALIGNMENT_BYTE 1 ALIGNMENT_WORD 2 ALIGNMENT_LONG 4"
        " ALIGNMENT_FLOAT32_IEEE 4 ALIGNMENT_FLOAT64_IEEE 8 /end MOD_COMMON",
        "    /begin MOD_PAR \"\"",
        f"      /begin MEMORY_SEGMENT Calibration \"calibration (DOWNLOAD, range-checked)\" DATA RAM INTERN"
        f" 0x{CALIBRATION_BASE:X} 0x{max(len(mem.calibration), 1):X} -1 -1 -1 -1 -1 /end MEMORY_SEGMENT",
        f"      /begin MEMORY_SEGMENT Measurement \"measurements (read-only)\" VARIABLES RAM INTERN"
        f" 0x{MEASUREMENT_BASE:X} 0x{max(len(mem.measurement), 1):X} -1 -1 -1 -1 -1 /end MEMORY_SEGMENT",
        "    /end MOD_PAR",
        *_if_data(slave, ids, bitrate),
        *cms,
        *(f"    /begin RECORD_LAYOUT RL_{t} FNC_VALUES 1 {t} COLUMN_DIR DIRECT /end RECORD_LAYOUT" for t in layouts),
    ]
    for v in mem.characteristics:
        lines += _characteristic(v, cm_of[v.name])
    for v in mem.measurements:
        lines += _measurement(v, cm_of[v.name])
    lines += _groups(mem.characteristics, "DEF_CHARACTERISTIC") + _groups(mem.measurements, "REF_MEASUREMENT")
    lines += ["  /end MODULE", "/end PROJECT", ""]
    return "\n".join(lines)
