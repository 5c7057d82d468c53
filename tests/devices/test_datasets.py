"""Dataset layouts as sources: each reader on a small folder the test writes
from the simulator (so the true poses, depth and intrinsics are known), and
the TartanAir axes on the real excerpt when ../shared is there."""

import json

import cv2
import numpy as np
import pytest
from abot_devices import open_source
from abot_devices.datasets import KITTI, NED_TO_CV, TUMRGBD, EuRoC, SevenScenes, TartanAir, detect_layout, open_layout
from abot_edge import SourceError
from abot_edge.se3 import inv_T, rot_to_quat_xyzw, so3_log
from abot_sim import SimCamera

N = 6


@pytest.fixture(scope="module")
def cam():
    return SimCamera("room", "handheld", n_frames=N, width=96, height=72, seed=11, fps=30.0)


@pytest.fixture(scope="module")
def rendered(cam):
    return [cam.frame_with_gt(i) for i in range(N)]


def bgr(img):
    return cv2.cvtColor(img, cv2.COLOR_RGB2BGR)


def tum_row(t, T):
    return f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *rot_to_quat_xyzw(T[:3, :3])))


def write_sevenscenes(root, cam, rendered, lost=()):
    root.mkdir(parents=True, exist_ok=True)
    np.savetxt(root / "camera-intrinsics.txt", cam.K)
    for i, f in enumerate(rendered):
        cv2.imwrite(str(root / f"frame-{i:06d}.color.png"), bgr(f["image"]))
        cv2.imwrite(str(root / f"frame-{i:06d}.depth.png"), np.round(f["depth"] * 1000).astype(np.uint16))
        T = np.full((4, 4), np.inf) if i in lost else f["T_world_cam"]
        np.savetxt(root / f"frame-{i:06d}.pose.txt", T)
    return root


def test_sevenscenes_frames_depth_and_lost_poses(tmp_path, cam, rendered):
    root = write_sevenscenes(tmp_path / "chess", cam, rendered, lost=(3,))
    src = open_source(str(root))
    assert isinstance(src, SevenScenes) and len(src) == N
    frames = list(src)
    assert len(frames) == N  # the depth PNGs are not frames
    np.testing.assert_allclose(np.diff([f.t_ns for f in frames]), 1e9 / 30, atol=1)
    np.testing.assert_array_equal(frames[2].image, rendered[2]["image"])
    np.testing.assert_allclose(src.gt(1)["T_world_cam"], rendered[1]["T_world_cam"], atol=1e-12)
    assert src.gt(3) is None
    d = src.frame(0)["depth"]
    np.testing.assert_allclose(d, np.round(rendered[0]["depth"] * 1000) / 1000, atol=1e-6)


def test_selection_and_a_forced_layout(tmp_path, cam, rendered):
    root = write_sevenscenes(tmp_path / "s", cam, rendered)
    sub = open_source(f"{root}@2:5")
    assert len(sub) == 3
    np.testing.assert_allclose(sub.gt(0)["T_world_cam"], rendered[2]["T_world_cam"])
    with pytest.raises(SourceError, match="selects no frames"):
        open_source(f"{root}@10:12")
    every = open_source(f"{root}@1::3")  # keyframes: every third frame from frame 1, the recording's timestamps
    assert len(every) == len(range(1, N, 3))
    np.testing.assert_allclose(every.gt(1)["T_world_cam"], rendered[4]["T_world_cam"])
    np.testing.assert_allclose(np.diff([f.t_ns for f in every]), 3e9 / 30, atol=1)
    for bad in ("0", "-1"):
        with pytest.raises(SourceError, match="step must be"):
            open_source(f"{root}@0:{N}:{bad}")
    plain = open_source(str(root), layout="folder")
    assert len(list(plain)) == 2 * N  # read as plain images: colour and depth alike
    with pytest.raises(SourceError, match="none of the dataset layouts"):
        open_layout(str(tmp_path))


