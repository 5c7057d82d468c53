"""Track refinement: KLT tracks on the model's depth correct its relative pose."""

import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from abot_edge import InputError, StreamingReconstructor
from abot_edge.se3 import inv_T, make_T, so3_exp, so3_log
from abot_edge.tracks import TrackConfig, klt_back, klt_tracks, refine_step, to_gray_u8, window_depth
from abot_sim import SimCamera

DEFAULT = Path(__file__).resolve().parents[2] / "models" / "default"


def rot_deg(R):
    return float(np.degrees(np.linalg.norm(so3_log(R))))


def _previous(step):
    """``refine_step``'s ``d_prev`` and ``R_prev`` for the step after the chain's ``step``."""
    if step is None:
        return {"d_prev": None, "R_prev": None}
    return {"d_prev": step[:3, :3].T @ step[:3, 3], "R_prev": step[:3, :3]}


def _pair(scene, traj, seed):
    cam = SimCamera(scene, traj, n_frames=6, width=224, height=126, seed=seed)
    a, b = cam.frame_with_gt(2), cam.frame_with_gt(3)
    gray = [cv2.cvtColor(x["image"], cv2.COLOR_RGB2GRAY) for x in (a, b)]
    return gray, a["depth"], cam.K[0, 0], inv_T(a["T_world_cam"]) @ b["T_world_cam"]


SEQS = [("room", "handheld", 11), ("field", "quadruped", 12), ("street", "drive", 13), ("street", "quadruped", 14)]


@pytest.mark.parametrize("scene,traj,seed", SEQS)
def test_rotation_is_recovered_whatever_the_depth_scale(scene, traj, seed):
    """A model pose 1.5 deg off with a third of the step length, refined on the
    true depth and on a depth twice too far: the rotation comes back to
    < 0.15 deg (0.02-0.11 measured) either way; ``rotation`` mode keeps the
    model's translation exactly; ``full`` on the true depth, trusted, restores
    the step length."""
    (g0, g1), depth, f, true = _pair(scene, traj, seed)
    bad = make_T(true[:3, :3] @ so3_exp(np.radians([0.8, -1.2, 0.5])), 0.3 * true[:3, 3])
    assert rot_deg(bad[:3, :3].T @ true[:3, :3]) > 1.4
    for scale in (1.0, 2.0):
        T, info = refine_step(g0, g1, depth * scale, f, bad, TrackConfig(mode="rotation"))
        assert info["used"] >= 100 and info["used"] <= info["tracks"]
        assert rot_deg(T[:3, :3].T @ true[:3, :3]) < 0.15, scale
        assert np.array_equal(T[:3, 3], bad[:3, 3])
        assert info["rot_change_deg"] == pytest.approx(rot_deg(bad[:3, :3].T @ T[:3, :3]), abs=1e-6)
    # the true depth, trusted (the default ``depth_rel`` 8 barely uses a depth)
    T, _ = refine_step(g0, g1, depth, f, bad, TrackConfig(mode="full", depth_rel=0.05))
    err = lambda T: np.linalg.norm(T[:3, 3] - true[:3, 3])  # noqa: E731
    assert err(T) < 0.6 * err(bad)  # 0.03-0.04 of the step measured; the street quadruped's short step 0.36
    T, _ = refine_step(g0, g1, depth, f, bad, TrackConfig(mode="direction"))
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(np.linalg.norm(bad[:3, 3]), rel=1e-9)


@pytest.mark.parametrize("scene,traj,seed", [("street", "drive", 13), ("room", "handheld", 11)])
def test_a_still_camera_that_the_model_sees_moving_is_stopped_by_the_parallax_check(scene, traj, seed):
    """The same image twice (a stopped car) with the model's step as if it
    drove on: the tracks do not move, so the step shrinks to ~0 in the modes
    that keep the model's length; a real step the tracks confirm is left as
    the model said; ``parallax_ratio=0`` turns the check off."""
    (g0, g1), depth, f, true = _pair(scene, traj, seed)
    driving = make_T(true[:3, :3], 3.0 * true[:3, 3])  # the default's 0.15 m/frame on a stopped car, say
    for mode in ("direction", "rotation"):
        T, info = refine_step(g0, g0, depth, f, driving, TrackConfig(mode=mode))
        p_obs, p_exp = info["parallax_px"]
        assert p_exp >= 1.0 and p_obs < 0.05 * p_exp, info["parallax_px"]
        assert info["length_scale"] < 0.2 and np.linalg.norm(T[:3, 3]) < 0.2 * np.linalg.norm(driving[:3, 3])
        T, info = refine_step(g0, g1, depth, f, true, TrackConfig(mode=mode))
        assert "length_scale" not in info and info["parallax_px"][0] > 0.5 * info["parallax_px"][1]
        assert np.linalg.norm(T[:3, 3]) == pytest.approx(np.linalg.norm(true[:3, 3]), rel=1e-9)
        T, info = refine_step(g0, g0, depth, f, driving, TrackConfig(mode=mode, parallax_ratio=0.0))
        assert "length_scale" not in info
        assert np.linalg.norm(T[:3, 3]) == pytest.approx(np.linalg.norm(driving[:3, 3]), rel=1e-9)


@pytest.mark.parametrize("scene,traj,seed", SEQS)
def test_a_wide_baseline_the_model_turned_wrong_is_solved_from_the_tracks_pnp(scene, traj, seed):
    """A 4-fps pair (0.18-1.8 m and up to 3.5 deg apart) with the model's
    rotation 8 deg off: most tracks miss the mistrack bound at the model's
    pose, and the solve held near it ends 0.75-1.9 deg from the truth
    (measured; asserted > 0.6). The PnP anchor brings it to 0.08-0.30 deg
    (asserted < 0.45), ``direction`` still at the model's step length. 1.5
    deg off, the model's pose is kept as the start: bit-equal to no anchor."""
    cam = SimCamera(scene, traj, n_frames=6, width=224, height=126, seed=seed, fps=4.0)
    a, b = cam.frame_with_gt(2), cam.frame_with_gt(3)
    g0, g1 = (cv2.cvtColor(x["image"], cv2.COLOR_RGB2GRAY) for x in (a, b))
    true, f = inv_T(a["T_world_cam"]) @ b["T_world_cam"], cam.K[0, 0]
    axis = np.array([0.6, -0.7, 0.39]) / np.linalg.norm([0.6, -0.7, 0.39])
    bad = make_T(true[:3, :3] @ so3_exp(np.radians(8.0) * axis), 0.5 * true[:3, 3])
    T_off, info_off = refine_step(g0, g1, a["depth"], f, bad, TrackConfig(anchor_below=0.0))
    T, info = refine_step(g0, g1, a["depth"], f, bad, TrackConfig())
    assert info_off["anchored"] == 0 and rot_deg(T_off[:3, :3].T @ true[:3, :3]) > 0.6
    assert info["anchored"] >= 50 and info["used"] > info_off["used"]
    assert rot_deg(T[:3, :3].T @ true[:3, :3]) < 0.45
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(np.linalg.norm(bad[:3, 3]), rel=1e-9)
    near = make_T(true[:3, :3] @ so3_exp(np.radians(1.5) * axis), 0.5 * true[:3, 3])
    T_off, _ = refine_step(g0, g1, a["depth"], f, near, TrackConfig(anchor_below=0.0))
    T, info = refine_step(g0, g1, a["depth"], f, near, TrackConfig())
    assert info["anchored"] == 0 and np.array_equal(T, T_off)


