import numpy as np
import pytest
from abot_edge.se3 import make_T, so3_exp
from abot_edge.trajectory import read_trajectory
from abot_eval.metrics import associate, ate, evaluate, rpe, umeyama


def _traj(rng, n=200):
    T = [np.eye(4)]
    for _ in range(n - 1):
        T.append(T[-1] @ make_T(so3_exp(rng.normal(size=3) * 0.02), rng.normal(size=3) * 0.1 + [0, 0, 0.3]))
    return np.stack(T)


def test_sim3_copy_has_zero_ate(rng):
    G = _traj(rng)
    S = make_T(so3_exp([0.3, -1.0, 0.5]), [4.0, -2.0, 1.0])
    P = G.copy()
    P[:, :3, :3] = S[:3, :3] @ G[:, :3, :3]
    P[:, :3, 3] = 2.5 * G[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    a = ate(G, P, "sim3")
    assert a["rmse"] < 1e-9 and abs(a["scale"] - 1 / 2.5) < 1e-9
    assert ate(G, P, "se3")["rmse"] > 0.1  # without scale it cannot fit


def test_known_rotation_error_gives_known_rpe(rng):
    G = _traj(rng)
    E = make_T(so3_exp([0.0, 0.0, np.radians(0.5)]), [0, 0, 0])
    P = [G[0]]
    for i in range(1, len(G)):
        P.append(P[-1] @ np.linalg.inv(G[i - 1]) @ G[i] @ E)
    r = rpe(G, np.stack(P), 1)
    assert np.allclose(r["rot_errors"], 0.5, atol=1e-9)
    assert np.allclose(r["trans_errors"], 0.0, atol=1e-9)


def test_umeyama_recovers_transform(rng):
    src = rng.normal(size=(50, 3))
    R = so3_exp([0.1, 0.2, 0.3])
    dst = 1.7 * src @ R.T + [1, 2, 3]
    R2, t2, s2 = umeyama(src, dst)
    assert np.allclose(R2, R) and np.allclose(t2, [1, 2, 3]) and abs(s2 - 1.7) < 1e-12


def test_association_tolerance():
    i_r, i_e = associate(np.arange(10) * 0.1, np.arange(5) * 0.2 + 0.004, max_diff=0.01)
    assert list(i_r) == [0, 2, 4, 6, 8] and list(i_e) == [0, 1, 2, 3, 4]


PAIRS = [
    ("KITTI_00_ORB.txt", "KITTI_00_gt.txt"),
    ("fr2_desk_ORB.txt", "fr2_desk_groundtruth.txt"),
    ("freiburg1_xyz-rgbdslam.txt", "freiburg1_xyz-groundtruth.txt"),
    ("V102.txt", "V102_groundtruth.csv"),
]


@pytest.mark.parametrize("pred,gt", PAIRS)
def test_matches_evo(shared_dir, pred, gt):
    evo = pytest.importorskip("evo")  # noqa: F841 - test-only dependency
    from evo.core import metrics, sync
    from evo.tools import file_interface

    root = shared_dir / "data" / "trajectories"
    if not (root / gt).is_file():
        pytest.skip("shared trajectories not available")
    kitti = gt.startswith("KITTI")
    if kitti:
        ref, est = (
            file_interface.read_kitti_poses_file(str(root / gt)),
            file_interface.read_kitti_poses_file(str(root / pred)),
        )
    else:
        read_ref = (
            file_interface.read_euroc_csv_trajectory if gt.endswith(".csv") else file_interface.read_tum_trajectory_file
        )
        ref, est = read_ref(str(root / gt)), file_interface.read_tum_trajectory_file(str(root / pred))
        ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    est.align(ref, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    out = {}
    for rel, key in ((metrics.PoseRelation.translation_part, "t"), (metrics.PoseRelation.rotation_angle_deg, "r")):
        for d in (1, 10):
            m = metrics.RPE(rel, delta=d, delta_unit=metrics.Unit.frames, all_pairs=True)
            m.process_data((ref, est))
            out[key, d] = m.get_statistic(metrics.StatisticsType.rmse)

    t_g, T_g = read_trajectory(root / gt)
    t_e, T_e = read_trajectory(root / pred)
    ours = evaluate(t_g, T_g, t_e, T_e, "sim3", deltas=(1, 10), associate_stamps=not kitti)
    assert ours["n_poses"] == ref.num_poses
    rel = lambda a, b: abs(a - b) / max(abs(b), 1e-12)  # noqa: E731
    assert rel(ours["ate_rmse"], ape.get_statistic(metrics.StatisticsType.rmse)) < 1e-6
    for d in (1, 10):
        assert rel(ours["rpe"][str(d)]["trans"]["rmse"], out["t", d]) < 1e-6
        assert rel(ours["rpe"][str(d)]["rot_deg"]["rmse"], out["r", d]) < 1e-6


def test_umeyama_never_returns_a_reflection(rng):
    """Points whose best orthogonal fit is a mirror: the rotation stays proper
    (det +1), which the reflection branch guarantees."""
    src = rng.normal(size=(50, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # mirrored through z = 0
    R, _, s = umeyama(src, dst)
    assert np.isclose(np.linalg.det(R), 1.0)
    assert s > 0