def test_tartanair_ned_axes_forward_and_yaw(tmp_path):
    """NED body: x forward, z down. Driving forward 1 m must be +z in the
    camera; yawing right (positive about z-down) must turn about +y (down)."""
    root = tmp_path / "office"
    (root / "image_left").mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(root / "image_left" / f"{i:06d}_left.png"), np.zeros((8, 8, 3), np.uint8))
    yaw = 0.2
    q_yaw = [0, 0, np.sin(yaw / 2), np.cos(yaw / 2)]
    rows = ["0 0 0 0 0 0 1", "1 0 0 0 0 0 1", "1 0 0 " + " ".join(map(str, q_yaw))]
    (root / "pose_left.txt").write_text("\n".join(rows) + "\n")
    src = open_source(str(root))
    assert isinstance(src, TartanAir)
    T = src.poses
    step = inv_T(T[0]) @ T[1]
    np.testing.assert_allclose(step[:3, 3], [0, 0, 1], atol=1e-12)
    turn = so3_log((inv_T(T[1]) @ T[2])[:3, :3])
    np.testing.assert_allclose(turn, [0, yaw, 0], atol=1e-12)


def test_tartanair_conversion_warps_real_frames(shared_dir):
    """Frame i sampled at frame j's pixels lifted by j's depth and moved by
    the converted relative pose: the photometric error is below half that of
    no motion and of the raw NED pose taken as if it were OpenCV's."""
    root = shared_dir / "data" / "real" / "tartanair_189"
    if not root.is_dir():
        pytest.skip(f"{root} absent (the real TartanAir excerpt lives in ../shared)")
    src = TartanAir(root)
    raw = src.poses.copy()
    raw[:] = NED_TO_CV.T @ src.poses @ NED_TO_CV  # back to the file's NED poses

    def err(i, j, T_i, T_j):
        fi, fj = src.frame(i), src.frame(j)
        gi = cv2.cvtColor(fi["image"], cv2.COLOR_RGB2GRAY).astype(np.float32)
        gj = cv2.cvtColor(fj["image"], cv2.COLOR_RGB2GRAY).astype(np.float32)
        K, d = src.K_px, fj["depth"]
        H, W = d.shape
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        X = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T * d[..., None]
        T = inv_T(T_i) @ T_j
        Xi = X @ T[:3, :3].T + T[:3, 3]
        p = Xi @ K.T
        z = p[..., 2]
        ok = (d > 0) & (z > 0.1)
        uu, vv = p[..., 0] / np.where(ok, z, 1) - 0.5, p[..., 1] / np.where(ok, z, 1) - 0.5
        ok &= (uu >= 0) & (uu < W - 1) & (vv >= 0) & (vv < H - 1)
        warped = cv2.remap(gi, uu.astype(np.float32), vv.astype(np.float32), cv2.INTER_LINEAR)
        return float(np.abs(warped - gj)[ok].mean())

    # medians over pairs along the sequence (a few pairs have occlusions that no pose explains)
    pairs = [(i, i + 3) for i in range(0, 180, 15)]
    e = np.median([err(i, j, src.poses[i], src.poses[j]) for i, j in pairs])
    assert e < 0.5 * np.median([err(i, j, np.eye(4), np.eye(4)) for i, j in pairs])
    assert e < 0.5 * np.median([err(i, j, raw[i], raw[j]) for i, j in pairs])


