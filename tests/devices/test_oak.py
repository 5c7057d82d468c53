import numpy as np
import pytest

pytest.importorskip("depthai")

from abot_devices import open_source  # noqa: E402
from abot_devices.oak import OakSource  # noqa: E402


def _feed(n):
    rng = np.random.default_rng(0)
    return [(rng.integers(0, 255, (40, 64, 3), dtype=np.uint8), 1_000_000 + i * 33_333_333) for i in range(n)]


def test_host_only_pipeline_delivers_rgb_with_device_timestamps():
    feed = _feed(6)
    with OakSource(feed=feed, queue_size=16, feed_period_s=0.005) as cam:
        frames = list(cam)
    assert [f.index for f in frames] == list(range(6))
    for f, (img, t_ns) in zip(frames, feed, strict=True):
        assert np.array_equal(f.image, img)  # BGR on the wire, RGB out
        assert abs(f.t_ns - t_ns) < 1000  # microsecond resolution of the device clock
    assert cam.stats == {"frames": 6, "dropped": 0}


def test_slow_consumer_drops_oldest_and_counts():
    feed = _feed(40)
    with OakSource(feed=feed, queue_size=2, stall_timeout_s=1.0) as cam:
        import time

        time.sleep(0.5)  # the feeder outruns us: the bounded queue keeps only the newest
        frames = list(cam)
    assert frames and frames[-1].index == 39
    assert cam.stats["dropped"] == 40 - len(frames)


def test_oak_spec_parses():
    src = open_source("oak:1844301011B546F500")
    assert isinstance(src, OakSource) and src.device_id == "1844301011B546F500"
    assert open_source("oak").device_id is None
