"""Sans-I/O codec of the host ↔ microcontroller link (see PROTOCOL.md): COBS frames, CRC-16, fixed layouts.

Nothing here touches a port: :class:`FrameDecoder` takes byte chunks and yields frames or errors,
:func:`encode_frame` turns a message into wire bytes. The bridge and the emulator share it, and the C
firmware implements the same layouts (``test_vectors.txt`` pins them byte by byte).

The CRC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0). It is computed with
the standard library's C ``binascii.crc_hqx`` (about 40x faster than a pure-Python table); the tests
check it against the ``crc`` package's ``Crc16.IBM_3740`` (the same CRC under its catalogue name).
"""

from __future__ import annotations

import binascii
import math
import struct
from dataclasses import dataclass, field
from typing import ClassVar, Iterator, Union

from cobs import cobs

from shared.errors import MannequinError

PROTOCOL_VERSION = 1
HEADER = struct.Struct("<BBHH")  # version, type, seq, payload length
CRC = struct.Struct("<H")
MAX_CHANNELS = 64
MAX_PAYLOAD = 400
MAX_RAW_FRAME = HEADER.size + MAX_PAYLOAD + CRC.size  # 408
MAX_WIRE_FRAME = MAX_RAW_FRAME + MAX_RAW_FRAME // 254 + 2  # COBS overhead + the 0x00 delimiter
RX_BUFFER = 512  # bytes kept while looking for a delimiter; more is garbage (overrun)
DUTY_SCALE = 32767  # Q15: ±32767 = ±1.0; -32768 is invalid

# SENSOR_REPORT status flags
STATUS_WATCHDOG_TRIPPED = 0x01
STATUS_ESTOP_LATCHED = 0x02
STATUS_CONFIGURED = 0x04
# per-channel limit-switch bits
LIMIT_RETRACTED = 0x01
LIMIT_EXTENDED = 0x02
# per-channel fault bits
CH_FAULT_SENSOR = 0x01
CH_FAULT_MOTOR = 0x02
# FAULT codes
FAULT_WATCHDOG = 1
FAULT_ESTOP = 2
FAULT_LIMIT = 3
FAULT_SENSOR = 4
FAULT_RX_ERRORS = 5
FAULT_NAMES = {FAULT_WATCHDOG: "watchdog", FAULT_ESTOP: "estop", FAULT_LIMIT: "limit",
               FAULT_SENSOR: "sensor", FAULT_RX_ERRORS: "rx_errors"}
# ACK status
ACK_OK = 0
ACK_BAD_LENGTH = 1
ACK_BAD_VALUE = 2
ACK_ESTOPPED = 3
ACK_UNKNOWN_TYPE = 4


