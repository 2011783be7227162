"""The wire protocol's frames: round trip, CRC rejection, resynchronization on a stream."""

from __future__ import annotations

import pytest

from backend.hardware import protocol as pr


def test_a_frame_round_trips_with_its_sequence_number_and_payload() -> None:
    state = pr.BoardState(1.5, 123.45e-6, 0.42, 0b1000001, 1.25, 0.0, pr.FLAG_PULSE_ACTIVE)
    frame = pr.encode(pr.MsgType.EXCHANGE | pr.REPLY, 0xDEADBEEF, pr.state_payload(state))
    assert len(frame) == pr.STATE_FRAME_SIZE
    decoded = pr.decode(frame)
    assert decoded.seq == 0xDEADBEEF
    assert decoded.msg_type == pr.MsgType.EXCHANGE | pr.REPLY
    assert pr.parse_state(decoded.payload) == state


def test_the_preallocated_exchange_request_equals_the_general_encoder() -> None:
    enc = pr.ExchangeEncoder()
    enc.pack(7, 2.5, 20.0, 2e-3, 1e-3)
    expected = pr.encode(pr.MsgType.EXCHANGE, 7, pr.EXCHANGE_REQ.pack(2.5, 20.0, 2e-3, 1e-3))
    assert bytes(enc.buf) == expected


@pytest.mark.parametrize("at", [0, 3, pr.HEADER_SIZE + 2, -1])
def test_any_flipped_byte_is_rejected(at: int) -> None:
    frame = bytearray(pr.encode(pr.MsgType.HEARTBEAT, 1, b"abc"))
    frame[at] ^= 0x10
    with pytest.raises(pr.ProtocolError):
        pr.decode(bytes(frame))


def test_a_corrupted_payload_is_a_crc_error_and_the_stream_recovers() -> None:
    good = pr.encode(pr.MsgType.READ_STATUS, 1)
    bad = bytearray(pr.encode(pr.MsgType.SET_VCM, 2, pr.SET_VCM_REQ.pack(3.0)))
    bad[pr.HEADER_SIZE] ^= 0xFF
    after = pr.encode(pr.MsgType.SET_VCM, 3, pr.SET_VCM_REQ.pack(1.0))
    stream = pr.StreamDecoder()
    stream.feed(good + bytes(bad) + after[:5])
    assert stream.next() == pr.Frame(pr.MsgType.READ_STATUS, 1, b"")
    with pytest.raises(pr.ProtocolError) as caught:
        stream.next()
    assert caught.value.kind == "crc"
    assert stream.next() is None  # the rest of the next frame is still on its way
    stream.feed(after[5:])
    assert stream.next() == pr.Frame(pr.MsgType.SET_VCM, 3, pr.SET_VCM_REQ.pack(1.0))


def test_garbage_before_a_frame_is_skipped() -> None:
    stream = pr.StreamDecoder()
    stream.feed(b"\x00\x01noise\xff" * 3 + pr.encode(pr.MsgType.HEARTBEAT, 9))
    frames = []
    for _ in range(10):
        try:
            frame = stream.next()
        except pr.ProtocolError:
            continue
        if frame is None:
            break
        frames.append(frame)
    assert frames == [pr.Frame(pr.MsgType.HEARTBEAT, 9, b"")]


def test_a_wrong_version_is_named() -> None:
    frame = bytearray(pr.encode(pr.MsgType.HEARTBEAT, 1))
    frame[2] = 9
    with pytest.raises(pr.ProtocolError, match="version 9"):
        pr.decode(bytes(frame))