def test_an_anchor_whose_rotation_the_tracks_refute_is_not_taken(monkeypatch):
    """``TrackConfig.anchor_epipolar``: the 4-fps pair with the model 8 deg
    off, where the real PnP anchor is taken (its rotation fits the tracks);
    a PnP that claims 200 inliers for a rotation 12 deg off about the optical
    axis (a wrong model depth on real footage) is refused, bit-equal to no
    anchor, and taken with the check off. (A yaw or pitch of 12 deg fits
    these narrow-view tracks about as well as the model's 8 deg: a turn and
    a sideways step look alike, which is why the check only refuses what
    fits worse than the start.)"""
    import abot_edge.tracks as tracks

    cam = SimCamera("room", "handheld", n_frames=6, width=224, height=126, seed=11, fps=4.0)
    a, b = cam.frame_with_gt(2), cam.frame_with_gt(3)
    g0, g1 = (cv2.cvtColor(x["image"], cv2.COLOR_RGB2GRAY) for x in (a, b))
    true, f = inv_T(a["T_world_cam"]) @ b["T_world_cam"], cam.K[0, 0]
    bad = make_T(true[:3, :3] @ so3_exp(np.radians([4.6, -5.4, 3.0])), 0.5 * true[:3, 3])
    _, info = refine_step(g0, g1, a["depth"], f, bad, TrackConfig())
    assert info["anchored"] >= 50
    wrong = inv_T(make_T(true[:3, :3] @ so3_exp(np.radians([3.0, 0.0, 12.0])), true[:3, 3]))
    x_wrong = np.r_[cv2.Rodrigues(wrong[:3, :3])[0].ravel(), wrong[:3, 3]]
    monkeypatch.setattr(tracks, "_pnp_anchor", lambda *args: (x_wrong.copy(), 200))
    T, info = refine_step(g0, g1, a["depth"], f, bad, TrackConfig())
    T_none, _ = refine_step(g0, g1, a["depth"], f, bad, TrackConfig(anchor_below=0.0))
    assert info["anchored"] == 0 and np.array_equal(T, T_none)
    T, info = refine_step(g0, g1, a["depth"], f, bad, TrackConfig(anchor_epipolar=False))
    assert info["anchored"] == 200 and not np.array_equal(T, T_none)


def test_a_start_that_loses_the_tracks_restarts_from_their_essential_matrix():
    """``TrackConfig.rescue_essential``: the 4-fps pair with 40 of its
    tracks (a low-texture frame), the model's pose turned 30 deg about the
    optical axis and 10 and 5 about the others, and no anchor: fewer than
    ``min_tracks`` are within the mistrack bound of it, and without the
    rescue the model's pose comes back untouched (``used`` 0); with it the
    solve starts from the tracks' essential matrix and ends within 1.5 deg of
    the truth at the model's step length."""
    cam = SimCamera("room", "handheld", n_frames=6, width=224, height=126, seed=11, fps=4.0)
    a, b = cam.frame_with_gt(2), cam.frame_with_gt(3)
    g0, g1 = (cv2.cvtColor(x["image"], cv2.COLOR_RGB2GRAY) for x in (a, b))
    true, f = inv_T(a["T_world_cam"]) @ b["T_world_cam"], cam.K[0, 0]
    p, q = klt_tracks(g0, g1, TrackConfig())
    few = (p[:: len(p) // 40][:40], q[:: len(p) // 40][:40])
    bad = make_T(true[:3, :3] @ so3_exp(np.radians([5.0, 10.0, 30.0])), 0.5 * true[:3, 3])
    off = TrackConfig(anchor_below=0.0, rescue_essential=False)
    T, info = refine_step(g0, g1, a["depth"], f, bad, off, few)
    assert info["used"] == 0 and np.array_equal(T, bad) and "rescued" not in info
    T, info = refine_step(g0, g1, a["depth"], f, bad, TrackConfig(anchor_below=0.0), few)
    assert info["rescued"] >= 20 and info["used"] >= 20
    assert rot_deg(T[:3, :3].T @ true[:3, :3]) < 1.5
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(np.linalg.norm(bad[:3, 3]), rel=1e-9)


def test_a_rotations_epipolar_fit_needs_no_depth_and_prefers_the_truth():
    """``rotation_fit_px2`` on synthetic tracks (0.1 px noise, a forward and
    a sideways step): the true rotation fits to about the noise, one 1 or 3
    deg off fits worse, and mistracks on a quarter of the tracks do not
    change which is better."""
    from abot_edge.tracks import _normalised, rotation_fit_px2

    for step_dir in ([0, 0, 1], [1, 0, 0.2]):
        a, b, true, K = _synthetic_tracks(step_dir)
        b[::4] += np.random.default_rng(1).uniform(-8, 8, (len(b[::4]), 2))
        x1, x2 = _normalised(a, K), _normalised(b, K)
        R = true[:3, :3].T  # X_cur = R X_prev
        fit = rotation_fit_px2(x1, x2, R, K[0, 0])
        assert fit < 0.05
        for deg in (1.0, 3.0):
            off = so3_exp(np.radians(deg) * np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])) @ R
            assert rotation_fit_px2(x1, x2, off, K[0, 0]) > 4 * fit, (step_dir, deg)


def _synthetic_tracks(step_dir, n=300, noise_px=0.1, seed=0, step_m=0.15):
    """Points 2-6 m ahead seen from two cameras ``step_m`` apart along
    ``step_dir`` (previous camera's frame) with a 2-deg turn: the tracks of a
    224x126 camera at focal 160, the truth ``T_prev_cur`` and ``K``."""
    rng = np.random.default_rng(seed)
    K = np.array([[160.0, 0, 111.5], [0, 160.0, 62.5], [0, 0, 1]])
    uv = rng.uniform([5, 5], [219, 121], (n, 2))
    z = rng.uniform(2.0, 6.0, n)
    X = np.c_[(uv - K[:2, 2]) / 160.0 * z[:, None], z]
    true = make_T(so3_exp(np.radians([0.5, 2.0, 0.3])), step_m * np.asarray(step_dir) / np.linalg.norm(step_dir))
    Xc = (X - true[:3, 3]) @ true[:3, :3]  # in the current camera
    uv1 = Xc[:, :2] / Xc[:, 2:] * 160.0 + K[:2, 2] + rng.normal(0, noise_px, (n, 2))
    return uv, uv1, true, K


def test_the_tracks_direction_replaces_a_model_direction_they_contradict():
    """The model's step points forward while the camera moved sideways
    (handheld footage): the tracks' essential matrix gives the direction
    back (14 deg off at 0.1-px noise against the model's 100: a narrow lens
    pins a sideways step's forward part poorly); a model direction the
    tracks agree with is left alone, and so is one the parallax cannot check
    (a turn on the spot)."""
    from abot_edge.tracks import _tracks_direction

    cfg = TrackConfig(direction="tracks")
    a, b, true, K = _synthetic_tracks([1.0, 0.1, -0.2])
    d = _tracks_direction(a, b, K, np.array([0.0, 0.0, 1.0]), cfg)
    t = true[:3, 3] / np.linalg.norm(true[:3, 3])
    angle = lambda u, v: np.degrees(np.arccos(np.clip(u @ v, -1, 1)))  # noqa: E731
    assert d is not None and angle(d, t) < 20.0 and angle(np.array([0.0, 0.0, 1.0]), t) > 95.0
    assert _tracks_direction(a, b, K, t, cfg) is None  # the model was right
    near = t + np.array([0.0, 0.2, 0.0])  # ~11 deg off: inside direction_min_deg
    assert _tracks_direction(a, b, K, near / np.linalg.norm(near), cfg) is None
    a, b, _, K = _synthetic_tracks([1.0, 0.0, 0.0])
    b = a + (b - a) * 0.0 + (b - a).mean(0)  # one shift for all: no parallax to measure
    assert _tracks_direction(a, b, K, np.array([0.0, 0.0, 1.0]), cfg) is None
    # a turn on the spot with a hair of translation: under direction_parallax_px
    a, b, true, K = _synthetic_tracks([1.0, 0.0, 0.0], noise_px=0.02, step_m=0.004)
    assert _tracks_direction(a, b, K, np.array([0.0, 0.0, 1.0]), cfg) is None


