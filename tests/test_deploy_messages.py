"""deploy/messages.py: wire format round trips, rejection reasons, and fuzzing of every decoder."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cmrl_ti.deploy import messages as m

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "policies" / "cmrl"


def h(seq=0):
    return m.header(seq, 123)


SAMPLES = [
    m.depth_frame(np.full((4, 6), 2.5), 3, 99),
    m.Odometry(h(), (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (0.0, 0.1, 1.5), (0.0, 0.0, 0.2)),
    m.Goal(h(), 7, (0.0, 29.0, 3.0)),
    m.Command(h(), 7, (1.0, -0.5, 0.2), 0.3, 42),
    m.Setpoint(h(), 7, "track", (0.0, 1.0, 3.0), (0.0, 1.0, 0.0), (0.0, 0.5, 0.0), 1.57, 0.0, (1.0, 0.0, 0.0, 0.0), 7.1),
    m.Status(h(), "shaper", "track", 100.0, 1.2, {"decode": 2}, "ok"),
    m.FlightReport(h(), 7, "arrive", 12.5, 28.3),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda x: type(x).__name__)
def test_encode_decode_round_trip(msg):
    kind = next(k for k, t in m.TYPES.items() if isinstance(msg, t))
    assert m.decode(kind, m.encode(msg)) == msg


def test_depth_frame_millimetres_round_trip():
    d = np.array([[0.0, 1.2345, np.nan], [11.0, -1.0, 65.6]])
    mm = m.depth_mm_array(m.depth_frame(d, 0, 0))
    assert mm.tolist() == [[0, 1234, 0], [11000, 0, 65535]]


@pytest.mark.parametrize("bad, reason", [
    (m.Goal(m.Header(2, 0, 0), 1, (0.0, 0.0, 0.0)), "version"),
    (m.Goal(h(), 1, (float("nan"), 0.0, 0.0)), "nonfinite"),
    (m.Command(h(), 1, (1e9, 0.0, 0.0), 0.0, 0), "range"),
    (m.DepthFrame(h(), 4, 4, b"\x00" * 30), "size"),
    (m.DepthFrame(h(), 0, 4, b""), "size"),
    (m.Odometry(h(), (0.0, 0.0, 0.0), (0.0, float("inf"), 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), "nonfinite"),
])
def test_invalid_messages_are_rejected_with_a_reason(bad, reason):
    kind = next(k for k, t in m.TYPES.items() if isinstance(bad, t))
    with pytest.raises(m.MessageError) as err:
        m.decode(kind, m.encode(bad))
    assert err.value.reason == reason


@settings(max_examples=300, deadline=None)
@given(kind=st.sampled_from(sorted(m.TYPES)), payload=st.binary(max_size=300))
def test_decoders_never_raise_anything_but_message_error_on_random_bytes(kind, payload):
    try:
        m.decode(kind, payload)
    except m.MessageError:
        pass


@settings(max_examples=200, deadline=None)
@given(kind=st.sampled_from(sorted(m.TYPES)), index=st.integers(0, len(SAMPLES) - 1),
       flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)), max_size=4))
def test_decoders_survive_corrupted_valid_messages(kind, index, flips):
    data = bytearray(m.encode(SAMPLES[index]))
    for pos, x in flips:
        data[pos % len(data)] ^= x
    try:
        msg = m.decode(kind, bytes(data))
    except m.MessageError:
        return
    assert isinstance(msg, m.TYPES[kind])  # what gets through is typed and validated


@settings(max_examples=200, deadline=None)
@given(vals=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=4, max_size=4))
def test_commands_with_any_floats_are_valid_or_rejected(vals):
    cmd = m.Command(h(), 0, tuple(vals[:3]), vals[3], 0)
    try:
        out = m.decode("cmd", m.encode(cmd))
    except m.MessageError:
        assert not all(math.isfinite(v) and abs(v) <= m.MAX_ACCEL_MPS2 for v in vals[:3]) or not (
            math.isfinite(vals[3]) and abs(vals[3]) <= m.MAX_RATE_RADPS)
        return
    assert all(math.isfinite(v) for v in out.acc_mps2)
