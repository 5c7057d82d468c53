"""Export wrappers: one input rank, a fixed named output tuple per graph.

The graph contract (names, shapes, dtypes) lives in ``graph_specs`` and is
written into every package's manifest; the SDK reads it from there.

decoder_step's cache holds K slots ("slot-major", each slot one contiguous
slab): K-1 valid frames plus the spare slot that receives this frame's KV.
The spare is masked invalid, so binding ``kv_new`` straight onto it is safe.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig
from .model import ABotRecon

GRAPHS = ("encoder", "decoder_step", "dense_head", "refiner")


def graph_specs(cfg: ModelConfig) -> dict[str, dict[str, dict[str, list]]]:
    """``{graph: {"inputs": {name: shape}, "outputs": {name: shape}}}`` (all float32 I/O)."""
    K, Lg, h, T, dh = cfg.window, cfg.n_temporal_layers, cfg.dec_heads, cfg.tokens_per_frame, cfg.dec_head_dim
    H, W, P, C, G = cfg.img_h, cfg.img_w, cfg.n_patches, cfg.enc_dim, cfg.dense_dim
    Dz, Dr = cfg.camera_dim, cfg.refiner_dim
    specs = {
        "encoder": {
            "inputs": {"image": [1, 3, H, W], **({"image_prev": [1, 3, H, W]} if cfg.stem_prev else {})},
            "outputs": {"patch_tokens": [1, P, C]},
        },
        "decoder_step": {
            "inputs": {
                "patch_tokens": [1, P, C],
                "kv_cache": [K, Lg, 2, h, T, dh],
                "kv_valid": [K],
                "z_prev": [1, Dz],
            },
            "outputs": {
                "kv_new": [Lg, 2, h, T, dh],
                "hidden": [1, T, G],
                "z": [1, Dz],
                "q": [1, 4 * Dz],
                "rot9": [1, 9],
                "trans": [1, 3],
            },
        },
        "dense_head": {"inputs": {"hidden": [1, T, G]}, "outputs": {"points": [1, H, W, 3], "conf": [1, H, W]}},
    }
    if cfg.use_refiner:
        specs["refiner"] = {
            "inputs": {
                "q": [1, 4 * Dz],
                "hidden_prev": [1, T, G],
                "hidden": [1, T, G],
                "f_hist": [K - 1, Dr],
                "f_valid": [K - 1],
                "trans": [1, 3],
            },
            # fixed for every refiner: one without a length head gives ds = 0
            "outputs": {"dw": [1, 3], "f": [1, Dr], "ds": [1, 1]},
        }
    return specs


class EncoderGraph(nn.Module):
    def __init__(self, model: ABotRecon):
        super().__init__()
        self.model = model
        # Resampled once in torch: the graph carries the exact same table.
        self.register_buffer("pos_embed", model.encoder.interpolated_pos_embed().detach().clone())

    def forward(self, image: torch.Tensor, image_prev: torch.Tensor | None = None) -> torch.Tensor:
        return self.model.encode(image, self.pos_embed, images_prev=image_prev)


class DecoderStepGraph(nn.Module):
    def __init__(self, model: ABotRecon):
        super().__init__()
        self.model = model

    def forward(self, patch_tokens, kv_cache, kv_valid, z_prev):
        m = self.model
        x = m.frame_tokens(patch_tokens)  # [1, T, D]
        valid = (kv_valid > 0.5)[None]  # [1, K]
        cache = [(kv_cache[:, li, 0][None], kv_cache[:, li, 1][None]) for li in range(m.cfg.n_temporal_layers)]
        hidden, kv = m.decode_step(x, cache, valid)
        kv_new = torch.stack([torch.stack([k[0], v[0]]) for k, v in kv])  # [Lg, 2, h, T, dh]
        z = m.descriptor(hidden)
        q, rot9, trans = m.relative_pose(z_prev, z)
        return kv_new, hidden, z, q, rot9, trans


class DenseHeadGraph(nn.Module):
    def __init__(self, model: ABotRecon):
        super().__init__()
        self.model = model

    def forward(self, hidden):
        return self.model.dense_head(hidden)


class RefinerGraph(nn.Module):
    def __init__(self, model: ABotRecon):
        super().__init__()
        self.model = model

    def forward(self, q, hidden_prev, hidden, f_hist, f_valid, trans):
        m, s = self.model, self.model.cfg.n_special
        f = m.refiner.pair_feature(q, hidden_prev[:, s:], hidden[:, s:], trans)  # [1, Dr]
        window = torch.cat([f_hist[None], f[:, None]], dim=1)  # [1, K, Dr]
        valid = torch.cat([f_valid > 0.5, torch.ones_like(f_valid[:1], dtype=torch.bool)])[None]  # [1, K]
        dw, ds = m.refiner.temporal(window, valid)
        if ds is None:  # the graph keeps its input and output either way (0 x trans keeps trans in the graph)
            ds = trans[:, :1] * 0.0  # [1, 1]
        return dw, f, ds


WRAPPERS = {
    "encoder": EncoderGraph,
    "decoder_step": DecoderStepGraph,
    "dense_head": DenseHeadGraph,
    "refiner": RefinerGraph,
}


def example_inputs(cfg: ModelConfig, graph: str, device="cpu", dtype=torch.float32, seed: int = 0):
    """Random inputs of the right shapes (the caches half valid)."""
    gen = torch.Generator().manual_seed(seed)
    out = []
    for name, shape in graph_specs(cfg)[graph]["inputs"].items():
        if name in ("kv_valid", "f_valid"):
            t = (torch.arange(shape[0]) % 2 == 0).float()
        elif name in ("image", "image_prev"):
            t = torch.rand(shape, generator=gen)
        else:
            t = torch.randn(shape, generator=gen)
        out.append(t.to(device=device, dtype=dtype))
    return tuple(out)
