import numpy as np
import pytest
from abot_eval.heldout import HELDOUT_SEED_BASE, classical_vo, conf_ranking, constant_velocity, heldout_table
from abot_eval.metrics import evaluate
from abot_sim import SimCamera


def test_heldout_table_structure(tiny_package):
    res = heldout_table(tiny_package, n_frames=12, sequences=(("street", "drive"), ("room", "handheld")), recon_every=6)
    assert len(res["rows"]) == 2 and {r["seed"] for r in res["rows"]} >= {HELDOUT_SEED_BASE}
    for m in ("model", "constant_velocity", "classical_vo"):
        assert set(res["mean"][m]) >= {"ate_rmse", "rpe_t", "rpe_r", "response"}
    assert set(res["mean"]["model"]["rpe_t_parts"]) == {"true_length", "true_direction"}
    assert set(res["model_beats_constant_velocity"]) == {"ate_rmse", "rpe_t", "rpe_r"}
    rc = res["rows"][0]["recon"]
    assert 0 <= rc["f1"] <= 1 and rc["chamfer"] > 0
    cr = rc["conf_ranking"]
    assert set(cr) == {"all", "all_good", "top25", "oracle25", "top50", "oracle50", "by_threshold"}
    assert 0 <= cr["oracle25"] <= cr["oracle50"] <= cr["all"] <= 1 and cr["oracle50"] <= cr["top50"]
    assert set(res["mean"]["model"]["conf_ranking"]) == set(cr)
    kept = [cr["by_threshold"][t]["kept"] for t in ("0.05", "0.1", "0.2", "0.5")]
    assert kept == sorted(kept, reverse=True) and 0 <= kept[-1] <= kept[0] <= 1
    assert set(res["mean"]["model"]["conf_ranking"]["by_threshold"]) == set(cr["by_threshold"])
    assert res["units"] == "relative" and "ate_se3" not in res["rows"][0]["model"]


def test_conf_ranking_tells_a_knowing_confidence_from_noise():
    rng = np.random.default_rng(0)
    err = rng.exponential(0.1, 10_000)
    knows, noise = conf_ranking(err, -err), conf_ranking(err, rng.random(10_000))
    assert knows["top50"] == pytest.approx(knows["oracle50"]) and knows["top25"] < knows["top50"] < knows["all"]
    assert abs(noise["top50"] - noise["all"]) < 0.05 * noise["all"] < knows["all"] - knows["top50"]
    assert conf_ranking(err, err)["top50"] > noise["all"]  # a confidence that is backwards
    # a map keeping conf >= c: a knowing confidence keeps better pixels the higher c is
    conf = 1.0 / (1.0 + err / 0.1)
    by = conf_ranking(err, conf)["by_threshold"]
    assert by["0.05"]["kept"] > by["0.5"]["kept"] > 0 and by["0.5"]["error"] < by["0.05"]["error"]
    assert by["0.5"]["good"] == 1.0 and by["0.5"]["kept"] == pytest.approx((err <= 0.1).mean(), abs=1e-3)


def test_metric_package_is_also_scored_without_the_scale_fit(tiny_package, tmp_path):
    import json
    import shutil

    from abot_edge.package import load_package

    pkg = tmp_path / "metric"
    shutil.copytree(tiny_package, pkg)
    m = json.loads((pkg / "manifest.json").read_text())
    m["config"]["units"] = "metric"
    (pkg / "manifest.json").write_text(json.dumps(m))
    assert load_package(pkg).units == "metric" and load_package(tiny_package).units == "relative"
    res = heldout_table(pkg, n_frames=8, sequences=(("room", "handheld"),), vo=False)
    row = res["rows"][0]["model"]
    assert res["units"] == "metric" and row["ate_se3"] >= row["ate_rmse"] - 1e-9  # the scale fit only helps


def test_classical_vo_tracks_a_turning_walk():
    cam = SimCamera("field", "handheld", n_frames=40, seed=HELDOUT_SEED_BASE + 7)
    imgs = [f.image for f in cam]
    T = classical_vo(imgs, cam.K)
    vo = evaluate(cam.times, cam.poses, cam.times, T, "sim3", deltas=(1,), max_diff=1e-6)
    cv = evaluate(cam.times, cam.poses, cam.times, constant_velocity(cam.poses), "sim3", deltas=(1,), max_diff=1e-6)
    assert vo["rpe_r"] < cv["rpe_r"]  # the classical baseline is a real one
    assert np.isfinite(vo["ate_rmse"])