def write_euroc(root, cam, rendered, dist, with_body=True):
    cdir = root / "mav0" / "cam0"
    (cdir / "data").mkdir(parents=True)
    T_BS = np.eye(4)
    T_BS[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.0, np.pi / 2]))[0]
    T_BS[:3, 3] = [0.02, -0.06, 0.01]
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    (cdir / "sensor.yaml").write_text(
        "%YAML:1.0\nsensor_type: camera\nT_BS:\n  cols: 4\n  rows: 4\n  data: ["
        + ", ".join(f"{v:.12f}" for v in T_BS.ravel())
        + "]\nrate_hz: 20\nresolution: [96, 72]\ncamera_model: pinhole\n"
        f"intrinsics: [{fx}, {fy}, {cx}, {cy}] #fu, fv, cu, cv\ndistortion_model: radial-tangential\n"
        f"distortion_coefficients: [{', '.join(map(str, dist))}]\n"
    )
    t0 = 1403715273262142976
    lines, gt = ["#timestamp [ns],filename"], ["#timestamp, p_RS_R_x [m], p_y, p_z, q_RS_w [], q_x, q_y, q_z"]
    for i, f in enumerate(rendered):
        t = t0 + i * 50_000_000
        gray = cv2.cvtColor(f["image"], cv2.COLOR_RGB2GRAY)
        cv2.imwrite(str(cdir / "data" / f"{t}.png"), distort(gray, cam.K, np.array(dist)))
        lines.append(f"{t},{t}.png")
        T_WB = f["T_world_cam"] @ inv_T(T_BS)
        q = rot_to_quat_xyzw(T_WB[:3, :3])
        gt.append(f"{t + 1000}," + ",".join(f"{v:.12f}" for v in (*T_WB[:3, 3], q[3], q[0], q[1], q[2])))
    (cdir / "data.csv").write_text("\n".join(lines) + "\n")
    if with_body:
        (root / "mav0" / "state_groundtruth_estimate0").mkdir()
        (root / "mav0" / "state_groundtruth_estimate0" / "data.csv").write_text("\n".join(gt) + "\n")
    return root


def distort(img, K, dist):
    """The radial-tangential camera's view of a pinhole image ``img`` with the same K."""
    H, W = img.shape[:2]
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    pts = np.stack([u.ravel(), v.ravel()], -1)[:, None]
    und = cv2.undistortPoints(pts, K, dist, P=K).reshape(H, W, 2)
    return cv2.remap(img, und[..., 0], und[..., 1], cv2.INTER_LINEAR)


