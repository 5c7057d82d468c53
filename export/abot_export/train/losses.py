"""Composition-aware losses (paper "Composition-aware Loss Functions") and the
Pi3-style local geometry losses.

Ground truth arrives scale-normalised per clip (``normalise_clip``). A
``relative`` model predicts points and translations in that unit; a ``metric``
one predicts metres, divided by the same clip scale before the losses.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..geometry import geodesic_angle


def pair_index(S: int, K: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """All supervised pairs ``(i, j)``, ``0 <= i < j < S``, ``j - i <= K - 1``."""
    i, j = torch.triu_indices(S, S, offset=1, device=device)
    keep = (j - i) <= K - 1
    return i[keep], j[keep]


def gap_weights(gaps: torch.Tensor, gamma: float) -> torch.Tensor:
    """alpha_ij = (j-i)^gamma / mean over the pair set of (n-m)^gamma (mean 1)."""
    if not 0 < gamma < 1:
        raise ValueError(f"{gamma=} must be in (0, 1)")
    w = gaps.double() ** gamma
    return (w / w.mean()).to(torch.float32)


def compose_pairs(T_rel: torch.Tensor, K: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Chain adjacent ``T_{k-1<-k}`` ``[B, S-1, 4, 4]`` into ``T_{i<-j}`` for every
    supervised pair. Returns (T_ij ``[B, n_pairs, 4, 4]``, i, j).

    Built as prefix products inside each window so that gradients reach every
    adjacent transform of the chain (no inverse of a predicted pose is taken).
    """
    B, n = T_rel.shape[:2]
    S = n + 1
    i, j = pair_index(S, K, T_rel.device)
    out = torch.empty(B, len(i), 4, 4, dtype=T_rel.dtype, device=T_rel.device)
    # chains starting at each i: C[i][g] = T_{i<-i+g}
    for start in range(S - 1):
        sel = (i == start).nonzero().flatten()
        if not len(sel):
            continue
        acc = T_rel[:, start]
        gaps = (j[sel] - start).tolist()
        g = 1
        for pos, gap in zip(sel.tolist(), gaps, strict=True):
            while g < gap:
                acc = acc @ T_rel[:, start + g]
                g += 1
            out[:, pos] = acc
    return out, i, j


