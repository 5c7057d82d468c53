"""Transformer building blocks shared by the encoder, decoder and heads.

One attention implementation serves every module: frame attention, windowed
temporal attention (extra cached keys/values plus an additive mask) and the
encoder's plain self-attention differ only in the context they are given.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

# Additive logit for masked keys. Finite so that fp16 graphs stay finite;
# exp(-1e4) underflows to exactly 0 in fp16 and fp32 after max-subtraction.
MASK_NEG = -1.0e4


def rope_tables(grid_h: int, grid_w: int, n_special: int, head_dim: int, freq: float) -> torch.Tensor:
    """2-D RoPE tables (CroCo/Pi3 convention) for one frame's tokens.

    Returns ``[2, T, head_dim]`` float32: cos and sin, the first half of the
    head's channels at the token's row (y), the second half at its column (x).
    Special tokens sit at position (0, 0); patch (r, c) at (r + 1, c + 1).
    Built in float64 and rounded once so the tables are bit-reproducible.
    """
    half = head_dim // 2
    inv_freq = 1.0 / (freq ** (torch.arange(0, half, 2, dtype=torch.float64) / half))  # [half/2]
    ys, xs = torch.meshgrid(
        torch.arange(grid_h, dtype=torch.float64), torch.arange(grid_w, dtype=torch.float64), indexing="ij"
    )
    pos_y = torch.cat([torch.zeros(n_special, dtype=torch.float64), ys.reshape(-1) + 1])  # [T]
    pos_x = torch.cat([torch.zeros(n_special, dtype=torch.float64), xs.reshape(-1) + 1])  # [T]
    f = [pos[:, None] * inv_freq[None, :] for pos in (pos_y, pos_x)]  # 2 x [T, half/2]
    f = torch.cat([f[0], f[0], f[1], f[1]], dim=-1)  # [T, head_dim]
    return torch.stack([f.cos(), f.sin()]).to(torch.float32)


def rope_rotation(head_dim: int) -> torch.Tensor:
    """``[head_dim, head_dim]``: ``x @ R`` is rotate-half applied to each half
    of ``x`` (``(a, b) -> (-b, a)`` per half). A signed permutation, so the
    product is exact; one MatMul in the graph instead of the splits, negations
    and concatenations of rotate-half (38 Split and 41 Concat nodes in the
    default decoder step)."""
    q = head_dim // 4
    R = torch.zeros(head_dim, head_dim)
    for off in (0, 2 * q):
        i = torch.arange(q) + off
        R[i + q, i] = -1.0  # out[a] = -x[b]
        R[i, i + q] = 1.0  # out[b] = x[a]
    return R


def apply_rope(x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """x ``[..., T, dh]``; rope = (tables ``[2, T, dh]`` of :func:`rope_tables`,
    rotation ``[dh, dh]`` of :func:`rope_rotation`): the first half of dh
    rotates by the row, the second half by the column."""
    tables, rotation = rope
    cos, sin = tables.to(x.dtype)
    return x * cos + (x @ rotation.to(x.dtype)) * sin


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, out: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int, qk_norm: bool):
        super().__init__()
        self.heads = heads
        self.head_dim = dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()

    def project(self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor] | None):
        """x ``[N, T, C]`` -> q, k, v ``[N, heads, T, dh]`` (k after norm and RoPE)."""
        N, T, C = x.shape
        qkv = self.qkv(x).view(N, T, 3, self.heads, self.head_dim)  # [N, T, 3, h, dh]
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # 3 x [N, h, T, dh]
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        return q, k, v

    def attend(self, q, k, v, mask: torch.Tensor | None) -> torch.Tensor:
        """q ``[N, h, Tq, dh]``, k/v ``[N, h, Tk, dh]``, additive mask broadcastable
        to ``[N, h, Tq, Tk]`` -> ``[N, Tq, C]``."""
        N, h, Tq, dh = q.shape
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # [N, h, Tq, dh]
        return self.proj(o.transpose(1, 2).reshape(N, Tq, h * dh))  # [N, Tq, C]


class Block(nn.Module):
    """Pre-norm transformer block (DINOv2 / Pi3 BlockRope naming).

    ``context`` turns this block's own k/v into the keys/values it attends to
    (and the additive mask); None means plain self-attention. The block's own
    k/v are returned so that streaming callers can cache them.
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: float, qk_norm: bool, ls_init: float | None):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads, qk_norm)
        self.ls1 = LayerScale(dim, ls_init) if ls_init is not None else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, ls_init) if ls_init is not None else nn.Identity()

    def forward(self, x: torch.Tensor, rope: torch.Tensor | None = None, context=None):
        q, k, v = self.attn.project(self.norm1(x), rope)
        if context is None:
            kk, vv, mask = k, v, None
        else:
            kk, vv, mask = context(k, v)
        x = x + self.ls1(self.attn.attend(q, kk, vv, mask))
        x = x + self.ls2(self.mlp(self.norm2(x)))
        return x, (k, v)


class TransformerDecoder(nn.Module):
    """Pi3's per-frame head decoder: project, a few RoPE blocks, linear out."""

    def __init__(self, in_dim: int, dim: int, depth: int, heads: int, out_dim: int, mlp_ratio: float):
        super().__init__()
        self.projects = nn.Linear(in_dim, dim)
        self.blocks = nn.ModuleList([Block(dim, heads, mlp_ratio, qk_norm=False, ls_init=None) for _ in range(depth)])
        self.linear_out = nn.Linear(dim, out_dim)

    def forward(self, x: torch.Tensor, rope: torch.Tensor) -> torch.Tensor:
        x = self.projects(x)
        for blk in self.blocks:
            x, _ = blk(x, rope)
        return self.linear_out(x)


def init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, (nn.Conv1d, nn.Conv2d)):
        nn.init.kaiming_uniform_(module.weight, a=math.sqrt(5))
        if module.bias is not None:
            nn.init.zeros_(module.bias)