def test_euroc_undistorts_and_composes_t_bs(tmp_path, cam, rendered):
    dist = [-0.25, 0.07, 0.0002, 0.00002]
    root = write_euroc(tmp_path / "V1", cam, rendered, dist)
    src = open_source(str(root))
    assert isinstance(src, EuRoC) and len(src) == N
    assert src.K_px[0, 0] == src.K_px[1, 1]  # square pixels after undistortion
    np.testing.assert_allclose(src.gt(2)["T_world_cam"], rendered[2]["T_world_cam"], atol=1e-9)
    assert np.diff(src.t_ns).tolist() == [50_000_000] * (N - 1)
    # the undistorted frame is the pinhole view with K_px: compare to the render resampled so
    out = cv2.cvtColor(src.image(1), cv2.COLOR_RGB2GRAY).astype(np.float32)
    ref_gray = cv2.cvtColor(rendered[1]["image"], cv2.COLOR_RGB2GRAY).astype(np.float32)
    H, W = ref_gray.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    x = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(src.K_px).T @ cam.K.T
    want = cv2.remap(ref_gray, x[..., 0].astype(np.float32), x[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    raw = cv2.imread(str(src.images[1]), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    c = (slice(12, H - 12), slice(12, W - 12))
    assert np.abs(out - want)[c].mean() < 0.5 * np.abs(raw - want)[c].mean()


def test_euroc_tum_ground_truth_beside_mav0(tmp_path, cam, rendered):
    root = write_euroc(tmp_path / "V1", cam, rendered, [0, 0, 0, 0], with_body=False)
    t = [int(p.stem) * 1e-9 for p in EuRoC(root).images]
    (root / "groundtruth_cam0_tum.txt").write_text(
        "# t tx ty tz qx qy qz qw\n"
        + "\n".join(tum_row(ti, f["T_world_cam"]) for ti, f in zip(t, rendered, strict=True))
        + "\n"
    )
    src = EuRoC(root)
    np.testing.assert_allclose(src.gt(4)["T_world_cam"], rendered[4]["T_world_cam"], atol=1e-6)
    np.testing.assert_allclose(src.K_px, cam.K)  # no distortion: the camera as it is


def test_kitti_colour_camera_offset_and_times(tmp_path, cam, rendered):
    seq = tmp_path / "sequences" / "07"
    (seq / "image_2").mkdir(parents=True)
    (tmp_path / "poses").mkdir()
    fx = cam.K[0, 0]
    P0 = np.hstack([cam.K, np.zeros((3, 1))])
    P2 = P0.copy()
    P2[0, 3] = fx * 0.06  # as KITTI: the colour camera 6 cm left of cam0
    (seq / "calib.txt").write_text(
        "\n".join(f"P{c}: " + " ".join(f"{v:.6e}" for v in P.ravel()) for c, P in ((0, P0), (1, P0), (2, P2), (3, P2)))
    )
    times = np.arange(N) * 0.1036
    np.savetxt(seq / "times.txt", times)
    T0 = np.stack([f["T_world_cam"] for f in rendered])
    np.savetxt(tmp_path / "poses" / "07.txt", T0[:, :3, :].reshape(N, 12))
    for i, f in enumerate(rendered):
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), bgr(f["image"]))
    src = open_source(str(seq))
    assert isinstance(src, KITTI)
    np.testing.assert_allclose(src.t_ns * 1e-9, times, atol=1e-9)
    # cam2 sits at x = -0.06 m in cam0's frame
    want = T0[3, :3, 3] + T0[3, :3, :3] @ [-0.06, 0, 0]
    np.testing.assert_allclose(src.gt(3)["T_world_cam"][:3, 3], want, atol=1e-9)
    np.testing.assert_allclose(src.gt(3)["T_world_cam"][:3, :3], T0[3, :3, :3], atol=1e-12)


def test_tum_association_depth_scale_and_quaternion_order(tmp_path, cam, rendered):
    root = tmp_path / "rgbd_dataset_freiburg3_synthetic"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb, dep, gt = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for i, f in enumerate(rendered):
        t = 1305031102.0 + i / 30
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), bgr(f["image"]))
        cv2.imwrite(str(root / "depth" / f"{t + 0.004:.6f}.png"), np.round(f["depth"] * 5000).astype(np.uint16))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
        gt.append(tum_row(t + 0.002, f["T_world_cam"]))
    for name, rows in (("rgb.txt", rgb), ("depth.txt", dep), ("groundtruth.txt", gt)):
        (root / name).write_text("\n".join(rows) + "\n")
    assert detect_layout(root) == "tum"
    src = open_source(str(root))
    assert isinstance(src, TUMRGBD) and len(src) == N
    np.testing.assert_allclose(src.gt(5)["T_world_cam"], rendered[5]["T_world_cam"], atol=1e-6)
    fr = src.frame(2)
    np.testing.assert_allclose(fr["depth"], np.round(rendered[2]["depth"] * 5000) / 5000, atol=1e-6)
    np.testing.assert_allclose(src.K_px, [[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])


def test_run_on_a_dataset_writes_ground_truth_and_eval(tiny_package, tmp_path, cam, rendered):
    from abot_cli import main

    root = write_sevenscenes(tmp_path / "s", cam, rendered, lost=(4,))
    out = tmp_path / "out"
    assert main(["run", f"{root}@0:6", "--model", str(tiny_package), "--out", str(out), "--pose-only"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == N and s["source_stats"]["layout"] == "sevenscenes"
    gt_rows = [ln for ln in (out / "groundtruth_tum.txt").read_text().splitlines() if not ln.startswith("#")]
    assert len(gt_rows) == N - 1  # the frame whose pose is lost is left out of the ground truth
    assert s["eval"]["model"]["n_poses"] == N - 1
    # the layout's intrinsics are the track solve's focal (run --focal auto), --focal model the model's own
    assert s["focal_from"] == "camera" and s["focal_px"] == pytest.approx(open_source(str(root)).K_px[0, 0])
    argv = ["run", f"{root}@0:3", "--model", str(tiny_package), "--out", str(out), "--pose-only"]
    assert main([*argv, "--focal", "model"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["focal_from"] == "model" and s["focal_px"] is None
