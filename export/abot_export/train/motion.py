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

Only the encoder and these probes train; the probes are thrown away after
(``probe.safetensors`` beside the checkpoint), the encoder goes on into stage I
(``abot-edge train --stage I --init DIR``). The pairs cost one encoder pass
each (~33 pairs/s on one core of this CPU against ~6 for the full model).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ..checkpoint import load_checkpoint, save_checkpoint
from ..geometry import so3_log
from ..model import ABotRecon
from .losses import gt_pairs
from .state import fresh_dir, load_optim_files, lr_at, optim_files, swap_in

log = logging.getLogger(__name__)

SUB = 2  # flow cells per patch side
ROT_UNIT = 0.01  # rad: the losses' unit for rotation (~0.6 deg)
TRANS_UNIT = 0.01  # of the mean depth: the losses' unit for translation
FLOW_MAX = 4.0  # patches: larger flows (near geometry in a fast drive) are not supervised


@dataclass(frozen=True)
class MotionConfig:
    steps: int = 3000
    lr: float = 5e-4
    lr_min: float = 1e-6
    warmup: int = 100
    weight_decay: float = 0.05
    clips: int = 8  # clips per step; each gives clip_len - 1 adjacent pairs
    clip_len: int = 4
    w_flow: float = 1.0
    w_rot: float = 1.0
    w_trans: float = 1.0
    ema: float = 0.998
    grad_clip: float = 1.0
    log_every: int = 10
    ckpt_every: int = 100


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


def motion_losses(model: ABotRecon, probe: MotionProbe, batch: dict, mc: MotionConfig) -> dict[str, torch.Tensor]:
    """Stage P: encode frames 1..S-1 of each clip (with their predecessors) and read the motion out."""
    images = batch["images"]  # [B, S, 3, H, W]
    cur, prev = images[:, 1:].flatten(0, 1), images[:, :-1].flatten(0, 1)
    tokens = model.encode(cur, images_prev=prev)  # [N, P, C]
    return probe_losses(probe, tokens, batch, model.cfg.patch, mc.w_flow, mc.w_rot, mc.w_trans)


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


def _cat_clips(clips: list[dict]) -> dict[str, torch.Tensor]:
    return {k: torch.cat([c[k] for c in clips], dim=0) for k in clips[0]}


def fit_motion(
    model: ABotRecon,
    mc: MotionConfig,
    data,
    out_dir: str | Path,
    progress: bool = True,
    stop_at: int | None = None,
    probe_init: str | Path | None = None,
) -> int:
    """Train the encoder (and the probes) for ``mc.steps`` steps (or until
    ``stop_at``, on the same schedule), resuming from ``out_dir/last``.
    Writes ``last/{model,ema,probe,optim}.safetensors`` + ``state.json``
    (the same layout stage I reads with ``--init``) and
    ``metrics.jsonl``. Returns the step reached."""
    from safetensors.torch import load_file, save_file

    if not model.cfg.stem_prev:
        raise ValueError(
            f"stage P needs an early-fusion config (stem_prev=True, e.g. --config edge); {model.cfg.name!r} encodes "
            "each frame alone, so the motion is not observable in its patch tokens"
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = model.cfg
    probe = MotionProbe(cfg.enc_dim, cfg.grid_h, cfg.grid_w)
    if probe_init is not None and Path(probe_init).is_file():  # continuing an earlier stage P (--init DIR)
        probe.load_state_dict(load_file(str(probe_init)))
    model.train()
    for n, p in model.named_parameters():
        p.requires_grad_(n.startswith("encoder."))
    params = [p for p in model.encoder.parameters()] + list(probe.parameters())
    opt = torch.optim.AdamW(params, lr=mc.lr, weight_decay=mc.weight_decay, betas=(0.9, 0.95))
    ema = {n: p.detach().clone() for n, p in model.encoder.named_parameters()}
    step = 0
    last = out / "last"
    if (last / "state.json").is_file():
        st = json.loads((last / "state.json").read_text())
        m, _ = load_checkpoint(last / "model.safetensors")
        model.load_state_dict(m.state_dict())
        probe.load_state_dict(load_file(str(last / "probe.safetensors")))
        e, _ = load_checkpoint(last / "ema.safetensors")
        ema = {n: p.detach().clone() for n, p in e.encoder.named_parameters()}
        load_optim_files(opt, st["optimizer"], load_file(str(last / "optim.safetensors")))
        if hasattr(data, "load_state") and st.get("data"):
            data.load_state(st["data"])
        step = st["step"]
        log.info("stage P resumed at step %d", step)

    def save():
        tmp = fresh_dir(out / ".last.tmp")
        extra = {"step": step, "stage": "P"}
        save_checkpoint(model, tmp / "model.safetensors", extra=extra)
        raw = {n: p.detach().clone() for n, p in model.encoder.named_parameters()}
        with torch.no_grad():
            for n, p in model.encoder.named_parameters():
                p.copy_(ema[n])
            save_checkpoint(model, tmp / "ema.safetensors", extra={**extra, "ema": mc.ema})
            for n, p in model.encoder.named_parameters():
                p.copy_(raw[n])
        save_file({k: v.contiguous() for k, v in probe.state_dict().items()}, str(tmp / "probe.safetensors"))
        tensors, opt_meta = optim_files(opt)
        save_file(tensors, str(tmp / "optim.safetensors"))
        state = {
            "step": step,
            "stage": "P",
            "motion_config": asdict(mc),
            "model_config": cfg.to_dict(),
            "optimizer": opt_meta,
            "data": data.state() if hasattr(data, "state") else {},
        }
        (tmp / "state.json").write_text(json.dumps(state, indent=1))
        swap_in(tmp, last)

    bar = None
    if progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=mc.steps, initial=step, desc="train stage P", unit="step")
        except ImportError:
            bar = None
    t0 = time.perf_counter()
    with open(out / "metrics.jsonl", "a") as mlog:
        end = mc.steps if stop_at is None else min(mc.steps, stop_at)
        while step < end:
            for g in opt.param_groups:
                g["lr"] = lr_at(step, mc, mc.lr)  # the trainer's warm-up + cosine
            batch = _cat_clips([data.next_clip() for _ in range(mc.clips)])
            res = motion_losses(model, probe, batch, mc)
            opt.zero_grad(set_to_none=True)
            res["loss"].backward()
            gn = float(torch.nn.utils.clip_grad_norm_(params, mc.grad_clip))
            opt.step()
            with torch.no_grad():
                for n, p in model.encoder.named_parameters():
                    ema[n].lerp_(p.detach(), 1 - mc.ema)
            step += 1
            if step % mc.log_every == 0 or step == mc.steps:
                logs = {k: round(float(v), 5) for k, v in res.items()}
                logs.update(grad_norm=gn, lr=opt.param_groups[0]["lr"], step=step)
                logs["elapsed_s"] = round(time.perf_counter() - t0, 1)
                mlog.write(json.dumps(logs) + "\n")
                mlog.flush()
            if bar is not None:
                bar.update(1)
                bar.set_postfix(epe=f"{float(res['flow_epe_px']):.2f}", rot=f"{float(res['rot_err_deg']):.2f}")
            if step % mc.ckpt_every == 0 or step == end:
                save()
    if bar is not None:
        bar.close()
    for p in model.parameters():
        p.requires_grad_(True)
    return step