def test_the_tracks_direction_in_front_of_a_wall_and_among_mistracks():
    """Ten sideways steps in front of a wall (80% of the corners on one
    plane 2.5 m ahead, the rest on the floor): a homography explains over
    80% of the tracks every time, and the plane check at 0.8 refuses all
    ten; with it off (the default) the essential matrix's direction replaces
    the model's forward one on 5 of them, each within 15 deg of the truth
    (2-14 measured; where the forward direction fits as well at some
    rotation, nothing switches). Half of the tracks mistracked (moved 5-20
    px): the inliers' direction still comes back at ``direction_min_inliers``
    0.4, not at 0.6."""
    from abot_edge.tracks import _tracks_direction

    K = np.array([[112.0, 0, 111.5], [0, 112.0, 62.5], [0, 0, 1]])
    fwd = np.array([0.0, 0.0, 1.0])
    angle = lambda u, v: np.degrees(np.arccos(np.clip(u @ v, -1, 1)))  # noqa: E731

    def project(P):
        return P[:, :2] / P[:, 2:] * 112.0 + K[:2, 2]

    taken = 0
    for seed in range(10):
        rng = np.random.default_rng(seed)
        uv = rng.uniform([5, 5], [219, 121], (240, 2))
        wall = np.c_[(uv - K[:2, 2]) / 112.0 * 2.5, np.full(240, 2.5)]
        floor = np.c_[rng.uniform(-1.5, 1.5, 60), np.full(60, 0.8), rng.uniform(1.2, 2.5, 60)]
        X = np.r_[wall, floor]
        true = make_T(so3_exp(np.radians([0.4, -1.5, 0.6])), 0.12 * np.array([1.0, 0.05, 0.15]) / 1.012)
        a = project(X) + rng.normal(0, 0.1, (300, 2))
        b = project((X - true[:3, 3]) @ true[:3, :3]) + rng.normal(0, 0.1, (300, 2))
        _, mh = cv2.findHomography(a, b, cv2.RANSAC, 1.0)
        assert mh.sum() > 0.8 * len(a)  # a plane for the homography test
        assert _tracks_direction(a, b, K, fwd, TrackConfig(direction_homography_max=0.8)) is None
        d = _tracks_direction(a, b, K, fwd, TrackConfig())
        if d is not None:
            taken += 1
            assert angle(d, true[:3, 3] / np.linalg.norm(true[:3, 3])) < 15.0
    assert taken >= 4  # 5 measured
    a, b, true, K = _synthetic_tracks([1.0, 0.1, -0.2])
    rng = np.random.default_rng(1)
    bad = rng.random(len(a)) < 0.5
    th, r = rng.uniform(0, 2 * np.pi, len(a)), rng.uniform(5, 20, len(a))
    b = np.where(bad[:, None], b + np.c_[np.cos(th), np.sin(th)] * r[:, None], b)
    d = _tracks_direction(a, b, K, fwd, TrackConfig())
    assert d is not None and angle(d, true[:3, 3] / np.linalg.norm(true[:3, 3])) < 20.0
    assert _tracks_direction(a, b, K, fwd, TrackConfig(direction_min_inliers=0.6)) is None
    for bad_cfg in (dict(direction_min_inliers=1.5), dict(direction_homography_max=-1.0)):
        with pytest.raises(ValueError):
            TrackConfig(**bad_cfg)


def test_the_previous_steps_direction_replaces_a_model_direction_the_tracks_reject():
    """Sideways tracks (the synthetic 224x126 camera), the model's step
    forward: the previous step's direction, 10 deg off the truth, fits the
    tracks better and becomes the direction the tests start from; one that
    points backwards does not, nor any with ``direction_previous`` off. On a
    simulated handheld pair with the model's direction 90 deg off, the
    refined step comes out closer to the true direction with it than without
    it (``refine_step(..., d_prev=)``: 4.6 deg against 36 measured)."""
    from abot_edge.tracks import _previous_fits_better

    a, b, true, K = _synthetic_tracks([1.0, 0.1, -0.2])
    t = true[:3, 3] / np.linalg.norm(true[:3, 3])
    fwd = np.array([0.0, 0.0, 1.0])
    model = make_T(true[:3, :3], 0.15 * fwd)
    near = so3_exp(np.radians([0.0, 0.0, 10.0])) @ t
    assert _previous_fits_better(a, b, K, fwd, near, model)
    assert not _previous_fits_better(a, b, K, t, -fwd, make_T(true[:3, :3], 0.15 * t))
    assert not _previous_fits_better(a, b, K, fwd, np.zeros(3), model)

    angle = lambda u, v: np.degrees(np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1)))  # noqa: E731
    (g0, g1), depth, f, true = _pair("room", "handheld", 11)
    t = true[:3, 3] / np.linalg.norm(true[:3, 3])
    side = np.cross(t, [0.0, 1.0, 0.0])
    bad = make_T(true[:3, :3], np.linalg.norm(true[:3, 3]) * side / np.linalg.norm(side))
    d_prev = so3_exp(np.radians([0.0, 8.0, 0.0])) @ t
    T_on, info_on = refine_step(g0, g1, depth, f, bad, TrackConfig(), d_prev=d_prev)
    T_off, info_off = refine_step(g0, g1, depth, f, bad, TrackConfig(direction_previous=False), d_prev=d_prev)
    assert info_on["direction_from_previous"] and not info_off["direction_from_previous"]
    assert angle(T_on[:3, 3], t) < angle(T_off[:3, 3], t)
    assert angle(T_on[:3, 3], t) < 10.0 and angle(T_off[:3, 3], t) > 20.0


def test_the_essential_matrix_computed_ahead_is_used_only_for_its_own_tracks_and_focal():
    """``epipolar`` (what the reconstructor computes on the tracks' thread)
    handed to the direction test gives the direction it computes itself; one
    for another focal or other tracks is not used (the test computes its
    own), so a stale one cannot change a step."""
    from abot_edge.tracks import _tracks_direction, epipolar

    cfg = TrackConfig()
    a, b, true, K = _synthetic_tracks([1.0, 0.1, -0.2])
    fwd = np.array([0.0, 0.0, 1.0])
    d = _tracks_direction(a, b, K, fwd, cfg)
    g = epipolar(a, b, K)
    assert g.fits(K, len(a)) and g.n > 0.9 * len(a)
    assert np.array_equal(_tracks_direction(a, b, K, fwd, cfg, None, g), d)
    K2 = K.copy()
    K2[0, 0] = K2[1, 1] = 120.0
    stale = epipolar(a, b, K2)
    assert not stale.fits(K, len(a)) and not g.fits(K, len(a) - 1)
    assert np.array_equal(_tracks_direction(a, b, K, fwd, cfg, None, stale), d)
    assert epipolar(a[:3], b[:3], K).n == 0  # too few tracks: no essential matrix


def test_the_previous_steps_rotation_is_the_start_where_it_explains_the_tracks_better():
    """A simulated handheld pair: the model's rotation 3 deg off, the
    previous step's within 0.3 deg of this one's (a constant angular
    velocity): the solve starts from the previous one (``R_prev``) and ends
    at least as close to the truth (0.015 deg against 0.055 measured); a previous rotation 4 deg off where the
    model's is right is not taken, nor any with ``rotation_previous`` off."""
    (g0, g1), depth, f, true = _pair("room", "handheld", 11)
    R_true = true[:3, :3]
    model = make_T(R_true @ so3_exp(np.radians([1.5, -2.5, 0.8])), true[:3, 3])
    near = R_true @ so3_exp(np.radians([0.2, 0.1, -0.15]))
    T_on, info_on = refine_step(g0, g1, depth, f, model, TrackConfig(), R_prev=near)
    T_off, info_off = refine_step(g0, g1, depth, f, model, TrackConfig(rotation_previous=False), R_prev=near)
    assert info_on["rotation_from_previous"] and not info_off["rotation_from_previous"]
    assert rot_deg(T_on[:3, :3].T @ R_true) <= rot_deg(T_off[:3, :3].T @ R_true) + 1e-9
    assert rot_deg(T_on[:3, :3].T @ R_true) < 0.3
    far = R_true @ so3_exp(np.radians([0.0, 4.0, 0.0]))
    right = make_T(R_true, true[:3, 3])
    assert not refine_step(g0, g1, depth, f, right, TrackConfig(), R_prev=far)[1]["rotation_from_previous"]
    # no previous step: the model's own start, as before
    T_none, info_none = refine_step(g0, g1, depth, f, model, TrackConfig())
    assert not info_none["rotation_from_previous"] and np.array_equal(T_none, T_off)


