"""The wire protocol's frames: round trip, CRC rejection, resynchronization on a stream, plans
and readings, and another version named."""

from __future__ import annotations

import numpy as np
import pytest

from backend.hardware import protocol as pr


def _state(n_readings: int = 1) -> bytes:
    head = pr.BoardState(1234, 1.234, 0b1000001, pr.FLAG_PULSE_ACTIVE, 7, 9, 1, 42, 250)
    readings = b"".join(
        pr.READING.pack(123.45e-6 + k * 10e-9, 0.42, 1.25, 0.0, 0, k) for k in range(n_readings)
    )
    return pr.state_payload(head, readings, n_readings)


def test_a_frame_round_trips_with_its_sequence_number_and_payload() -> None:
    frame = pr.encode(pr.MsgType.EXCHANGE | pr.REPLY, 0xDEADBEEF, _state(3))
    decoded = pr.decode(frame)
    assert decoded.seq == 0xDEADBEEF
    assert decoded.msg_type == pr.MsgType.EXCHANGE | pr.REPLY
    state, n = pr.parse_state(decoded.payload)
    assert n == 3 and state.tick == 1234 and state.plan_left == 42
    position, _, _, _, _, depth = pr.READING.unpack_from(
        decoded.payload, pr.STATE_HEAD.size + 2 * pr.READING.size
    )
    assert position == pytest.approx(123.47e-6) and depth == 2


def test_a_plan_packs_its_commands_as_int16_and_parses_back() -> None:
    enc = pr.ExchangeEncoder()
    volts = np.array([2.5, -1.0, 9.99, -10.0, 0.0003])
    frame = bytes(enc.pack(7, 100, 0, 100, volts, 5, 3, 101, 20.0, 1e-3))
    decoded = pr.decode(frame)
    plan = pr.parse_plan(decoded.payload)
    assert (plan.have_tick, plan.start, plan.length, plan.pulse_id, plan.pulse_tick) == (
        100,
        100,
        5,
        3,
        101,
    )
    assert plan.pulse_amplitude_v == pytest.approx(20.0)
    np.testing.assert_allclose(plan.vcm_counts / pr.VCM_COUNTS_PER_V, volts, atol=0.5e-3)


def test_a_plan_longer_than_the_limit_is_refused_by_name() -> None:
    payload = pr.EXCHANGE_HEAD.pack(0, 0, 0, pr.MAX_PLAN + 1, 0, 0, 0.0, 0.0)
    with pytest.raises(pr.ProtocolError, match="plan of 201 commands"):
        pr.parse_plan(payload + b"\0\0" * (pr.MAX_PLAN + 1))


@pytest.mark.parametrize("at", [0, 3, pr.HEADER_SIZE + 2, -1])
def test_any_flipped_byte_is_rejected(at: int) -> None:
    frame = bytearray(pr.encode(pr.MsgType.HEARTBEAT, 1, b"abc"))
    frame[at] ^= 0x10
    with pytest.raises(pr.ProtocolError):
        pr.decode(bytes(frame))


def test_a_corrupted_payload_is_a_crc_error_and_the_stream_recovers() -> None:
    good = pr.encode(pr.MsgType.READ_STATUS, 1)
    control = pr.CONTROL_REQ.pack(pr.ControlOp.CLEAR_LATCHED, 0, 0.0)
    bad = bytearray(pr.encode(pr.MsgType.CONTROL, 2, control))
    bad[pr.HEADER_SIZE] ^= 0xFF
    after = pr.encode(pr.MsgType.CONTROL, 3, control)
    stream = pr.StreamDecoder()
    stream.feed(good + bytes(bad) + after[:5])
    assert stream.next() == pr.Frame(pr.MsgType.READ_STATUS, 1, b"")
    with pytest.raises(pr.ProtocolError) as caught:
        stream.next()
    assert caught.value.kind == "crc"
    assert stream.next() is None  # the rest of the next frame is still on its way
    stream.feed(after[5:])
    assert stream.next() == pr.Frame(pr.MsgType.CONTROL, 3, control)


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


def test_a_frame_of_another_version_is_named_and_skipped_whole() -> None:
    old = bytearray(pr.encode(pr.MsgType.HEARTBEAT, 5, b"xyz"))
    old[2] = 1
    stream = pr.StreamDecoder()
    stream.feed(bytes(old) + pr.encode(pr.MsgType.HEARTBEAT, 6))
    with pytest.raises(pr.ProtocolError, match="version 1 is not supported") as caught:
        stream.next()
    assert caught.value.kind == "version" and caught.value.version == 1
    assert stream.last_bad_seq == 5
    assert stream.next() == pr.Frame(pr.MsgType.HEARTBEAT, 6, b"")
