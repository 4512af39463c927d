"""fjm serial protocol, host side: COBS framing, CRC-16, message codec (no rclpy).

The wire format is specified in ``fjm_bridge/PROTOCOL.md``; the MCU twin is
``fjm_bridge/firmware/src/fjm_proto.c``. Both are checked against the shared
vectors in ``fjm_bridge/firmware/vectors/frames.txt``.

Frame on the wire::

    COBS( payload || crc16(payload) as little-endian u16 ) || 0x00

``payload[0]`` is the message type, every multi-byte field is little-endian.
CRC-16/CCITT-FALSE (CRC-16/IBM-3740 in the reveng catalogue): poly 0x1021,
init 0xFFFF, refin = refout = false, xorout 0x0000, check("123456789") =
0x29B1; computed with :func:`binascii.crc_hqx` ``(data, 0xFFFF)``. COBS is
the ``cobs`` package.

:class:`Decoder` turns a byte stream into messages and never raises: every
bad chunk is counted and dropped, and decoding resumes at the next 0x00.
"""

from __future__ import annotations

import binascii
import math
import struct
from dataclasses import dataclass, field
from typing import ClassVar, Union

from cobs import cobs

PROTOCOL_VERSION = 1
DEFAULT_BAUD = 921600
#: Decoders drop anything longer than this between two delimiters (bytes).
DECODER_CAPACITY = 64
CRC_INIT = 0xFFFF

# message types: bit 7 set = host -> MCU
STATE = 0x01
HELLO = 0x02
ERROR = 0x03
COMMAND = 0x81
HELLO_REQUEST = 0x82

# STATE flags
FLAG_ENABLED = 0x01
FLAG_WATCHDOG = 0x02
FLAG_DRIVER_FAULT = 0x04
FLAG_CLAMPED = 0x08
FLAG_RX_ERROR = 0x10

# COMMAND flags
CMD_ENABLE = 0x01

#: ERROR report codes
ERROR_CODES = {
    1: 'rx_crc', 2: 'rx_framing', 3: 'rx_length', 4: 'rx_unknown', 5: 'cmd_seq_gap',
    6: 'watchdog', 7: 'driver_fault', 8: 'rx_overflow', 9: 'version', 10: 'tx_overflow',
}

#: Largest |voltage| a COMMAND can carry (int16 millivolts), V.
WIRE_VOLTAGE_LIMIT = 32.767