def test_a_direction_is_judged_at_the_rotation_that_suits_it():
    """A forward step with a 2-deg turn (points 4-40 m ahead, like a street):
    at a rotation 1.5 deg off in yaw the right direction fits the tracks
    badly (a yaw and a sideways step move distant points alike), at its own
    best rotation within the noise; a sideways direction stays a bad fit
    whatever the rotation (the near points' parallax tells them apart)."""
    from abot_edge.se3 import skew
    from abot_edge.tracks import _fit_directions, _sampson_px2, direction_fit_px2

    rng = np.random.default_rng(3)
    K = np.array([[160.0, 0, 111.5], [0, 160.0, 62.5], [0, 0, 1]])
    uv = rng.uniform([5, 5], [219, 121], (300, 2))
    z = rng.uniform(4.0, 40.0, 300)
    X = np.c_[(uv - K[:2, 2]) / 160.0 * z[:, None], z]
    true = make_T(so3_exp(np.radians([0.3, 2.0, 0.2])), np.array([0.0, 0.0, 1.0]))
    Xc = (X - true[:3, 3]) @ true[:3, :3]
    uv1 = Xc[:, :2] / Xc[:, 2:] * 160.0 + K[:2, 2] + rng.normal(0, 0.1, (300, 2))
    Ki = np.linalg.inv(K)
    x1, x2 = np.c_[uv, np.ones(300)] @ Ki.T, np.c_[uv1, np.ones(300)] @ Ki.T
    R_true = true[:3, :3].T  # X_cur = R X_prev + t
    R_off = so3_exp(np.radians([0.0, 1.5, 0.0])) @ R_true
    fwd, side = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    noise = _sampson_px2(skew(-R_true @ fwd) @ R_true, x1, x2, 160.0)
    assert noise < 0.02  # 0.1-px noise: ~0.005 px^2
    assert _sampson_px2(skew(-R_off @ fwd) @ R_off, x1, x2, 160.0) > 100 * noise
    assert direction_fit_px2(x1, x2, fwd, [R_off], 160.0) < 2 * noise
    assert direction_fit_px2(x1, x2, side, [R_off, R_true], 160.0) > 100 * noise
    # several directions fitted in one batch: each as on its own
    both = _fit_directions(x1, x2, np.stack([fwd, side]), R_off, 160.0)
    alone = [direction_fit_px2(x1, x2, d, [R_off], 160.0) for d in (fwd, side)]
    assert both == pytest.approx(alone, rel=1e-9)


def test_the_window_depth_is_the_triangulated_shape_in_the_models_units():
    """Corners 1.5-5 m ahead seen again from a frame 0.25 m and 3 deg away
    (0.1-px tracks), the model's depth 1.7x too far with 30% noise: the
    triangulated depth keeps the true shape (median error 0.5%, asserted
    2%) at the model's scale (within 8% of 1.7), its relative standard
    deviation a few percent; corners that did not track or tracked 4 px off
    their epipolar line are not used; a baseline a thousand times shorter
    triangulates nothing."""
    rng = np.random.default_rng(3)
    K = np.array([[150.0, 0, 111.5], [0, 150.0, 62.5], [0, 0, 1]])
    n = 200
    a, z = rng.uniform([5, 5], [219, 121], (n, 2)), rng.uniform(1.5, 5.0, n)
    X = np.c_[(a - K[:2, 2]) / 150.0 * z[:, None], z]  # previous camera

    def seen_from(T_old_prev):
        Xo = X @ T_old_prev[:3, :3].T + T_old_prev[:3, 3]
        return Xo[:, :2] / Xo[:, 2:] * 150.0 + K[:2, 2] + rng.normal(0, 0.1, (n, 2))

    T_op = make_T(so3_exp(np.radians([1.0, -3.0, 0.5])), np.array([0.25, 0.03, 0.05]))
    a_old = seen_from(T_op)
    z_model = 1.7 * z * (1 + 0.3 * rng.standard_normal(n))
    ok = np.ones(n, bool)
    ok[:10] = False
    a_old[10:20] += [0.0, 4.0]
    z_w, rel, good, s = window_depth(a, a_old, ok, T_op, K, z_model, TrackConfig())
    assert good.sum() >= 150 and not good[:20].any()
    scale = np.median(z_w[good] / z[good])
    assert scale == pytest.approx(1.7, rel=0.08)
    assert np.median(np.abs(z_w[good] / (scale * z[good]) - 1)) < 0.02
    assert np.median(rel[good]) < 0.1
    assert s == pytest.approx(1 / 1.7, rel=0.08)  # the true baseline: the model's depth is 1.7x too far
    # the chain's step between the two frames 2.5x too long: the same shape, the scale says 2.5x
    long = make_T(T_op[:3, :3], 2.5 * T_op[:3, 3])
    z_l, _, good_l, s_l = window_depth(a, a_old, ok, long, K, z_model, TrackConfig())
    assert good_l.sum() >= 150 and s_l / s == pytest.approx(2.5, rel=0.02)
    np.testing.assert_allclose(z_l[good & good_l], z_w[good & good_l], rtol=0.02)
    short = make_T(T_op[:3, :3], 1e-3 * T_op[:3, 3])
    z_s, _, good_s, s_s = window_depth(a, seen_from(short), ok, short, K, z_model, TrackConfig())
    assert not good_s.any() and math.isnan(s_s)


@pytest.mark.parametrize("traj,seed", [("handheld", 11), ("real:fr2_desk", 15)])
def test_the_window_depth_corrects_a_model_depth_with_the_wrong_shape(traj, seed):
    """Frame 10 -> 11 of a simulated room, the model's depth 1.7x too far and
    tilted (+-30% across, +-20% down), its direction 40 deg off. The
    recorded handheld motion (fr2_desk) moved sideways since frame 0: lifted
    on that depth the tracks turn the direction to 28 deg off (measured),
    lifted on the depth the corners triangulate with frame 0 (the chain's
    pose, here the truth) to 19. The synthetic walker moved within 30 deg
    of its optical axis: no window depth (measured with it: 33 -> 28) and no
    scale from it. Where it is used, its scale is the model depth's error
    (the chain's poses are the truth here: 1 / 1.7 within 10%)."""
    cam = SimCamera("room", traj, n_frames=14, width=224, height=126, seed=seed)
    fo, fp, fc = cam.frame_with_gt(0), cam.frame_with_gt(10), cam.frame_with_gt(11)
    go, gp, gc = (cv2.cvtColor(x["image"], cv2.COLOR_RGB2GRAY) for x in (fo, fp, fc))
    true = inv_T(fp["T_world_cam"]) @ fc["T_world_cam"]
    H, W = fp["depth"].shape
    yy, xx = np.mgrid[0:H, 0:W]
    z_bad = fp["depth"] * 1.7 * (1 + 0.6 * (xx / W - 0.5)) * (1 + 0.4 * (yy / H - 0.5))
    t = true[:3, 3]
    bad = make_T(true[:3, :3], 1.7 * so3_exp(np.radians([0, 40, 0])) @ t)
    cfg = TrackConfig()
    tracks = klt_tracks(gp, gc, cfg)
    window = (*klt_back(gp, go, tracks[0], cfg), inv_T(fo["T_world_cam"]) @ fp["T_world_cam"])

    def off_deg(T):
        return float(np.degrees(np.arccos(T[:3, 3] @ t / np.linalg.norm(T[:3, 3]) / np.linalg.norm(t))))

    T0, info0 = refine_step(gp, gc, z_bad, cam.K[0, 0], bad, cfg, tracks)
    T1, info1 = refine_step(gp, gc, z_bad, cam.K[0, 0], bad, cfg, tracks, window)
    assert info0["window_points"] == 0 and off_deg(bad) > 39
    if traj == "handheld":  # forwards: the corners near the focus of expansion have no parallax to triangulate
        assert info1["window_points"] == 0 and np.array_equal(T1, T0) and "window_scale" not in info1
        T1, info1 = refine_step(gp, gc, z_bad, cam.K[0, 0], bad, TrackConfig(window_min_angle_deg=0.0), tracks, window)
    assert info1["window_points"] >= 100 and off_deg(T1) < off_deg(T0) - (2.0 if traj == "handheld" else 5.0)
    assert info1["window_scale"] == pytest.approx(1 / 1.7, rel=0.1)
    off = TrackConfig(window_min_points=10_000)  # too few triangulated corners: the model's depth, as without
    assert np.array_equal(refine_step(gp, gc, z_bad, cam.K[0, 0], bad, off, tracks, window)[0], T0)


