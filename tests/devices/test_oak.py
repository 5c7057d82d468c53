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


def test_the_cameras_calibration_gives_the_focal_and_undistorts_its_frames():
    """The device's calibration at the requested size (DepthAI scales to
    cover and crops, as ``requestOutput`` does): ``focal_px`` is the
    undistorted pinhole's and the frames come through the shared
    ``Undistorter``; ``undistort=False`` leaves them as the camera gives them."""
    import depthai as dai
    from abot_devices.calibration import Undistorter
    from abot_devices.oak import calibration_from_dai

    h = dai.CalibrationHandler()
    h.setCameraIntrinsics(dai.CameraBoardSocket.CAM_A, [[1000, 0, 960], [0, 1000, 540], [0, 0, 1]], 1920, 1080)
    h.setDistortionCoefficients(dai.CameraBoardSocket.CAM_A, [-0.2, 0.05] + [0.0] * 12)
    c = calibration_from_dai(h, 64, 40)
    assert c.size == (64, 40) and c.K[0, 0] == pytest.approx(1000 * 40 / 1080, rel=1e-4) and c.distorted
    feed = _feed(3)
    with OakSource(feed=feed, queue_size=16, calibration=c) as cam:
        frames = list(cam)
    und = Undistorter(c)
    assert cam.focal_px == pytest.approx(und.focal_px) and cam.stats["calibration"]["size"] == [64, 40]
    for f, (img, _) in zip(frames, feed, strict=True):
        np.testing.assert_array_equal(f.image, und(img))
    with OakSource(feed=feed, queue_size=16, calibration=c, undistort=False) as cam:
        frames = list(cam)
    assert cam.focal_px == pytest.approx(c.K[0, 0])
    assert all(np.array_equal(f.image, img) for f, (img, _) in zip(frames, feed, strict=True))
    assert OakSource(feed=feed).focal_px is None  # a replay without a calibration knows no focal