class ProtocolError(MannequinError):
    """A payload that does not match its message layout (wrong length, out-of-range field)."""


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data``."""
    return binascii.crc_hqx(data, 0xFFFF)


def duty_to_q15(duty: float) -> int:
    """Motor duty in [-1, 1] → int16 Q15; anything else is an error (never clamped)."""
    if not (isinstance(duty, (int, float)) and math.isfinite(duty) and -1.0 <= duty <= 1.0):
        raise ProtocolError(f"duty {duty!r} is not a finite number in [-1, 1]")
    return int(round(duty * DUTY_SCALE))


def q15_to_duty(q: int) -> float:
    return q / DUTY_SCALE


# ----------------------------------------------------------------------------------------------------
# messages: one dataclass per type, integer fields only (what the C side sees)

def _need(payload: bytes, size: int, name: str) -> None:
    if len(payload) != size:
        raise ProtocolError(f"{name}: payload has {len(payload)} bytes, expected {size}")


def _check_n(n: int, name: str) -> None:
    if not 0 <= n <= MAX_CHANNELS:
        raise ProtocolError(f"{name}: {n} channels, at most {MAX_CHANNELS}")


@dataclass(frozen=True)
class Hello:
    """host → MCU: who are you? The MCU answers INFO."""

    TYPE: ClassVar[int] = 0x01
    _S: ClassVar[struct.Struct] = struct.Struct("<H")
    protocol: int = PROTOCOL_VERSION

    def pack(self) -> bytes:
        return self._S.pack(self.protocol)

    @classmethod
    def unpack(cls, p: bytes) -> "Hello":
        _need(p, cls._S.size, "HELLO")
        return cls(*cls._S.unpack(p))


@dataclass(frozen=True)
class Info:
    """MCU → host: firmware version, channel count, ADC resolution, sensor range (Pa), current settings."""

    TYPE: ClassVar[int] = 0x02
    _S: ClassVar[struct.Struct] = struct.Struct("<BBBBBBHiiI")
    protocol: int
    fw_major: int
    fw_minor: int
    fw_patch: int
    n_channels: int
    adc_bits: int
    watchdog_ms: int
    sensor_min_pa: int
    sensor_max_pa: int
    report_period_us: int

    def pack(self) -> bytes:
        _check_n(self.n_channels, "INFO")
        return self._S.pack(self.protocol, self.fw_major, self.fw_minor, self.fw_patch, self.n_channels,
                            self.adc_bits, self.watchdog_ms, self.sensor_min_pa, self.sensor_max_pa,
                            self.report_period_us)

    @classmethod
    def unpack(cls, p: bytes) -> "Info":
        _need(p, cls._S.size, "INFO")
        m = cls(*cls._S.unpack(p))
        _check_n(m.n_channels, "INFO")
        if not 1 <= m.adc_bits <= 16:
            raise ProtocolError(f"INFO: adc_bits {m.adc_bits} outside 1..16")
        return m

    @property
    def firmware_version(self) -> str:
        return f"{self.fw_major}.{self.fw_minor}.{self.fw_patch}"


@dataclass(frozen=True)
class Config:
    """host → MCU: watchdog period and sensor report period. The MCU answers ACK."""

    TYPE: ClassVar[int] = 0x03
    _S: ClassVar[struct.Struct] = struct.Struct("<HHI")
    watchdog_ms: int
    report_period_us: int

    def pack(self) -> bytes:
        return self._S.pack(self.watchdog_ms, 0, self.report_period_us)

    @classmethod
    def unpack(cls, p: bytes) -> "Config":
        _need(p, cls._S.size, "CONFIG")
        wd, _reserved, period = cls._S.unpack(p)
        return cls(wd, period)


@dataclass(frozen=True)
class Ack:
    """MCU → host: result of CONFIG, ESTOP (and of a rejected MOTOR_COMMAND)."""

    TYPE: ClassVar[int] = 0x04
    _S: ClassVar[struct.Struct] = struct.Struct("<HBB")
    acked_seq: int
    acked_type: int
    status: int = ACK_OK

    def pack(self) -> bytes:
        return self._S.pack(self.acked_seq, self.acked_type, self.status)

    @classmethod
    def unpack(cls, p: bytes) -> "Ack":
        _need(p, cls._S.size, "ACK")
        return cls(*cls._S.unpack(p))


@dataclass(frozen=True)
class MotorCommand:
    """host → MCU: one Q15 duty per channel (positive pushes the plunger in). Also feeds the watchdog."""

    TYPE: ClassVar[int] = 0x10
    duty_q15: tuple[int, ...]

    @classmethod
    def from_duty(cls, duty) -> "MotorCommand":
        return cls(tuple(duty_to_q15(float(d)) for d in duty))

    @property
    def duty(self) -> tuple[float, ...]:
        return tuple(q15_to_duty(q) for q in self.duty_q15)

    def pack(self) -> bytes:
        n = len(self.duty_q15)
        _check_n(n, "MOTOR_COMMAND")
        for q in self.duty_q15:
            if not -DUTY_SCALE <= q <= DUTY_SCALE:
                raise ProtocolError(f"MOTOR_COMMAND: duty {q} outside ±{DUTY_SCALE}")
        return struct.pack(f"<BB{n}h", n, 0, *self.duty_q15)

    @classmethod
    def unpack(cls, p: bytes) -> "MotorCommand":
        if len(p) < 2:
            raise ProtocolError(f"MOTOR_COMMAND: payload has {len(p)} bytes, expected at least 2")
        n = p[0]
        _check_n(n, "MOTOR_COMMAND")
        _need(p, 2 + 2 * n, "MOTOR_COMMAND")
        q = struct.unpack_from(f"<{n}h", p, 2)
        if any(v == -32768 for v in q):
            raise ProtocolError("MOTOR_COMMAND: duty -32768 is invalid (Q15 range is ±32767)")
        return cls(tuple(q))


@dataclass(frozen=True)
class Heartbeat:
    """host → MCU: feeds the watchdog without changing the duty."""

    TYPE: ClassVar[int] = 0x11
    _S: ClassVar[struct.Struct] = struct.Struct("<I")
    host_ms: int = 0

    def pack(self) -> bytes:
        return self._S.pack(self.host_ms & 0xFFFFFFFF)

    @classmethod
    def unpack(cls, p: bytes) -> "Heartbeat":
        _need(p, cls._S.size, "HEARTBEAT")
        return cls(*cls._S.unpack(p))


@dataclass(frozen=True)
class ChannelReport:
    """One channel of a SENSOR_REPORT."""

    adc: int
    position: int  # plunger position, 0 = fully retracted, 65535 = fully pushed in
    limits: int = 0
    faults: int = 0


_CH = struct.Struct("<HHBB")
_REPORT_HEAD = struct.Struct("<IBBH")


@dataclass(frozen=True)
class SensorReport:
    """MCU → host, every report period: MCU time, status flags and every channel's readings."""

    TYPE: ClassVar[int] = 0x20
    mcu_time_us: int
    status: int
    rx_crc_errors: int
    channels: tuple[ChannelReport, ...] = field(default_factory=tuple)

    def pack(self) -> bytes:
        n = len(self.channels)
        _check_n(n, "SENSOR_REPORT")
        out = bytearray(_REPORT_HEAD.pack(self.mcu_time_us & 0xFFFFFFFF, n, self.status,
                                          min(self.rx_crc_errors, 0xFFFF)))
        for c in self.channels:
            out += _CH.pack(c.adc, c.position, c.limits, c.faults)
        return bytes(out)

    @classmethod
    def unpack(cls, p: bytes) -> "SensorReport":
        if len(p) < _REPORT_HEAD.size:
            raise ProtocolError(f"SENSOR_REPORT: payload has {len(p)} bytes, expected at least {_REPORT_HEAD.size}")
        t, n, status, rx = _REPORT_HEAD.unpack_from(p)
        _check_n(n, "SENSOR_REPORT")
        _need(p, _REPORT_HEAD.size + _CH.size * n, "SENSOR_REPORT")
        chans = tuple(ChannelReport(*_CH.unpack_from(p, _REPORT_HEAD.size + i * _CH.size)) for i in range(n))
        return cls(t, status, rx, chans)