def test_the_parallax_is_what_the_rotation_does_not_explain():
    """The rotation's own image motion counts for nothing; a sideways step of
    0.15 m at 2-6 m and focal 160 moves the tracks ~6 px (160 x 0.15 / 4)."""
    from abot_edge.tracks import rotation_parallax_px

    for step_m, lo, hi in ((0.0, 0.0, 0.05), (0.15, 4.0, 9.0)):
        a, b, true, K = _synthetic_tracks([1.0, 0.0, 0.0], noise_px=0.0, step_m=step_m)
        R_cur_prev = true[:3, :3].T  # X_cur = R X_prev + t
        assert lo <= rotation_parallax_px(a, b, K, R_cur_prev) <= hi
        assert rotation_parallax_px(a, b, K, np.eye(3)) > 5.0  # the 2-deg turn itself is ~6 px
    with pytest.raises(ValueError, match="direction"):
        TrackConfig(direction="imu")


def test_no_texture_or_no_focal_returns_the_model_pose():
    flat = np.full((126, 224), 128, np.uint8)
    T0 = make_T(so3_exp(np.array([0.01, 0.0, 0.0])), np.array([0.0, 0.0, 0.1]))
    depth = np.full((126, 224), 3.0, np.float32)
    for args in ((flat, flat, depth, 150.0), (*_pair("room", "handheld", 11)[0], depth, float("nan"))):
        T, info = refine_step(*args, T0, TrackConfig())
        assert T is T0 and info["used"] == 0
    assert klt_tracks(flat, flat, TrackConfig())[0].shape == (0, 2)


def test_a_low_texture_frame_is_searched_again_for_fainter_corners():
    """A bare wall (faint texture, one bright edge that sets the corner
    quality's scale): fewer than ``few_corners`` corners at ``quality``,
    so the frame is searched down to ``quality_few`` and gives several times
    the tracks, all of them right; a textured frame gets the same tracks as
    without the second search."""
    rng = np.random.default_rng(3)
    wall = cv2.GaussianBlur(rng.normal(128, 25, (126, 224)), (0, 0), 1.5)
    wall[40:60, 100:140] = 250  # one strong feature
    wall = np.clip(wall, 0, 255).astype(np.uint8)
    shift = np.array([1.5, 0.5])
    moved = cv2.warpAffine(wall, np.float64([[1, 0, shift[0]], [0, 1, shift[1]]]), (224, 126), flags=cv2.INTER_CUBIC)
    once = klt_tracks(wall, moved, TrackConfig(few_corners=0))
    twice = klt_tracks(wall, moved, TrackConfig())
    assert len(once[0]) < TrackConfig().few_corners and len(twice[0]) > 3 * max(len(once[0]), 10)
    assert np.median(np.linalg.norm(twice[1] - twice[0] - shift, axis=1)) < 0.1
    textured = _pair("room", "handheld", 11)[0]
    for x, y in zip(
        klt_tracks(*textured, TrackConfig(few_corners=0)), klt_tracks(*textured, TrackConfig()), strict=True
    ):
        assert len(x) >= TrackConfig().few_corners
        np.testing.assert_array_equal(x, y)
    for bad in ({"few_corners": -1}, {"quality_few": 0.0}, {"quality_few": 0.05}):
        with pytest.raises(ValueError, match="few_corners|quality_few"):
            TrackConfig(**bad)


def test_tracks_at_a_multiple_of_the_input_come_back_in_input_pixels_and_are_finer():
    """``klt_tracks(..., scale=k)`` on images k times the model input's size:
    the tracks in the input's pixels (a known shift of 2.4 / -1.2 px at 3x is
    0.8 / -0.4 px there), closer to the truth than tracks on the same images
    fitted down to the input; ``scale_for`` takes as much of the camera's
    resolution as it has, rounded down, up to ``max_scale``."""
    cam = SimCamera("room", "handheld", n_frames=2, width=672, height=378, seed=5)
    big = cv2.cvtColor(cam.frame_with_gt(0)["image"], cv2.COLOR_RGB2GRAY)
    shift = np.array([2.4, -1.2])
    M = np.float64([[1, 0, shift[0]], [0, 1, shift[1]]])
    moved = cv2.warpAffine(big, M, big.shape[::-1], flags=cv2.INTER_CUBIC)
    cfg = TrackConfig()
    a, b = klt_tracks(big, moved, cfg, scale=3)
    inside = (a[:, 0] > 2) & (a[:, 0] < 221) & (a[:, 1] > 2) & (a[:, 1] < 123)
    assert inside.sum() >= 100 and a.max(0)[0] < 224 and a.max(0)[1] < 126
    err3 = np.median(np.linalg.norm((b - a)[inside] - shift / 3, axis=1))
    small = [cv2.resize(x, (224, 126), interpolation=cv2.INTER_AREA) for x in (big, moved)]
    a1, b1 = klt_tracks(*small, cfg)
    err1 = np.median(np.linalg.norm((b1 - a1) - shift / 3, axis=1))
    assert err3 < 0.03 and err3 < 0.5 * err1, (err3, err1)  # measured 0.016 against 0.073
    assert klt_tracks(big, small[1], cfg, scale=3)[0].shape == (0, 2)  # sizes differ: no tracks
    assert TrackConfig().scale_for(480, 640, 126, 224) == 1
    assert TrackConfig(max_scale=3).scale_for(480, 640, 126, 224) == 2  # 640 / 224 = 2.86
    assert TrackConfig(max_scale=3).scale_for(378, 672, 126, 224) == 3
    assert TrackConfig(max_scale=3).scale_for(1080, 1920, 126, 224) == 3
    assert TrackConfig(max_scale=3).scale_for(100, 150, 126, 224) == 1
    with pytest.raises(ValueError, match="max_scale"):
        TrackConfig(max_scale=0)


def test_unknown_mode_is_a_clear_error():
    with pytest.raises(ValueError, match="mode"):
        TrackConfig(mode="translation")


def test_to_gray_u8_matches_opencv():
    rng = np.random.default_rng(0)
    u8 = rng.integers(0, 256, (10, 12, 3), dtype=np.uint8)
    assert np.array_equal(to_gray_u8(u8.astype(np.float32) / 255), cv2.cvtColor(u8, cv2.COLOR_RGB2GRAY))


