"""ABot-Recon reference model (PyTorch).

Module names follow the Pi3 checkpoint wherever a module is shared
(``encoder``, ``decoder``, ``register_token``, ``point_decoder``/``point_head``,
``conf_decoder``/``conf_head``, ``camera_decoder``/``camera_head``), so a Pi3
state dict loads by name. New modules: ``camera_token`` (L learnable camera
tokens), ``pose_head`` (pairwise descriptor -> Pi3's camera MLP width) and
``refiner``.

Pose path of frame i (paper "Local Geometry Estimation"):
``c_i = camera_decoder(G_i)[camera tokens]``;
``z_i = mean_l phi_desc(c_i^l)`` with phi_desc = ``camera_head.res_conv``;
``q_i = [z_{i-1}, z_i, z_i - z_{i-1}, z_{i-1} * z_i]``;
``T_{i-1<-i} = (fc_rot, fc_t)(camera_head.more_mlps(pose_head(q_i)))``.

Two forward modes that agree to float rounding: ``forward_sequence`` (a clip,
block-causal windowed temporal attention) and ``step`` (streaming, explicit KV
cache of the last K-1 frames).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from .config import ModelConfig
from .geometry import make_T, so3_exp, svd_orthogonalize
from .layers import MASK_NEG, Block, TransformerDecoder, init_weights, rope_rotation, rope_tables

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def pairwise(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """R(x, y) = [x, y, y - x, x * y] along the last axis."""
    return torch.cat([x, y, y - x, x * y], dim=-1)


class CorrStem(nn.Module):
    """Local correlation of the fused pair, pooled onto the patch grid.

    A fixed random conv net (two 3x3 layers, the first strided: half
    resolution) maps both frames to unit-length features;
    ``corr[d](p) = <f_cur(p), f_prev(p + d)>`` for every displacement ``d``
    in a ``(2r+1)^2`` window, averaged over each patch, plus its soft-argmax
    (the patch's expected displacement, in units of r), is projected linearly
    into the patch embedding. The matching that a linear patch embedding of
    stacked frames can only approximate is here explicit, so the tokens carry
    how far the image moved (the translation's length), not only that it
    moved. The features are buffers, not trained: random features already
    match (tests), and back-propagating through the (2r+1)^2 shifted products
    made a stage-P step 2.1 s instead of 1.45 s on this CPU. The projection
    starts at zero: added to a trained model it changes nothing until trained."""

    FEAT = 16
    TEMPERATURE = 20.0  # softmax sharpness over patch-mean cosine correlations in [-1, 1]

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        r, F_ = cfg.stem_corr, self.FEAT
        self.r, self.pool = r, cfg.patch // 2
        # He-normal weights from the global generator (build_model seeds it); kept in the state dict
        self.register_buffer("w1", torch.randn(F_, 3, 3, 3) * (2.0 / 27) ** 0.5)
        self.register_buffer("w2", torch.randn(F_, F_, 3, 3) * (2.0 / (9 * F_)) ** 0.5)
        self.proj = nn.Conv2d((2 * r + 1) ** 2 + 2, cfg.enc_dim, 1)
        d = torch.arange(-r, r + 1, dtype=torch.float32)
        dy, dx = torch.meshgrid(d, d, indexing="ij")
        self.register_buffer(
            "disp", torch.stack([dx.flatten(), dy.flatten()]).view(1, 2, -1, 1, 1) / r, persistent=False
        )
        # where displacement (dy, dx) of feature column x sits in a row's band of
        # products (see forward): (dy + r) (w + 2r) + x + dx + r
        h, w = -(-cfg.img_h // 2), -(-cfg.img_w // 2)  # the stride-2 features' grid
        D, x = 2 * r + 1, torch.arange(w)
        idx = torch.stack([j * (w + 2 * r) + x[:, None] + torch.arange(D)[None] for j in range(D)], 1)  # [w, D, D]
        self.register_buffer(
            "band_idx", idx.reshape(1, 1, w, D * D).expand(1, h, w, D * D).contiguous(), persistent=False
        )

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(F.conv2d(F.gelu(F.conv2d(x, self.w1, stride=2, padding=1)), self.w2, padding=1), dim=1)

    def forward(self, cur: torch.Tensor, prev: torch.Tensor) -> torch.Tensor:
        """cur, prev ``[N, 3, H, W]`` (normalised) -> ``[N, C, H/patch, W/patch]``."""
        with torch.no_grad():  # nothing below the projection learns
            fc, fp = self.features(cur), self.features(prev)
            r, (N, _, h, w) = self.r, fc.shape
            if tuple(self.band_idx.shape[1:3]) != (h, w):
                raise ValueError(
                    f"CorrStem built for a {tuple(self.band_idx.shape[1:3])} feature grid, got {(h, w)}: "
                    "build the model from a config with this image size"
                )
            fp = F.pad(fp, (r, r, r, r))
            # One batched matmul per image row y: f_cur(y, x) against every column
            # of the padded previous rows y + dy (all 2r+1 side by side), then the
            # (2r+1)^2 displacements gathered from that band. Equal to the
            # (2r+1)^2 shifted products summed over channels (1e-7), in one
            # MatMul + GatherElements: 11 ms instead of 14 ms on ORT, 2 threads.
            win = torch.cat([fp[:, :, r + dy : r + dy + h] for dy in range(-r, r + 1)], dim=3)  # [N, C, h, D (w+2r)]
            band = fc.permute(0, 2, 3, 1) @ win.permute(0, 2, 1, 3)  # [N, h, w, D (w+2r)]
            corr = torch.gather(band, 3, self.band_idx.expand(N, -1, -1, -1)).permute(0, 3, 1, 2)  # [N, D^2, h, w]
            # per patch: the mean matching score of each displacement and its soft-argmax
            corr = F.avg_pool2d(corr, self.pool)  # [N, (2r+1)^2, H/patch, W/patch]
            p = torch.softmax(corr * self.TEMPERATURE, dim=1)
            flow = (p[:, None] * self.disp).sum(2)  # [N, 2, ...]: expected displacement / r
        return self.proj(torch.cat([corr, flow], dim=1))


class Encoder(nn.Module):
    """DINOv2-style ViT/14 with register tokens; returns normalised patch tokens."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        C = cfg.enc_dim
        self.cfg = cfg
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(6 if cfg.stem_prev else 3, C, cfg.patch, cfg.patch)
        if cfg.stem_coarse:  # on the 2x-pooled pair: kernel = 2 patches of the image, stride = 1 patch
            self.patch_embed.coarse = nn.Conv2d(6, C, cfg.patch, cfg.patch // 2)
        if cfg.stem_corr:
            self.patch_embed.corr = CorrStem(cfg)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, C))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + cfg.enc_pos_grid**2, C))
        self.register_tokens = nn.Parameter(torch.zeros(1, cfg.enc_registers, C))
        self.blocks = nn.ModuleList(
            [Block(C, cfg.enc_heads, cfg.mlp_ratio, qk_norm=False, ls_init=1.0) for _ in range(cfg.enc_depth)]
        )
        self.norm = nn.LayerNorm(C, eps=1e-6)

    def interpolated_pos_embed(self) -> torch.Tensor:
        """Pos-embed resampled to the config's patch grid: ``[1, 1 + P, C]``
        (bicubic with antialias, as DINOv2 with registers does)."""
        cfg, pe = self.cfg, self.pos_embed
        G, C = cfg.enc_pos_grid, pe.shape[-1]
        if (cfg.grid_h, cfg.grid_w) == (G, G):
            return pe
        grid = pe[:, 1:].reshape(1, G, G, C).permute(0, 3, 1, 2)  # [1, C, G, G]
        grid = F.interpolate(
            grid.float(), size=(cfg.grid_h, cfg.grid_w), mode="bicubic", antialias=True, align_corners=False
        ).to(pe.dtype)
        grid = grid.permute(0, 2, 3, 1).reshape(1, cfg.n_patches, C)  # [1, P, C]
        return torch.cat([pe[:, :1], grid], dim=1)

    def forward(self, x: torch.Tensor, pos_embed: torch.Tensor | None = None) -> torch.Tensor:
        """x ``[N, 3, H, W]`` ImageNet-normalised -> patch tokens ``[N, P, C]``."""
        N = x.shape[0]
        pos = self.interpolated_pos_embed() if pos_embed is None else pos_embed
        fine = self.patch_embed.proj(x)  # [N, C, gh, gw]
        if self.cfg.stem_coarse:
            s = self.cfg.patch // 2  # pad the pooled image so the coarse grid is the fine one, centred
            c = F.pad(F.avg_pool2d(x, 2), (s // 2, s - s // 2, s // 2, s - s // 2), mode="replicate")
            fine = fine + self.patch_embed.coarse(c)
        if self.cfg.stem_corr:
            fine = fine + self.patch_embed.corr(x[:, :3], x[:, 3:6])
        x = fine.flatten(2).transpose(1, 2)  # [N, P, C]
        x = torch.cat([self.cls_token.expand(N, -1, -1), x], dim=1) + pos  # [N, 1 + P, C]
        x = torch.cat([x[:, :1], self.register_tokens.expand(N, -1, -1), x[:, 1:]], dim=1)  # [N, 1+R+P, C]
        for blk in self.blocks:
            x, _ = blk(x)
        return self.norm(x)[:, 1 + self.cfg.enc_registers :]  # [N, P, C]


class ResConvBlock(nn.Module):
    """Pi3 camera-head residual MLP block (per token)."""

    def __init__(self, dim: int):
        super().__init__()
        self.res_conv1 = nn.Linear(dim, dim)
        self.res_conv2 = nn.Linear(dim, dim)
        self.res_conv3 = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.res_conv1(x))
        y = F.relu(self.res_conv2(y))
        y = F.relu(self.res_conv3(y))
        return x + y


class CameraHead(nn.Module):
    """Pi3's camera head, split: ``res_conv`` is phi_desc (per camera token),
    ``more_mlps`` + ``fc_t``/``fc_rot`` finish the relative pose."""

    def __init__(self, dim: int):
        super().__init__()
        self.res_conv = nn.ModuleList([ResConvBlock(dim) for _ in range(2)])
        self.more_mlps = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU())
        self.fc_t = nn.Linear(dim, 3)
        self.fc_rot = nn.Linear(dim, 9)

    def descriptor(self, cam_tokens: torch.Tensor) -> torch.Tensor:
        """``[N, L, Dz] -> z [N, Dz]`` (mean over the L camera tokens)."""
        for blk in self.res_conv:
            cam_tokens = blk(cam_tokens)
        return cam_tokens.mean(dim=1)

    def pose(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[N, Dz]`` -> raw rotation ``[N, 9]`` (row-major, not orthonormal), t ``[N, 3]``."""
        feat = self.more_mlps(feat)
        return self.fc_rot(feat), self.fc_t(feat)


class PoseHead(nn.Module):
    """Maps the pairwise descriptor q (4*Dz) into the camera-MLP width Dz."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        h = cfg.pose_hidden
        self.proj = nn.Sequential(
            nn.Linear(cfg.pair_dim, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, cfg.camera_dim)
        )

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.proj(q)


SCALE_MAX = 1.5  # refiner_scale: |ds| bound (natural log of the length factor)


def step_features(trans: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """``[N, 3]`` translation -> ``[N, 4]``: log(|t| + eps) and the unit direction."""
    n = trans.norm(dim=-1, keepdim=True)
    return torch.cat([torch.log(n + eps), trans / (n + 1e-6)], dim=-1)


class RotationRefiner(nn.Module):
    """Motion-visual contextualised rotation refiner (paper Sec. "Rotation Refiner").

    ``pair_feature``: f_i = phi_fuse([phi_m(q_i); CrossAttn(phi_v(R(mean G_{i-1},
    mean G_i)), [G_{i-1}; G_i])]). ``temporal``: a gated causal TCN over the
    window [f_{i-K+1}..f_i] -> axis-angle residual dw_i (rad). With
    ``cfg.refiner_scale`` (ours) f_i also embeds the pair's initial
    translation and the same window gives a log step-length residual ds_i.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        D, G = cfg.refiner_dim, cfg.dense_dim
        self.heads = cfg.refiner_heads
        self.kernel = cfg.refiner_kernel
        self.dilations = tuple(cfg.refiner_dilations)
        self.phi_m = nn.Sequential(nn.LayerNorm(cfg.pair_dim), nn.Linear(cfg.pair_dim, D), nn.GELU(), nn.Linear(D, D))
        self.phi_v = nn.Sequential(nn.LayerNorm(4 * G), nn.Linear(4 * G, D), nn.GELU(), nn.Linear(D, D))
        self.kv_norm = nn.LayerNorm(G)
        self.q_proj = nn.Linear(D, D)
        self.k_proj = nn.Linear(G, D)
        self.v_proj = nn.Linear(G, D)
        self.out_proj = nn.Linear(D, D)
        self.phi_fuse = nn.Sequential(nn.Linear(2 * D, D), nn.GELU(), nn.Linear(D, D))
        self.tcn_h = nn.ModuleList([nn.Conv1d(D, D, self.kernel, dilation=d) for d in self.dilations])
        self.tcn_g = nn.ModuleList([nn.Conv1d(D, D, self.kernel, dilation=d) for d in self.dilations])
        self.phi_o = nn.Sequential(nn.Linear(D, D), nn.GELU(), nn.Linear(D, 3))
        # cfg.refiner_scale: the same window also corrects the step's length
        # (ours, not the paper's): phi_l embeds each pair's initial translation
        # into its feature, phi_s reads a log-length residual ds off the TCN
        self.scale = cfg.refiner_scale
        if self.scale:
            self.phi_l = nn.Sequential(nn.Linear(4, D), nn.GELU(), nn.Linear(D, D))
            self.phi_s = nn.Sequential(nn.Linear(D, D), nn.GELU(), nn.Linear(D, 1))

    def pair_feature(
        self, q: torch.Tensor, g_prev: torch.Tensor, g_cur: torch.Tensor, trans: torch.Tensor | None = None
    ) -> torch.Tensor:
        """q ``[N, 4Dz]``, dense patch tokens ``[N, P, Dg]`` of both frames
        (and, with ``refiner_scale``, the initial translation ``[N, 3]``) -> f ``[N, Dr]``."""
        N = q.shape[0]
        f_m = self.phi_m(q)  # [N, Dr]
        query = self.phi_v(pairwise(g_prev.mean(1), g_cur.mean(1)))  # [N, Dr]
        ctx = self.kv_norm(torch.cat([g_prev, g_cur], dim=1))  # [N, 2P, Dg]
        h, dh = self.heads, query.shape[-1] // self.heads
        qq = self.q_proj(query).view(N, h, 1, dh)  # [N, h, 1, dh]
        kk = self.k_proj(ctx).view(N, -1, h, dh).transpose(1, 2)  # [N, h, 2P, dh]
        vv = self.v_proj(ctx).view(N, -1, h, dh).transpose(1, 2)  # [N, h, 2P, dh]
        f_v = self.out_proj(F.scaled_dot_product_attention(qq, kk, vv).reshape(N, h * dh))  # [N, Dr]
        f = self.phi_fuse(torch.cat([f_m, f_v], dim=-1))  # [N, Dr]
        if self.scale:
            if trans is None:
                raise ValueError("a refiner_scale refiner needs the pair's initial translation")
            f = f + self.phi_l(step_features(trans))
        return f

    def _tcn(self, convs: nn.ModuleList, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        # Invalid window positions are held at zero after every layer, exactly
        # like the causal zero padding in front of the window.
        for conv, d in zip(convs, self.dilations, strict=True):
            y = conv(F.pad(x, ((self.kernel - 1) * d, 0)))  # [N, Dr, K]
            x = (x + F.gelu(y)) * valid
        return x[..., -1]  # [N, Dr]

    def temporal(self, window: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """window ``[N, K, Dr]`` (oldest first, current last), valid ``[N, K]``
        -> (dw ``[N, 3]``, ds ``[N, 1]`` with ``refiner_scale``, else None).

        ds is the log of the factor the initial translation is scaled by,
        bounded to +-SCALE_MAX (a factor of at most e^1.5 = 4.5 either way)."""
        v = valid.to(window.dtype)[:, None, :]  # [N, 1, K]
        x = window.transpose(1, 2) * v  # [N, Dr, K]
        h = self._tcn(self.tcn_h, x, v)
        g = self._tcn(self.tcn_g, x, v)
        y = h * torch.sigmoid(g)  # [N, Dr]
        ds = SCALE_MAX * torch.tanh(self.phi_s(y) / SCALE_MAX) if self.scale else None
        return self.phi_o(y), ds


@dataclass
class StreamState:
    """Streaming state of ``ABotRecon.step``: everything that survives a frame.

    ``kv[l] = (k, v)`` each ``[B, n, heads, T, dh]`` for temporal layer l, the
    n <= K-1 most recent frames oldest first; ``f_hist`` ``[B, m, Dr]`` the
    m <= K-1 most recent pairwise refiner features.
    """

    kv: list[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=list)
    z_prev: torch.Tensor | None = None
    g_prev: torch.Tensor | None = None
    f_hist: torch.Tensor | None = None
    n_frames: int = 0
    img_prev: torch.Tensor | None = None  # only with cfg.stem_prev

    def cached_frames(self) -> int:
        return 0 if not self.kv else self.kv[0][0].shape[1]


class ABotRecon(nn.Module):
    def __init__(self, cfg: ModelConfig, ls_init: float = 0.01):
        super().__init__()
        if cfg.enc_dim != cfg.dec_dim:
            raise ValueError(f"{cfg.enc_dim=} must equal {cfg.dec_dim=} (as in Pi3)")
        self.cfg = cfg
        D = cfg.dec_dim
        self.encoder = Encoder(cfg)
        self.decoder = nn.ModuleList(
            [Block(D, cfg.dec_heads, cfg.mlp_ratio, qk_norm=True, ls_init=ls_init) for _ in range(cfg.dec_depth)]
        )
        self.register_token = nn.Parameter(torch.zeros(1, 1, cfg.n_register, D))
        self.camera_token = nn.Parameter(torch.zeros(1, 1, cfg.n_camera, D))
        hd = (cfg.dense_dim, cfg.head_dim, cfg.head_depth, cfg.head_heads)
        self.point_decoder = TransformerDecoder(*hd, out_dim=cfg.head_dim, mlp_ratio=cfg.mlp_ratio)
        self.point_head = nn.Module()
        self.point_head.proj = nn.Linear(cfg.head_dim, 3 * cfg.patch**2)
        self.conf_decoder = TransformerDecoder(*hd, out_dim=cfg.head_dim, mlp_ratio=cfg.mlp_ratio)
        self.conf_head = nn.Module()
        self.conf_head.proj = nn.Linear(cfg.head_dim, cfg.patch**2)
        self.camera_decoder = TransformerDecoder(*hd, out_dim=cfg.camera_dim, mlp_ratio=cfg.mlp_ratio)
        self.camera_head = CameraHead(cfg.camera_dim)
        self.pose_head = PoseHead(cfg)
        self.refiner = RotationRefiner(cfg) if cfg.use_refiner else None
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        args = (cfg.grid_h, cfg.grid_w, cfg.n_special)
        for name, dh in (("dec", cfg.dec_head_dim), ("head", cfg.head_dim // cfg.head_heads)):
            self.register_buffer(f"rope_{name}_tables", rope_tables(*args, dh, cfg.rope_freq), persistent=False)
            self.register_buffer(f"rope_{name}_rotation", rope_rotation(dh), persistent=False)
        self.reset_parameters()

    @property
    def rope_dec(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.rope_dec_tables, self.rope_dec_rotation

    @property
    def rope_head(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.rope_head_tables, self.rope_head_rotation

    # ------------------------------------------------------------------ init
    def reset_parameters(self) -> None:
        self.apply(init_weights)
        enc = self.encoder
        nn.init.trunc_normal_(enc.pos_embed, std=0.02)
        nn.init.normal_(enc.cls_token, std=1e-6)
        nn.init.normal_(enc.register_tokens, std=1e-6)
        nn.init.normal_(self.register_token, std=1e-6)
        nn.init.normal_(self.camera_token, std=0.02)
        if self.cfg.stem_corr:  # no effect until trained
            corr = self.encoder.patch_embed.corr
            nn.init.zeros_(corr.proj.weight)
            nn.init.zeros_(corr.proj.bias)
        # Plain (non-residual) MLP chains get a variance-preserving He init: with
        # the ViT std 0.02 the 6 Linear layers from z to fc_rot/fc_t shrank the
        # signal ~1e-4x, so the pose came out constant and the pose loss's
        # gradient reached z at 5e-6 of its size at rot9 (measured): the trained
        # pose path collapsed to a constant motion.
        for mlp in self._plain_mlps():
            for m in mlp.modules():
                if isinstance(m, nn.Linear):
                    nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                    nn.init.zeros_(m.bias)
        # adjacent frames barely move: start the relative pose at the identity
        with torch.no_grad():
            self.camera_head.fc_rot.bias.copy_(torch.eye(3).flatten())
            self.camera_head.fc_rot.weight.mul_(0.1)
            self.camera_head.fc_t.weight.mul_(0.1)
            if self.refiner is not None:  # and the refiner at exactly a zero residual: a package
                # exported before stage II (the refiner untrained) must not rotate the pose at random
                # (measured with the He-init MLPs and a 0.1x last layer: 17 deg RPE_r on held-out)
                last = [self.refiner.phi_o[-1]]
                if self.refiner.scale:  # the step's length and the features untouched until trained
                    last += [self.refiner.phi_s[-1], self.refiner.phi_l[-1]]
                for lin in last:
                    nn.init.zeros_(lin.weight)
                    nn.init.zeros_(lin.bias)

    def _plain_mlps(self) -> list[nn.Module]:
        mlps = [self.pose_head.proj, self.camera_head.more_mlps]
        if self.refiner is not None:
            r = self.refiner
            mlps += [r.phi_m, r.phi_v, r.phi_fuse, r.phi_o]
            if r.scale:
                mlps += [r.phi_l, r.phi_s]
        return mlps

    # -------------------------------------------------------------- per frame
    def encode(
        self, images: torch.Tensor, pos_embed: torch.Tensor | None = None, images_prev: torch.Tensor | None = None
    ) -> torch.Tensor:
        """images ``[N, 3, H, W]`` RGB in [0, 1] -> patch tokens ``[N, P, C]``.

        With ``cfg.stem_prev`` the previous frames ``images_prev`` (same
        shape; the frame itself for a stream's first frame) are stacked on
        the channels before the patch embedding."""
        x = (images - self.image_mean) / self.image_std
        if self.cfg.stem_prev:
            if images_prev is None:
                raise ValueError("cfg.stem_prev needs images_prev")
            x = torch.cat([x, (images_prev - self.image_mean) / self.image_std], dim=1)  # [N, 6, H, W]
        return self.encoder(x, pos_embed)

    def frame_tokens(self, patches: torch.Tensor) -> torch.Tensor:
        """``[N, P, D] -> [N, T, D]`` with register and camera tokens in front."""
        N = patches.shape[0]
        reg = self.register_token[0].expand(N, -1, -1)
        cam = self.camera_token[0].expand(N, -1, -1)
        return torch.cat([reg, cam, patches], dim=1)

    def dense_head(self, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """hidden ``[N, T, 2D]`` -> points ``[N, H, W, 3]`` (current camera frame,
        OpenCV axes, model units), conf logits ``[N, H, W]``."""
        cfg = self.cfg
        N, p, h, w = hidden.shape[0], cfg.patch, cfg.grid_h, cfg.grid_w
        s = cfg.n_special

        def shuffle(tokens: torch.Tensor, proj: nn.Linear) -> torch.Tensor:
            feat = proj(tokens[:, s:])  # [N, P, c*p*p]
            feat = feat.transpose(1, 2).reshape(N, -1, h, w)  # [N, c*p*p, h, w]
            return F.pixel_shuffle(feat, p).permute(0, 2, 3, 1)  # [N, H, W, c]

        raw = shuffle(self.point_decoder(hidden, self.rope_head), self.point_head.proj)
        xy, logz = raw.split([2, 1], dim=-1)
        z = torch.exp(logz)
        points = torch.cat([xy * z, z], dim=-1)  # [N, H, W, 3]
        conf = shuffle(self.conf_decoder(hidden, self.rope_head), self.conf_head.proj)[..., 0]  # [N, H, W]
        return points, conf

    def descriptor(self, hidden: torch.Tensor) -> torch.Tensor:
        """hidden ``[N, T, 2D]`` -> frame pose descriptor z ``[N, Dz]``."""
        cfg = self.cfg
        cam = self.camera_decoder(hidden, self.rope_head)  # [N, T, Dz]
        return self.camera_head.descriptor(cam[:, cfg.n_register : cfg.n_special])  # [N, Dz]

    def relative_pose(self, z_prev: torch.Tensor, z: torch.Tensor):
        """-> q ``[N, 4Dz]``, raw rotation ``[N, 9]``, translation ``[N, 3]`` of
        T_{i-1<-i} (maps points of frame i into frame i-1)."""
        q = pairwise(z_prev, z)
        rot9, t = self.camera_head.pose(self.pose_head(q))
        return q, rot9, t

    # ---------------------------------------------------------------- decoder
    def _temporal_layers(self) -> list[int]:
        return list(range(1, self.cfg.dec_depth, 2))

    def _decode(self, x: torch.Tensor, temporal_context) -> tuple[torch.Tensor, list]:
        """Run the decoder on frame tokens ``[N, T, D]``; odd blocks attend
        through ``temporal_context(layer_index, k, v)``. Returns the dense
        tokens ``[N, T, 2D]`` and each temporal layer's own (k, v)."""
        outs, kv = [], []
        n = len(self.decoder)
        for i, blk in enumerate(self.decoder):
            if i % 2 == 0:
                x, _ = blk(x, self.rope_dec)
            else:
                li = len(kv)
                x, own = blk(x, self.rope_dec, context=lambda k, v, li=li: temporal_context(li, k, v))
                kv.append(own)
            if i >= n - 2:
                outs.append(x)
        return torch.cat(outs, dim=-1), kv

    def decode_sequence(self, x: torch.Tensor, B: int, S: int, attn_impl: str = "window") -> torch.Tensor:
        """x ``[B*S, T, D]`` -> dense tokens ``[B*S, T, 2D]`` with windowed causal
        temporal attention: frame s attends frames max(0, s-K+1)..s.

        ``attn_impl="window"`` gathers each frame's K-frame key window (memory
        O(S*K*T)); ``"mask"`` is the literal block-causal mask over all S*T
        tokens (O((S*T)^2), small clips only). Both give the same result.
        """
        cfg = self.cfg
        K, T = cfg.window, cfg.tokens_per_frame
        s_idx = torch.arange(S, device=x.device)
        if attn_impl == "window":
            src = s_idx[:, None] - (K - 1) + torch.arange(K, device=x.device)[None, :]  # [S, K]
            valid = src >= 0
            mask = torch.where(valid, 0.0, MASK_NEG).to(x.dtype)  # [S, K]
            mask = mask[:, :, None].expand(S, K, T).reshape(1, S, 1, 1, K * T)  # [1, S, 1, 1, K*T]
            mask = mask.expand(B, S, 1, 1, K * T).reshape(B * S, 1, 1, K * T)

            def ctx(li, k, v):
                h, dh = k.shape[1], k.shape[-1]

                def window(t):
                    # shifted slices of a zero-padded copy, not an index gather: the
                    # backward is then plain slice adds, deterministic on any thread count
                    t = t.view(B, S, h, T, dh)
                    t = torch.cat([t.new_zeros(B, K - 1, h, T, dh), t], dim=1)  # [B, K-1+S, h, T, dh]
                    t = torch.stack([t[:, j : j + S] for j in range(K)], dim=2)  # [B, S, K, h, T, dh]
                    return t.permute(0, 1, 3, 2, 4, 5).reshape(B * S, h, K * T, dh)

                return window(k), window(v), mask

            hidden, _ = self._decode(x, ctx)
            return hidden
        if attn_impl == "mask":
            frame = s_idx.repeat_interleave(T)  # [S*T]
            gap = frame[:, None] - frame[None, :]
            mask = torch.where((gap >= 0) & (gap < K), 0.0, MASK_NEG).to(x.dtype)  # [S*T, S*T]

            def ctx(li, k, v):
                h, dh = k.shape[1], k.shape[-1]

                def joint(t):
                    return t.view(B, S, h, T, dh).permute(0, 2, 1, 3, 4).reshape(B, h, S * T, dh)

                return joint(k), joint(v), mask

            # Queries of each frame against all S*T keys: fold frames into the batch.
            def ctx_frames(li, k, v):
                kk, vv, m = ctx(li, k, v)
                h, dh = kk.shape[1], kk.shape[-1]
                kk = kk[:, None].expand(B, S, h, S * T, dh).reshape(B * S, h, S * T, dh)
                vv = vv[:, None].expand(B, S, h, S * T, dh).reshape(B * S, h, S * T, dh)
                m = m.view(S, 1, T, S * T)[None].expand(B, S, 1, T, S * T).reshape(B * S, 1, T, S * T)
                return kk, vv, m

            hidden, _ = self._decode(x, ctx_frames)
            return hidden
        raise ValueError(f"unknown {attn_impl=}")

    def decode_step(self, x: torch.Tensor, cache: list, valid: torch.Tensor):
        """One frame through the decoder against an explicit cache.

        x ``[N, T, D]``; ``cache[l] = (k, v)`` each ``[N, n, heads, T, dh]``;
        valid ``[N, n]`` bool. The frame always sees itself. Returns dense
        tokens ``[N, T, 2D]`` and this frame's (k, v) per temporal layer,
        each ``[N, heads, T, dh]``.
        """
        N, T = x.shape[0], self.cfg.tokens_per_frame
        n = valid.shape[1]
        slot_mask = torch.where(valid, 0.0, MASK_NEG).to(x.dtype)  # [N, n]
        mask = torch.cat([slot_mask[:, :, None].expand(N, n, T).reshape(N, n * T), x.new_zeros(N, T)], dim=1)
        mask = mask.view(N, 1, 1, (n + 1) * T)

        def ctx(li, k, v):
            ck, cv = cache[li]
            h, dh = k.shape[1], k.shape[-1]

            def cat(c, t):
                c = c.permute(0, 2, 1, 3, 4).reshape(N, h, n * T, dh)  # [N, h, n*T, dh]
                return torch.cat([c, t], dim=2)  # [N, h, (n+1)*T, dh]

            return cat(ck, k), cat(cv, v), mask

        return self._decode(x, ctx)

    # ----------------------------------------------------------- full modes
    def forward(self, images: torch.Tensor, refine: bool = True) -> dict[str, torch.Tensor]:
        return self.forward_sequence(images, refine=refine)

    def forward_sequence(
        self, images: torch.Tensor, attn_impl: str = "window", refine: bool = True
    ) -> dict[str, torch.Tensor]:
        """A clip, all frames at once (training / reference). ``refine=False``
        skips the refiner (training stage I: dw = 0).

        images ``[B, S, 3, H, W]`` RGB in [0, 1]. Returns
          points      ``[B, S, H, W, 3]`` local point map in each frame's camera (OpenCV axes)
          conf        ``[B, S, H, W]``   confidence logits
          z           ``[B, S, Dz]``     frame pose descriptors
          patches     ``[B, S, P, C]``   encoder patch tokens
          rot_init    ``[B, S-1, 3, 3]`` R~_{i-1<-i}, i = 1..S-1
          trans_init  ``[B, S-1, 3]``    t~_{i-1<-i} (model units), the pose head's
          trans       ``[B, S-1, 3]``    refined t^_{i-1<-i} = t~ exp(ds)
          dw          ``[B, S-1, 3]``    refiner axis-angle residual (rad); zeros without refiner
          ds          ``[B, S-1, 1]``    refiner log step-length residual; zeros without refiner_scale
          rot         ``[B, S-1, 3, 3]`` refined R^_{i-1<-i} = R~ Exp(dw)
          T_prev_cur  ``[B, S-1, 4, 4]`` refined T_{i-1<-i}
        """
        cfg = self.cfg
        B, S = images.shape[:2]
        prev = torch.cat([images[:, :1], images[:, :-1]], dim=1)  # frame 0 sees itself
        patches = self.encode(images.flatten(0, 1), images_prev=prev.flatten(0, 1))  # [B*S, P, D]
        hidden = self.decode_sequence(self.frame_tokens(patches), B, S, attn_impl)  # [B*S, T, 2D]
        points, conf = self.dense_head(hidden)
        z = self.descriptor(hidden).view(B, S, -1)  # [B, S, Dz]
        out = {
            "points": points.view(B, S, cfg.img_h, cfg.img_w, 3),
            "conf": conf.view(B, S, cfg.img_h, cfg.img_w),
            "z": z,
            "patches": patches.view(B, S, cfg.n_patches, -1),  # encoder tokens (auxiliary losses)
        }
        q, rot9, t = self.relative_pose(z[:, :-1].flatten(0, 1), z[:, 1:].flatten(0, 1))
        rot_init = svd_orthogonalize(rot9).view(B, S - 1, 3, 3)
        if self.refiner is not None and refine and S > 1:
            g = hidden[:, cfg.n_special :].reshape(B, S, cfg.n_patches, -1)  # [B, S, P, 2D]
            f = self.refiner.pair_feature(q, g[:, :-1].flatten(0, 1), g[:, 1:].flatten(0, 1), t)
            f = f.view(B, S - 1, -1)
            K = cfg.window
            f_pad = torch.cat([f.new_zeros(B, K - 1, f.shape[-1]), f], dim=1)  # [B, K-1+S-1, Dr]
            idx = torch.arange(S - 1)[:, None] + torch.arange(K)[None, :]  # [S-1, K]
            windows = torch.stack([f_pad[:, j : j + S - 1] for j in range(K)], dim=2)  # [B, S-1, K, Dr]
            valid = (idx >= K - 1)[None].expand(B, -1, -1)  # [B, S-1, K]
            dw, ds = self.refiner.temporal(windows.flatten(0, 1), valid.flatten(0, 1))
            dw = dw.view(B, S - 1, 3)
        else:
            dw, ds = rot_init.new_zeros(B, S - 1, 3), None
        rot = rot_init @ so3_exp(dw)
        t_init = t.view(B, S - 1, 3)
        if ds is None:  # no length head: the step keeps its length (ds reported as zeros)
            t, ds = t_init, t_init.new_zeros(B, S - 1, 1)
        else:
            ds = ds.view(B, S - 1, 1)
            t = t_init * torch.exp(ds)
        out.update(rot_init=rot_init, trans_init=t_init, trans=t, dw=dw, ds=ds, rot=rot, T_prev_cur=make_T(rot, t))
        return out

    def init_state(self) -> StreamState:
        return StreamState()

    @torch.no_grad()
    def step(self, image: torch.Tensor, state: StreamState) -> tuple[dict, StreamState]:
        """Streaming: one frame ``[B, 3, H, W]`` RGB in [0, 1] against ``state``.

        Returns (outputs, new state). Outputs: ``points [B, H, W, 3]``,
        ``conf [B, H, W]``, ``z [B, Dz]``, ``hidden [B, T, 2D]`` and, from the
        second frame on, ``rot_init``/``rot [B, 3, 3]``, ``trans [B, 3]``,
        ``dw [B, 3]``, ``T_prev_cur [B, 4, 4]`` (None on the first frame).
        The new state keeps KV of at most K-1 frames.
        """
        cfg = self.cfg
        B = image.shape[0]
        K = cfg.window
        prev = image if state.img_prev is None else state.img_prev
        x = self.frame_tokens(self.encode(image, images_prev=prev))  # [B, T, D]
        n = state.cached_frames()
        if n:
            cache = state.kv
        else:
            h, T, dh = cfg.dec_heads, cfg.tokens_per_frame, cfg.dec_head_dim
            empty = x.new_zeros(B, 0, h, T, dh)
            cache = [(empty, empty)] * cfg.n_temporal_layers
        valid = torch.ones(B, n, dtype=torch.bool, device=x.device)
        hidden, kv_new = self.decode_step(x, cache, valid)
        points, conf = self.dense_head(hidden)
        z = self.descriptor(hidden)
        g = hidden[:, cfg.n_special :]  # [B, P, 2D]
        out = {"points": points, "conf": conf, "z": z, "hidden": hidden}
        out.update(rot_init=None, rot=None, trans_init=None, trans=None, dw=None, ds=None, T_prev_cur=None)
        f_hist = state.f_hist
        if state.z_prev is not None:
            q, rot9, t = self.relative_pose(state.z_prev, z)
            rot_init = svd_orthogonalize(rot9)
            if self.refiner is not None:
                f = self.refiner.pair_feature(q, state.g_prev, g, t)  # [B, Dr]
                hist = f_hist if f_hist is not None else f.new_zeros(B, 0, f.shape[-1])
                m = hist.shape[1]
                window = torch.cat([f.new_zeros(B, K - 1 - m, f.shape[-1]), hist, f[:, None]], dim=1)  # [B, K, Dr]
                valid_w = torch.arange(K, device=f.device)[None].expand(B, K) >= K - 1 - m
                dw, ds = self.refiner.temporal(window, valid_w)
                f_hist = torch.cat([hist, f[:, None]], dim=1)[:, -(K - 1) :]
            else:
                dw, ds = rot_init.new_zeros(B, 3), None
            rot = rot_init @ so3_exp(dw)
            t_ref = t if ds is None else t * torch.exp(ds)
            ds = t.new_zeros(B, 1) if ds is None else ds
            T = make_T(rot, t_ref)
            out.update(rot_init=rot_init, rot=rot, trans_init=t, trans=t_ref, dw=dw, ds=ds, T_prev_cur=T)
        new_kv = []
        for (ck, cv), (k, v) in zip(cache, kv_new, strict=True):
            new_kv.append(
                (torch.cat([ck, k[:, None]], 1)[:, -(K - 1) :], torch.cat([cv, v[:, None]], 1)[:, -(K - 1) :])
            )
        new_state = StreamState(
            kv=new_kv,
            z_prev=z,
            g_prev=g,
            f_hist=f_hist,
            n_frames=state.n_frames + 1,
            img_prev=image if cfg.stem_prev else None,
        )
        return out, new_state


def without_refiner(model: ABotRecon) -> ABotRecon:
    """The same weights in a model whose config has no refiner (poses = the initial estimate)."""
    cfg = model.cfg.with_(use_refiner=False, refiner_scale=False)
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("refiner.")}
    out = build_model(cfg)
    out.load_state_dict(state, strict=True)
    return out.train(model.training)


INITS = ("train", "unit")


@torch.no_grad()
def _unit_init(model: nn.Module, gen: torch.Generator) -> None:
    """Variance-preserving random weights: every layer passes O(1) signals, so
    parity checks on random weights compare real numbers, not values that a
    small training init shrinks to ~1e-7 by the last head."""
    for name, p in model.named_parameters():
        if p.ndim >= 2:
            fan_in = p[0].numel()
            p.copy_(torch.randn(p.shape, generator=gen) / fan_in**0.5)
        elif name.endswith("gamma"):
            p.copy_(0.5 + 0.5 * torch.rand(p.shape, generator=gen))
        elif "norm" in name and name.endswith("weight"):
            p.copy_(1 + 0.1 * torch.randn(p.shape, generator=gen))
        else:
            p.copy_(0.1 * torch.randn(p.shape, generator=gen))
    # Real log-depth spans a few units; unit weights would give exp(+-10).
    model.point_head.proj.weight.mul_(0.2)
    model.point_head.proj.bias.zero_()
    model.image_mean.copy_(torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
    model.image_std.copy_(torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))


def build_model(
    cfg: ModelConfig, seed: int | None = None, init: str = "train", device: str | torch.device = "cpu"
) -> ABotRecon:
    """Build a model in eval mode, deterministically for a given seed.

    ``init="train"``: the training init (Pi3/DINOv2 style small weights);
    ``init="unit"``: variance-preserving random weights for parity checks of
    randomly initialised packages (``abot-edge export --random-init``).
    """
    if init not in INITS:
        raise ValueError(f"unknown {init=}; one of {INITS}")
    gen_state = torch.random.get_rng_state()
    if seed is not None:
        torch.manual_seed(seed)
    with torch.device(device):
        model = ABotRecon(cfg)
    if init == "unit":
        gen = torch.Generator().manual_seed(0 if seed is None else seed)
        _unit_init(model, gen)
    torch.random.set_rng_state(gen_state)
    return model.eval()
