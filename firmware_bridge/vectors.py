"""Shared test vectors of the serial protocol: writes and reads ``test_vectors.txt`` (format in PROTOCOL.md).

``python -m firmware_bridge.vectors`` regenerates the file; the Python tests check that it is unchanged
and that every line decodes to its stated meaning, the C firmware's tests read the same file.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from cobs import cobs

from . import protocol as p

VECTORS_PATH = Path(__file__).resolve().parent / "test_vectors.txt"

HEADER_TEXT = """\
# Serial protocol test vectors (firmware_bridge/PROTOCOL.md). One vector per line, fields separated by
# single spaces:  NAME HEX TYPE key=value ...
#   HEX   the exact wire bytes, COBS-encoded, including the trailing 00 delimiter
#   TYPE  the message type name (HELLO, INFO, ..., ESTOP) of a valid frame, or ERROR for a frame the
#         decoder must drop; an ERROR line has one field kind=<cobs|short|crc|version|length|type|payload>
#   seq=N the frame's sequence number; other fields are the message's integer fields in layout order;
#         a list is comma-separated (duty_q15=1,2,3); SENSOR_REPORT channels are four lists of n values:
#         adc=, position=, limits=, faults=
# Lines starting with '#' and empty lines are comments. Regenerate: python -m firmware_bridge.vectors
"""


def _raw_frame(type_: int, seq: int, payload: bytes, *, version: int = p.PROTOCOL_VERSION,
               length: int | None = None, crc_delta: int = 0) -> bytes:
    """A frame built by hand, for vectors the encoder refuses to make."""
    n = len(payload) if length is None else length
    raw = p.HEADER.pack(version, type_, seq, n) + payload
    raw += p.CRC.pack((p.crc16(raw) + crc_delta) & 0xFFFF)
    return cobs.encode(raw) + b"\x00"


def valid_vectors() -> list[tuple[str, int, p.MessageType]]:
    ch = p.ChannelReport
    return [
        ("hello", 0, p.Hello()),
        ("info_sim", 1, p.Info(1, 0, 3, 1, 4, 12, 250, 0, 100_000, 5_000)),
        ("info_64ch", 65535, p.Info(1, 2, 0, 0, 64, 16, 10_000, -101_325, 1_000_000, 1_000)),
        ("config", 2, p.Config(250, 10_000)),
        ("ack_ok", 3, p.Ack(2, p.Config.TYPE, p.ACK_OK)),
        ("ack_estopped", 4, p.Ack(17, p.MotorCommand.TYPE, p.ACK_ESTOPPED)),
        ("motor_zero", 5, p.MotorCommand((0, 0, 0, 0))),
        ("motor_mixed", 6, p.MotorCommand((32767, -32767, 16384, -1))),
        ("motor_none", 7, p.MotorCommand(())),
        ("heartbeat", 8, p.Heartbeat(123456789)),
        ("report_4ch", 9, p.SensorReport(1_000_000, p.STATUS_CONFIGURED, 0,
                                         (ch(410, 0, p.LIMIT_RETRACTED, 0), ch(1000, 12000, 0, 0),
                                          ch(4095, 65535, p.LIMIT_EXTENDED, p.CH_FAULT_SENSOR),
                                          ch(0, 256, 0, p.CH_FAULT_MOTOR)))),
        ("report_wrap", 255, p.SensorReport(0xFFFFFFFF, p.STATUS_WATCHDOG_TRIPPED | p.STATUS_ESTOP_LATCHED,
                                            65535, (ch(0x0100, 0x0001, 0, 0),))),
        ("fault_watchdog", 10, p.Fault(250_000, p.FAULT_WATCHDOG, 0xFF, 250)),
        ("fault_limit", 11, p.Fault(42, p.FAULT_LIMIT, 2, p.LIMIT_EXTENDED)),
        ("estop_engage", 12, p.Estop(True)),
        ("estop_reset", 13, p.Estop(False)),
    ]


def error_vectors() -> list[tuple[str, bytes, str]]:
    good = p.encode_frame(p.Heartbeat(1), 20)
    flipped = bytearray(cobs.decode(good[:-1]))
    flipped[7] ^= 0x10  # one payload bit
    return [
        ("err_crc", _raw_frame(p.Heartbeat.TYPE, 20, p.Heartbeat(1).pack(), crc_delta=1), "crc"),
        ("err_bitflip", cobs.encode(bytes(flipped)) + b"\x00", "crc"),
        ("err_short", cobs.encode(b"\x01\x11\x00") + b"\x00", "short"),
        ("err_version", _raw_frame(p.Heartbeat.TYPE, 21, p.Heartbeat(1).pack(), version=2), "version"),
        ("err_length", _raw_frame(p.Heartbeat.TYPE, 22, p.Heartbeat(1).pack(), length=5), "length"),
        ("err_type", _raw_frame(0x7F, 23, b""), "type"),
        ("err_payload_size", _raw_frame(p.Heartbeat.TYPE, 24, b"\x01\x02"), "payload"),
        ("err_motor_count", _raw_frame(p.MotorCommand.TYPE, 25, b"\x03\x00\x00\x00"), "payload"),
        ("err_motor_q15", _raw_frame(p.MotorCommand.TYPE, 26, b"\x01\x00\x00\x80"), "payload"),
        ("err_estop_action", _raw_frame(p.Estop.TYPE, 27, b"\x02"), "payload"),
        ("err_cobs", bytes([0x05, 0x01, 0x00]), "cobs"),
    ]


def message_fields(seq: int, m: p.MessageType) -> list[tuple[str, str]]:
    """(key, value) pairs of a vector line, in layout order."""
    out = [("seq", str(seq))]
    if isinstance(m, p.SensorReport):
        out += [("mcu_time_us", str(m.mcu_time_us)), ("n", str(len(m.channels))), ("status", str(m.status)),
                ("rx_crc_errors", str(m.rx_crc_errors))]
        for name in ("adc", "position", "limits", "faults"):
            out.append((name, ",".join(str(getattr(c, name)) for c in m.channels)))
    elif isinstance(m, p.MotorCommand):
        out += [("n", str(len(m.duty_q15))), ("duty_q15", ",".join(str(q) for q in m.duty_q15))]
    else:
        for f in dataclasses.fields(m):
            v = getattr(m, f.name)
            out.append((f.name, str(int(v))))
    return out


def render() -> str:
    lines = [HEADER_TEXT]
    for name, seq, m in valid_vectors():
        kv = " ".join(f"{k}={v}" for k, v in message_fields(seq, m))
        lines.append(f"{name} {p.encode_frame(m, seq).hex()} {p.TYPE_NAMES[m.TYPE]} {kv}")
    for name, wire, kind in error_vectors():
        lines.append(f"{name} {wire.hex()} ERROR kind={kind}")
    return "\n".join(lines) + "\n"


def parse(text: str) -> list[tuple[str, bytes, str, dict[str, str]]]:
    """Lines of a vectors file as (name, wire bytes, TYPE, fields)."""
    out = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split(" ")
        if len(parts) < 3:
            raise ValueError(f"line {lineno}: expected NAME HEX TYPE key=value..., got {line!r}")
        fields = dict(kv.split("=", 1) for kv in parts[3:])
        out.append((parts[0], bytes.fromhex(parts[1]), parts[2], fields))
    return out


def main() -> int:
    VECTORS_PATH.write_text(render())
    print(f"wrote {VECTORS_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