def gt_pairs(T_world_cam: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    """``T_{i<-j} = T_wi^-1 T_wj`` ``[B, n_pairs, 4, 4]`` from camera-to-world poses ``[B, S, 4, 4]``."""
    Ti, Tj = T_world_cam[:, i], T_world_cam[:, j]
    Ri, ti = Ti[..., :3, :3], Ti[..., :3, 3]
    inv = torch.zeros_like(Ti)
    inv[..., :3, :3] = Ri.transpose(-1, -2)
    inv[..., :3, 3] = -(Ri.transpose(-1, -2) @ ti[..., None])[..., 0]
    inv[..., 3, 3] = 1
    return inv @ Tj


def pose_loss(
    T_rel_pred,
    T_world_gt,
    K: int,
    gamma: float = 0.5,
    w_trans: float = 1.0,
    w_rot: float = 1.0,
    adjacent_only: bool = False,
) -> dict[str, torch.Tensor]:
    """Multi-gap composed pose loss (Pi3's terms per pair: smooth-L1 on the
    translation, geodesic angle in rad on the rotation; rotation weighted by
    alpha_ij). ``adjacent_only`` gives the ablation's adjacent-pair loss."""
    Kp = 2 if adjacent_only else K
    T_pred, i, j = compose_pairs(T_rel_pred, Kp)
    T_gt = gt_pairs(T_world_gt.to(T_pred.dtype), i, j)
    alpha = gap_weights((j - i).to(T_pred.device), gamma) if not adjacent_only else torch.ones(len(i))
    alpha = alpha.to(T_pred.device)
    # smooth-L1 with beta small against per-frame motion (~0.01-0.1 of the mean depth):
    # the L1 regime, unscaled (huber_loss would multiply it by delta)
    l_t = F.smooth_l1_loss(T_pred[..., :3, 3], T_gt[..., :3, 3], reduction="none", beta=0.005).sum(-1)  # [B, n]
    l_r = geodesic_angle(T_pred[..., :3, :3], T_gt[..., :3, :3])  # [B, n]
    loss = (w_trans * l_t + alpha * w_rot * l_r).mean()
    return {"pose": loss, "pose_trans": l_t.mean().detach(), "pose_rot_deg": torch.rad2deg(l_r).mean().detach()}


def adjacent_gt_steps(T_rel_pred: torch.Tensor, T_world_gt: torch.Tensor) -> torch.Tensor:
    """The true translation of every adjacent pair ``[B, S-1, 3]`` (in the
    previous camera's frame), beside the predicted ``T_rel_pred [B, S-1, 4, 4]``."""
    idx = torch.arange(T_rel_pred.shape[1], device=T_rel_pred.device)
    return gt_pairs(T_world_gt.to(T_rel_pred.dtype), idx, idx + 1)[..., :3, 3]


def log_step_ratio(T_rel_pred: torch.Tensor, T_world_gt: torch.Tensor, eps: float = 2e-3) -> torch.Tensor:
    """``log((|t_pred| + eps) / (|t_gt| + eps))`` of every adjacent pair ``[B, S-1]``."""
    l_pred = T_rel_pred[..., :3, 3].norm(dim=-1)
    l_gt = adjacent_gt_steps(T_rel_pred, T_world_gt).norm(dim=-1)
    return torch.log((l_pred + eps) / (l_gt + eps))


def step_length_loss(T_rel_pred: torch.Tensor, T_world_gt: torch.Tensor, eps: float = 2e-3) -> torch.Tensor:
    """L1 of the log step-length ratio of every adjacent pair,
    ``|log((|t_pred| + eps) / (|t_gt| + eps))|``, averaged.

    The translation term of ``pose_loss`` is an L1 in the clip's unit (its mean
    depth): a 3x-short step on a deep street and a 30% error in a room weigh
    about alike there. This term is the step's *relative* error, the quantity
    Sim(3)-aligned RPE_t and a robot's odometry scale depend on; ``eps`` (in
    the clip unit) keeps near-still frames from dominating.
    """
    return log_step_ratio(T_rel_pred, T_world_gt, eps).abs().mean()


def step_consistency_loss(T_rel_pred: torch.Tensor, T_world_gt: torch.Tensor, eps: float = 2e-3) -> torch.Tensor:
    """L1 of the log step-length ratio *less its clip mean*: how much the
    scale of the steps wanders inside a clip, whatever the clip's own scale.

    A Sim(3)-aligned trajectory forgives one scale for the whole stream, not
    a scale that changes from frame to frame; on streets the metric step's
    error is mostly such a wander (log error std 0.35-0.6 per frame with a
    lag-1 autocorrelation of 0.6-0.7; docs/training_log.md), which ``step_length_loss``
    only sees mixed with the absolute scale the clip's appearance gives.
    """
    r = log_step_ratio(T_rel_pred, T_world_gt, eps)
    return (r - r.mean(dim=1, keepdim=True)).abs().mean()


def step_direction_loss(T_rel_pred: torch.Tensor, T_world_gt: torch.Tensor, eps: float = 2e-3) -> torch.Tensor:
    """``1 - cos`` of the angle between each adjacent step's predicted and
    true translation, averaged with weights ``|t_gt| / (|t_gt| + eps)`` (a
    still frame has no direction to learn; ``eps`` in the clip unit).

    The translation term of ``pose_loss`` is an L1 on steps of 0.3-1% of the
    clip's depth on handheld footage: a step that points the wrong way costs
    it as little as one of the wrong length, and a model taught by walks that
    look where they go answers "forward" whatever the motion
    (docs/training_log.md). This term is scale-free and bounded (0 to 2), so
    a sideways step weighs as much in a room as on a street.
    """
    t_gt = adjacent_gt_steps(T_rel_pred, T_world_gt)
    t_pred = T_rel_pred[..., :3, 3]
    cos = F.cosine_similarity(t_pred, t_gt, dim=-1, eps=1e-12)
    n = t_gt.norm(dim=-1)
    w = n / (n + eps)
    return ((1 - cos) * w).sum() / w.sum().clamp_min(1e-12)


def smooth_loss(dw: torch.Tensor) -> torch.Tensor:
    """Magnitude plus temporal variation of the refiner residuals ``[B, S-1, 3]``."""
    mag = (dw**2).sum(-1).mean()
    var = ((dw[:, 1:] - dw[:, :-1]) ** 2).sum(-1).mean() if dw.shape[1] > 1 else dw.new_zeros(())
    return mag + var


def points_from_depth(depth: torch.Tensor, K_px: torch.Tensor) -> torch.Tensor:
    """z-depth ``[B, S, H, W]`` and intrinsics ``[B, S, 3, 3]`` -> camera points ``[B, S, H, W, 3]``."""
    B, S, H, W = depth.shape
    v, u = torch.meshgrid(
        torch.arange(H, device=depth.device) + 0.5, torch.arange(W, device=depth.device) + 0.5, indexing="ij"
    )
    fx, fy = K_px[..., 0, 0][..., None, None], K_px[..., 1, 1][..., None, None]
    cx, cy = K_px[..., 0, 2][..., None, None], K_px[..., 1, 2][..., None, None]
    x = (u - cx) / fx * depth
    y = (v - cy) / fy * depth
    return torch.stack([x, y, depth], dim=-1)


def normalise_clip(points_gt, valid, T_world_cam):
    """Scale-normalise a clip so the mean valid depth is 1 (Pi3/DUSt3R style);
    translations scale with it. Returns points, poses, per-clip scale ``[B]``."""
    z = points_gt[..., 2]
    n_valid = valid.flatten(1).sum(1)
    scale = (z * valid).flatten(1).sum(1) / n_valid.clamp_min(1)  # [B]
    # a clip that sees (almost) nothing but sky has no depth to normalise by:
    # keep its metres (dividing by the 1e-3 floor made translation losses of ~900)
    scale = torch.where(n_valid >= 0.01 * valid[0].numel(), scale.clamp_min(1e-3), torch.ones_like(scale))
    pts = points_gt / scale[:, None, None, None, None]
    return pts, scale_translation(T_world_cam, 1.0 / scale.to(T_world_cam.dtype)), scale


def scale_translation(T: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """``T [B, ..., 4, 4]`` with its translations multiplied by ``s [B]`` (a copy; differentiable)."""
    out = T.clone()
    out[..., :3, 3] = T[..., :3, 3] * s.reshape(-1, *([1] * (T.dim() - 2)))
    return out


def point_loss(points_pred, points_gt, valid) -> torch.Tensor:
    """L1 of the local point maps, weighted by 1/z (near geometry counts more)."""
    w = valid / points_gt[..., 2].clamp_min(1e-3)
    err = (points_pred - points_gt).abs().sum(-1)
    return (err * w).sum() / w.sum().clamp_min(1e-6)


def normals(points: torch.Tensor) -> torch.Tensor:
    """Per-pixel normals of a point map ``[..., H, W, 3]`` (``[..., H-1, W-1, 3]``)."""
    dx = points[..., :-1, 1:, :] - points[..., :-1, :-1, :]
    dy = points[..., 1:, :-1, :] - points[..., :-1, :-1, :]
    return F.normalize(torch.cross(dx, dy, dim=-1), dim=-1, eps=1e-8)


def normal_loss(points_pred, points_gt, valid) -> torch.Tensor:
    v = valid[..., :-1, :-1] * valid[..., 1:, :-1] * valid[..., :-1, 1:]
    cos = (normals(points_pred) * normals(points_gt)).sum(-1)
    return ((1 - cos) * v).sum() / v.sum().clamp_min(1)


def conf_loss(conf_logits, points_pred, points_gt, valid, tau: float = 0.1, align: bool = False) -> torch.Tensor:
    """BCE towards 'this pixel's relative point error is below tau' (0 where
    there is no surface, e.g. sky); targets come from detached predictions.
    ``align``: the error after one median depth scale per frame (``[..., H,
    W]`` leading dims are frames), the way ``heldout`` scores the confidence:
    a confidence of the shape, not of the frame's metric scale."""
    with torch.no_grad():
        if align:
            ok = valid > 0
            nan = torch.tensor(float("nan"), device=points_gt.device, dtype=points_gt.dtype)
            zg = torch.where(ok, points_gt[..., 2], nan).flatten(-2).nanmedian(-1).values
            zp = torch.where(ok, points_pred[..., 2], nan).flatten(-2).nanmedian(-1).values
            scale = torch.nan_to_num(zg / zp.clamp_min(1e-6), nan=1.0)[..., None, None, None]
            points_pred = points_pred * scale
        rel = (points_pred - points_gt).norm(dim=-1) / points_gt.norm(dim=-1).clamp_min(1e-3)
        target = ((rel < tau) & (valid > 0)).float()
    return F.binary_cross_entropy_with_logits(conf_logits, target)