@dataclass(frozen=True)
class Fault:
    """MCU → host: something the firmware did on its own (watchdog stop, estop, limit, sensor)."""

    TYPE: ClassVar[int] = 0x21
    _S: ClassVar[struct.Struct] = struct.Struct("<IBBH")
    mcu_time_us: int
    code: int
    channel: int = 0xFF  # 0xFF: not about one channel
    detail: int = 0

    def pack(self) -> bytes:
        return self._S.pack(self.mcu_time_us & 0xFFFFFFFF, self.code, self.channel, self.detail)

    @classmethod
    def unpack(cls, p: bytes) -> "Fault":
        _need(p, cls._S.size, "FAULT")
        return cls(*cls._S.unpack(p))

    @property
    def name(self) -> str:
        return FAULT_NAMES.get(self.code, f"code{self.code}")


@dataclass(frozen=True)
class Estop:
    """host → MCU: engage (1) latches a motor stop in the firmware, reset (0) clears it. Answered by ACK."""

    TYPE: ClassVar[int] = 0x30
    engage: bool = True

    def pack(self) -> bytes:
        return bytes([1 if self.engage else 0])

    @classmethod
    def unpack(cls, p: bytes) -> "Estop":
        _need(p, 1, "ESTOP")
        if p[0] not in (0, 1):
            raise ProtocolError(f"ESTOP: action {p[0]} is neither 0 (reset) nor 1 (engage)")
        return cls(bool(p[0]))


MessageType = Union[Hello, Info, Config, Ack, MotorCommand, Heartbeat, SensorReport, Fault, Estop]
MESSAGE_TYPES: dict[int, type] = {c.TYPE: c for c in (Hello, Info, Config, Ack, MotorCommand, Heartbeat,
                                                       SensorReport, Fault, Estop)}
TYPE_NAMES: dict[int, str] = {Hello.TYPE: "HELLO", Info.TYPE: "INFO", Config.TYPE: "CONFIG", Ack.TYPE: "ACK",
                              MotorCommand.TYPE: "MOTOR_COMMAND", Heartbeat.TYPE: "HEARTBEAT",
                              SensorReport.TYPE: "SENSOR_REPORT", Fault.TYPE: "FAULT", Estop.TYPE: "ESTOP"}


# ----------------------------------------------------------------------------------------------------
# framing

@dataclass(frozen=True)
class Frame:
    """A decoded, CRC-checked frame."""

    seq: int
    message: MessageType


@dataclass(frozen=True)
class FrameError:
    """A frame that was dropped, and why (``kind``: cobs, short, crc, version, length, type, payload, overrun)."""

    kind: str
    detail: str


