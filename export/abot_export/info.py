"""Parameter and FLOP accounting (``abot-edge model-info``)."""

from __future__ import annotations

import torch
from torch.utils.flop_counter import FlopCounterMode

from .config import ModelConfig
from .graphs import WRAPPERS, example_inputs, graph_specs
from .model import ABotRecon


def param_counts(model: ABotRecon) -> dict[str, int]:
    counts = {name: sum(p.numel() for p in mod.parameters()) for name, mod in model.named_children()}
    counts["register_token"] = model.register_token.numel()
    counts["camera_token"] = model.camera_token.numel()
    counts = {k: v for k, v in counts.items() if v}
    counts["total"] = sum(p.numel() for p in model.parameters())
    counts["total_without_refiner"] = counts["total"] - counts.get("refiner", 0)
    return counts


def graph_flops(model: ABotRecon) -> dict[str, int]:
    """FLOPs (2 x multiply-adds) of one call of each exported graph, with a
    full cache for decoder_step; counted on the meta device when the model is
    there, so ``large`` costs no memory."""
    device = next(model.parameters()).device
    out = {}
    for name in graph_specs(model.cfg):
        wrapper = WRAPPERS[name](model) if name != "encoder" or device.type != "meta" else None
        if wrapper is None:  # the encoder wrapper resamples pos-embed eagerly; meta can't
            wrapper = _MetaEncoder(model)
        inputs = example_inputs(model.cfg, name, device="cpu")
        inputs = tuple(t.to(device) for t in inputs)
        if name == "decoder_step":
            inputs = (inputs[0], inputs[1], torch.ones_like(inputs[2]), inputs[3])
        with FlopCounterMode(display=False) as fc, torch.no_grad():
            wrapper(*inputs)
        out[name] = int(fc.get_total_flops())
    out["per_frame"] = sum(out.values())
    out["per_frame_pose_only"] = out["per_frame"] - out["dense_head"]
    return out


class _MetaEncoder(torch.nn.Module):
    def __init__(self, model: ABotRecon):
        super().__init__()
        self.model = model

    def forward(self, image, image_prev=None):
        return self.model.encode(image, images_prev=image_prev)


def model_info(cfg: ModelConfig) -> dict:
    with torch.device("meta"):
        model = ABotRecon(cfg)
    return {
        "config": cfg.name,
        "resolution": [cfg.img_h, cfg.img_w],
        "window": cfg.window,
        "tokens_per_frame": cfg.tokens_per_frame,
        "patches_per_frame": cfg.n_patches,
        "temporal_layers": cfg.n_temporal_layers,
        "kv_bytes_per_frame_fp32": 4 * cfg.n_temporal_layers * 2 * cfg.tokens_per_frame * cfg.dec_dim,
        "params": param_counts(model),
        "flops": graph_flops(model),
    }