def test_reconstructor_track_refine_pose_only(tiny_package):
    """Pose-only with track refinement: the dense head runs (the depth is
    needed) but no points come out; ``rotation`` mode changes only the
    rotation of the model's step (the model's own outputs do not depend on
    it); every frame after the first reports its tracks or counts a fallback;
    reset starts again without a previous frame."""
    cam = SimCamera("room", "handheld", n_frames=8, width=224, height=126, seed=21)
    imgs = [f.image for f in cam]
    with StreamingReconstructor(tiny_package, pose_only=True) as plain:
        base = [plain.step(im).T_prev_cur for im in imgs]
    with StreamingReconstructor(tiny_package, pose_only=True, track_refine="rotation") as rec:
        out = [rec.step(im) for im in imgs]
        assert out[0].tracks is None and all(r.tracks is not None for r in out[1:])
        assert all(r.points_cam is None for r in out) and rec.stats["dense_frames"] == 0
        assert rec.stats["track_fallbacks"] == sum(r.tracks["used"] == 0 for r in out[1:])
        assert "tracks" in out[1].latency_ms and "tracks" in rec.graph_latency_ms()
        for r, T in zip(out[1:], base[1:], strict=True):
            assert np.array_equal(r.T_prev_cur[:3, 3], T[:3, 3])
            assert np.array_equal(r.tracks["T_model"], T)  # the model's own step, before the tracks
            assert r.tracks["focal_px"] > 0 or r.tracks["used"] == 0
        assert rec._step_prev is not None and np.array_equal(rec._step_prev, out[-1].T_prev_cur)
        rec.reset()  # the previous step's direction goes with the stream
        assert rec._step_prev is None
        assert rec.step(imgs[0]).tracks is None and rec._step_prev is None
        assert rec.step(imgs[1]).tracks is not None
    with StreamingReconstructor(tiny_package, dense_every=3, track_refine="direction") as rec:
        out = [rec.step(im) for im in imgs]
        assert [r.points_cam is not None for r in out] == [i % 3 == 0 for i in range(8)]
        for r, T in zip(out[1:], base[1:], strict=True):
            assert np.linalg.norm(r.T_prev_cur[:3, 3]) == pytest.approx(np.linalg.norm(T[:3, 3]), rel=1e-9)


def test_tracking_beside_the_graphs_gives_what_tracking_after_them_gives(tiny_package):
    """The reconstructor tracks frame n-1 -> n on its own thread while the
    graphs run; the refined step is exactly what ``refine_step`` computes
    from the same inputs afterwards, in order."""
    cam = SimCamera("room", "handheld", n_frames=8, width=224, height=126, seed=22)
    with StreamingReconstructor(tiny_package, track_refine="direction", keep_image=True) as rec:
        for k, f in enumerate(cam):
            before, step_prev = rec._track_prev, rec._step_prev
            r = rec.step(f.image)
            if k == 0:
                continue
            g_prev, z_prev, f_prev = before
            want, info = refine_step(
                g_prev, to_gray_u8(r.image), z_prev, f_prev, r.tracks["T_model"], rec.track_cfg, **_previous(step_prev)
            )
            assert np.array_equal(r.T_prev_cur, want) and info["used"] == r.tracks["used"]
    assert rec._track_pool is None  # close() stopped the tracking thread


def test_an_essential_matrix_that_fails_on_the_tracks_thread_is_computed_again(tiny_package, monkeypatch):
    """The reconstructor's essential matrix ahead of the solve is an
    optimisation: where it raises on the tracks' thread the solve computes
    its own, and the steps are those of a run where it worked."""
    import abot_edge.reconstructor as rc

    cam = SimCamera("room", "handheld", n_frames=6, width=224, height=126, seed=24)
    imgs = [f.image for f in cam]
    with StreamingReconstructor(tiny_package, track_refine="direction", focal_px=cam.K[0, 0]) as rec:
        want = [rec.step(im).T_prev_cur for im in imgs]

    def broken(*args):
        raise RuntimeError("essential matrix failed")

    monkeypatch.setattr(rc, "epipolar", broken)
    with StreamingReconstructor(tiny_package, track_refine="direction", focal_px=cam.K[0, 0]) as rec:
        got = [rec.step(im).T_prev_cur for im in imgs]
    assert got[0] is None and all(np.array_equal(g, w) for g, w in zip(got[1:], want[1:], strict=True))


def test_tracks_at_the_cameras_resolution_follow_the_same_frames_and_survive_a_size_change():
    """``max_scale`` 3 on a 672x378 camera: the tracks run on the frame at 3x
    the input (the same window), and the refined step is ``refine_step`` on
    those tracks brought to the input's pixels; a frame of another size in
    the stream gives no tracks for that pair (a counted fallback), not an
    error. The shipped package (random weights fit no focal to track with)."""
    from abot_edge.preprocess import fit_to

    cam = SimCamera("room", "handheld", n_frames=5, width=672, height=378, seed=23)
    cfg = TrackConfig(mode="direction", max_scale=3)
    imgs = [f.image for f in cam]
    with StreamingReconstructor(DEFAULT, track_refine=cfg, keep_image=True) as rec:
        assert (rec.H, rec.W) == (126, 224)
        for k, im in enumerate(imgs):
            before, step_prev = rec._track_prev, rec._step_prev
            r = rec.step(im)
            assert rec._track_prev[0].gray.shape == (378, 672) and rec._track_prev[0].scale == 3
            if k == 0:
                continue
            g_prev, z_prev, f_prev = before
            g_cur = to_gray_u8(fit_to(im.astype(np.float32) / 255, 378, 672, rec.package.input_fit))
            assert np.array_equal(rec._track_prev[0].gray, g_cur)  # 16:9: the whole view is the input's
            tracks = klt_tracks(g_prev.gray, g_cur, cfg, 3)
            want, info = refine_step(
                g_prev.gray, g_cur, z_prev, f_prev, r.tracks["T_model"], cfg, tracks, **_previous(step_prev)
            )
            assert np.array_equal(r.T_prev_cur, want) and info["used"] == r.tracks["used"] > 50
            assert r.tracks["tracks"] == len(tracks[0])
        fallbacks = rec.stats["track_fallbacks"]
        small = [cv2.resize(im, (224, 126), interpolation=cv2.INTER_AREA) for im in imgs[:2]]
        r = rec.step(small[0])
        assert r.tracks["used"] == 0 and rec.stats["track_fallbacks"] == fallbacks + 1
        assert rec._track_prev[0].gray.shape == (126, 224)  # 224x126 is the input's own size
        assert rec.step(small[1]).tracks["used"] > 50


def test_stream_with_tracks_and_the_step_filter_is_step_and_an_early_stop_keeps_the_track_pair():
    """run's pipeline (tracks beside the graphs, the step filter) through the
    lookahead feed gives step()'s poses to the bit; after a consumer stops
    early, the next step() tracks from the last frame processed, not from
    the frame that was read ahead. The shipped package, 6 frames."""
    cam = SimCamera("room", "handheld", n_frames=7, width=448, height=252, seed=29)
    imgs, ts = [f.image for f in cam], [float(t) for t in cam.times]
    opts = dict(track_refine="direction", step_smooth_s=1.0)
    with StreamingReconstructor(DEFAULT, **opts) as a, StreamingReconstructor(DEFAULT, threads=1, **opts) as b:
        want = [a.step(im, timestamp=t) for im, t in zip(imgs[:5], ts[:5], strict=True)]
        got = [r for _, r in b.stream(zip(imgs[:5], ts[:5], strict=True))]
        assert [r.tracks and r.tracks["used"] for r in got] == [r.tracks and r.tracks["used"] for r in want]
        assert sum(bool(r.tracks and r.tracks["used"]) for r in got) >= 3
        for x, y in zip(want, got, strict=True):
            np.testing.assert_array_equal(x.T_world_cam, y.T_world_cam)
            assert x.step_length_raw == y.step_length_raw
        for x, y in _stop_early_then_step(a, b, imgs, ts, 3, [6]):
            assert x.tracks["used"] > 0 and x.tracks["used"] == y.tracks["used"]
            np.testing.assert_array_equal(x.T_world_cam, y.T_world_cam)


def _stop_early_then_step(a, b, imgs, ts, processed: int, then: list[int]):
    """``b`` streams the first frames and its consumer stops once
    ``processed`` of them are in its chain (the next one read ahead and
    dropped); ``a`` steps the same ``processed`` frames; then both step the
    frames ``then``: the pairs of their results."""
    b.reset()
    for k, _ in b.stream(zip(imgs[: processed + 3], ts[: processed + 3], strict=True)):
        if k == processed - 2:
            break  # frames 0 .. processed - 1 in the chain, the next one read ahead
    a.reset()
    for im, t in zip(imgs[:processed], ts[:processed], strict=True):
        a.step(im, timestamp=t)
    return [(a.step(imgs[i], timestamp=ts[i]), b.step(imgs[i], timestamp=ts[i])) for i in then]


