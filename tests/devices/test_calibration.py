"""Calibration files (ROS camera_info, OpenCV, Kalibr, EuRoC) and the
undistortion every source shares: the files the test writes parse to the
same camera, a distorted image comes back straight, frames of another size
are fitted to the calibration, and `run --calib` gives the track solve the
camera's focal."""

import json

import cv2
import numpy as np
import pytest
from abot_cli import main
from abot_devices import open_source
from abot_devices.calibration import Calibrated, Calibration, Undistorter, load_calibration, pinhole_of
from abot_edge import SourceError

K = np.array([[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1.0]])
D = np.array([-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
SIZE = (752, 480)

ROS = """image_width: 752
image_height: 480
camera_name: cam0
camera_matrix:
  rows: 3
  cols: 3
  data: [458.654, 0.0, 367.215, 0.0, 457.296, 248.375, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 4
  data: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
"""

KALIBR = """cam0:
  T_cam_imu:
  - [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975]
  - [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768]
  - [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
  distortion_model: radtan
  intrinsics: [458.654, 457.296, 367.215, 248.375]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
cam1:
  camera_model: pinhole
  distortion_coeffs: [0.0, 0.0, 0.0, 0.0]
  distortion_model: radtan
  intrinsics: [400.0, 400.0, 376.0, 240.0]
  resolution: [752, 480]
"""


def _opencv_file(path):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", SIZE[0])
    fs.write("image_height", SIZE[1])
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", D.reshape(1, -1))
    fs.release()
    return path


def test_the_usual_calibration_files_give_the_same_camera(tmp_path):
    (tmp_path / "ros.yaml").write_text(ROS)
    (tmp_path / "kalibr.yaml").write_text(KALIBR)
    files = [
        tmp_path / "ros.yaml",
        tmp_path / "kalibr.yaml",
        _opencv_file(tmp_path / "ocv.yaml"),
        _opencv_file(tmp_path / "ocv.xml"),
        _opencv_file(tmp_path / "ocv.json"),
    ]
    for f in files:
        c = load_calibration(f)
        np.testing.assert_allclose(c.K, K, err_msg=str(f))
        np.testing.assert_allclose(c.D, D, err_msg=str(f))
        assert c.size == SIZE and not c.fisheye, f
    cam1 = load_calibration(f"{tmp_path / 'kalibr.yaml'}#cam1")
    assert cam1.K[0, 0] == 400.0 and not cam1.distorted and cam1.origin.endswith("#cam1")
    fish = tmp_path / "fish.yaml"
    fish.write_text(KALIBR.replace("radtan", "equidistant", 1))
    assert load_calibration(fish).fisheye


def test_bad_calibration_files_say_what_is_wrong(tmp_path):
    cases = {
        "missing.yaml": None,
        "broken.yaml": "a: [1, 2\n b: }",
        "empty.yaml": "camera_name: x\n",
        "k8.yaml": ROS.replace("data: [458.654, 0.0, 367.215, 0.0,", "data: [458.654, 0.0, 367.215,"),
        "omni.yaml": KALIBR.replace("camera_model: pinhole", "camera_model: omni", 1),
        "model.yaml": ROS.replace("plumb_bob", "division"),
        "zero.yaml": ROS.replace("458.654", "0.0"),
    }
    want = {
        "missing.yaml": "does not exist",
        "broken.yaml": "does not parse",
        "empty.yaml": "no camera intrinsics",
        "k8.yaml": "8 numbers, not 9",
        "omni.yaml": "camera model 'omni' is not supported",
        "model.yaml": "distortion model 'division' is not supported",
        "zero.yaml": "positive focal",
    }
    for name, text in cases.items():
        if text is not None:
            (tmp_path / name).write_text(text)
        with pytest.raises(SourceError, match=want[name]):
            load_calibration(tmp_path / name)
    (tmp_path / "kalibr.yaml").write_text(KALIBR)
    with pytest.raises(SourceError, match="no camera 'cam7'.*cam0, cam1"):
        load_calibration(f"{tmp_path / 'kalibr.yaml'}#cam7")


def _checkerboard(w, h, sq=24):
    y, x = np.mgrid[0:h, 0:w]
    g = (((x // sq) + (y // sq)) % 2 * 200 + 30).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def test_a_distorted_image_comes_back_straight_at_the_calibrations_resolution():
    """A pinhole image distorted with the calibration: the Undistorter gives
    back the pinhole image it came from (within interpolation) in its own
    K, from the full-size frames and from half-size ones alike."""
    calib = Calibration(K, D, SIZE)
    und = Undistorter(calib)
    Kp = und.K
    assert Kp[0, 0] == Kp[1, 1] == und.focal_px and Kp[0, 2] == K[0, 2]
    np.testing.assert_allclose(pinhole_of(calib, *SIZE), Kp)
    sharp = cv2.GaussianBlur(_checkerboard(*SIZE), (0, 0), 1.5)
    # the distorted camera's pixel (u, v) sees what the pinhole Kp sees at its undistorted point
    u, v = np.meshgrid(np.arange(SIZE[0], dtype=np.float32), np.arange(SIZE[1], dtype=np.float32))
    pts = cv2.undistortPoints(np.stack([u.ravel(), v.ravel()], 1)[:, None], K, D, P=Kp).reshape(SIZE[1], SIZE[0], 2)
    distorted = cv2.remap(sharp, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR)
    back = und(distorted)
    assert back.shape == sharp.shape
    inner = (slice(40, -40), slice(40, -40))
    err = np.abs(back[inner].astype(float) - sharp[inner]).mean()
    raw = np.abs(distorted[inner].astype(float) - sharp[inner]).mean()
    assert err < 3.0 and raw > 4 * err, (err, raw)
    half = und(cv2.resize(distorted, (SIZE[0] // 2, SIZE[1] // 2), interpolation=cv2.INTER_AREA))
    assert half.shape == sharp.shape and np.abs(half[inner].astype(float) - sharp[inner]).mean() < 2 * err + 3
    with pytest.raises(SourceError, match="another aspect ratio"):
        und(np.zeros((480, 480, 3), np.uint8))
    plain = Undistorter(Calibration(K, np.zeros(5), SIZE))
    img = _checkerboard(*SIZE)
    assert plain(img) is img and plain(img[::2, ::2]).shape == img.shape


def test_calibrated_sources_and_run_take_the_cameras_focal(tiny_package, tmp_path):
    """A folder of frames with `--calib`: undistorted frames and its pinhole's
    focal for the track solve (as `--focal` with the same number on the
    undistorted frames); a dataset layout or the simulator refuses one."""
    from abot_sim import SimCamera

    cam = SimCamera("room", "handheld", n_frames=6, width=160, height=120, seed=4, fps=15.0)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(cam):
        cv2.imwrite(str(folder / f"{i:03d}.png"), cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR))
    Kc = cam.K.copy()
    calib = tmp_path / "cam.yaml"
    calib.write_text(
        ROS.replace("752", "160")
        .replace("480", "120")
        .replace("458.654, 0.0, 367.215, 0.0, 457.296, 248.375", f"{Kc[0, 0]}, 0.0, 80.0, 0.0, {Kc[1, 1]}, 60.0")
        .replace("-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05", "-0.05, 0.01, 0.0, 0.0")
    )
    src = open_source(str(folder), calibration=str(calib))
    assert src.focal_px == pytest.approx(src.undistort.K[0, 0]) and src.undistort.calib.distorted
    with src:
        frames = list(src)
    assert len(frames) == 6 and frames[0].image.shape == (120, 160, 3)
    assert not np.array_equal(frames[0].image, cv2.imread(str(folder / "000.png"))[..., ::-1])
    out = tmp_path / "out"
    argv = ["run", str(folder), "--model", str(tiny_package), "--out", str(out), "--pose-only", "--calib", str(calib)]
    assert main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["focal_from"] == "camera" and s["focal_px"] == pytest.approx(src.focal_px)
    assert s["source_stats"]["calibration"]["origin"] == str(calib)
    # the same frames undistorted beforehand, told the focal: the same trajectory
    und = tmp_path / "und"
    und.mkdir()
    for f in frames:
        cv2.imwrite(str(und / f"{f.index:03d}.png"), cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR))
    out2 = tmp_path / "out2"
    argv = ["run", str(und), "--model", str(tiny_package), "--out", str(out2), "--pose-only"]
    assert main([*argv, "--focal", repr(src.focal_px)]) == 0
    assert (out / "trajectory_tum.txt").read_text() == (out2 / "trajectory_tum.txt").read_text()
    with pytest.raises(SourceError, match="carries its own intrinsics"):
        open_source("sim:room:handheld?frames=3", calibration=str(calib))
    with pytest.raises(SourceError, match="carries its own intrinsics"):
        Calibrated(open_source(str(folder), calibration=str(calib)), load_calibration(calib))


def test_run_takes_a_focal_the_camera_gives_only_once_it_is_open(tiny_package, tmp_path, monkeypatch):
    """A camera that reads its calibration when it opens (an OAK): `run`
    hands that focal to the reconstructor before the first frame."""
    import abot_devices
    from abot_devices.opencv_source import FolderSource
    from abot_sim import SimCamera

    cam = SimCamera("room", "handheld", n_frames=4, width=160, height=120, seed=4, fps=15.0)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(cam):
        cv2.imwrite(str(folder / f"{i:03d}.png"), cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR))

    class OpensWithItsFocal(FolderSource):
        focal_px = None

        def open(self):
            self.focal_px = 123.0
            return self

    monkeypatch.setattr(abot_devices, "open_source", lambda spec, **kw: OpensWithItsFocal(spec))
    out = tmp_path / "out"
    assert main(["run", str(folder), "--model", str(tiny_package), "--out", str(out), "--pose-only"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["focal_from"] == "camera" and s["focal_px"] == 123.0


def test_a_euroc_folder_read_as_plain_images_with_its_sensor_yaml_equals_the_layout(shared_dir):
    """EuRoC's own sensor.yaml through `--calib` on the bare image folder: the
    same undistorted frames and focal as the EuRoC layout gives."""
    from abot_devices.datasets import EuRoC
    from abot_devices.opencv_source import FolderSource

    root = shared_dir / "data" / "real" / "euroc_v101"
    if not root.is_dir():
        pytest.skip(f"{root} absent (the real EuRoC excerpt lives in ../shared)")
    layout = EuRoC(root).select(0, 3)
    calib = load_calibration(root / "mav0" / "cam0" / "sensor.yaml")
    assert calib.size == (752, 480) and calib.distorted and not calib.fisheye
    src = Calibrated(FolderSource(root / "mav0" / "cam0" / "data"), calib)
    assert src.focal_px == pytest.approx(layout.focal_px, rel=1e-12)
    for f, (i, want) in zip(src, enumerate(layout), strict=False):
        np.testing.assert_array_equal(f.image, want.image, err_msg=f"frame {i}")
