import os
import threading
import time

import pytest

pytest.importorskip("serial")

from abot_devices.serial_link import Decoder, SerialOdometrySink  # noqa: E402
from abot_edge import StreamingReconstructor  # noqa: E402
from abot_sim import SimCamera  # noqa: E402


@pytest.mark.slow
def test_soak_10k_sim_frames_through_sdk_to_serial(tiny_package):
    """source -> SDK (tiny, pose-only) -> serial over a pty: every frame is
    either decoded on the robot side or counted as dropped by the sink."""
    n = 10_000
    master, slave = os.openpty()
    dec, got, stop = Decoder(), [], threading.Event()

    def reader():
        os.set_blocking(master, False)
        while not stop.is_set():
            try:
                got.extend(dec.feed(os.read(master, 65536)))
            except BlockingIOError:
                time.sleep(0.002)

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    cam = SimCamera("loop", n_frames=n, width=196, height=112, seed=5)
    with (
        StreamingReconstructor(tiny_package, pose_only=True) as rec,
        SerialOdometrySink(os.ttyname(slave), 921600, queue_size=64) as sink,
    ):
        for frame in cam:
            sink.put(rec.step(frame.image, timestamp=frame.t_ns * 1e-9))
    time.sleep(0.5)
    stop.set()
    th.join()
    s = sink.stats
    assert s["queued"] == n and rec.stats["frames"] == n
    assert len(got) == s["sent"] and s["sent"] + s["dropped"] == n
    assert [f.sequence for f in got] == list(range(len(got)))  # nothing lost on the wire
    assert dec.stats["crc_errors"] == 0
