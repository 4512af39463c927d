"""The serial codec (fjm_bridge.protocol), plain pytest + hypothesis, and its agreement with the C codec.

What a user relies on: a frame the MCU sends is decoded to the same numbers; a
corrupted frame is never taken for a good one; after garbage, a cut frame or a
lost delimiter the decoder is back in step by the next frame; nothing raises.
"""

from __future__ import annotations

import binascii
import dataclasses
import random
import struct
import subprocess
from pathlib import Path

import pytest
from cobs import cobs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fjm_bridge import protocol as p

FIRMWARE = Path(p.__file__).resolve().parent.parent / 'firmware'
VECTORS = FIRMWARE / 'vectors' / 'frames.txt'
TYPE_NAMES = {'STATE': p.State, 'HELLO': p.Hello, 'ERROR': p.ErrorReport, 'COMMAND': p.Command,
              'HELLO_REQUEST': p.HelloRequest}
# deterministic examples: a failure is reproducible, and a pass cannot turn into a failure by luck
FUZZ = settings(max_examples=300, derandomize=True, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
i16 = st.integers(-0x8000, 0x7FFF)
i32 = st.integers(-0x80000000, 0x7FFFFFFF)

states = st.builds(p.State, boot=u8, seq=u16, t_us=u32, link_counts=i32, motor_counts=i32,
                   cmd_seq=u16, u_mv=i16, flags=u8)
hellos = st.builds(p.Hello, version=u8, fw_version=u16, boot_counter=u32, link_cpr=u32, motor_cpr=u32,
                   state_period_us=u32, watchdog_ms=u16, u_max_mv=u16)
errors = st.builds(p.ErrorReport, code=u8, count=u16, t_us=u32, detail=u32)
commands = st.builds(p.Command, flags=u8, seq=u16, u_mv=i16)
hello_requests = st.builds(p.HelloRequest, version=u8)
mcu_messages = st.one_of(states, hellos, errors)
messages = st.one_of(states, hellos, errors, commands, hello_requests)


def _crc_reference(data: bytes) -> int:
    """Bitwise CRC-16/CCITT-FALSE, written from the definition (poly 0x1021, init 0xFFFF, no reflection)."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


# -- CRC, framing, the shared vectors --------------------------------------------------------


def test_crc_is_ccitt_false_with_the_published_check_value():
    assert p.crc16(b'123456789') == 0x29B1
    assert binascii.crc_hqx(b'123456789', 0) == 0x31C3  # XMODEM, the variant we do not use


@given(st.binary(max_size=64))
def test_crc_matches_the_definition(data):
    assert p.crc16(data) == _crc_reference(data)


def _vectors():
    out = []
    for line in VECTORS.read_text().splitlines():
        if line and not line.startswith('#'):
            out.append(line.split())
    return out


def test_vector_file_covers_every_message_type_and_error_kind():
    rows = _vectors()
    frame_types = {r[3] for r in rows if r[0] == 'FRAME'}
    bad_kinds = {r[3] for r in rows if r[0] == 'BAD'}
    assert frame_types == set(TYPE_NAMES)
    assert bad_kinds == {'framing', 'crc', 'length', 'unknown'}


@pytest.mark.parametrize('row', [r for r in _vectors() if r[0] == 'FRAME'], ids=lambda r: r[1])
def test_python_decodes_and_encodes_each_frame_vector(row):
    _, _, hexframe, type_name, *fields = row
    cls = TYPE_NAMES[type_name]
    values = {k: int(v) for k, v in (f.split('=') for f in fields)}
    msg = cls(**values)
    frame = bytes.fromhex(hexframe)
    assert p.encode(msg) == frame
    assert p.decode(frame[:-1]) == msg
    assert len(frame) == p.FRAME_LENGTH[cls.TYPE]


@pytest.mark.parametrize('row', [r for r in _vectors() if r[0] == 'BAD'], ids=lambda r: r[1])
def test_python_rejects_each_bad_vector_for_the_stated_reason(row):
    _, _, hexchunk, kind = row
    with pytest.raises(p.ProtocolError) as exc:
        p.decode(bytes.fromhex(hexchunk))
    assert exc.value.kind == kind


@pytest.mark.parametrize('row', [r for r in _vectors() if r[0] in ('CRC', 'COBS')], ids=lambda r: r[1])
def test_crc_and_cobs_vectors(row):
    kind, _, a, b = row
    data = b'' if a == '-' else bytes.fromhex(a)
    if kind == 'CRC':
        assert p.crc16(data) == int(b, 16)
    else:
        assert cobs.encode(data) == bytes.fromhex(b)
        assert cobs.decode(bytes.fromhex(b)) == data


def test_frame_lengths_match_the_link_budget_in_protocol_md():
    assert p.FRAME_LENGTH == {p.STATE: 25, p.HELLO: 28, p.ERROR: 16, p.COMMAND: 10, p.HELLO_REQUEST: 6}


# -- round trip ------------------------------------------------------------------------------


@given(messages)
def test_every_message_survives_the_round_trip(msg):
    frame = p.encode(msg)
    assert frame.endswith(b'\x00') and b'\x00' not in frame[:-1]
    assert p.decode(frame[:-1]) == msg
    dec = p.Decoder(accept=p.MCU_TO_HOST | p.HOST_TO_MCU)
    assert dec.feed(frame) == [msg]


def test_out_of_range_fields_are_refused_when_encoding():
    with pytest.raises(ValueError):
        p.encode(p.State(seq=70000))
    with pytest.raises(ValueError):
        p.encode(p.Command(u_mv=40000))


@pytest.mark.parametrize('volts,enable,u_mv,flags', [
    (5.0, True, 5000, p.CMD_ENABLE),
    (20.0, True, 12000, p.CMD_ENABLE),        # clamped to u_max
    (-20.0, True, -12000, p.CMD_ENABLE),
    (float('nan'), True, 0, 0),                # never reaches the motor
    (float('inf'), True, 0, 0),
    (3.0, False, 0, 0),                        # disabled means 0 V
])
def test_command_from_volts_clamps_and_refuses_non_finite(volts, enable, u_mv, flags):
    c = p.Command.from_volts(7, volts, enable, 12.0)
    assert (c.u_mv, c.flags, c.seq) == (u_mv, flags, 7)


# -- fuzz: the decoder never raises, never accepts a damaged frame, resyncs ------------------


@FUZZ
@given(st.binary(max_size=600), st.lists(st.integers(1, 50), max_size=20))
def test_random_bytes_never_raise_and_only_literal_frames_come_out(data, cuts):
    dec = p.Decoder()
    out = []
    pos = 0
    for c in cuts:
        out += dec.feed(data[pos:pos + c])
        pos += c
    out += dec.feed(data[pos:])
    chunks = set(data.split(b'\x00')[:-1])
    for msg in out:  # anything decoded was literally in the stream, delimited
        assert p.encode(msg)[:-1] in chunks
    s = dec.stats
    assert s.frames == len(out)
    assert s.bytes == len(data)


@FUZZ
@given(st.lists(st.one_of(st.binary(max_size=40), mcu_messages), max_size=25), st.integers(1, 50))
def test_frames_among_random_bytes_come_out_and_nothing_else(parts, cut):
    """Real frames spliced between random bytes: each one that starts after a delimiter (or at
    the start) decodes, to the message that was sent; nothing else comes out but literal frames."""
    stream, expected, boundary = b'', [], True
    for part in parts:
        if isinstance(part, bytes):
            stream += part
            boundary = part.endswith(b'\x00') if part else boundary
        else:
            stream += p.encode(part)
            if boundary:
                expected.append(part)
            boundary = True
    dec = p.Decoder()
    out = []
    for pos in range(0, len(stream), cut):
        out += dec.feed(stream[pos:pos + cut])
    chunks = set(stream.split(b'\x00')[:-1])
    for msg in out:
        assert p.encode(msg)[:-1] in chunks
    for msg in expected:
        assert msg in out


@FUZZ
@given(st.lists(mcu_messages, min_size=1, max_size=30), st.data())
def test_concatenated_frames_split_anywhere_decode_in_order(msgs, data):
    stream = b''.join(p.encode(m) for m in msgs)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=15)))
    dec = p.Decoder()
    out, prev = [], 0
    for c in cuts + [len(stream)]:
        out += dec.feed(stream[prev:c])
        prev = c
    assert out == msgs
    assert dec.stats.errors == 0


def _is_subsequence(sub, seq) -> bool:
    it = iter(seq)
    return all(any(x == y for y in it) for x in sub)


@FUZZ
@given(st.lists(mcu_messages, min_size=2, max_size=20), st.data())
def test_bit_flips_are_never_accepted_and_untouched_frames_still_decode(msgs, data):
    frames = [p.encode(m) for m in msgs]
    stream = bytearray(b''.join(frames))
    nbits = data.draw(st.integers(1, 4))
    flips = data.draw(st.lists(st.integers(0, len(stream) * 8 - 1), min_size=nbits, max_size=nbits,
                               unique=True))
    for bit in flips:
        stream[bit // 8] ^= 1 << (bit % 8)
    out = p.Decoder().feed(bytes(stream))
    # nothing that was not sent comes out, and in the order it was sent
    assert _is_subsequence(out, msgs)
    # a frame decodes if neither it nor the delimiter before it was hit
    hit_frames = set()
    starts, pos = [], 0
    for f in frames:
        starts.append(pos)
        pos += len(f)
    for bit in flips:
        byte = bit // 8
        i = max(k for k, s in enumerate(starts) if s <= byte)
        hit_frames.add(i)
        if byte == starts[i] + len(frames[i]) - 1 and i + 1 < len(frames):
            hit_frames.add(i + 1)  # its delimiter is gone: it swallows the next frame
    expected = [m for k, m in enumerate(msgs) if k not in hit_frames]
    assert _is_subsequence(expected, out)


@FUZZ
@given(st.lists(states, min_size=3, max_size=10), st.data())
def test_truncated_frame_costs_at_most_the_frame_after_it(msgs, data):
    frames = [p.encode(m) for m in msgs]
    k = data.draw(st.integers(1, len(frames[0]) - 1))
    out = p.Decoder().feed(frames[0][:k] + b''.join(frames[1:]))
    assert out == msgs[2:]  # the cut frame swallows the next one; everything after is back in step


@FUZZ
@given(st.binary(min_size=1, max_size=300), st.lists(mcu_messages, min_size=2, max_size=10))
def test_garbage_before_frames_costs_at_most_one_frame(garbage, msgs):
    out = p.Decoder().feed(garbage + b''.join(p.encode(m) for m in msgs))
    assert out == (msgs if garbage.endswith(b'\x00') else msgs[1:])


def test_an_overlong_chunk_is_dropped_and_the_next_frame_decodes():
    dec = p.Decoder()
    good = p.State(seq=1, link_counts=5)
    assert dec.feed(b'\x55' * 1000) == []
    assert dec.feed(b'\x00' + p.encode(good)) == [good]
    assert dec.stats.framing_errors == 1


def test_host_decoder_refuses_host_to_mcu_messages():
    dec = p.Decoder()
    assert dec.feed(p.encode(p.Command(seq=1, u_mv=1000, flags=1))) == []
    assert dec.stats.unknown_type == 1


# -- C and Python agree ----------------------------------------------------------------------


@pytest.fixture(scope='module')
def c_codec():
    tool = FIRMWARE / 'build' / 'fjm_codec'
    if not tool.exists():
        subprocess.run(['make', '-s', '-C', str(FIRMWARE), 'build/fjm_codec'], check=True)
    proc = subprocess.Popen([str(tool)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def ask(line: str, until: str | None = None):
        proc.stdin.write(line + '\n')
        proc.stdin.flush()
        if until is None:
            return proc.stdout.readline().strip()
        lines = []
        while (ans := proc.stdout.readline().strip()) != until:
            lines.append(ans)
        return lines

    yield ask
    proc.stdin.close()
    proc.wait(timeout=5)


_C_KIND = {'-2': 'framing', '-3': 'crc', '-4': 'length', '-5': 'unknown'}
_NAMES = {v: k for k, v in TYPE_NAMES.items()}


def _fields(msg) -> list:
    return [getattr(msg, f.name) for f in dataclasses.fields(msg)]


@settings(max_examples=300, deadline=None, derandomize=True)
@given(messages)
def test_c_encodes_every_message_like_python(c_codec, msg):
    line = ' '.join(['E', _NAMES[type(msg)]] + [str(v) for v in _fields(msg)])
    assert c_codec(line) == p.encode(msg).hex()


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.one_of(messages.map(lambda m: p.encode(m)[:-1]),
                 st.binary(min_size=1, max_size=80).map(lambda b: b.replace(b'\x00', b'\x01'))),
       st.data())
def test_c_decodes_every_chunk_like_python(c_codec, chunk, data):
    if data.draw(st.booleans()):  # damage a good chunk a little
        b = bytearray(chunk)
        i = data.draw(st.integers(0, len(b) - 1))
        b[i] = data.draw(st.integers(1, 255))
        chunk = bytes(b)
    answer = c_codec('D ' + chunk.hex())
    try:
        msg = p.decode(chunk)
    except p.ProtocolError as exc:
        assert answer.startswith('ERR') and _C_KIND[answer.split()[1]] == exc.kind, (chunk.hex(), answer)
    else:
        assert answer == ' '.join(['OK', _NAMES[type(msg)]] + [str(v) for v in _fields(msg)])


def test_c_stream_decoder_resyncs_like_python(c_codec):
    rng = random.Random(4)
    msgs = [p.State(seq=i, t_us=2500 * i, link_counts=i * 3, motor_counts=-i) for i in range(40)]
    stream = bytearray(b''.join(p.encode(m) for m in msgs))
    for _ in range(12):
        stream[rng.randrange(len(stream))] ^= 1 << rng.randrange(8)
    dec = p.Decoder(accept=p.MCU_TO_HOST)
    py = dec.feed(bytes(stream))
    lines = c_codec('S ' + bytes(stream).hex(), until='END')
    c_msgs = [line.split()[2:] for line in lines if line.startswith('M ')]
    c_errors = [line for line in lines if line.startswith('X ')]
    assert [[str(v) for v in _fields(m)] for m in py] == c_msgs
    assert len(c_errors) == dec.stats.errors > 0
    assert 20 <= len(py) < len(msgs) and _is_subsequence(py, msgs)


def test_the_worked_examples_of_protocol_md():
    """PROTOCOL.md section 7, byte for byte (written by hand from the spec, not by this codec)."""
    cmd = p.Command(seq=1, u_mv=12000, flags=p.CMD_ENABLE)
    assert p.encode(cmd) == bytes.fromhex('04 81 01 01 05 e0 2e 6b 96 00')
    assert p.crc16(bytes.fromhex('81 01 01 00 e0 2e')) == 0x966B
    state = p.State(boot=1, seq=42, t_us=2_500_000, link_counts=1000, motor_counts=800, cmd_seq=41,
                    u_mv=3456, flags=p.FLAG_ENABLED)
    payload = bytes.fromhex('01 01 2a 00 a0 25 26 00 e8 03 00 00 20 03 00 00 29 00 80 0d 01')
    # the STATE layout of section 3, packed field by field with struct, little-endian
    assert payload == struct.pack('<BBHIiiHhB', 0x01, 1, 42, 2_500_000, 1000, 800, 41, 3456, 0x01)
    assert p.crc16(payload) == 0x3C2B
    assert p.encode(state) == bytes.fromhex(
        '04 01 01 2a 04 a0 25 26 03 e8 03 01 03 20 03 01 02 29 06 80 0d 01 2b 3c 00')
    assert p.decode(p.encode(state)[:-1]) == state