def test_pose_response_tells_a_constant_output_from_a_live_one():
    from abot_eval.heldout import pose_response

    cam = SimCamera("room", "handheld", n_frames=40, seed=HELDOUT_SEED_BASE + 3)
    T = cam.poses
    live = pose_response(T, T)
    assert live["rot_std_ratio"] == np.float64(1.0) and live["rot_corr"] > 0.999 and live["trans_dir_cos"] > 0.999
    const = pose_response(constant_velocity(T), T)  # the same step every frame
    assert const["rot_std_ratio"] < 1e-6 and const["rot_corr"] == 0.0


def test_step_response_tells_a_measured_step_from_a_speed_prior():
    from abot_eval.heldout import pose_response, step_response

    true = np.concatenate([np.linspace(0.5, 0.0, 20), np.zeros(5), np.linspace(0.0, 0.8, 25)])
    rng = np.random.default_rng(1)
    measured = step_response(0.2 * true * rng.uniform(0.95, 1.05, true.size), true)  # a sixth of the unit, noisy
    assert measured["step_corr"] > 0.98 and measured["step_slope"] == pytest.approx(1.0, abs=0.08)
    assert measured["still_frames"] == 7 and measured["pred_still_m"] == 0.0
    prior = step_response(np.full_like(true, 0.09) + rng.normal(0, 1e-3, true.size), true)  # a street prior
    assert abs(prior["step_corr"]) < 0.5 and abs(prior["step_slope"]) < 0.05
    assert prior["pred_still_m"] == pytest.approx(0.09, abs=0.01)
    const = step_response(true[:10] * 0 + 0.3, np.full(10, 0.3))  # constant speed: nothing to follow
    assert const["step_corr"] is None and const["step_slope"] is None
    cam = SimCamera("street", "drive-varied", n_frames=40, seed=HELDOUT_SEED_BASE + 7)
    r = pose_response(cam.poses, cam.poses)
    assert r["step_corr"] == pytest.approx(1.0) and r["step_slope"] == pytest.approx(1.0)
    assert pose_response(constant_velocity(cam.poses), cam.poses)["step_slope"] == pytest.approx(0.0, abs=1e-9)


def test_rpe_t_parts_split_direction_from_length_error():
    from abot_edge.se3 import relative_steps
    from abot_eval.heldout import rpe_t_parts

    cam = SimCamera("room", "handheld", n_frames=40, seed=HELDOUT_SEED_BASE + 5)
    T, t = cam.poses, cam.times
    assert max(rpe_t_parts(T, T, t).values()) < 1e-9
    S = relative_steps(T)
    rng = np.random.default_rng(0)
    S[:, :3, 3] *= rng.uniform(0.5, 1.5, (len(S), 1))  # right directions, wrong lengths
    out = [T[0]]
    for step in S:
        out.append(out[-1] @ step)
    parts = rpe_t_parts(np.stack(out), T, t)
    full = evaluate(t, T, t, np.stack(out), "sim3", deltas=(1,), max_diff=1e-6)["rpe_t"]
    assert parts["true_length"] < 1e-6 and parts["true_direction"] == pytest.approx(full, rel=1e-6)


def test_heldout_with_track_refinement_reports_it(tiny_package):
    res = heldout_table(tiny_package, n_frames=8, sequences=(("room", "handheld"),), vo=False, track_refine="rotation")
    row = res["rows"][0]
    assert res["track_refine"] == "rotation" and 0 <= row["track_fallbacks"] <= 7
    assert "tracks" in row["latency_ms"] and np.isfinite(row["model"]["rpe_r"])
    assert heldout_table(tiny_package, n_frames=4, sequences=(("room", "handheld"),), vo=False)["track_refine"] is None


def test_seed_base_moves_the_seeds_and_refuses_the_training_range(tiny_package):
    res = heldout_table(
        tiny_package, n_frames=4, sequences=(("room", "handheld"), ("field", "quadruped")), vo=False, seed_base=500
    )
    assert [r["seed"] for r in res["rows"]] == [500, 600] and res["seed_base"] == 500
    assert res["sequences"] == ["room:handheld", "field:quadruped"]
    with pytest.raises(ValueError, match="training seeds"):
        heldout_table(tiny_package, n_frames=4, sequences=(("room", "handheld"),), vo=False, seed_base=499_950)
