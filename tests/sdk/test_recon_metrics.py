import numpy as np
import pytest

pytest.importorskip("trimesh")

from abot_edge.se3 import so3_exp  # noqa: E402
from abot_eval.recon_metrics import recon_metrics  # noqa: E402


def _surface(rng, n=20000):
    """Points on a box-like room surface (1 x 1 x 1 m floor and two walls)."""
    u = rng.random((n, 2))
    face = rng.integers(0, 3, n)
    pts = np.zeros((n, 3))
    pts[face == 0] = np.c_[u[face == 0], np.zeros((face == 0).sum())]
    pts[face == 1] = np.c_[u[face == 1, 0], np.zeros((face == 1).sum()), u[face == 1, 1]]
    pts[face == 2] = np.c_[np.zeros((face == 2).sum()), u[face == 2]]
    return pts


def test_identical_clouds_are_perfect(rng):
    g = _surface(rng)
    r = recon_metrics(g, g)
    assert r["chamfer"] < 1e-3 and r["f1"] > 0.999


def test_sim3_transformed_copy_is_recovered(rng):
    g = _surface(rng)
    R = so3_exp([0.4, -0.2, 0.9])
    p = (g - [0.3, 0.1, 0.0]) @ R.T / 2.5  # predicted in another frame and scale, rows correspond
    r = recon_metrics(p, g)
    assert abs(r["scale"] - 2.5) < 1e-6 and r["chamfer"] < 2e-3 and r["f1"] > 0.99


def test_noise_lowers_f1_and_raises_chamfer(rng):
    g = _surface(rng)
    clean = recon_metrics(g + rng.normal(scale=0.005, size=g.shape), g, threshold=0.02)
    noisy = recon_metrics(g + rng.normal(scale=0.05, size=g.shape), g, threshold=0.02)
    assert noisy["chamfer"] > 3 * clean["chamfer"] and noisy["f1"] < clean["f1"] - 0.3
    half = recon_metrics(g[g[:, 2] < 0.5], g, correspondences=False)  # missing the top half: completeness suffers
    assert half["recall"] < 0.85 and half["precision"] > 0.95
