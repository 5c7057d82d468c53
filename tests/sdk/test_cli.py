import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from abot_cli import main
from abot_edge.writers import read_tum


@pytest.fixture
def video(tmp_path, frames):
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (frames.shape[2], frames.shape[1]))
    for f in frames:
        w.write(f[..., ::-1])
    w.release()
    return path


def test_run_maps_at_the_packages_own_threshold_unless_told(tiny_package, video, tmp_path):
    import shutil

    from abot_edge.errors import PackageError
    from abot_edge.package import load_package

    pkg = tmp_path / "pkg"
    shutil.copytree(tiny_package, pkg)
    man = json.loads((pkg / "manifest.json").read_text())
    runs = {}
    for name, mc, extra in (("low", 0.0, []), ("high", 0.9, []), ("told", 0.9, ["--conf", "0.0"])):
        (pkg / "manifest.json").write_text(json.dumps({**man, "map_conf": mc}))
        out = tmp_path / name
        argv = ["run", str(video), "--model", str(pkg), "--out", str(out), "--max-frames", "4", "--track-refine", "off"]
        assert main([*argv, *extra]) == 0
        runs[name] = json.loads((out / "summary.json").read_text())
    assert runs["low"]["map_conf"] == 0.0 and runs["high"]["map_conf"] == 0.9 and runs["told"]["map_conf"] == 0.0
    assert runs["low"]["map_confident_fraction"] == 1.0 == runs["told"]["map_confident_fraction"]
    assert runs["high"]["map_confident_fraction"] < runs["low"]["map_confident_fraction"]
    (pkg / "manifest.json").write_text(json.dumps({**man, "map_conf": 1.5}))
    with pytest.raises(PackageError, match="map_conf"):
        load_package(pkg, verify_checksums=False)


def test_run_filters_steps_at_the_packages_own_time_constant_unless_told(tiny_package, video, tmp_path):
    import shutil

    from abot_edge.errors import PackageError
    from abot_edge.package import load_package
    from abot_edge.stepfilter import DEFAULT_TAU_S

    pkg = tmp_path / "pkg"
    shutil.copytree(tiny_package, pkg)
    man = json.loads((pkg / "manifest.json").read_text())
    runs = {}
    for name, own, extra in (("silent", None, []), ("own", 0.3, []), ("off", 0.3, ["--step-smooth", "0"])):
        (pkg / "manifest.json").write_text(json.dumps({**man, **({"step_smooth_s": own} if own is not None else {})}))
        out = tmp_path / name
        argv = ["run", str(video), "--model", str(pkg), "--out", str(out), "--max-frames", "4", "--pose-only"]
        assert main([*argv, "--track-refine", "off", *extra]) == 0
        runs[name] = json.loads((out / "summary.json").read_text())["step_smooth_s"]
    assert runs == {"silent": DEFAULT_TAU_S, "own": 0.3, "off": None}
    (pkg / "manifest.json").write_text(json.dumps({**man, "step_smooth_s": -1}))
    with pytest.raises(PackageError, match="step_smooth_s"):
        load_package(pkg, verify_checksums=False)


