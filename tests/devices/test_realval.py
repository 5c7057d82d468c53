"""abot-edge validate on recordings the test writes, and the metric check it feeds."""

import json
import shutil

import numpy as np
import pytest
from abot_cli import main
from abot_edge.package import load_package, metric_check_from
from abot_eval.realval import TRACK_COUNTS, targets, wander
from test_datasets import write_sevenscenes


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    from abot_sim import SimCamera

    root = tmp_path_factory.mktemp("rec")
    cam = SimCamera("room", "handheld", n_frames=10, width=96, height=72, seed=12, fps=30.0)
    moving = write_sevenscenes(root / "moving", cam, [cam.frame_with_gt(i) for i in range(10)])
    f0 = cam.frame_with_gt(0)
    still = write_sevenscenes(root / "still", cam, [f0] * 8)
    return moving, still


def test_validate_scores_moving_and_still_recordings(tiny_package, recordings, tmp_path, capsys):
    moving, still = recordings
    out = tmp_path / "val.json"
    args = ["validate", "--model", str(tiny_package), "--recording", f"mov={moving}@0:10", "--recording", str(still)]
    assert main([*args, "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    mov, st = rep["recordings"]
    assert mov["name"] == "mov" and mov["frames"] == 10 and not mov["still"]
    # the pipeline's track counts: frames it fell back on, anchored, took the tracks' direction on (of 9 steps)
    assert all(0 <= mov[k] <= 9 for k in TRACK_COUNTS) and mov["track_fallbacks"] + mov["track_anchored"] <= 9
    for m in ("model", "pipeline", "constant_velocity", "classical_vo"):
        assert np.isfinite(mov[m]["ate_rmse"]) and mov[m]["scale"] > 0
    # constant velocity of a non-constant handheld path is not exact; the scores differ per method
    assert len({round(mov[m]["ate_rmse"], 9) for m in ("model", "constant_velocity", "classical_vo")}) == 3
    assert st["still"] and st["gt_spread_m"] == 0.0 and "moved" in st["pipeline"]
    assert set(rep["targets"]["mov"]) >= {"model_beats_cv_rpe_t", "pipeline_beats_vo_ate", "scale_within_0.67_1.5"}
    assert rep["targets"]["still"]["pipeline_still_under_2cm"] == (st["pipeline"]["moved"]["max_m"] < 0.02)
    assert rep["track_direction"] == "tracks" and rep["track_window"] == 10 and rep["window_scale"] == 0
    assert rep["focal"] == "camera"
    assert mov["window_scale_gain"] is None
    # the model's own direction for the pipeline, on every 2nd frame of the recording
    assert (
        main(
            [
                "validate",
                "--model",
                str(tiny_package),
                "--recording",
                f"mov={moving}@0:10:2",
                "--no-vo",
                "--track-direction",
                "model",
                "--track-window",
                "3",
                "--window-scale",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    rep = json.loads(out.read_text())
    assert rep["track_direction"] == "model" and rep["recordings"][0]["frames"] == 5
    assert rep["recordings"][0]["track_direction_from_tracks"] == 0
    assert rep["track_window"] == 3 and rep["window_scale"] == 1
    w = rep["recordings"][0]
    assert (w["window_scale_gain"] is None) == (w["track_window_depth"] == 0)
    assert np.isfinite(rep["recordings"][0]["pipeline"]["ate_rmse"])
    assert "| mov (10 frames) |" in capsys.readouterr().err


def test_a_recording_seen_by_a_camera_of_another_shape(tiny_package, recordings, tmp_path, capsys):
    """``validate --aspect``: the frames centre-cropped to the aspect, the
    principal point moved with them (a 96x72 recording at 2:1 is 96x48,
    12 rows off the top; at 1:1 72x72, 12 columns off the left); the
    report says the size and the aspect; one that makes no sense is a clear
    error."""
    from abot_eval.realval import crop_to_aspect

    K = np.array([[80.0, 0, 47.5], [0, 80.0, 35.5], [0, 0, 1]])
    img = np.arange(72 * 96 * 3, dtype=np.uint8).reshape(72, 96, 3)
    (out,), K2 = crop_to_aspect([img], K, 2.0)
    assert out.shape == (48, 96, 3) and np.array_equal(out, img[12:60]) and out.flags["C_CONTIGUOUS"]
    assert K2[1, 2] == 23.5 and K2[0, 2] == 47.5 and K2[0, 0] == 80.0 and K[1, 2] == 35.5
    (out,), K2 = crop_to_aspect([img], K, 1.0)
    assert out.shape == (72, 72, 3) and np.array_equal(out, img[:, 12:84]) and K2[0, 2] == 35.5
    with pytest.raises(ValueError, match="one size"):
        crop_to_aspect([img, img[:60]], K, 2.0)
    moving, _ = recordings
    rep_path = tmp_path / "aspect.json"
    args = ["validate", "--model", str(tiny_package), "--recording", f"mov={moving}@0:6", "--aspect", "2"]
    assert main([*args, "--out", str(rep_path)]) == 0
    rep = json.loads(rep_path.read_text())
    assert rep["aspect"] == 2.0 and rep["recordings"][0]["size"] == [48, 96]
    assert np.isfinite(rep["recordings"][0]["classical_vo"]["ate_rmse"])
    assert main([*args[:-1], "40"]) == 2
    assert "between 0.2 and 10" in capsys.readouterr().err


def test_targets_and_wander_on_known_figures():
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, 0, 3], T[2, 0, 3] = 0.03, 0.01
    w = wander(T)
    assert (
        w["max_m"] == pytest.approx(0.03) and w["final_m"] == pytest.approx(0.01) and w["path_m"] == pytest.approx(0.05)
    )
    row = {"name": "a", "still": False, "classical_vo": {"ate_rmse": 0.2, "rpe_r": 0.6}}
    row["model"] = {"ate_rmse": 0.1, "rpe_t": 0.02, "rpe_r": 0.4, "scale": 1.2}
    row["pipeline"] = {"ate_rmse": 0.3, "rpe_t": 0.01, "rpe_r": 0.3, "scale": 0.5}
    row["constant_velocity"] = {"ate_rmse": 0.2, "rpe_t": 0.01, "rpe_r": 0.5}
    t = targets([row])["a"]
    assert t["model_beats_cv_ate_rmse"] and not t["model_beats_cv_rpe_t"] and t["model_beats_cv_rpe_r"]
    assert t["model_beats_vo_rpe_r"] and not t["pipeline_beats_vo_ate"] and not t["scale_within_0.67_1.5"]


def test_metric_check_goes_into_the_manifest_and_warns(tiny_package, tmp_path):
    rep = {
        "recordings": [
            {"name": "room", "still": False, "pipeline": {"scale": 1.1}},
            {"name": "drive", "still": False, "pipeline": {"scale": 0.4}},
            {"name": "still", "still": True, "pipeline": {"moved": {"max_m": 0.0}}},
        ]
    }
    mc = metric_check_from(rep)
    assert mc["scales"] == {"room": 1.1, "drive": 0.4} and not mc["trusted"]
    assert metric_check_from({"recordings": rep["recordings"][:1]})["trusted"]
    with pytest.raises(ValueError, match="no moving recording"):
        metric_check_from({"recordings": rep["recordings"][2:]})
    pkg = tmp_path / "pkg"
    shutil.copytree(tiny_package, pkg)
    man = json.loads((pkg / "manifest.json").read_text())
    man["config"]["units"] = "metric"
    (pkg / "manifest.json").write_text(json.dumps(man))
    assert "never checked" in load_package(pkg, verify_checksums=False).scale_warning()
    man["metric_check"] = mc
    (pkg / "manifest.json").write_text(json.dumps(man))
    warn = load_package(pkg, verify_checksums=False).scale_warning()
    assert "drive 0.40" in warn and "did not hold" in warn
    man["metric_check"] = metric_check_from({"recordings": rep["recordings"][:1]})
    (pkg / "manifest.json").write_text(json.dumps(man))
    assert load_package(pkg, verify_checksums=False).scale_warning() is None


def test_run_summary_carries_the_scale_warning(tiny_package, recordings, tmp_path, capsys):
    pkg = tmp_path / "pkg"
    shutil.copytree(tiny_package, pkg)
    man = json.loads((pkg / "manifest.json").read_text())
    man["config"]["units"] = "metric"
    man["metric_check"] = {"scales": {"room": 3.0}, "bounds": [0.67, 1.5], "trusted": False}
    (pkg / "manifest.json").write_text(json.dumps(man))
    out = tmp_path / "o"
    assert main(["run", f"{recordings[0]}@0:4", "--model", str(pkg), "--out", str(out), "--pose-only"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["metric_check"]["scales"] == {"room": 3.0} and "room 3.00" in s["scale_warning"]
    assert "--window-scale 1 takes" in s["scale_warning"]  # what to try about it
    assert "warning: the metres" in capsys.readouterr().err
    # with the window's scale on: whether it measured anything (4 frames: it could not)
    assert main(["run", f"{recordings[0]}@0:4", "--model", str(pkg), "--out", str(out), "--window-scale", "1"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert "room 3.00" in s["scale_warning"] and "never measured the scale" in s["scale_warning"]
    assert s["window_scale_gain"] is None


def test_the_scale_warning_says_what_the_window_scale_did():
    from types import SimpleNamespace

    from abot_cli.run import _with_window_scale
    from abot_edge.tracks import TrackConfig

    def rec(tau, gain, window=10, smooth=True):
        cfg = TrackConfig(window_frames=window, window_scale_tau_s=tau)
        return SimpleNamespace(track_cfg=cfg, window_scale_gain=lambda: gain, step_filter=object() if smooth else None)

    w = "the metres of this model did not hold"
    assert "gain 0.25" in _with_window_scale(w, rec(1.0, 0.25)) and _with_window_scale(w, rec(1.0, 0.25)).startswith(w)
    assert _with_window_scale(None, rec(1.0, 0.25)) is None  # measured metres that hold: nothing to say
    assert "never measured" in _with_window_scale(None, rec(1.0, None))
    assert "--window-scale 1 takes" in _with_window_scale(w, rec(0.0, None))
    assert _with_window_scale(w, rec(0.0, None, window=0)) == w  # no window depth: nothing to offer
    assert _with_window_scale(w, rec(0.0, None, smooth=False)) == w
    assert _with_window_scale(None, rec(0.0, None)) is None