def test_the_window_depth_in_the_stream_is_steps_and_an_early_stop_keeps_its_frames():
    """With the window depth on (``window_frames`` 3 and at any angle to the
    optical axis, so that 12 frames can use it): the lookahead feed gives
    step()'s poses to the bit and uses the window on the same frames; a consumer that stops early leaves the
    window's frames as step() would have them (the frame read ahead is not
    among them), so both go on alike. ``window_frames`` 0 uses none."""
    cam = SimCamera("room", "real:fr2_desk", n_frames=13, width=448, height=252, seed=31)
    imgs, ts = [f.image for f in cam], [float(t) for t in cam.times]
    cfg = TrackConfig(
        mode="direction", window_frames=3, window_min_points=10, window_min_angle_deg=0.0, window_scale_tau_s=1.0
    )
    opts = dict(track_refine=cfg, step_smooth_s=1.0)
    with StreamingReconstructor(DEFAULT, **opts) as a, StreamingReconstructor(DEFAULT, threads=1, **opts) as b:
        want = [a.step(im, timestamp=t) for im, t in zip(imgs[:10], ts[:10], strict=True)]
        got = [r for _, r in b.stream(zip(imgs[:10], ts[:10], strict=True))]
        used = [r.tracks and r.tracks["window_points"] for r in want]
        assert [r.tracks and r.tracks["window_points"] for r in got] == used
        assert not any(used[:4]) and sum(bool(u) for u in used) >= 3 and a.stats["track_window_depth"] >= 3
        for x, y in zip(want, got, strict=True):
            np.testing.assert_array_equal(x.T_world_cam, y.T_world_cam)
        # the window's scale put a gain on the lengths from its first measurement on, alike in both
        first = used.index(next(u for u in used if u))
        assert a.window_scale_gain() == b.window_scale_gain() != 1.0
        with StreamingReconstructor(DEFAULT, track_refine=replace(cfg, window_scale_tau_s=0.0), step_smooth_s=1.0) as c:
            plain = [c.step(im, timestamp=t).T_world_cam for im, t in zip(imgs[: first + 1], ts, strict=False)]
            assert c.window_scale_gain() is None
        for x, y in zip(want[:first], plain, strict=False):
            np.testing.assert_array_equal(x.T_world_cam, y)
        assert not np.allclose(want[first].T_world_cam, plain[first])
        for x, y in _stop_early_then_step(a, b, imgs, ts, 7, [9, 10, 11, 12]):
            assert x.tracks["window_points"] == y.tracks["window_points"] > 0
            np.testing.assert_array_equal(x.T_world_cam, y.T_world_cam)
    with StreamingReconstructor(DEFAULT, track_refine=TrackConfig(window_frames=0)) as c:
        out = [c.step(im) for im in imgs[:6]]
        assert all(r.tracks["window_points"] == 0 for r in out[1:]) and c.stats["track_window_depth"] == 0
        assert c.window_scale_gain() is None
    with pytest.raises(InputError, match="step filter"):
        StreamingReconstructor(DEFAULT, track_refine=cfg, step_smooth_s=0)
    with pytest.raises(ValueError, match="window_frames > 0"):
        TrackConfig(window_frames=0, window_scale_tau_s=1.0)


def test_the_cameras_focal_fitted_to_the_input_is_what_the_track_solve_works_at(tiny_package):
    """``focal_px``: the camera's focal in the frames' pixels, fitted to the
    input with the frame (``fit_geometry``: a 448x252 camera and a 4:3 one
    at their own scales), in place of the focal the model's points imply;
    the model's own steps as without it; a bad focal is a clear error."""
    from abot_edge.preprocess import fit_geometry

    cam = SimCamera("room", "handheld", n_frames=5, width=448, height=252, seed=21)
    imgs = [f.image for f in cam]
    with StreamingReconstructor(tiny_package, pose_only=True, track_refine="direction") as own:
        mine = [own.step(im) for im in imgs]
    f = cam.focal_px
    with StreamingReconstructor(tiny_package, pose_only=True, track_refine="direction", focal_px=f) as rec:
        H, W, fit = rec.H, rec.W, rec.package.input_fit

        def fitted(h, w):
            return f * fit_geometry(h, w, H, W, fit)[2] / w

        out = [rec.step(im) for im in imgs]
        assert all(r.tracks["focal_px"] == pytest.approx(fitted(252, 448), rel=1e-12) for r in out[1:])
        assert all(r.tracks["focal_px"] != pytest.approx(fitted(252, 448), rel=1e-3) for r in mine[1:])
        for a, b in zip(mine[1:], out[1:], strict=True):
            np.testing.assert_array_equal(a.tracks["T_model"], b.tracks["T_model"])
        rec.reset()
        out = [rec.step(cv2.resize(im, (320, 240))) for im in imgs[:3]]
        assert out[1].tracks["focal_px"] == pytest.approx(fitted(240, 320), rel=1e-12) != fitted(252, 448)
    for bad in (0.0, -5.0, float("nan")):
        with pytest.raises(InputError, match="focal_px"):
            StreamingReconstructor(tiny_package, focal_px=bad)


def test_each_frame_keeps_its_own_fitted_focal_through_a_size_change_and_set_focal(tiny_package):
    """A stream that changes frame size mid-way: every frame's tracks lift the
    frame before on that frame's own fitted focal, in ``stream`` (where the
    next frame is admitted before this one's dense head runs) as in ``step``;
    ``set_focal`` takes effect from the next frame admitted."""
    from abot_edge.preprocess import fit_geometry

    cam = SimCamera("room", "handheld", n_frames=8, width=448, height=252, seed=22)
    imgs = [f.image for f in cam]
    mixed = imgs[:4] + [cv2.resize(im, (320, 240)) for im in imgs[4:]]
    f = cam.focal_px
    kw = {"pose_only": True, "track_refine": "direction"}
    with StreamingReconstructor(tiny_package, focal_px=f, **kw) as rec:
        H, W, fit = rec.H, rec.W, rec.package.input_fit

        def fitted(h, w):
            return f * fit_geometry(h, w, H, W, fit)[2] / w

        stepped = [rec.step(im, timestamp=i / 15) for i, im in enumerate(mixed)]
        rec.reset()
        streamed = [r for _, r in rec.stream((im, i / 15) for i, im in enumerate(mixed))]
    want = [fitted(252, 448)] * 4 + [fitted(240, 320)] * 3  # frame i reports frame i - 1's
    for out in (stepped, streamed):
        assert [r.tracks["focal_px"] for r in out[1:]] == pytest.approx(want, rel=1e-12)
    assert fitted(252, 448) != pytest.approx(fitted(240, 320), rel=1e-3)
    with StreamingReconstructor(tiny_package, **kw) as rec:
        out = [rec.step(im) for im in imgs[:3]]
        rec.set_focal(f)
        out += [rec.step(im) for im in imgs[3:6]]
        with pytest.raises(InputError, match="focal_px"):
            rec.set_focal(-1.0)
    assert all(r.tracks["focal_px"] != pytest.approx(fitted(252, 448), rel=1e-3) for r in out[1:3])
    assert [r.tracks["focal_px"] for r in out[4:]] == pytest.approx([fitted(252, 448)] * 2, rel=1e-12)