def test_run_on_video_writes_all_outputs(tiny_package, video, tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", str(video), "--model", str(tiny_package), "--out", str(out), "--max-frames", "20", "--npz"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 20 and s["status"] == "completed" and s["fps"] > 0
    assert set(s["latency_ms"]) == {"encoder", "decoder_step", "dense_head", "refiner", "tracks"}
    assert s["track_refine"] == "direction"  # run's default
    ts, T = read_tum(out / "trajectory_tum.txt")
    assert len(ts) == 20 and np.all(np.diff(ts) > 0)
    np.testing.assert_allclose(ts[1] - ts[0], 1 / 15, atol=1e-3)  # container timestamps
    assert len(np.loadtxt(out / "trajectory_kitti.txt")) == 20
    assert len(list((out / "frames").glob("*.npz"))) == 20
    # a file: the frames go through the lookahead feed; frame by frame, the same trajectory
    assert s["lookahead"] is True
    seq = tmp_path / "seq"
    argv = ["run", str(video), "--model", str(tiny_package), "--out", str(seq), "--max-frames", "20"]
    assert main([*argv, "--lookahead", "off", "--track-refine", "direction"]) == 0
    assert json.loads((seq / "summary.json").read_text())["lookahead"] is False
    np.testing.assert_array_equal(read_tum(seq / "trajectory_tum.txt")[1], T)
    assert (out / "map.ply").read_bytes().startswith(b"ply\n")
    assert 0 < s["map_confident_fraction"] <= 1 and "warning" not in s
    assert s["map_conf"] == 0.1  # the tiny package says nothing: DEFAULT_MAP_CONF
    # a confidence below the threshold everywhere: an (almost) empty map, said plainly
    out2 = tmp_path / "strict"
    argv = ["run", str(video), "--model", str(tiny_package), "--out", str(out2), "--max-frames", "4", "--conf", "1.01"]
    assert main([*argv, "--track-refine", "off"]) == 0
    s2 = json.loads((out2 / "summary.json").read_text())
    assert s2["track_refine"] is None and "tracks" not in s2["latency_ms"]
    assert s2["map_confident_fraction"] == 0 and s2["map_points"] == 0 and "lower --conf" in s2["warning"]
    assert "lower --conf" in capsys.readouterr().err
    # pose-only with the track refinement: the depth is computed, no map is written
    out3 = tmp_path / "tracks"
    argv = ["run", str(video), "--model", str(tiny_package), "--out", str(out3), "--max-frames", "6", "--pose-only"]
    assert main([*argv, "--track-refine", "rotation"]) == 0
    s3 = json.loads((out3 / "summary.json").read_text())
    assert s3["track_refine"] == "rotation" and 0 <= s3["track_fallbacks"] <= 5 and s3["map_points"] == 0
    assert {"dense_head", "tracks"} <= set(s3["latency_ms"]) and len(read_tum(out3 / "trajectory_tum.txt")[0]) == 6
    assert s3["track_scale"] == 1 and 0 <= s3["track_anchored"] <= 5 - s3["track_fallbacks"]
    assert 0 <= s3["track_rescued"] <= 5 - s3["track_fallbacks"]
    assert s3["track_direction"] == "tracks" and 0 <= s3["track_direction_from_tracks"] <= 5
    assert s3["track_window"] == 10 and s3["track_window_depth"] == 0  # 6 frames: none has one 10 back
    out4 = tmp_path / "model_dir"
    argv4 = [str(out4) if a == str(out3) else a for a in argv]
    assert main([*argv4, "--track-direction", "model", "--track-window", "0"]) == 0
    s4 = json.loads((out4 / "summary.json").read_text())
    assert s4["track_direction"] == "model" and s4["track_direction_from_tracks"] == 0
    assert s4["track_window"] == 0 and s4["track_window_depth"] == 0
    assert s4["window_scale_s"] == 0 and s4["window_scale_gain"] is None
    assert s4["focal_from"] == "model" and s4["focal_px"] is None  # a video: no intrinsics
    assert main([*argv4, "--focal", "180"]) == 0
    s4 = json.loads((out4 / "summary.json").read_text())
    assert s4["focal_from"] == "given" and s4["focal_px"] == 180.0
    for bad in ("wide", "-3"):
        assert main([*argv4, "--focal", bad]) == 2
        assert "--focal" in capsys.readouterr().err
    assert main([*argv4, "--track-window", "-1"]) == 2  # a clear error, not a traceback
    assert "--track-window -1" in capsys.readouterr().err
    assert main([*argv4, "--window-scale", "0.5"]) == 0
    s4 = json.loads((out4 / "summary.json").read_text())
    assert s4["window_scale_s"] == 0.5 and s4["window_scale_gain"] is None  # 6 frames: no window measured
    for bad, says in (
        (["--window-scale", "-1"], "seconds >= 0"),
        (["--window-scale", "1", "--track-window", "0"], "window_frames > 0"),
    ):
        assert main([*argv4, *bad]) == 2
        assert says in capsys.readouterr().err
    assert main([*argv4, "--window-scale", "1", "--step-smooth", "0"]) == 2
    assert "step filter" in capsys.readouterr().err
    assert main([*argv, "--track-refine", "rotation", "--track-scale", "2"]) == 0
    assert json.loads((out3 / "summary.json").read_text())["track_scale"] == 2
    # the whole view: auto (a 16:9 clip: the window is all of it), the flag alone, off; a clear error otherwise
    assert s3["track_full_view"] == "auto" and s3["track_whole_view"] is False
    for flag, setting, whole in ((["--track-full-view"], True, True), (["--track-full-view", "off"], False, False)):
        assert main([*argv, *flag]) == 0
        s5 = json.loads((out3 / "summary.json").read_text())
        assert (s5["track_full_view"], s5["track_whole_view"]) == (setting, whole)
    with pytest.raises(SystemExit) as e:
        main([*argv, "--track-full-view", "wide"])
    assert e.value.code == 2 and "auto, on, off" in capsys.readouterr().err
    assert main([*argv, "--track-scale", "0"]) == 2  # a clear error, not a traceback
    assert "--track-scale 0" in capsys.readouterr().err


def test_run_on_shared_real_video(tiny_package, shared_dir, tmp_path):
    video = shared_dir / "data" / "videos" / "skating.mp4"
    if not video.is_file():
        pytest.skip("shared skating.mp4 not available")
    out = tmp_path / "skate"
    assert (
        main(
            [
                "run",
                str(video),
                "--model",
                str(tiny_package),
                "--out",
                str(out),
                "--max-frames",
                "12",
                "--pose-only",
                "--stride",
                "2",
            ]
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    # pose-only writes no map; the default track refinement still needs the depth
    assert s["frames"] == 12 and {"dense_head", "tracks"} <= set(s["latency_ms"]) and s["map_points"] == 0


def test_sigterm_mid_run_leaves_valid_files(tiny_package, tmp_path, frames):
    src = tmp_path / "imgs"
    src.mkdir()
    for i in range(400):
        cv2.imwrite(str(src / f"{i}.png"), frames[i % len(frames)])
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "abot_cli", "run", str(src), "--model", str(tiny_package), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    tum = out / "trajectory_tum.txt"
    deadline = time.time() + 60
    while time.time() < deadline:
        if tum.exists() and len(tum.read_text().splitlines()) > 10:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=60)
    assert proc.returncode == 1  # interrupted, not a crash
    s = json.loads((out / "summary.json").read_text())
    assert s["status"].startswith("interrupted") and 10 <= s["frames"] < 400
    ts, T = read_tum(tum)
    assert len(ts) == s["frames"]  # every completed frame is there, and parses
    assert len(np.loadtxt(out / "trajectory_kitti.txt")) == s["frames"]
    assert (out / "map.ply").read_bytes().startswith(b"ply\n")


def test_bad_source_and_missing_model_give_clear_errors(tiny_package, tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.mp4"), "--model", str(tiny_package), "--out", str(tmp_path / "o")]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    assert main(["run", "webcam:x", "--model", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "manifest.json missing" in capsys.readouterr().err


def test_run_on_sim_writes_ground_truth_and_eval(tiny_package, tmp_path):
    out = tmp_path / "sim"
    assert main(["run", "sim:street", "--model", str(tiny_package), "--out", str(out), "--max-frames", "15"]) == 0
    s = json.loads((out / "summary.json").read_text())
    gt_t, _ = read_tum(out / "groundtruth_tum.txt")
    est_t, _ = read_tum(out / "trajectory_tum.txt")
    assert np.array_equal(gt_t, est_t) and len(gt_t) == 15
    ev = s["eval"]
    # the constant-velocity baseline is the first true step repeated, scored like the model
    from abot_eval.metrics import constant_velocity, evaluate

    t_gt, T_gt = read_tum(out / "groundtruth_tum.txt")
    base = evaluate(t_gt, T_gt, t_gt, constant_velocity(T_gt), "sim3", deltas=(1, 5), max_diff=1e-3)
    assert ev["model"]["n_poses"] == 15
    assert ev["constant_velocity"]["ate_rmse"] == pytest.approx(base["ate_rmse"]) and base["ate_rmse"] > 0
    assert (out / "trajectory.png").read_bytes()[:4] == b"\x89PNG"


def test_demo_with_a_package_prints_ate(tiny_package, tmp_path, capsys):
    assert main(["demo", "--model", str(tiny_package), "--out", str(tmp_path / "demo"), "--max-frames", "12"]) == 0
    err = capsys.readouterr().err
    assert "ATE (Sim(3)-aligned)" in err and "constant-velocity baseline" in err


def test_record_then_replay_keeps_timestamps(tmp_path):
    rec = tmp_path / "rec"
    assert main(["record", "sim:field", "--out", str(rec), "--max-frames", "6"]) == 0
    from abot_devices import FolderSource

    frames = list(FolderSource(rec))
    assert len(frames) == 6
    assert [f.t_ns for f in frames] == [int(round(i / 15 * 1e9)) for i in range(6)]
    # the simulator knows its camera: its pinhole beside the frames, which the folder takes as its own
    from abot_sim import parse_sim_spec

    want = parse_sim_spec("sim:field").intrinsics
    src = FolderSource(rec)
    assert (rec / "camera_info.yaml").is_file() and src.focal_px == pytest.approx(want[0, 0])
    np.testing.assert_allclose(src.intrinsics, want)
    # a calibrated camera recorded: the frames undistorted, the pinhole (no distortion) beside them
    plain = tmp_path / "plain"
    plain.mkdir()
    for f in frames[:3]:
        cv2.imwrite(str(plain / f"{f.index:03d}.png"), cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR))
    h, w = frames[0].image.shape[:2]
    calib = tmp_path / "cam.yaml"
    calib.write_text(
        f"image_width: {w}\nimage_height: {h}\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
        f"  data: [{w * 0.8}, 0.0, {w / 2}, 0.0, {w * 0.8}, {h / 2}, 0.0, 0.0, 1.0]\n"
        "distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n"
        "  data: [-0.1, 0.01, 0.0, 0.0, 0.0]\n"
    )
    rec2 = tmp_path / "rec2"
    assert main(["record", str(plain), "--calib", str(calib), "--out", str(rec2)]) == 0
    from abot_devices.calibration import load_calibration

    live = FolderSource(plain, calibration=load_calibration(calib))
    again = FolderSource(rec2)
    assert again.focal_px == pytest.approx(live.focal_px) and again.undistort.calib.distorted is False
    for a, b in zip(again, live, strict=True):
        np.testing.assert_array_equal(a.image, b.image)


def test_eval_cli_on_shared_trajectories(shared_dir, tmp_path, capsys):
    root = shared_dir / "data" / "trajectories"
    if not root.is_dir():
        pytest.skip("shared trajectories not available")
    png = tmp_path / "plot.png"
    assert (
        main(
            [
                "eval",
                "--pred",
                str(root / "fr2_desk_ORB.txt"),
                "--gt",
                str(root / "fr2_desk_groundtruth.txt"),
                "--plot",
                str(png),
            ]
        )
        == 0
    )
    res = json.loads(capsys.readouterr().out)
    for k in ("ate_rmse", "rpe_t", "rpe_r", "scale", "n_poses"):
        assert k in res
    assert res["n_poses"] > 2000 and 0 < res["ate_rmse"] < 0.05 and png.stat().st_size > 1000


def test_run_streams_poses_to_a_serial_port(tiny_package, tmp_path):
    pytest.importorskip("serial")
    import os

    from abot_devices.serial_link import Decoder

    master, slave = os.openpty()
    out = tmp_path / "ser"
    assert (
        main(
            [
                "run",
                "sim:room",
                "--model",
                str(tiny_package),
                "--out",
                str(out),
                "--max-frames",
                "8",
                "--pose-only",
                "--serial",
                f"{os.ttyname(slave)}:921600",
            ]
        )
        == 0
    )
    os.set_blocking(master, False)
    data = b""
    try:
        while True:
            data += os.read(master, 65536)
    except BlockingIOError:
        pass
    got = Decoder().feed(data)
    s = json.loads((out / "summary.json").read_text())
    assert len(got) == 8 == s["serial"]["sent"]
    _, T = read_tum(out / "trajectory_tum.txt")
    assert np.allclose([f.position for f in got], T[:, :3, 3], atol=1e-6)


def test_rerun_recording(tiny_package, tmp_path):
    pytest.importorskip("rerun")
    rrd = tmp_path / "run.rrd"
    assert (
        main(
            [
                "run",
                "sim:room",
                "--model",
                str(tiny_package),
                "--out",
                str(tmp_path / "r"),
                "--max-frames",
                "5",
                "--rerun",
                str(rrd),
            ]
        )
        == 0
    )
    data = rrd.read_bytes()
    assert data[:4] == b"RRF2" and len(data) > 10_000  # rerun's file magic; images and points inside


def test_heldout_cli_takes_sequences_and_a_seed_base(tiny_package, tmp_path, capsys):
    out = tmp_path / "h.json"
    argv = ["heldout", "--model", str(tiny_package), "--frames", "4", "--no-vo", "--track-refine", "off"]
    assert (
        main([*argv, "--sequences", "room:handheld, field:real:fr1_xyz@2", "--seed-base", "500", "--out", str(out)])
        == 0
    )
    res = json.loads(out.read_text())
    assert res["sequences"] == ["room:handheld", "field:real:fr1_xyz@2"] and res["track_refine"] is None
    assert [r["seed"] for r in res["rows"]] == [500, 600] and [r["trajectory"] for r in res["rows"]][
        1
    ] == "real:fr1_xyz@2"
    assert main([*argv, "--sequences", "moon:drive"]) == 2
    assert "SCENE:TRAJECTORY" in capsys.readouterr().err
    # another camera: KITTI's aspect and field of view, fitted by the SDK
    argv2 = [*argv, "--sequences", "street:drive", "--seed-base", "500", "--camera", "124x38@81", "--out", str(out)]
    assert main(argv2) == 0
    res = json.loads(out.read_text())
    assert res["camera"] == [124, 38, 81.0]
    argv3 = ["heldout", "--model", str(tiny_package), "--frames", "4", "--no-vo", "--track-refine", "direction"]
    argv3 += ["--track-direction", "model", "--track-window", "2", "--sequences", "room:handheld", "--out", str(out)]
    assert main(argv3) == 0
    res = json.loads(out.read_text())
    assert res["track_direction"] == "model" and res["rows"][0]["track_direction_from_tracks"] == 0
    assert res["track_window"] == 2 and 0 <= res["rows"][0]["track_window_depth"] <= 1
    assert res["window_scale"] == 0 and res["focal"] == "camera"
    assert main([*argv3, "--focal", "model"]) == 0 and json.loads(out.read_text())["focal"] == "model"
    assert main([*argv3, "--window-scale", "1", "--step-smooth", "1"]) == 0
    assert json.loads(out.read_text())["window_scale"] == 1
    assert main([*argv3, "--window-scale", "1"]) == 2  # the gain lives in the step filter, off here
    assert "step filter" in capsys.readouterr().err
    assert main([*argv, "--camera", "wide"]) == 2
    assert "WIDTHxHEIGHT@HFOV_DEG" in capsys.readouterr().err


def test_a_frames_writes_finish_before_a_signal_even_with_worker_threads():
    """``run``'s frame writes hold SIGTERM until the frame is whole, also
    when worker threads are alive (the SDK's encoder, dense-head and KLT
    threads): a thread's signal mask would hand the signal to one of them,
    and Python would still run its handler in the main thread, mid-write."""
    import threading

    from abot_cli.common import _sigterm_to_interrupt
    from abot_cli.run import _whole_frame

    before = signal.getsignal(signal.SIGTERM)
    stop = threading.Event()
    worker = threading.Thread(target=stop.wait, daemon=True)
    worker.start()
    try:
        _sigterm_to_interrupt()
        written = []
        with pytest.raises(KeyboardInterrupt, match="signal 15"):
            with _whole_frame():
                os.kill(os.getpid(), signal.SIGTERM)
                for line in range(3):
                    time.sleep(0.02)  # the handler would run here if it were not held
                    written.append(line)
        assert written == [0, 1, 2]
    finally:
        stop.set()
        signal.signal(signal.SIGTERM, before)


def test_a_run_of_wide_baselines_is_told_what_to_do():
    """More than a fifth of at least 10 frames solved from the tracks' PnP
    gives a warning that names the option (unless it is on already)."""
    from abot_cli.run import wide_baseline_warning

    assert wide_baseline_warning(2, 10, "model") is None and wide_baseline_warning(5, 9, "model") is None
    w = wide_baseline_warning(19, 63, "model")
    assert w.startswith("19 of 63 frames were wide baselines") and "--track-direction tracks" in w
    assert "--track-direction" not in wide_baseline_warning(19, 63, "tracks")