def volts_to_mv(volts: float) -> int:
    """``u_mv`` of a voltage already clamped to the wire range (PROTOCOL.md, section 3, "voltage").

    The nearest integer millivolt, halves away from zero (C ``lround(volts * 1000)``), so that
    +v and -v give opposite commands; Python's ``round`` would send 2 mV for 2.5 mV and -2 mV for -2.5.
    """
    mv = math.floor(abs(volts) * 1000.0 + 0.5)
    return int(-mv if volts < 0 else mv)


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF, no reflection, xorout 0)."""
    return binascii.crc_hqx(data, CRC_INIT)


class ProtocolError(ValueError):
    """A chunk is not a valid frame; ``kind`` is 'framing', 'crc', 'length' or 'unknown'."""

    def __init__(self, kind: str, detail: str = ''):
        super().__init__(f'{kind}: {detail}' if detail else kind)
        self.kind = kind


@dataclass(frozen=True)
class State:
    """MCU -> host, once per state period: the encoder sample and the output state.

    ``link_counts``/``motor_counts`` are raw counter readings (convert with
    :class:`fjm_sim.encoder.Encoder`), ``u_mv`` the voltage applied (mV).
    """

    TYPE: ClassVar[int] = STATE
    FORMAT: ClassVar[str] = '<BHIiiHhB'
    boot: int = 0
    seq: int = 0
    t_us: int = 0
    link_counts: int = 0
    motor_counts: int = 0
    cmd_seq: int = 0
    u_mv: int = 0
    flags: int = 0

    @property
    def voltage(self) -> float:
        """Applied voltage, V."""
        return self.u_mv / 1000.0

    @property
    def enabled(self) -> bool:
        return bool(self.flags & FLAG_ENABLED)

    @property
    def watchdog(self) -> bool:
        return bool(self.flags & FLAG_WATCHDOG)

    @property
    def driver_fault(self) -> bool:
        return bool(self.flags & FLAG_DRIVER_FAULT)

    def _fields(self):
        return (self.boot, self.seq, self.t_us, self.link_counts, self.motor_counts,
                self.cmd_seq, self.u_mv, self.flags)


@dataclass(frozen=True)
class Hello:
    """MCU -> host at boot, on request and periodically: version, encoder resolution, boot counter."""

    TYPE: ClassVar[int] = HELLO
    FORMAT: ClassVar[str] = '<BHIIIIHH'
    version: int = PROTOCOL_VERSION
    fw_version: int = 0x0100
    boot_counter: int = 0
    link_cpr: int = 4000
    motor_cpr: int = 16896
    state_period_us: int = 2500
    watchdog_ms: int = 50
    u_max_mv: int = 12000

    def _fields(self):
        return (self.version, self.fw_version, self.boot_counter, self.link_cpr, self.motor_cpr,
                self.state_period_us, self.watchdog_ms, self.u_max_mv)


@dataclass(frozen=True)
class ErrorReport:
    """MCU -> host: the MCU saw an error ``code`` (see :data:`ERROR_CODES`) ``count`` times since boot."""

    TYPE: ClassVar[int] = ERROR
    FORMAT: ClassVar[str] = '<BHII'
    code: int = 0
    count: int = 0
    t_us: int = 0
    detail: int = 0

    @property
    def name(self) -> str:
        return ERROR_CODES.get(self.code, f'code_{self.code}')

    def _fields(self):
        return (self.code, self.count, self.t_us, self.detail)


@dataclass(frozen=True)
class Command:
    """Host -> MCU: motor voltage (mV) and enable."""

    TYPE: ClassVar[int] = COMMAND
    FORMAT: ClassVar[str] = '<BHh'
    flags: int = 0
    seq: int = 0
    u_mv: int = 0

    @property
    def enable(self) -> bool:
        return bool(self.flags & CMD_ENABLE)

    @property
    def voltage(self) -> float:
        return self.u_mv / 1000.0

    @classmethod
    def from_volts(cls, seq: int, volts: float, enable: bool, u_max: float) -> 'Command':
        """A command for ``volts`` clamped to ``[-u_max, u_max]``; NaN/inf or ``enable=False`` give 0 V, disabled."""
        limit = min(abs(u_max), WIRE_VOLTAGE_LIMIT) if math.isfinite(u_max) else 0.0
        if not enable or not isinstance(volts, (int, float)) or not math.isfinite(volts):
            return cls(flags=0, seq=seq & 0xFFFF, u_mv=0)
        v = -limit if volts < -limit else limit if volts > limit else float(volts)
        return cls(flags=CMD_ENABLE, seq=seq & 0xFFFF, u_mv=volts_to_mv(v))

    def _fields(self):
        return (self.flags, self.seq, self.u_mv)


@dataclass(frozen=True)
class HelloRequest:
    """Host -> MCU: send a HELLO now."""

    TYPE: ClassVar[int] = HELLO_REQUEST
    FORMAT: ClassVar[str] = '<B'
    version: int = PROTOCOL_VERSION

    def _fields(self):
        return (self.version,)


Message = Union[State, Hello, ErrorReport, Command, HelloRequest]
MESSAGE_TYPES = {cls.TYPE: cls for cls in (State, Hello, ErrorReport, Command, HelloRequest)}
_STRUCTS = {t: struct.Struct(cls.FORMAT) for t, cls in MESSAGE_TYPES.items()}
#: Payload length of each type, type byte included, CRC excluded.
PAYLOAD_LENGTH = {t: 1 + s.size for t, s in _STRUCTS.items()}
#: Frame length on the wire (COBS code byte and delimiter included) of each type.
FRAME_LENGTH = {t: n + 2 + 1 + 1 for t, n in PAYLOAD_LENGTH.items()}
MCU_TO_HOST = frozenset({STATE, HELLO, ERROR})
HOST_TO_MCU = frozenset({COMMAND, HELLO_REQUEST})


def pack(msg: Message) -> bytes:
    """Payload of ``msg`` (type byte first, no CRC); ValueError when a field is out of range."""
    try:
        return bytes([msg.TYPE]) + _STRUCTS[msg.TYPE].pack(*msg._fields())
    except struct.error as exc:
        raise ValueError(f'{type(msg).__name__}: {exc}') from None


def encode(msg: Message) -> bytes:
    """Whole frame of ``msg``: COBS(payload || CRC) || 0x00."""
    payload = pack(msg)
    return cobs.encode(payload + crc16(payload).to_bytes(2, 'little')) + b'\x00'


def unpack(payload: bytes) -> Message:
    """Message of a payload whose CRC was checked; ProtocolError when type or length is wrong."""
    if not payload:
        raise ProtocolError('length', 'empty payload')
    cls = MESSAGE_TYPES.get(payload[0])
    if cls is None:
        raise ProtocolError('unknown', f'type 0x{payload[0]:02x}')
    if len(payload) != PAYLOAD_LENGTH[cls.TYPE]:
        raise ProtocolError('length', f'{cls.__name__} of {len(payload)} bytes')
    return cls(*_STRUCTS[cls.TYPE].unpack(payload[1:]))


def decode(chunk: bytes) -> Message:
    """Message of one chunk (the bytes between two delimiters); ProtocolError when invalid."""
    if len(chunk) > DECODER_CAPACITY:
        raise ProtocolError('framing', f'{len(chunk)} bytes between delimiters')
    try:
        raw = cobs.decode(chunk)
    except cobs.DecodeError as exc:
        raise ProtocolError('framing', str(exc)) from None
    if len(raw) < 3:
        raise ProtocolError('length', f'{len(raw)} bytes after COBS')
    payload, crc = raw[:-2], int.from_bytes(raw[-2:], 'little')
    if crc16(payload) != crc:
        raise ProtocolError('crc')
    return unpack(payload)


@dataclass
class DecoderStats:
    """Counters of a :class:`Decoder`."""

    frames: int = 0
    crc_errors: int = 0
    framing_errors: int = 0
    length_errors: int = 0
    unknown_type: int = 0
    bytes: int = 0

    @property
    def errors(self) -> int:
        return self.crc_errors + self.framing_errors + self.length_errors + self.unknown_type


_KIND_FIELD = {'crc': 'crc_errors', 'framing': 'framing_errors', 'length': 'length_errors',
               'unknown': 'unknown_type'}


@dataclass
class Decoder:
    """Stream decoder: :meth:`feed` bytes, get whole messages; never raises on bad input.

    ``accept`` is the set of message types this side may receive (the host
    accepts :data:`MCU_TO_HOST`); other valid types count as ``unknown_type``.
    A chunk longer than :data:`DECODER_CAPACITY` is dropped up to the next
    delimiter. After any corruption, the first frame that starts after a
    delimiter the corruption did not touch is decoded.
    """

    accept: frozenset = MCU_TO_HOST
    stats: DecoderStats = field(default_factory=DecoderStats)

    def __post_init__(self):
        self._buf = bytearray()
        self._overflow = False

    def reset(self) -> None:
        """Forget a partial frame (e.g. after the port was reopened)."""
        self._buf.clear()
        self._overflow = False

    def feed(self, data: bytes) -> list:
        """Add received bytes; return the messages completed by them, in order."""
        out = []
        self.stats.bytes += len(data)
        start = 0
        while True:
            end = data.find(0, start)
            if end < 0:
                self._append(data[start:])
                return out
            self._append(data[start:end])
            chunk, overflow = bytes(self._buf), self._overflow
            self._buf.clear()
            self._overflow = False
            start = end + 1
            if overflow:
                self.stats.framing_errors += 1
                continue
            if not chunk:
                continue  # back-to-back delimiters: idle line filler
            msg = self._decode(chunk)
            if msg is not None:
                out.append(msg)

    def _append(self, part: bytes) -> None:
        if self._overflow or not part:
            return
        if len(self._buf) + len(part) > DECODER_CAPACITY:
            self._buf.clear()
            self._overflow = True
        else:
            self._buf += part

    def _decode(self, chunk: bytes):
        try:
            msg = decode(chunk)
        except ProtocolError as exc:
            name = _KIND_FIELD[exc.kind]
            setattr(self.stats, name, getattr(self.stats, name) + 1)
            return None
        if msg.TYPE not in self.accept:
            self.stats.unknown_type += 1
            return None
        self.stats.frames += 1
        return msg


__all__ = [
    'PROTOCOL_VERSION', 'DEFAULT_BAUD', 'DECODER_CAPACITY', 'STATE', 'HELLO', 'ERROR', 'COMMAND',
    'HELLO_REQUEST', 'FLAG_ENABLED', 'FLAG_WATCHDOG', 'FLAG_DRIVER_FAULT', 'FLAG_CLAMPED',
    'FLAG_RX_ERROR', 'CMD_ENABLE', 'ERROR_CODES', 'WIRE_VOLTAGE_LIMIT', 'volts_to_mv', 'crc16', 'ProtocolError',
    'State', 'Hello', 'ErrorReport', 'Command', 'HelloRequest', 'Message', 'MESSAGE_TYPES',
    'PAYLOAD_LENGTH', 'FRAME_LENGTH', 'MCU_TO_HOST', 'HOST_TO_MCU', 'pack', 'encode', 'unpack',
    'decode', 'DecoderStats', 'Decoder',
]
