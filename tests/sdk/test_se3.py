import numpy as np
from abot_edge.se3 import (
    PoseChain,
    compose_steps,
    inv_T,
    make_T,
    quat_xyzw_to_rot,
    relative_steps,
    reorthonormalize,
    rot_to_quat_xyzw,
    skew,
    so3_exp,
    so3_log,
    svd_orthogonalize,
)


def _rand_T(rng):
    return make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3))


def test_exp_and_skew_take_a_batch_row_by_row(rng):
    """``so3_exp`` and ``skew`` of ``[..., 3]``: each row exactly as on its
    own (tiny angles on the series branch included); ``skew(v) @ x`` is the
    cross product."""
    w = np.r_[rng.normal(0, 0.05, (20, 3)), rng.normal(0, 1e-6, (4, 3)), np.zeros((1, 3))].reshape(5, 5, 3)
    R = so3_exp(w)
    assert R.shape == (5, 5, 3, 3)
    assert all(np.array_equal(R[i, j], so3_exp(w[i, j])) for i in range(5) for j in range(5))
    v, x = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    np.testing.assert_allclose((skew(v) @ x[..., None])[..., 0], np.cross(v, x), atol=1e-12)
    assert all(np.array_equal(skew(v)[i], skew(v[i])) for i in range(7))


def test_inverse_and_exp_log(rng):
    for _ in range(20):
        T = _rand_T(rng)
        np.testing.assert_allclose(inv_T(T) @ T, np.eye(4), atol=1e-12)
        w = rng.normal(size=3)
        w *= min(1.0, 3.0 / np.linalg.norm(w))
        np.testing.assert_allclose(so3_log(so3_exp(w)), w, atol=1e-9)
    w = np.array([0.0, 0.0, np.pi - 1e-6])
    np.testing.assert_allclose(so3_exp(so3_log(so3_exp(w))), so3_exp(w), atol=1e-6)


def test_quaternion_round_trip_tum_order(rng):
    for _ in range(20):
        R = so3_exp(rng.normal(size=3))
        q = rot_to_quat_xyzw(R)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(quat_xyzw_to_rot(q), R, atol=1e-12)
    np.testing.assert_allclose(rot_to_quat_xyzw(so3_exp([0, 0, np.pi / 2])), [0, 0, np.sqrt(0.5), np.sqrt(0.5)])


def test_svd_orthogonalize_is_nearest_rotation(rng):
    R = so3_exp(rng.normal(size=3))
    np.testing.assert_allclose(svd_orthogonalize((R * 2.5).reshape(9)), R, atol=1e-12)
    reflected = -R  # det -1 input still yields a rotation
    out = svd_orthogonalize(reflected.reshape(9))
    assert abs(np.linalg.det(out) - 1) < 1e-12


def test_chain_composes_and_stays_on_so3(rng):
    steps = [_rand_T(rng) * 1.0 for _ in range(5)]
    chain = PoseChain()
    expect = np.eye(4)
    for T in steps:
        expect = expect @ T
        got = chain.push(T)
    np.testing.assert_allclose(got, expect, atol=1e-10)
    # a slightly non-orthonormal step for 100k frames does not drift off SO(3)
    bad = make_T(so3_exp([0.01, 0.02, 0.0]) * (1 + 1e-7), [0, 0, 0.1])
    chain.reset()
    for _ in range(100_000):
        T = chain.push(bad)
    R = T[:3, :3]
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12
    np.testing.assert_allclose(reorthonormalize(R), R, atol=1e-12)


def test_relative_steps_recompose_the_trajectory():
    rng = np.random.default_rng(4)
    chain = PoseChain()
    T = [chain.T_world_cur.copy()]
    for _ in range(20):
        T.append(chain.push(make_T(so3_exp(0.1 * rng.standard_normal(3)), rng.standard_normal(3))).copy())
    S = relative_steps(np.stack(T))
    assert S.shape == (20, 4, 4)
    back = PoseChain()
    np.testing.assert_allclose([back.push(s) for s in S][-1], T[-1], atol=1e-9)
    np.testing.assert_allclose(compose_steps(T[0], S), np.stack(T), atol=1e-9)  # its inverse


def test_interpolate_poses_follows_the_geodesic_and_clamps():
    from abot_edge.se3 import interpolate_poses, make_T, so3_exp, so3_log

    w = np.array([0.1, -0.4, 0.3])
    T = np.stack([make_T(np.eye(3), [0, 0, 0]), make_T(so3_exp(w), [2.0, -1.0, 4.0])])
    out = interpolate_poses([1.0, 3.0], T, [0.0, 1.0, 1.5, 3.0, 9.0])
    assert all(np.allclose(out[k], T[0]) for k in (0, 1)) and all(np.allclose(out[k], T[1]) for k in (3, 4))
    assert np.allclose(so3_log(out[2, :3, :3]), 0.25 * w) and np.allclose(out[2, :3, 3], [0.5, -0.25, 1.0])
    assert np.allclose(out[2, :3, :3] @ out[2, :3, :3].T, np.eye(3))
