import cv2
import numpy as np
import pytest
from abot_devices import open_source
from abot_edge.errors import SourceError
from abot_edge.se3 import inv_T, make_T, so3_exp
from abot_sim import SCENES, SimCamera


def warp_error(cam, a, b, T_a_b=None):
    """Photometric error of frame b predicted from frame a by b's depth and T_a_b."""
    fa, fb = cam.frame_with_gt(a), cam.frame_with_gt(b)
    if T_a_b is None:
        T_a_b = inv_T(fa["T_world_cam"]) @ fb["T_world_cam"]
    H, W = fb["depth"].shape
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T
    X = rays * fb["depth"][..., None]  # [H, W, 3] in b
    Xa = X @ T_a_b[:3, :3].T + T_a_b[:3, 3]
    z = Xa[..., 2]
    ua = (cam.K[0, 0] * Xa[..., 0] / z + cam.K[0, 2] - 0.5).astype(np.float32)
    va = (cam.K[1, 1] * Xa[..., 1] / z + cam.K[1, 2] - 0.5).astype(np.float32)
    pred = cv2.remap(fa["image"].astype(np.float32), ua, va, cv2.INTER_LINEAR, borderValue=-1)
    ok = (fb["depth"] > 0) & (z > 0.1) & (pred[..., 0] >= 0)
    ok = cv2.erode(ok.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0  # away from occlusion edges
    return float(np.abs(pred - fb["image"])[ok].mean()), float(ok.mean())


@pytest.mark.parametrize("scene,traj", [("room", "handheld"), ("street", "drive"), ("field", "quadruped")])
def test_ground_truth_is_geometrically_consistent(scene, traj):
    cam = SimCamera(scene, traj, n_frames=40, seed=3)
    a, b = 10, 13
    true_err, frac = warp_error(cam, a, b)
    fa, fb = cam.gt(a)["T_world_cam"], cam.gt(b)["T_world_cam"]
    no_warp = float(np.abs(cam.frame_with_gt(a)["image"].astype(float) - cam.frame_with_gt(b)["image"]).mean())
    T_true = inv_T(fa) @ fb
    wrong = T_true @ make_T(so3_exp([0.0, 0.03, 0.0]), [0.05, 0.0, 0.0])
    wrong_err, _ = warp_error(cam, a, b, wrong)
    assert frac > 0.3
    assert true_err < 0.45 * no_warp, (true_err, no_warp)
    assert true_err < 0.5 * wrong_err, (true_err, wrong_err)


def test_deterministic_by_seed_and_scene_list():
    a = SimCamera("room", n_frames=5, seed=1)
    b = SimCamera("room", n_frames=5, seed=1)
    c = SimCamera("room", n_frames=5, seed=2)
    fa, fb, fc = a.frame_with_gt(4), b.frame_with_gt(4), c.frame_with_gt(4)
    assert np.array_equal(fa["image"], fb["image"]) and np.array_equal(fa["depth"], fb["depth"])
    assert not np.array_equal(fa["image"], fc["image"])
    assert set(SCENES) >= {"room", "street", "field", "loop"}


def test_sim_source_spec_and_frames():
    src = open_source("sim:street")
    assert src.scene_name == "street" and src.trajectory == "drive"
    cam = SimCamera("field", "quadruped", n_frames=6, width=224, height=126)
    frames = list(cam)
    assert len(frames) == 6 and frames[0].image.shape == (126, 224, 3) and frames[0].image.dtype == np.uint8
    assert np.all(np.diff([f.t_ns for f in frames]) > 0)
    z = cam.poses[:, 2, 3]
    assert 0.25 < z.min() and z.max() < 0.45  # low quadruped viewpoint with gait bob
    assert z.std() > 1e-3


def test_sim_source_spec_options():
    src = open_source("sim:room:real:fr2_desk?frames=40,seed=7,fps=30")
    assert src.trajectory == "real:fr2_desk" and src.n_frames == 40 and src.seed == 7 and src.fps == 30.0
    assert open_source("sim:loop?seed=3").seed == 3 and open_source("sim:loop").seed == 0
    with pytest.raises(SourceError, match="KEY=VALUE"):
        open_source("sim:loop?length=400")
    with pytest.raises(SourceError, match="not an int"):
        open_source("sim:loop?frames=many")


def test_loop_scene_revisits_and_street_does_not():
    loop = SimCamera("loop", n_frames=600, seed=0)
    p = loop.poses[:, :3, 3]
    d = np.linalg.norm(p[:100, None] - p[None, 300:], axis=-1)
    assert d.min() < 1.0  # comes back to where it started
    street = SimCamera("street", n_frames=600, seed=0)
    q = street.poses[:, :3, 3]
    far = np.linalg.norm(q[:100, None] - q[None, 300:], axis=-1)
    assert far.min() > 5.0


def test_real_trajectories_ship_with_the_package(shared_dir):
    """The recorded trajectories are read from the package's own data (a
    user's clone has no ../shared); where ../shared is there, they are the
    same files."""
    from abot_sim import REAL, TRAJECTORY_DIR

    assert (TRAJECTORY_DIR / "LICENSE.md").is_file()
    for name, _ in REAL.values():
        theirs = shared_dir / "data" / "trajectories" / name
        if theirs.is_file():
            assert (TRAJECTORY_DIR / name).read_bytes() == theirs.read_bytes()
    for traj in ("real:kitti00", "real:fr2_desk", "real:euroc_v102"):
        cam = SimCamera("room" if "kitti" not in traj else "street", traj, n_frames=150)
        R = cam.poses[:, :3, :3]
        assert np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() < 1e-6
        assert np.linalg.norm(np.diff(cam.poses[:, :3, 3], axis=0), axis=1).sum() > 0.05, traj
    # KITTI's poses are 10 Hz: at 15 fps the camera must still move every frame
    # (nearest-sample lookup gave every third step zero length)
    kitti = SimCamera("street", "real:kitti00@100", n_frames=60).poses[:, :3, 3]
    step = np.linalg.norm(np.diff(kitti, axis=0), axis=1)
    assert step.min() > 0.5 * np.median(step) and step.max() < 1.5 * np.median(step)


def test_real_trajectory_stretches_and_the_held_out_one_stays_out():
    from abot_eval.heldout import HELDOUT
    from abot_export.train.data import MIXES

    def pos(traj, seed):
        return SimCamera("room", traj, n_frames=30, seed=seed).poses[:, :3, 3]

    whole = pos("real:fr1_xyz", 1)
    assert np.array_equal(whole, pos("real:fr1_xyz@0", 2))  # no offset: the recording's start
    steps = lambda p: np.diff(p, axis=0)  # noqa: E731 (positions are re-anchored: compare motions)
    a, b = steps(pos("real:fr1_xyz@*", 1)), steps(pos("real:fr1_xyz@*", 2))
    assert not np.allclose(a, b) and not np.allclose(a, steps(whole))  # seed-drawn stretches differ
    assert np.allclose(a, steps(pos("real:fr1_xyz@*", 1)))  # and repeat for the same seed
    with pytest.raises(ValueError, match="SECONDS"):
        pos("real:fr1_xyz@soon", 1)
    held = {t.split("@")[0] for _, t in HELDOUT if t.startswith("real:")}
    for mix in MIXES.values():
        assert not held & {t.split("@")[0] for _, t in mix}


@pytest.mark.parametrize("n,fps,seed", [(150, 15, 1_000_000), (150, 15, 1_000_001), (600, 15, 7), (240, 30, 5)])
def test_a_drive_never_looks_past_the_edge_of_the_world(n, fps, seed):
    """A drive stays on its street and inside the city (which grows for long
    drives): every frame sees scene structure ahead, not the void beyond the
    world's edge (the held-out drives used to spend their last seconds there)."""
    from abot_sim import VIEW_AHEAD

    cam = SimCamera("street", "drive", n_frames=n, fps=fps, seed=seed, width=112, height=63)
    p = cam.poses[:, :2, 3]
    lateral = p[:, int(np.ptp(p[:, 0]) > np.ptp(p[:, 1]))]  # the coordinate across the street
    assert np.ptp(lateral) < 1e-6  # one street, driven straight
    half = max(abs(q.P0[:2]).max() for q in cam.scene.quads)  # the ground's extent
    assert np.abs(p).max() + VIEW_AHEAD <= half + 1e-6
    for i in range(0, n, n // 10):
        assert (cam.frame_with_gt(i)["depth"] > 0).mean() > 0.6, i  # mostly structure, little sky


def test_varied_drives_brake_stop_and_pull_away_within_a_cars_acceleration():
    """``drive-varied``: the speed changes and stops (a constant-speed drive
    lets a model learn a street's speed as a prior); never faster than a car
    brakes or pulls away, and it stays on its street inside the city."""
    from abot_export.train.data import MIXES
    from abot_sim import VIEW_AHEAD

    stopped, spread = 0, []
    for seed in range(6):
        cam = SimCamera("street", "drive-varied", n_frames=150, fps=15, seed=seed, width=112, height=63)
        p = cam.poses[:, :2, 3]
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) * 15  # m/s
        assert np.abs(np.diff(v)).max() * 15 <= 2.5 + 1e-6 and v.max() <= 10.0 + 1e-6
        stopped += int((v < 0.05).any())
        R = cam.poses[:, :3, :3]
        turn = np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", R[:-1], R[1:]) - 1) / 2, -1, 1)))
        assert turn.max() < 1.0, turn.max()  # a stop is not a turn: the heading holds
        spread.append(np.ptp(v))
        lateral = p[:, int(np.ptp(p[:, 0]) > np.ptp(p[:, 1]))]
        assert np.ptp(lateral) < 1e-6
        half = max(abs(q.P0[:2]).max() for q in cam.scene.quads)
        assert np.abs(p).max() + VIEW_AHEAD <= half + 1e-6
    assert stopped >= 2 and np.median(spread) > 2.0  # stops, and speeds that change by metres per second
    const = SimCamera("street", "drive", n_frames=150, fps=15, seed=0, width=112, height=63).poses[:, :2, 3]
    assert np.ptp(np.linalg.norm(np.diff(const, axis=0), axis=1)) < 1e-9  # the held-out kind stays as it was
    assert ("street", "drive-varied") in MIXES["varied"] and ("street", "drive") not in MIXES["varied-heavy"]


def test_slow_handheld_moves_at_real_handheld_speeds_and_the_walk_is_unchanged():
    """``handheld-slow``: speeds in 0.1-0.8 m/s (real handheld captures: 7-Scenes
    0.22 m/s median); ``handheld`` keeps its walking speeds (the held-out
    tables were measured on them)."""
    from abot_export.train.data import MIXES
    from abot_sim import make_trajectory

    def speeds(kind):
        out = []
        for seed in range(6):
            T, t = make_trajectory(kind, 90, 15.0, 900_000 + seed, "room")
            out.append(np.median(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) / np.diff(t)))
        return np.array(out)

    slow, walk = speeds("handheld-slow"), speeds("handheld")
    assert (slow > 0.08).all() and (slow < 0.85).all() and np.median(slow) < 0.45
    assert (walk > 0.45).all() and (walk < 1.3).all()
    T0, _ = make_trajectory("handheld", 90, 15.0, 900_000, "room")
    assert T0[0, 2, 3] == pytest.approx(1.5, abs=0.2) and np.isfinite(T0).all()
    assert ("room", "handheld-slow") in MIXES["with-real-varied-slow"]