def test_the_whole_field_of_view_brings_the_tracks_outside_the_models_window():
    """``TrackConfig.full_view`` on a 4:3 camera (320x240 -> the 224x126
    input crops 21 rows off the top and the bottom at 224x168): the track
    image is the whole resized frame with the input's window at (0, 21), the
    same pixels inside it; tracks come back in the input's pixels, some above
    and below it; where the image moved >= ``full_view_min_px`` they join
    the solve (more tracks used, the rotation within 0.3 deg of the truth),
    below it they are left out (the tracks inside alone); off, the track
    image is the input's window itself."""
    from abot_edge.preprocess import fit_depth, fit_to
    from abot_edge.tracks import TrackImage, track_image

    cam = SimCamera("room", "handheld", n_frames=8, width=320, height=240, seed=31, fov_deg=60)
    f0, f1 = cam.frame_with_gt(2), cam.frame_with_gt(5)  # a wide baseline: three frames apart
    rgb = [x["image"].astype(np.float32) / 255 for x in (f0, f1)]
    on, off = TrackConfig(full_view=True), TrackConfig(full_view=False)
    t0, t1 = (track_image(x, 126, 224, "cover", on) for x in rgb)
    assert t0.gray.shape == (168, 224) and t0.origin == (0, 21) and t0.scale == 1
    crop = to_gray_u8(fit_to(rgb[0], 126, 224, "cover"))
    assert np.array_equal(t0.gray[21:147], crop)
    assert np.array_equal(track_image(rgb[0], 126, 224, "cover", off).gray, crop)
    a, b = klt_tracks(t0, t1, on)
    out = (a[:, 1] < -0.5) | (a[:, 1] > 125.5)
    assert out.sum() >= 20 and (~out).sum() >= 20 and a[:, 0].min() >= 0 and a[:, 0].max() <= 223
    a_in, _ = klt_tracks(t0.gray[21:147], t1.gray[21:147], on)
    assert len(a_in) < len(a)
    # a TrackImage of another window gives no tracks, not wrong ones
    assert len(klt_tracks(t0, TrackImage(t1.gray[21:147]), on)[0]) == 0

    depth = fit_depth(f0["depth"], 126, 224, "cover")
    K = cam.K * (224 / 320)
    T_true = inv_T(f0["T_world_cam"]) @ f1["T_world_cam"]
    T_model = make_T(T_true[:3, :3] @ so3_exp(np.radians([0.5, -0.8, 0.3])), T_true[:3, 3])
    moved = float(np.median(np.linalg.norm(b - a, axis=1)))
    assert moved > 3.0
    T_on, i_on = refine_step(t0, t1, depth, K[0, 0], T_model, on, (a, b))
    T_off, i_off = refine_step(t0, t1, depth, K[0, 0], T_model, on, klt_tracks(t0.gray[21:147], t1.gray[21:147], on))
    assert i_on["tracks"] == len(a) and i_on["used"] > i_off["used"]
    assert rot_deg(T_true[:3, :3].T @ T_on[:3, :3]) < 0.3
    _, i_still = refine_step(t0, t1, depth, K[0, 0], T_model, replace(on, full_view_min_px=moved + 1), (a, b))
    assert i_still["tracks"] == (~out).sum()
    with pytest.raises(ValueError, match="full_view_min_px"):
        TrackConfig(full_view_min_px=-1.0)


def test_the_whole_view_by_default_where_the_models_window_hides_much_of_the_camera():
    """``full_view="auto"`` (the default): a KITTI-like 3.3:1 frame (the
    window shows 54% of it), a portrait phone video, an ultra-wide 3:1 one
    and a 4:3 camera (75%) are tracked on their whole view; a 3:2 (84%),
    EuRoC's 752x480 (89%) and a 16:9 camera on the window; ``True`` /
    ``False`` force it; the reconstructor says which it used; other values
    are a clear error."""
    from abot_edge.tracks import track_image

    auto = TrackConfig()
    assert auto.full_view == "auto"
    for (h, w), whole in (
        ((376, 1241), True),
        ((1920, 1080), True),
        ((240, 720), True),
        ((480, 640), True),
        ((400, 600), False),
        ((480, 752), False),
        ((720, 1280), False),
    ):
        assert auto.whole_view(h, w, 126, 224, "cover") is whole, (h, w)
        assert TrackConfig(full_view=True).whole_view(h, w, 126, 224, "cover")
        assert not TrackConfig(full_view=False).whole_view(h, w, 126, 224, "cover")
    assert not TrackConfig(full_view_auto_share=0.5).whole_view(376, 1241, 126, 224, "cover")
    assert not TrackConfig(full_view_auto_share=0.7).whole_view(480, 640, 126, 224, "cover")
    rgb = np.random.default_rng(0).uniform(0, 1, (188, 620, 3)).astype(np.float32)
    t = track_image(rgb, 126, 224, "cover", auto)
    assert t.gray.shape == (126, 416) and t.origin == (96, 0)
    for bad in ({"full_view": "yes"}, {"full_view": 1}, {"full_view_auto_share": 1.5}):
        with pytest.raises(ValueError, match="full_view"):
            TrackConfig(**bad)
    with StreamingReconstructor(DEFAULT, track_refine="direction") as rec:
        assert rec.track_whole_view is None
        rec.step((rgb * 255).astype(np.uint8))
        assert rec.track_whole_view is True and rec._track_prev[0].origin == (96, 0)
        rec.step((rgb[:, 100:400] * 255).astype(np.uint8))  # 300x188: the window is most of it
        assert rec.track_whole_view is False


def test_the_reconstructor_tracks_the_whole_view_and_steps_as_refine_step():
    """A 4:3 stream with ``full_view``: the reconstructor keeps each frame's
    whole-view track image and its steps are ``refine_step`` on the tracks
    between them (the shipped package)."""
    from abot_edge.tracks import track_image

    cam = SimCamera("room", "handheld", n_frames=4, width=320, height=240, seed=32, fov_deg=60)
    cfg = TrackConfig(mode="direction", full_view=True)
    imgs = [f.image for f in cam]
    with StreamingReconstructor(DEFAULT, track_refine=cfg, focal_px=cam.K[0, 0]) as rec:
        for k, im in enumerate(imgs):
            before, step_prev = rec._track_prev, rec._step_prev
            r = rec.step(im)
            assert rec._track_prev[0].gray.shape == (168, 224) and rec._track_prev[0].origin == (0, 21)
            if k == 0:
                continue
            g_prev, z_prev, f_prev = before
            g_cur = track_image(im.astype(np.float32) / 255, 126, 224, rec.package.input_fit, cfg)
            want, _ = refine_step(
                g_prev,
                g_cur,
                z_prev,
                f_prev,
                r.tracks["T_model"],
                cfg,
                klt_tracks(g_prev, g_cur, cfg),
                **_previous(step_prev),
            )
            # to 1e-6: the essential matrix's RANSAC ran on the tracks' thread, with that thread's random state
            assert np.abs(r.T_prev_cur - want).max() < 1e-6 and r.tracks["tracks"] > 0


def test_an_exposure_step_is_tracked_again_at_the_previous_frames_brightness():
    """A textured pair shifted by (2.3, 1.1) px whose second frame is 30%
    darker, 45% darker or 40% brighter: plain LK (``gain_match`` 0) keeps
    under an eighth of the tracks, each far off; with the default check
    they all come back within 0.05 px of the shift (the 45% step through
    the images' means, too few tracks being left to measure it on); without
    a step the default gives the same tracks as the check off; a bad share
    is a clear error."""
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (200, 300)).astype(np.float32), (0, 0), 2.0)
    base = cv2.normalize(base, None, 30, 220, cv2.NORM_MINMAX)
    g0 = base[40:166, 40:264].astype(np.uint8)
    shifted = cv2.warpAffine(base, np.float32([[1, 0, 2.3], [0, 1, 1.1]]), (300, 200))[40:166, 40:264]
    shift = np.array([2.3, 1.1])
    assert TrackConfig().gain_match == 0.05
    a_ref, b_ref = klt_tracks(g0, shifted.astype(np.uint8), TrackConfig(gain_match=0.0))
    a_def, b_def = klt_tracks(g0, shifted.astype(np.uint8), TrackConfig())
    assert len(a_ref) > 300 and np.array_equal(a_ref, a_def) and np.array_equal(b_ref, b_def)
    for gain in (0.7, 0.55, 1.4):
        g1 = np.clip(shifted * gain, 0, 255).astype(np.uint8)
        a, b = klt_tracks(g0, g1, TrackConfig(gain_match=0.0))
        assert len(a) < len(a_ref) / 8, gain
        assert len(a) == 0 or np.median(np.linalg.norm(b - a - shift, axis=1)) > 0.3, gain
        a, b = klt_tracks(g0, g1, TrackConfig())
        assert len(a) >= 0.95 * len(a_ref), gain
        assert np.median(np.linalg.norm(b - a - shift, axis=1)) < 0.05, gain
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="gain_match"):
            TrackConfig(gain_match=bad)
