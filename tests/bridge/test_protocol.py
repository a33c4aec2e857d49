"""The serial codec: byte-exact test vectors, round trips, and no crash on any input (hypothesis)."""

from __future__ import annotations

import dataclasses

import pytest
from cobs import cobs
from crc import Calculator, Crc16
from hypothesis import given, settings, strategies as st

from firmware_bridge import protocol as p
from firmware_bridge import vectors


def _fields_of(frame: p.Frame) -> dict[str, str]:
    return dict(vectors.message_fields(frame.seq, frame.message))


def test_crc_is_ccitt_false_as_the_crc_package_computes_it():
    calc = Calculator(Crc16.IBM_3740)  # the catalogue name of CRC-16/CCITT-FALSE
    assert p.crc16(b"123456789") == 0x29B1
    for data in (b"", b"\x00", bytes(range(256)), b"\xff" * 50):
        assert p.crc16(data) == calc.checksum(data)


def test_vector_file_is_current():
    assert vectors.VECTORS_PATH.read_text() == vectors.render(), \
        "test_vectors.txt differs from firmware_bridge/vectors.py: regenerate it"


@pytest.mark.parametrize("name,wire,type_,fields", vectors.parse(vectors.VECTORS_PATH.read_text()),
                         ids=lambda v: v if isinstance(v, str) and v.isidentifier() else "")
def test_every_vector_decodes_to_its_meaning(name, wire, type_, fields):
    dec = p.FrameDecoder()
    out = list(dec.feed(wire))
    assert len(out) == 1, out
    item = out[0]
    if type_ == "ERROR":
        assert isinstance(item, p.FrameError), item
        assert item.kind == fields["kind"]
        assert dec.stats.frames == 0 and dec.stats.errors == 1
    else:
        assert isinstance(item, p.Frame), item
        assert p.TYPE_NAMES[item.message.TYPE] == type_
        assert _fields_of(item) == fields
        assert p.encode_frame(item.message, item.seq) == wire  # and back, byte for byte


def test_vectors_decode_fed_one_byte_at_a_time_in_one_stream():
    items = vectors.parse(vectors.VECTORS_PATH.read_text())
    stream = b"".join(w for _, w, _, _ in items)
    dec = p.FrameDecoder()
    out = [x for b in stream for x in dec.feed(bytes([b]))]
    assert [("ERROR" if isinstance(x, p.FrameError) else p.TYPE_NAMES[x.message.TYPE]) for x in out] == \
        [t for _, _, t, _ in items]


def test_layout_of_a_motor_command_by_hand():
    wire = p.encode_frame(p.MotorCommand.from_duty([1.0, -0.5]), seq=0x0102)
    raw = cobs.decode(wire[:-1])
    assert wire[-1] == 0 and 0 not in wire[:-1]
    assert raw[:6] == bytes([1, 0x10, 0x02, 0x01, 6, 0])  # version, type, seq LE, length LE
    assert raw[6:12] == bytes([2, 0]) + (32767).to_bytes(2, "little") + (-16384).to_bytes(2, "little", signed=True)
    assert int.from_bytes(raw[12:], "little") == p.crc16(raw[:12])


@pytest.mark.parametrize("duty", [1.0001, -1.5, float("nan"), float("inf")])
def test_duty_out_of_range_is_refused_not_clamped(duty):
    with pytest.raises(p.ProtocolError, match="duty"):
        p.MotorCommand.from_duty([0.0, duty])


def test_garbage_then_a_frame_resynchronises():
    dec = p.FrameDecoder()
    junk = bytes(range(1, 256)) * 3  # 765 bytes with no delimiter: an overrun
    out = list(dec.feed(junk + b"\x00" + p.encode_frame(p.Heartbeat(7), 3)))
    assert [type(x) for x in out] == [p.Frame]
    assert out[0].message == p.Heartbeat(7)
    assert dec.stats.overruns == 1


def test_sequence_gaps_are_counted():
    dec = p.FrameDecoder()
    wire = b"".join(p.encode_frame(p.Heartbeat(), s) for s in (65534, 65535, 0, 3))
    assert len(list(dec.feed(wire))) == 4
    assert dec.stats.seq_gaps == 2


def test_encoder_numbers_frames_and_wraps():
    enc = p.FrameEncoder(first_seq=65535)
    dec = p.FrameDecoder()
    frames = list(dec.feed(enc.encode(p.Hello()) + enc.encode(p.Hello())))
    assert [f.seq for f in frames] == [65535, 0]


_channel = st.builds(p.ChannelReport, st.integers(0, 65535), st.integers(0, 65535), st.integers(0, 255),
                     st.integers(0, 255))
_messages = st.one_of(
    st.builds(p.Hello, st.integers(0, 65535)),
    st.builds(p.Config, st.integers(0, 65535), st.integers(0, 2**32 - 1)),
    st.builds(p.Ack, st.integers(0, 65535), st.integers(0, 255), st.integers(0, 255)),
    st.builds(p.MotorCommand, st.lists(st.integers(-32767, 32767), max_size=64).map(tuple)),
    st.builds(p.Heartbeat, st.integers(0, 2**32 - 1)),
    st.builds(p.SensorReport, st.integers(0, 2**32 - 1), st.integers(0, 255), st.integers(0, 65535),
              st.lists(_channel, max_size=64).map(tuple)),
    st.builds(p.Fault, st.integers(0, 2**32 - 1), st.integers(0, 255), st.integers(0, 255), st.integers(0, 65535)),
    st.builds(p.Estop, st.booleans()),
)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(_messages, st.integers(0, 65535))
def test_round_trip_of_any_message(msg, seq):
    wire = p.encode_frame(msg, seq)
    assert len(wire) <= p.MAX_WIRE_FRAME
    out = list(p.FrameDecoder().feed(wire))
    assert out == [p.Frame(seq, msg)]


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=2000), st.lists(st.integers(1, 64), max_size=40))
def test_random_bytes_never_crash_the_decoder(data, cuts):
    dec = p.FrameDecoder()
    pos = 0
    for c in cuts + [len(data)]:
        for item in dec.feed(data[pos:pos + c]):
            assert isinstance(item, (p.Frame, p.FrameError))
        pos += c
    # and it still decodes a good frame afterwards
    out = list(dec.feed(b"\x00" + p.encode_frame(p.Heartbeat(5), 9)))
    assert out[-1] == p.Frame(9, p.Heartbeat(5))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(_messages, st.integers(0, 65535), st.data())
def test_a_corrupted_frame_is_dropped_never_misread(msg, seq, data):
    wire = bytearray(p.encode_frame(msg, seq))
    i = data.draw(st.integers(0, len(wire) - 2))
    bit = data.draw(st.integers(0, 7))
    wire[i] ^= 1 << bit
    trailer = p.Frame(7, p.Fault(0xC0FFEE, 99))  # differs from every drawn message
    out = list(p.FrameDecoder().feed(bytes(wire) + p.encode_frame(trailer.message, trailer.seq)))
    frames = [x for x in out if isinstance(x, p.Frame)]
    assert frames == [trailer]  # one flipped bit is always caught; resynchronised on the next frame
