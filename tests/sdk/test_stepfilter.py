"""The step-length filter (abot_edge.stepfilter) and its place in the stream."""

import math

import numpy as np
import pytest
from abot_cli import main
from abot_edge import StreamingReconstructor
from abot_edge.stepfilter import StepLengthFilter
from abot_sim import SimCamera


def test_filter_keeps_a_steady_speed_and_ignores_a_dropped_frame():
    f = StepLengthFilter(tau_s=1.0)
    out = [f.update(0.5, 1 / 15) for _ in range(20)]
    assert np.allclose(out, 0.5, rtol=1e-12)
    # a dropped frame: twice the interval, twice the step, the same speed: no innovation
    assert f.update(1.0, 2 / 15) == pytest.approx(1.0, rel=1e-12)
    assert f.update(0.5, None) == pytest.approx(0.5, rel=1e-12)  # no timestamp: 1 / fps


def test_filter_cuts_per_frame_noise_and_follows_a_change_with_its_time_constant():
    rng = np.random.default_rng(0)
    n, dt, tau = 600, 1 / 15, 1.0
    raw = 0.4 * np.exp(rng.normal(0, 0.3, n))  # a 30% per-frame length error at constant speed
    f = StepLengthFilter(tau_s=tau, clip_log=10.0)
    out = np.array([f.update(x, dt) for x in raw])
    assert np.log(out[100:]).std() < 0.3 * np.log(raw[100:]).std()
    # a step change of speed x2: after tau seconds 1 - 1/e of the way (in log speed)
    f = StepLengthFilter(tau_s=tau, clip_log=10.0)
    f.update(0.2, dt)
    k = round(tau / dt)
    out = [f.update(0.4, dt) for _ in range(k)]
    assert math.log(out[-1] / 0.2) / math.log(2.0) == pytest.approx(1 - math.exp(-1), abs=0.01)
    # the same time constant at 30 fps: the same curve in seconds
    f30 = StepLengthFilter(tau_s=tau, clip_log=10.0)
    f30.update(0.1, dt / 2)
    out30 = [f30.update(0.2, dt / 2) for _ in range(2 * k)]
    assert math.log(out30[-1] / 0.1) == pytest.approx(math.log(out[-1] / 0.2), rel=1e-9)


def test_filter_bounds_what_one_frame_can_do_and_rejects_bad_settings():
    f = StepLengthFilter(tau_s=0.5, clip_log=0.5)
    f.update(0.3, 0.1)
    g = 1 - math.exp(-0.1 / 0.5)
    assert math.log(f.update(300.0, 0.1) / 0.3) == pytest.approx(g * 0.5, rel=1e-9)  # a glitch, clipped
    assert np.isfinite(f.update(0.0, 0.1))  # a zero step is a finite (small) speed
    f.reset()
    assert f.update(0.7, 0.1) == pytest.approx(0.7)  # the first step after a reset starts the speed
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="tau_s"):
            StepLengthFilter(tau_s=bad)


def test_the_gain_from_a_scale_measurement_sets_at_once_then_follows_and_keeps_the_speed():
    """``rescale``: the first measurement that the lengths were 4x too long
    puts a quarter on every length at once; the next, of lengths given out at
    that gain, moves it by 1 - exp(-dt / tau) of the way (in log); a bad
    ratio is ignored; the filter's speed stays the model's; reset clears."""
    dt = 1 / 30
    f = StepLengthFilter(tau_s=1.0)
    assert f.update(0.02, dt) == pytest.approx(0.02)
    f.rescale(4.0, dt, 1.0, 0.0)
    assert f.gain_measured and f.update(0.02, dt) == pytest.approx(0.005, rel=1e-12)
    f.rescale(2.0, dt, 0.5, math.log(0.25))  # at the gain 1/4 still 2x too long: the target is 1/8
    g = 1 - math.exp(-dt / 0.5)
    assert f.log_gain == pytest.approx(math.log(0.25) - g * math.log(2.0), rel=1e-12)
    before = f.log_gain
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        f.rescale(bad, dt, 1.0, 0.0)
    assert f.log_gain == before
    assert math.log(f.update(0.02, dt) / 0.02) == pytest.approx(before, rel=1e-12)
    assert f.log_speed == pytest.approx(math.log(0.02 / dt), rel=1e-12)
    f.reset()
    assert not f.gain_measured and f.update(0.02, dt) == pytest.approx(0.02)
    # at most clip_log a frame once measured
    f = StepLengthFilter(tau_s=1.0, clip_log=0.5)
    f.rescale(1.0, dt, 1.0, 0.0)
    f.rescale(1e6, 10.0, 1.0, 0.0)
    assert f.log_gain == pytest.approx(-0.5 * (1 - math.exp(-10.0)), rel=1e-12)


def test_reconstructor_filters_the_length_and_keeps_the_direction(tiny_package):
    cam = SimCamera("room", "handheld", n_frames=10, width=224, height=126, seed=23)
    frames = list(cam)
    with StreamingReconstructor(tiny_package, pose_only=True) as plain:
        base = [plain.step(f.image, timestamp=f.t_ns * 1e-9).T_prev_cur for f in frames]
    with StreamingReconstructor(tiny_package, pose_only=True, step_smooth_s=0.5) as rec:
        out = [rec.step(f.image, timestamp=f.t_ns * 1e-9) for f in frames]
        ref = StepLengthFilter(0.5)
        for i, (r, T) in enumerate(zip(out[1:], base[1:], strict=True), start=1):
            L = np.linalg.norm(T[:3, 3])
            assert r.step_length_raw == pytest.approx(L, rel=1e-12)
            want = ref.update(L, (frames[i].t_ns - frames[i - 1].t_ns) * 1e-9)
            assert np.linalg.norm(r.T_prev_cur[:3, 3]) == pytest.approx(want, rel=1e-9)
            cos = r.T_prev_cur[:3, 3] @ T[:3, 3] / (np.linalg.norm(r.T_prev_cur[:3, 3]) * L)
            assert cos == pytest.approx(1.0, abs=1e-12)
            assert np.array_equal(r.T_prev_cur[:3, :3], T[:3, :3])
        assert out[0].step_length_raw is None
        lengths = [np.linalg.norm(r.T_prev_cur[:3, 3]) for r in out[1:]]
        assert np.std(np.log(lengths)) < np.std(np.log([np.linalg.norm(T[:3, 3]) for T in base[1:]]))
        rec.reset()
        rec.step(frames[0].image, timestamp=1.0)
        r = rec.step(frames[1].image, timestamp=1.1)
        assert np.linalg.norm(r.T_prev_cur[:3, 3]) == pytest.approx(r.step_length_raw, rel=1e-12)  # starts again


def test_run_reports_the_filter_and_rejects_a_negative_time_constant(tiny_package, tmp_path, capsys):
    import json

    rc = main(
        ["run", "sim:room", "--model", str(tiny_package), "--out", str(tmp_path / "r"), "--max-frames", "6"]
        + ["--pose-only", "--track-refine", "off", "--step-smooth", "0.7"]
    )
    assert rc == 0
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["step_smooth_s"] == 0.7
    rc = main(["run", "sim:room", "--model", str(tiny_package), "--out", str(tmp_path / "s"), "--step-smooth", "-1"])
    assert rc == 2 and "--step-smooth -1" in capsys.readouterr().err
