import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from abot_edge.cli import main
from abot_edge.writers import read_tum


@pytest.fixture
def video(tmp_path, frames):
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (frames.shape[2], frames.shape[1]))
    for f in frames:
        w.write(f[..., ::-1])
    w.release()
    return path


def test_run_on_video_writes_all_outputs(tiny_package, video, tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", str(video), "--model", str(tiny_package), "--out", str(out), "--max-frames", "20", "--npz"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 20 and s["status"] == "completed" and s["fps"] > 0
    assert set(s["latency_ms"]) == {"encoder", "decoder_step", "dense_head", "refiner"}
    ts, T = read_tum(out / "trajectory_tum.txt")
    assert len(ts) == 20 and np.all(np.diff(ts) > 0)
    np.testing.assert_allclose(ts[1] - ts[0], 1 / 15, atol=1e-3)  # container timestamps
    assert len(np.loadtxt(out / "trajectory_kitti.txt")) == 20
    assert len(list((out / "frames").glob("*.npz"))) == 20
    assert (out / "map.ply").read_bytes().startswith(b"ply\n")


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
    assert s["frames"] == 12 and "dense_head" not in s["latency_ms"] and s["map_points"] == 0


def test_sigterm_mid_run_leaves_valid_files(tiny_package, tmp_path, frames):
    src = tmp_path / "imgs"
    src.mkdir()
    for i in range(400):
        cv2.imwrite(str(src / f"{i}.png"), frames[i % len(frames)])
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "abot_edge.cli", "run", str(src), "--model", str(tiny_package), "--out", str(out)],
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