def encode_frame(message: MessageType, seq: int) -> bytes:
    """Wire bytes of one message: COBS(header + payload + CRC) followed by the 0x00 delimiter."""
    payload = message.pack()
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"{TYPE_NAMES[message.TYPE]}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    raw = HEADER.pack(PROTOCOL_VERSION, message.TYPE, seq & 0xFFFF, len(payload)) + payload
    raw += CRC.pack(crc16(raw))
    return cobs.encode(raw) + b"\x00"


def decode_raw(raw: bytes) -> Frame:
    """Check and parse one COBS-decoded frame, or raise ProtocolError saying what is wrong (kind first)."""
    if len(raw) < HEADER.size + CRC.size:
        raise ProtocolError(f"short: {len(raw)} bytes, a frame has at least {HEADER.size + CRC.size}")
    (crc_rx,) = CRC.unpack_from(raw, len(raw) - CRC.size)
    body = memoryview(raw)[:-CRC.size]
    crc_calc = crc16(body)
    if crc_rx != crc_calc:
        raise ProtocolError(f"crc: received 0x{crc_rx:04x}, computed 0x{crc_calc:04x}")
    version, type_, seq, length = HEADER.unpack_from(raw)
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f"version: frame speaks protocol {version}, we speak {PROTOCOL_VERSION}")
    if length != len(body) - HEADER.size:
        raise ProtocolError(f"length: header says {length} payload bytes, frame has {len(body) - HEADER.size}")
    cls = MESSAGE_TYPES.get(type_)
    if cls is None:
        raise ProtocolError(f"type: unknown message type 0x{type_:02x}")
    try:
        return Frame(seq, cls.unpack(bytes(body[HEADER.size:])))
    except ProtocolError as exc:
        raise ProtocolError(f"payload: {exc}") from None


@dataclass
class DecoderStats:
    """Counters of a FrameDecoder (what the bridge reports in its status)."""

    frames: int = 0
    bytes: int = 0
    crc_errors: int = 0
    other_errors: int = 0  # cobs, short, version, length, type, payload
    overruns: int = 0
    seq_gaps: int = 0  # frames missing between consecutive sequence numbers

    @property
    def errors(self) -> int:
        return self.crc_errors + self.other_errors + self.overruns


class FrameDecoder:
    """Byte stream → frames. Bounded: a run of more than RX_BUFFER bytes without a delimiter is dropped
    as an overrun and decoding resynchronises at the next 0x00."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._discarding = False
        self._last_seq: int | None = None
        self.stats = DecoderStats()

    def reset(self) -> None:
        """Forget partial input and the sequence history (after a reconnect)."""
        self._buf.clear()
        self._discarding = False
        self._last_seq = None

    def feed(self, data: bytes | bytearray | memoryview) -> Iterator[Frame | FrameError]:
        """Consume ``data``; yield a Frame or a FrameError for every delimiter-terminated chunk."""
        self.stats.bytes += len(data)
        start = 0
        data = bytes(data)
        while True:
            end = data.find(b"\x00", start)
            if end < 0:
                self._append(data[start:])
                return
            self._append(data[start:end])
            start = end + 1
            if self._discarding:
                self._discarding = False
                self._buf.clear()
                continue
            if not self._buf:
                continue  # back-to-back delimiters: idle line or resync, not an error
            chunk = bytes(self._buf)
            self._buf.clear()
            yield self._decode(chunk)

    def _append(self, part: bytes) -> None:
        if self._discarding or not part:
            return
        if len(self._buf) + len(part) > RX_BUFFER:
            self._buf.clear()
            self._discarding = True
            self.stats.overruns += 1
            return
        self._buf += part

    def _decode(self, chunk: bytes) -> Frame | FrameError:
        try:
            raw = cobs.decode(chunk)
        except cobs.DecodeError as exc:
            self.stats.other_errors += 1
            return FrameError("cobs", str(exc))
        try:
            frame = decode_raw(raw)
        except ProtocolError as exc:
            text = str(exc)
            kind = text.split(":", 1)[0]
            if kind == "crc":
                self.stats.crc_errors += 1
            else:
                self.stats.other_errors += 1
            return FrameError(kind, text)
        self.stats.frames += 1
        if self._last_seq is not None:
            gap = (frame.seq - self._last_seq - 1) & 0xFFFF
            if 0 < gap < 0x8000:
                self.stats.seq_gaps += gap
        self._last_seq = frame.seq
        return frame


class FrameEncoder:
    """Numbers outgoing frames with a wrapping 16-bit sequence."""

    def __init__(self, first_seq: int = 0) -> None:
        self.seq = first_seq & 0xFFFF

    def encode(self, message: MessageType) -> bytes:
        wire = encode_frame(message, self.seq)
        self.seq = (self.seq + 1) & 0xFFFF
        return wire
