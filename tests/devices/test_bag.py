"""ROS bags and MCAP files as sources: bags the test writes with rosbags from
simulated frames (ROS 1, ROS 2 sqlite3 and MCAP; raw and compressed images)
stream the same frames, stamps and poses as a folder of the same images."""

import json

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")
from abot_cli import main  # noqa: E402
from abot_devices import open_source  # noqa: E402
from abot_devices.bag import BagSource, image_from_msg, list_topics  # noqa: E402
from abot_edge import SourceError  # noqa: E402
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

N = 8
T0 = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def frames():
    from abot_sim import SimCamera

    cam = SimCamera("room", "handheld", n_frames=N, width=96, height=64, seed=3, fps=15.0)
    return [f.image for f in cam], cam.K


def _header(ts, t_ns):
    T = ts.types
    sec, nsec = divmod(t_ns, 1_000_000_000)
    stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    ros1 = "seq" in T["std_msgs/msg/Header"].__dataclass_fields__
    return T["std_msgs/msg/Header"](**({"seq": 0} if ros1 else {}), stamp=stamp, frame_id="cam")


def _msgs(ts, img, kind: str, t_ns: int, bad: bool = False):
    T = ts.types
    header = _header(ts, t_ns)
    h, w = img.shape[:2]
    if kind == "compressed":
        ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        return T["sensor_msgs/msg/CompressedImage"](header=header, format="png", data=buf.ravel())
    enc = "yuv422" if bad else kind
    data = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if kind == "bgr8" else img
    step = w * 3 + 4  # rows padded, as some drivers do
    rows = np.zeros((h, step), np.uint8)
    rows[:, : w * 3] = data.reshape(h, w * 3)
    return T["sensor_msgs/msg/Image"](
        header=header, height=h, width=w, encoding=enc, is_bigendian=0, step=step, data=rows.ravel()
    )


def _info(ts, K, w, h, t_ns, D=(0.0, 0.0, 0.0, 0.0, 0.0)):
    T = ts.types
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    P = np.hstack([K, np.zeros((3, 1))])
    mats = {"d": np.array(D), "k": K.ravel(), "r": np.eye(3).ravel(), "p": P.ravel()}
    if "D" in T["sensor_msgs/msg/CameraInfo"].__dataclass_fields__:  # ROS 1 spells them in capitals
        mats = {k.upper(): v for k, v in mats.items()}
    return T["sensor_msgs/msg/CameraInfo"](
        header=_header(ts, t_ns),
        height=h,
        width=w,
        distortion_model="plumb_bob",
        binning_x=0,
        binning_y=0,
        roi=roi,
        **mats,
    )


