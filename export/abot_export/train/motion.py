"""Stage P: motion pretraining of the early-fusion encoder.

Why: trained end to end from scratch, the small presets' pose path settles on
the mean motion (a constant) long before the trunk learns anything about
motion (measured: see models/MODEL_CARD.md). The early-fusion stem sees the
frame and its predecessor, so the motion is *observable per patch*; the
simulator knows it exactly. Stage P supervises it densely:

* optical flow of every 7x7 cell (2x2 per patch) from the current frame back to
  the previous one, computed from the rendered depth, the intrinsics and the
  two poses (sky pixels: rotation only, the points are at infinity), read out of
  each patch token by a per-patch linear map;
* the relative pose (axis-angle and depth-normalised translation) read out of a
  coarse 3x4 pooling of the patch tokens by a small MLP.

Stage P is a stage of the one training loop (``trainer.STAGES["P"]``: the
encoder and these probes train, clips of 4, 8 a step). The probes are kept
beside the checkpoint (``probe.safetensors``) for an auxiliary loss later
(``w_flow``); the encoder goes on into stage I (``abot-edge train --stage I
--init DIR``). The pairs cost one encoder pass each (~33 pairs/s on one core
of this CPU against ~6 for the full model).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..geometry import so3_log
from ..model import ABotRecon
from .losses import gt_pairs

SUB = 2  # flow cells per patch side
ROT_UNIT = 0.01  # rad: the losses' unit for rotation (~0.6 deg)
TRANS_UNIT = 0.01  # of the mean depth: the losses' unit for translation
FLOW_MAX = 4.0  # patches: larger flows (near geometry in a fast drive) are not supervised


class MotionProbe(nn.Module):
    """Per-patch flow readout (linear: the encoder has to make the motion
    linearly readable, which is what the camera decoder will do with it) and a
    pose readout from a 3x4 pooling of the patch tokens."""

    def __init__(self, enc_dim: int, grid_h: int, grid_w: int, hidden: int = 64):
        super().__init__()
        self.grid = (grid_h, grid_w)
        self.flow = nn.Linear(enc_dim, 2 * SUB * SUB)
        self.cell = nn.Sequential(nn.Linear(enc_dim, hidden), nn.GELU())
        self.pose = nn.Sequential(nn.Linear(hidden * 12, 256), nn.GELU(), nn.Linear(256, 6))
        nn.init.zeros_(self.flow.weight)
        nn.init.zeros_(self.flow.bias)

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """tokens ``[N, P, C]`` -> flow ``[N, P, SUB*SUB, 2]`` (patches), w ``[N, 3]`` (rad), t ``[N, 3]``."""
        N, P, _ = tokens.shape
        flow = self.flow(tokens).view(N, P, SUB * SUB, 2)
        h, w = self.grid
        cells = self.cell(tokens).transpose(1, 2).reshape(N, -1, h, w)  # [N, hidden, h, w]
        pooled = F.adaptive_avg_pool2d(cells, (3, 4)).flatten(1)  # [N, hidden*12]
        out = self.pose(pooled)
        return flow, out[:, :3] * ROT_UNIT, out[:, 3:] * TRANS_UNIT


def flow_targets(depth, K, T_world_cam, patch: int, sub: int = SUB) -> tuple[torch.Tensor, torch.Tensor]:
    """Flow of each cell of frame s back into frame s-1, for s = 1..S-1.

    depth ``[B, S, H, W]`` (z-depth, 0 = no surface: treated as infinitely far),
    K ``[B, S, 3, 3]``, T_world_cam ``[B, S, 4, 4]``. Returns the mean flow per
    cell in patch units ``[B*(S-1), P, sub*sub, 2]`` (cells row-major inside
    the patch) and the cell weights (the fraction of its pixels whose flow is
    defined) ``[B*(S-1), P, sub*sub]``.
    Patch order matches the encoder's tokens (row-major over the grid).
    """
    B, S, H, W = depth.shape
    d = depth[:, 1:].double()  # [B, S1, H, W]
    Kc, Kp = K[:, 1:].double(), K[:, :-1].double()
    S1 = S - 1
    ar = torch.arange(S1, device=depth.device)
    T = gt_pairs(T_world_cam.double(), ar, ar + 1)  # T_{s-1<-s} [B, S1, 4, 4]
    R, t = T[..., :3, :3], T[..., :3, 3]
    v, u = torch.meshgrid(
        torch.arange(H, device=depth.device, dtype=torch.float64) + 0.5,
        torch.arange(W, device=depth.device, dtype=torch.float64) + 0.5,
        indexing="ij",
    )
    fx, fy = Kc[..., 0, 0][..., None, None], Kc[..., 1, 1][..., None, None]
    cx, cy = Kc[..., 0, 2][..., None, None], Kc[..., 1, 2][..., None, None]
    ray = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(d)], dim=-1)  # [B, S1, H, W, 3]
    sky = d <= 0
    X = torch.where(sky[..., None], ray, ray * d[..., None])
    Xp = torch.einsum("bsij,bshwj->bshwi", R, X) + torch.where(sky[..., None], 0.0, 1.0) * t[:, :, None, None, :]
    zp = Xp[..., 2]
    ok = zp > 1e-3
    zs = zp.clamp_min(1e-3)
    up = Kp[..., 0, 0][..., None, None] * Xp[..., 0] / zs + Kp[..., 0, 2][..., None, None]
    vp = Kp[..., 1, 1][..., None, None] * Xp[..., 1] / zs + Kp[..., 1, 2][..., None, None]
    flow = torch.stack([up - u, vp - v], dim=-1) / patch  # [B, S1, H, W, 2]
    ok = ok & (flow.abs().amax(-1) < FLOW_MAX)
    flow = torch.where(ok[..., None], flow, 0.0)
    if patch % sub:
        raise ValueError(f"{patch=} is not divisible into {sub=} cells")
    gh, gw, c = H // patch, W // patch, patch // sub

    def cells(x):  # [B, S1, H, W, k] -> [B*S1, P, sub*sub, k]
        k = x.shape[-1]
        x = x.reshape(B * S1, gh, sub, c, gw, sub, c, k).sum(dim=(3, 6))  # [N, gh, sub, gw, sub, k]
        return x.permute(0, 1, 3, 2, 4, 5).reshape(B * S1, gh * gw, sub * sub, k)

    n = cells(ok[..., None].double())[..., 0]
    fsum = cells(flow)
    return (fsum / n.clamp_min(1)[..., None]).float(), (n / c**2).float()


def pose_targets(depth, T_world_cam) -> tuple[torch.Tensor, torch.Tensor]:
    """Axis-angle ``[B*(S-1), 3]`` (rad) and translation in units of the current
    frame's mean depth ``[B*(S-1), 3]`` of T_{s-1<-s}."""
    B, S = depth.shape[:2]
    ar = torch.arange(S - 1, device=depth.device)
    T = gt_pairs(T_world_cam.double(), ar, ar + 1).flatten(0, 1)  # [N, 4, 4]
    d = depth[:, 1:].flatten(0, 1).double()  # [N, H, W]
    valid = d > 0
    n = valid.flatten(1).sum(1)
    mean = (d * valid).flatten(1).sum(1) / n.clamp_min(1)
    mean = torch.where(n >= 0.01 * valid[0].numel(), mean.clamp_min(1e-3), torch.ones_like(mean))
    return so3_log(T[:, :3, :3]).float(), (T[:, :3, 3] / mean[:, None]).float()


