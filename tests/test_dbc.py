"""The DBC against the byte tables of spec/dio-dump.md, message by message.

Each frame is packed by hand with ``struct`` straight from the spec's table (byte offsets,
types, scales); the project's DBC must decode it, through both cantools and the vectorised
codec, to the physical values that were packed. Tolerance: half a raw step of the field
(the value is exactly representable after rounding to the scale).
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from processing.bus.codec import decode_message, encode_message, load_bus


def int24(v: int) -> bytes:
    return int(v).to_bytes(3, "little", signed=True)


def frame(fmt: str, *raw) -> bytes:
    return struct.pack(fmt, *raw)


# (message, id, payload built from the spec's table, expected physical values)
CASES = [
    ("IMU_RATE", 0x100, frame("<BBhhh", 7, 1, round(12.345 / 0.005), round(-3.2 / 0.005),
                              round(100.0 / 0.005)),
     {"seq": 7, "status": 1, "P": 12.345, "Q": -3.2, "R": 100.0}),
    ("IMU_ACCEL", 0x101, frame("<BBhhh", 7, 3, round(0.5 / 0.002), round(-1.234 / 0.002),
                               round(-9.806 / 0.002)),
     {"seq": 7, "status": 3, "ax": 0.5, "ay": -1.234, "az": -9.806}),
    ("IMU_STATUS", 0x102, frame("<hHI", round(31.5 / 0.01), 0x0102, 4_000_000_000),
     {"temperature": 31.5, "bit_flags": 0x0102, "cycle_counter": 4_000_000_000}),
    ("GPS1_TIME", 0x200, frame("<HIBB", 2417, 345_600_200, 9, 3),
     {"week": 2417, "tow_ms": 345_600_200, "sats_used": 9, "fix": 3}),
    ("GPS1_VEL", 0x201, int24(round(101.234 / 0.001)) + int24(round(-55.5 / 0.001))
     + struct.pack("<h", round(-5.08 / 0.001)),
     {"vn": 101.234, "ve": -55.5, "vd": -5.08}),
    ("GPS1_POS1", 0x202, frame("<ii", round(22.3080123 / 1e-7), round(113.9185432 / 1e-7)),
     {"lat": 22.3080123, "lon": 113.9185432}),
    ("GPS1_POS2", 0x203, frame("<iHH", round(1523.456 / 0.001), round(1.25 / 0.01),
                               round(0.035 / 0.001)),
     {"height": 1523.456, "hacc": 1.25, "sacc": 0.035}),
    ("GPS1_SV", 0x204, frame("<BBhhh", 17, 201, round(0.5 * 32767), round(-0.25 * 32767),
                             round(-0.8 * 32767)),
     {"prn": 17, "epoch_tag": 201, "los_n": 0.5, "los_e": -0.25, "los_d": -0.8}),
    ("GPS1_PHASE", 0x205, frame("<BBBBI", 17, 201, 4, round(45.25 / 0.25),
                                round(16_000_123.5 * 256)),
     {"prn": 17, "epoch_tag": 201, "lock_count": 4, "cn0": 45.25, "phase": 16_000_123.5}),
    ("GPS2_TIME", 0x210, frame("<HIBB", 2417, 200, 8, 4),
     {"week": 2417, "tow_ms": 200, "sats_used": 8, "fix": 4}),
    ("GPS2_VEL", 0x211, int24(-8_388_608) + int24(8_388_607) + struct.pack("<h", 32767),
     {"vn": -8388.608, "ve": 8388.607, "vd": 32.767}),
    ("GPS2_POS1", 0x212, frame("<ii", round(-33.9 / 1e-7), round(-151.2 / 1e-7)),
     {"lat": -33.9, "lon": -151.2}),
    ("GPS2_POS2", 0x213, frame("<iHH", round(-25.0 / 0.001), 65535, 0),
     {"height": -25.0, "hacc": 655.35, "sacc": 0.0}),
    ("GPS2_SV", 0x214, frame("<BBhhh", 3, 0, 32767, 0, -32767),
     {"prn": 3, "epoch_tag": 0, "los_n": 1.0, "los_e": 0.0, "los_d": -1.0}),
    ("GPS2_PHASE", 0x215, frame("<BBBBI", 3, 0, 255, 255, 0xFFFFFFFF),
     {"prn": 3, "epoch_tag": 0, "lock_count": 255, "cn0": 63.75,
      "phase": 0xFFFFFFFF / 256}),
    ("ADP_PRESS", 0x300, frame("<BBhhh", 250, 0b011, round(5123.5 / 0.5), round(-61.25 / 0.25),
                               round(12.75 / 0.25)),
     {"seq": 250, "status": 3, "q": 5123.5, "p_alpha": -61.25, "p_beta": 12.75}),
    ("ADP_MET", 0x301, frame("<IhBB", round(101325.12 / 0.01), round(24.565 / 0.005),
                             round(67.5 / 0.5), 250),
     {"static_pressure": 101325.12, "thermistor": 24.565, "rh": 67.5, "seq": 250}),
    ("ADP_ACCEL", 0x302, frame("<BBhhh", 12, 1, round(0.3 / 0.002), round(1.1 / 0.002),
                               round(-9.74 / 0.002)),
     {"seq": 12, "status": 1, "ax": 0.3, "ay": 1.1, "az": -9.74}),
    ("CPM_ATT", 0x400, frame("<hhHH", round(-45.12 / 0.01), round(3.5 / 0.01),
                             round(359.99 / 0.01), 54_321),
     {"roll": -45.12, "pitch": 3.5, "heading": 359.99, "tow_ms_low16": 54_321}),
    ("CPM_WIND", 0x401, frame("<hhhH", round(-12.34 / 0.01), round(5.67 / 0.01),
                              round(-0.89 / 0.01), round(101.23 / 0.01)),
     {"u": -12.34, "v": 5.67, "w": -0.89, "tas": 101.23}),
    ("CPM_MET", 0x402, frame("<hHI", round(-12.5 / 0.01), round(85.25 / 0.01),
                             round(70012.34 / 0.01)),
     {"temperature": -12.5, "rh": 85.25, "static_pressure": 70012.34}),
    ("DIO_STATUS", 0x500, frame("<BBIH", 1, 2, 7_654_321, 17),
     {"logging": 1, "file_index": 2, "free_kib": 7_654_321, "frames_dropped": 17}),
]


def test_every_spec_message_is_in_the_dbc():
    bus = load_bus()
    assert {c[0]: c[1] for c in CASES} == {m.name: m.frame_id for m in bus.by_id.values()}
    assert all(m.length == 8 for m in bus.by_id.values())


@pytest.mark.parametrize("name,frame_id,payload,expected", CASES, ids=[c[0] for c in CASES])
def test_hand_packed_frame_decodes_to_spec_values(name, frame_id, payload, expected):
    bus = load_bus()
    msg = bus.by_id[frame_id]
    assert msg.name == name
    decoded = decode_message(msg, np.frombuffer(payload, np.uint8).reshape(1, 8))
    for sig, value in expected.items():
        step = msg.signal(sig).scale
        assert decoded[sig][0] == pytest.approx(value, abs=step / 2 + 1e-12), sig
    # cantools, reading the same DBC, agrees with the vectorised codec.
    import cantools

    db = cantools.database.load_file(bus.path)
    ref = db.decode_message(frame_id, payload, decode_choices=False, scaling=True)
    for sig, value in ref.items():
        assert decoded[sig][0] == pytest.approx(value, abs=1e-9), sig


@pytest.mark.parametrize("name,frame_id,payload,expected", CASES, ids=[c[0] for c in CASES])
def test_encode_reproduces_the_hand_packed_bytes(name, frame_id, payload, expected):
    msg = load_bus().by_id[frame_id]
    out, saturated = encode_message(msg, {k: np.array([v]) for k, v in expected.items()})
    assert bytes(out[0]) == payload
    assert not saturated[0]


def test_encode_saturates_and_flags_out_of_range():
    msg = load_bus().by_name["IMU_RATE"]
    out, saturated = encode_message(msg, {"P": np.array([500.0, 1.0])})
    dec = decode_message(msg, out)
    assert saturated.tolist() == [True, False]
    assert dec["P"][0] == pytest.approx(32767 * 0.005)