def write_bag(
    path, frames, kind="rgb8", ros=2, storage=StoragePlugin.SQLITE3, bad=(), info=True, extra_topic=False, **info_kw
):
    imgs, K = frames
    ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    mt = "sensor_msgs/msg/CompressedImage" if kind == "compressed" else "sensor_msgs/msg/Image"
    topic = "/cam/image_raw" + ("/compressed" if kind == "compressed" else "")
    w = Writer1(path) if ros == 1 else Writer2(path, version=9, storage_plugin=storage)
    ser = ts.serialize_ros1 if ros == 1 else ts.serialize_cdr
    with w:
        c_img = w.add_connection(topic, mt, typestore=ts)
        c_inf = w.add_connection("/cam/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts) if info else None
        c_x = w.add_connection("/imu", "std_msgs/msg/String", typestore=ts) if extra_topic else None
        for i, img in enumerate(imgs):
            t = T0 + i * 66_666_667
            if c_inf is not None:
                iw, ih = info_kw.get("wh") or (img.shape[1], img.shape[0])
                msg = _info(ts, K, iw, ih, t, **({"D": info_kw["D"]} if "D" in info_kw else {}))
                w.write(c_inf, t, ser(msg, c_inf.msgtype))
            w.write(c_img, t + 5_000_000, ser(_msgs(ts, img, kind, t, bad=i in bad), mt))
            if c_x is not None:
                w.write(c_x, t, ser(ts.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"))
    return topic


@pytest.mark.parametrize(
    "kind,ros,storage",
    [
        ("rgb8", 1, None),
        ("bgr8", 2, StoragePlugin.SQLITE3),
        ("compressed", 2, StoragePlugin.MCAP),
        ("compressed", 1, None),
    ],
)
def test_bag_streams_the_frames_with_header_stamps_and_camera_info(tmp_path, frames, kind, ros, storage):
    path = tmp_path / ("rec.bag" if ros == 1 else "rec")
    topic = write_bag(path, frames, kind, ros, storage)
    src = open_source(str(path))
    assert isinstance(src, BagSource) and src.topic == topic
    got = list(src)
    assert len(got) == N
    assert [f.t_ns for f in got] == [T0 + i * 66_666_667 for i in range(N)]  # header stamps, not receive times
    for f, want in zip(got, frames[0], strict=True):
        np.testing.assert_array_equal(f.image, want)
    np.testing.assert_allclose(src.stats["camera_info"]["K"], frames[1])
    assert {t["topic"] for t in list_topics(path)} == {topic, "/cam/camera_info"}


@pytest.mark.parametrize("wh", [None, (0, 0)])
def test_camera_info_gives_the_focal_and_undistorts_and_a_calibration_replaces_it(tmp_path, frames, wh):
    """A CameraInfo with distortion: the frames come undistorted (the shared
    ``Undistorter``) and ``focal_px`` is its pinhole's, known before the
    first frame (a CameraInfo that leaves its size at 0 x 0: the frames');
    a calibration passed in takes the CameraInfo's place."""
    from abot_devices.calibration import Calibration, Undistorter

    imgs, K = frames
    D = (-0.12, 0.02, 0.0, 0.0, 0.0)
    write_bag(tmp_path / "rec.bag", frames, "rgb8", 1, D=D, wh=wh)
    src = BagSource(tmp_path / "rec.bag")
    und = Undistorter(Calibration(K, D, (96, 64)))
    assert src.focal_px == pytest.approx(und.focal_px) and und.focal_px != pytest.approx(K[0, 0], rel=1e-3)
    got = list(src)
    assert len(got) == N and src.stats["undistorted_K"] == und.K.tolist()
    for f, raw in zip(got, imgs, strict=True):
        np.testing.assert_array_equal(f.image, und(raw))
        assert not np.array_equal(f.image, raw)
    mine = Calibration(K * [[1.1], [1.1], [1]], np.zeros(5), (96, 64), origin="mine.yaml")
    src = open_source(str(tmp_path / "rec.bag"), calibration=mine)
    assert src.focal_px == pytest.approx(1.1 * K[0, 0]) and src.stats["calibration"]["origin"] == "mine.yaml"
    assert all(np.array_equal(f.image, raw) for f, raw in zip(src, imgs, strict=True))
    assert BagSource(tmp_path / "rec.bag", undistort=False).focal_px == pytest.approx(K[0, 0])


def test_a_bare_mcap_file_reads_like_its_bag(tmp_path, frames):
    write_bag(tmp_path / "r2", frames, "rgb8", 2, StoragePlugin.MCAP)
    (mcap,) = (tmp_path / "r2").glob("*.mcap")
    got = list(open_source(str(mcap)))
    assert len(got) == N and np.array_equal(got[3].image, frames[0][3])


def test_run_on_a_bag_equals_run_on_the_same_frames_as_a_folder(tiny_package, tmp_path, frames):
    write_bag(tmp_path / "rec.bag", frames, "rgb8", 1, extra_topic=True)
    folder = tmp_path / "folder"
    folder.mkdir()
    lines = []
    for i, img in enumerate(frames[0]):
        cv2.imwrite(str(folder / f"{i:04d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        lines.append(f"{i:04d}.png {T0 + i * 66_666_667}")
    (folder / "timestamps.txt").write_text("\n".join(lines) + "\n")
    outs = []
    # the bag's CameraInfo gives the track solve its focal (--focal auto); the folder is told it
    for src, focal in ((tmp_path / "rec.bag", "auto"), (folder, str(frames[1][0, 0]))):
        out = tmp_path / f"out_{src.name}"
        argv = ["run", str(src), "--model", str(tiny_package), "--out", str(out), "--pose-only", "--focal", focal]
        assert main(argv) == 0
        outs.append((out / "trajectory_tum.txt").read_text())
    assert outs[0] == outs[1] and len(outs[0].splitlines()) >= N
    s = json.loads((tmp_path / "out_rec.bag" / "summary.json").read_text())
    assert s["source_stats"]["topic"] == "/cam/image_raw" and s["source_stats"]["camera_info"]["width"] == 96
    assert s["focal_from"] == "camera" and s["focal_px"] == pytest.approx(frames[1][0, 0])


def test_bad_messages_are_counted_and_a_bag_that_dies_keeps_what_came_before(
    tiny_package, tmp_path, frames, monkeypatch, capsys
):
    write_bag(tmp_path / "rec.bag", frames, "rgb8", 1, bad=(2,))
    src = BagSource(tmp_path / "rec.bag")
    assert len(list(src)) == N - 1 and src.stats["bad_messages"] == 1
    # a truncated ROS 1 bag has lost its index: a clear error before anything runs
    data = (tmp_path / "rec.bag").read_bytes()
    (tmp_path / "cut.bag").write_bytes(data[: len(data) // 2])
    assert main(["run", str(tmp_path / "cut.bag"), "--model", str(tiny_package), "--out", str(tmp_path / "x")]) == 2
    assert "not a readable bag" in capsys.readouterr().err
    # a bag that dies mid-stream (a disk error, a damaged chunk): every frame before it is on disk
    from rosbags.highlevel import AnyReader

    real = AnyReader.messages

    def dying(self, *a, **kw):
        for k, m in enumerate(real(self, *a, **kw)):
            if k == 4:
                raise OSError("read error")
            yield m

    monkeypatch.setattr(AnyReader, "messages", dying)
    write_bag(tmp_path / "ok.bag", frames, "rgb8", 1, info=False)
    out = tmp_path / "o"
    assert main(["run", str(tmp_path / "ok.bag"), "--model", str(tiny_package), "--out", str(out), "--pose-only"]) == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "source failed" and "died after 4 messages" in s["error"]
    rows = [ln for ln in (out / "trajectory_tum.txt").read_text().splitlines() if not ln.startswith("#")]
    assert len(rows) == s["frames"] == 4


def test_errors_name_the_topics_and_the_fix(tmp_path, frames, capsys):
    write_bag(tmp_path / "a.bag", frames, "rgb8", 1)
    with pytest.raises(SourceError, match="image topics: /cam/image_raw"):
        BagSource(tmp_path / "a.bag", topic="/nope")
    write_bag(tmp_path / "b", frames, "rgb8", 2)
    assert main(["run", str(tmp_path / "b"), "--list-topics"]) == 0
    assert "/cam/image_raw\tsensor_msgs/msg/Image\t8" in capsys.readouterr().out
    with pytest.raises(SourceError, match="--topic"):
        open_source(str(tmp_path), topic="/cam/image_raw")
    ts = get_typestore(Stores.ROS1_NOETIC)
    with Writer1(tmp_path / "imu.bag") as w:
        c = w.add_connection("/imu", "std_msgs/msg/String", typestore=ts)
        w.write(c, T0, ts.serialize_ros1(ts.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"))
    with pytest.raises(SourceError, match="no sensor_msgs Image or CompressedImage topic .*topics: /imu"):
        BagSource(tmp_path / "imu.bag")
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all")
    with pytest.raises(SourceError, match="not a readable bag"):
        BagSource(tmp_path / "junk.bag")


def test_image_encodings():
    class M:
        pass

    rgb = np.random.default_rng(0).integers(0, 255, (4, 6, 3), np.uint8)
    m = M()
    m.height, m.width, m.is_bigendian = 4, 6, 0
    m.encoding, m.step, m.data = "mono16", 12, (np.arange(24, dtype="<u2") * 1000).view(np.uint8)
    assert image_from_msg(m, "sensor_msgs/msg/Image")[0, 1, 0] == 1000 >> 8
    m.encoding, m.step, m.data = "rgba8", 24, np.dstack([rgb, np.full((4, 6), 7, np.uint8)]).ravel()
    np.testing.assert_array_equal(image_from_msg(m, "sensor_msgs/msg/Image"), rgb)
    bayer = np.zeros((4, 6), np.uint8)
    bayer[0::2, 0::2] = 200  # R sites of an RGGB mosaic
    m.encoding, m.step, m.data = "bayer_rggb8", 6, bayer.ravel()
    out = image_from_msg(m, "sensor_msgs/msg/Image")
    assert out[1, 1, 0] > out[1, 1, 2]  # red comes out red
    m.encoding = "yuv422"
    with pytest.raises(ValueError, match="not supported"):
        image_from_msg(m, "sensor_msgs/msg/Image")