def motion_losses(model: ABotRecon, probe: MotionProbe, batch: dict) -> dict[str, torch.Tensor]:
    """Stage P's terms: encode frames 1..S-1 of each clip (with their predecessors) and read the motion out."""
    images = batch["images"]  # [B, S, 3, H, W]
    cur, prev = images[:, 1:].flatten(0, 1), images[:, :-1].flatten(0, 1)
    tokens = model.encode(cur, images_prev=prev)  # [N, P, C]
    return probe_losses(probe, tokens, batch, model.cfg.patch)


def probe_losses(
    probe: MotionProbe, tokens: torch.Tensor, batch: dict, patch: int, w_flow=1.0, w_rot=1.0, w_trans=1.0
) -> dict[str, torch.Tensor]:
    """tokens ``[B*(S-1), P, C]``: the encoder tokens of frames 1..S-1 of each
    clip (each fused with its predecessor) -> the probes' losses and metrics."""
    flow, w, t = probe(tokens)
    f_gt, f_w = flow_targets(batch["depth"], batch["K"], batch["T_world_cam"], patch)
    w_gt, t_gt = pose_targets(batch["depth"], batch["T_world_cam"])
    l_flow = ((flow - f_gt).abs().sum(-1) * f_w).sum() / f_w.sum().clamp_min(1)
    l_rot = (w - w_gt).abs().sum(-1).mean() / ROT_UNIT
    l_trans = (t - t_gt).abs().sum(-1).mean() / TRANS_UNIT
    with torch.no_grad():
        epe = ((flow - f_gt).norm(dim=-1) * f_w).sum() / f_w.sum().clamp_min(1) * patch
        epe0 = (f_gt.norm(dim=-1) * f_w).sum() / f_w.sum().clamp_min(1) * patch
        rot_err = torch.rad2deg((w - w_gt).norm(dim=-1)).mean()
        rot_mean = torch.rad2deg((w_gt - w_gt.mean(0)).norm(dim=-1)).mean()
    return {
        "loss": w_flow * l_flow + w_rot * l_rot + w_trans * l_trans,
        "flow": l_flow.detach(),
        "rot": l_rot.detach(),
        "trans": l_trans.detach(),
        "flow_epe_px": epe,  # end-point error of the cell flows, pixels
        "flow_zero_px": epe0,  # ... of predicting no motion
        "rot_err_deg": rot_err,  # pose probe
        "rot_mean_deg": rot_mean,  # ... of predicting the batch's mean motion: the collapse level
    }
