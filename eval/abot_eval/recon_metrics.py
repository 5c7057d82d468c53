"""Dense reconstruction metrics (paper protocol): Umeyama Sim(3) from
corresponding points, voxel downsampling, point-to-point ICP, then
accuracy / completeness / Chamfer distance and precision / recall / F1 at a
threshold. trimesh does the ICP and scipy's KD-tree the nearest neighbours
(extra ``eval``: pip install 'abot-edge[eval]'); the voxel grid is the map's.

(Open3D was the first choice; its wheel needs the system libusb-1.0, which a
plain Python machine lacks.)"""

from __future__ import annotations

import numpy as np
from abot_edge.mapping import VoxelMap

from .metrics import umeyama


def _deps():
    try:
        from scipy.spatial import cKDTree
        from trimesh.registration import icp
    except ImportError:
        raise ImportError("reconstruction metrics need trimesh and scipy: pip install 'abot-edge[eval]'") from None
    return cKDTree, icp


def voxel_down(pts: np.ndarray, voxel: float) -> np.ndarray:
    vm = VoxelMap(voxel_size=voxel, conf_threshold=-np.inf, max_points_per_frame=len(pts) + 1)
    vm.insert(pts.astype(np.float64), np.ones(len(pts)))
    return vm.points()[0].astype(np.float64)


def recon_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    threshold: float = 0.05,
    voxel: float = 0.02,
    correspondences: bool = True,
    icp: bool = True,
    icp_max_dist: float | None = None,
    max_align_points: int = 50_000,
    seed: int = 0,
) -> dict:
    """``pred``/``gt`` ``[N, 3]`` world points. With ``correspondences`` the
    rows correspond (same pixels of the same frames) and seed the Umeyama
    Sim(3); then both are voxel-downsampled and ICP refines the alignment."""
    pred = np.asarray(pred, np.float64).reshape(-1, 3)
    gt = np.asarray(gt, np.float64).reshape(-1, 3)
    ok = np.isfinite(pred).all(1)
    if correspondences:
        ok &= np.isfinite(gt).all(1)
        idx = np.flatnonzero(ok)
        if len(idx) > max_align_points:
            idx = np.random.default_rng(seed).choice(idx, max_align_points, replace=False)
        R, t, s = umeyama(pred[idx], gt[idx], with_scale=True)
    else:
        R, t, s = np.eye(3), np.zeros(3), 1.0
    aligned = s * pred[ok] @ R.T + t
    cKDTree, icp_fn = _deps()
    P = voxel_down(aligned, voxel)
    G = voxel_down(gt[np.isfinite(gt).all(1)], voxel)
    T_icp, cost = np.eye(4), None
    if icp:
        # trimesh's ICP matches every point; keep pairs near the surface by
        # running it on the points within icp_max_dist of the reference
        near = cKDTree(G).query(P, distance_upper_bound=icp_max_dist or 5 * threshold)[0] < np.inf
        if near.sum() >= 3:
            T_icp, _, cost = icp_fn(
                P[near], G, max_iterations=50, threshold=1e-7, reflection=False, translation=True, scale=False
            )
            P = P @ T_icp[:3, :3].T + T_icp[:3, 3]
    d_pg = cKDTree(G).query(P)[0]  # accuracy: predicted -> ground truth
    d_gp = cKDTree(P).query(G)[0]  # completeness: ground truth -> predicted
    acc, comp = float(d_pg.mean()), float(d_gp.mean())
    prec, rec = float((d_pg < threshold).mean()), float((d_gp < threshold).mean())
    f1 = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return {
        "accuracy": acc,
        "completeness": comp,
        "chamfer": 0.5 * (acc + comp),
        "precision": prec,
        "recall": rec,
        "f1": f1,
        "threshold": threshold,
        "voxel": voxel,
        "scale": s,
        "icp_cost": None if cost is None else float(cost),
        "icp_transform": np.asarray(T_icp).tolist(),
        "n_pred": len(P),
        "n_gt": len(G),
    }
