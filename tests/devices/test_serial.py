import os
import time

import numpy as np
import pytest

pytest.importorskip("serial")

from abot_devices.serial_link import (  # noqa: E402
    FLAG_RESET,
    FRAME_SIZE,
    Decoder,
    OdomFrame,
    SerialOdometrySink,
    encode,
    mavlink_odometry,
)
from abot_edge.reconstructor import FrameResult  # noqa: E402
from abot_edge.se3 import make_T, rot_to_quat_xyzw, so3_exp  # noqa: E402


def _result(i, rng):
    T = make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 10)
    return FrameResult(index=i, timestamp=1.5 + i / 30, T_world_cam=T)


def test_frame_round_trip_and_size():
    f = OdomFrame(7, 123456789012, (1.25, -2.5, 3e3), (0.1, 0.2, 0.3, 0.927362), FLAG_RESET, 4242)
    b = encode(f)
    assert len(b) == FRAME_SIZE == 60 and b[:2] == b"\xab\x0e"
    (g,) = Decoder().feed(b)
    assert g.sequence == 7 and g.t_ns == 123456789012 and g.position == f.position and g.quality == 4242
    assert np.allclose(g.quat_xyzw, f.quat_xyzw, atol=1e-7)


def test_corruption_rejected_and_resynchronised(rng):
    frames = [OdomFrame(i, i * 1000, tuple(rng.normal(size=3)), (0, 0, 0, 1.0)) for i in range(5)]
    raw = [bytearray(encode(f)) for f in frames]
    raw[2][30] ^= 0x40  # flip a bit inside frame 2
    stream = b"\x00\xab\x17noise\xab" + b"".join(raw[:3]) + b"\xab\x0e\x01junk" + b"".join(raw[3:])
    dec = Decoder()
    got = []
    for k in range(0, len(stream), 7):  # arrives in pieces
        got += dec.feed(stream[k : k + 7])
    assert [f.sequence for f in got] == [0, 1, 3, 4]
    assert dec.stats["crc_errors"] >= 1
    assert got[0].position == frames[0].position


def _pty():
    master, slave = os.openpty()
    return master, os.ttyname(slave), slave


def _read_all(fd, n_bytes, timeout=10.0):
    buf, t0 = b"", time.monotonic()
    os.set_blocking(fd, False)
    while len(buf) < n_bytes and time.monotonic() - t0 < timeout:
        try:
            buf += os.read(fd, 65536)
        except BlockingIOError:
            time.sleep(0.005)
    return buf


def test_every_frame_sent_over_a_pty_is_decoded_bit_exact(rng):
    master, path, _slave = _pty()
    results = [_result(i, rng) for i in range(200)]
    with SerialOdometrySink(path, 921600, queue_size=512) as sink:
        for r in results:
            sink.put(r)
        data = _read_all(master, 200 * FRAME_SIZE)
    got = Decoder().feed(data)
    assert len(got) == 200 and sink.stats["dropped"] == 0
    for r, f in zip(results, got, strict=True):
        assert f.position == tuple(r.T_world_cam[:3, 3])  # float64 on the wire: bit-exact
        assert np.array_equal(np.float32(rot_to_quat_xyzw(r.T_world_cam[:3, :3])), np.float32(f.quat_xyzw))
        assert f.t_ns == int(round(r.timestamp * 1e9))
    assert [f.sequence for f in got] == list(range(200)) and got[0].flags & FLAG_RESET


def test_loop_url_and_mavlink_encoding(rng):
    from pymavlink.dialects.v20 import common as mavlink2

    sink = SerialOdometrySink("loop://", fmt="mavlink")
    r = _result(3, rng)
    sink.put(r)
    deadline = time.monotonic() + 5
    while sink.stats["sent"] < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    data = sink.ser.read(sink.ser.in_waiting)
    sink.close()
    mav = mavlink2.MAVLink(None)
    msgs = mav.parse_buffer(data)
    assert msgs and msgs[0].get_type() == "ODOMETRY"
    m = msgs[0]
    # FRD: forward = camera z, right = camera x, down = camera y
    assert np.allclose([m.x, m.y, m.z], r.T_world_cam[[2, 0, 1], 3], atol=1e-4)
    assert mavlink_odometry(r.T_world_cam, 0)[:1] == b"\xfd"  # MAVLink v2


def test_full_queue_drops_oldest_and_counts(rng):
    master, path, _slave = _pty()  # nobody reads: the port stalls once its buffer is full
    sink = SerialOdometrySink(path, queue_size=4, reconnect_s=0.05)
    t0 = time.monotonic()
    for i in range(3000):
        sink.put(_result(i, rng))
    assert time.monotonic() - t0 < 2.0  # put never blocks on the port
    time.sleep(0.3)
    s = sink.stats
    assert s["dropped"] > 0 and s["queued"] == 3000
    assert s["sent"] + s["dropped"] + len(sink.q) + 1 >= s["queued"] - 1  # each frame sent, dropped or pending
    os.close(master)
    sink._stop = True


@pytest.mark.filterwarnings("error::pytest.PytestUnhandledThreadExceptionWarning")  # the sink thread must live
def test_port_disappears_and_comes_back(tmp_path, rng):
    link = tmp_path / "robot"
    m1, p1, s1 = _pty()
    os.symlink(p1, link)
    sink = SerialOdometrySink(str(link), queue_size=64, reconnect_s=0.05)
    sink.put(_result(0, rng))
    assert len(Decoder().feed(_read_all(m1, FRAME_SIZE))) == 1
    os.close(m1)
    os.close(s1)  # the device is unplugged
    for i in range(1, 4):
        sink.put(_result(i, rng))
    time.sleep(0.3)
    m2, p2, _s2 = _pty()  # ...and plugged back in under the same name
    link.unlink()
    os.symlink(p2, link)
    got = Decoder().feed(_read_all(m2, 2 * FRAME_SIZE, timeout=5))
    sink.put(_result(4, rng))
    got += Decoder().feed(_read_all(m2, FRAME_SIZE, timeout=5))
    sink.close(timeout=1)
    assert sink.stats["reconnects"] >= 1
    assert got and got[-1].t_ns == int(round(_result(4, rng).timestamp * 1e9))


def test_crc_is_the_documented_ccitt_false():
    """CRC-16/CCITT-FALSE's standard check value: a robot-side decoder written
    from the documented protocol computes this, so ours must too."""
    from abot_devices.serial_link import crc16

    assert crc16(b"123456789") == 0x29B1