def test_scanning_camera_steps_sideways_like_real_handheld_footage_and_stays_in_the_room():
    """``handheld-scan``: the camera looks at a point while it moves, so its step
    in its own frame is mostly not forward (real 7-Scenes: 10% of the steps
    within 45 deg of the optical axis, the walks 99%), at handheld speeds,
    without jumps, inside the room's free area; unknown scenes are refused."""
    from abot_edge.se3 import so3_log
    from abot_export.train.data import MIXES
    from abot_sim import build_scene, make_trajectory

    def steps(kind, scene):
        u, speed, rot = [], [], []
        for seed in range(8):
            T, t = make_trajectory(kind, 90, 15.0, 910_000 + seed, scene)
            S = np.linalg.inv(T[:-1]) @ T[1:]
            n = np.linalg.norm(S[:, :3, 3], axis=1)
            u.append(S[:, :3, 3] / n[:, None])
            speed.append(np.median(n / np.diff(t)))
            rot.append(max(np.degrees(np.linalg.norm(so3_log(R))) for R in S[:, :3, :3]))
        return np.concatenate(u), np.array(speed), np.array(rot)

    for scene in ("room", "field"):
        u, speed, rot = steps("handheld-scan", scene)
        assert np.mean(u[:, 2] > 0.7) < 0.35 and np.mean(u[:, 2] < -0.7) > 0.05, scene
        assert np.abs(u[:, 0]).mean() > 0.45, scene
        assert (speed > 0.05).all() and (speed < 0.85).all(), scene
        assert (rot < 6.0).all(), scene  # deg per frame at 15 fps: no jumps
    walk, _, _ = steps("handheld", "room")
    assert np.mean(walk[:, 2] > 0.7) > 0.9
    lo, hi = build_scene("room", 0).bounds  # the free space for camera paths
    for seed in range(8):
        T, _ = make_trajectory("handheld-scan", 150, 15.0, 910_000 + seed, "room")
        assert (T[:, :3, 3] > lo).all() and (T[:, :3, 3] < hi).all()
    with pytest.raises(ValueError, match="handheld-scan"):
        make_trajectory("handheld-scan", 30, 15.0, 0, "street")
    assert MIXES["with-real-varied-scan"].count(("room", "handheld-scan")) == 2
    heavy = MIXES["with-real-varied-scan-heavy"]
    assert sum(kind == "handheld-scan" for _, kind in heavy) * 3 > len(heavy)
