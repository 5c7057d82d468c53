"""Checkpoints: our own (safetensors + config, no pickle) and Pi3's.

Our format: one ``.safetensors`` file whose metadata holds
``{"format": "abot-recon", "format_version": "1", "config": <ModelConfig JSON>}``
plus a human-readable ``<name>.json`` with the same config beside it.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from abot_edge.package import sha256_file as file_sha256

from .config import ModelConfig
from .model import ABotRecon, build_model

log = logging.getLogger(__name__)

FORMAT = "abot-recon"
FORMAT_VERSION = "1"


class CheckpointError(ValueError):
    pass


def save_checkpoint(model: ABotRecon, path: str | Path, extra: dict | None = None) -> Path:
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": model.cfg.to_json()}
    if extra:
        meta["extra"] = json.dumps(extra, sort_keys=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    tmp = path.with_suffix(path.suffix + ".tmp")
    save_file(state, str(tmp), metadata=meta)
    tmp.replace(path)  # atomic: a crash never leaves a half-written checkpoint
    path.with_suffix(".json").write_text(json.dumps(model.cfg.to_dict(), indent=2, sort_keys=True) + "\n")
    return path


def read_metadata(path: str | Path) -> dict:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata() or {})


def load_checkpoint(path: str | Path, device: str = "cpu") -> tuple[ABotRecon, dict]:
    """Load one of our checkpoints; the config comes from the file itself."""
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{str(path)!r}: no such checkpoint file")
    if path.suffix != ".safetensors":
        raise CheckpointError(f"{str(path)!r}: expected a .safetensors checkpoint (pickle is not loaded)")
    meta = read_metadata(path)
    if meta.get("format") != FORMAT:
        raise CheckpointError(
            f"{str(path)!r}: format={meta.get('format')!r}, expected {FORMAT!r}; "
            "for a Pi3 checkpoint use --init-pi3 / load_pi3()"
        )
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{str(path)!r}: format_version={meta.get('format_version')!r}, expected {FORMAT_VERSION}"
        )
    cfg = ModelConfig.from_dict(json.loads(meta["config"]))
    model = build_model(cfg, device=device)
    state = load_file(str(path), device=device)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{str(path)!r}: {missing=} {unexpected=} for config {cfg.name!r}")
    extra = json.loads(meta["extra"]) if "extra" in meta else {}
    return model.eval(), extra


# ----------------------------------------------------------------- Pi3
def pi3_key_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """The state-dict names and shapes a Pi3 model of ``cfg``'s sizes has.

    Written from Pi3's architecture (DINOv2-reg encoder, 36 BlockRope decoder
    blocks with QK-norm and layer-scale, three TransformerDecoder heads, the
    camera head), independently of our modules, so that tests can check our
    naming against it; at ``large`` it equals the real checkpoint's list.
    """
    C, D, Hd, Dz, p = cfg.enc_dim, cfg.dec_dim, cfg.head_dim, cfg.camera_dim, cfg.patch
    mlp = lambda d: int(d * cfg.mlp_ratio)  # noqa: E731
    s: dict[str, tuple[int, ...]] = {
        "register_token": (1, 1, cfg.n_register, D),
        "image_mean": (1, 3, 1, 1),
        "image_std": (1, 3, 1, 1),
        "encoder.cls_token": (1, 1, C),
        "encoder.pos_embed": (1, 1 + cfg.enc_pos_grid**2, C),
        "encoder.register_tokens": (1, cfg.enc_registers, C),
        "encoder.patch_embed.proj.weight": (C, 3, p, p),
        "encoder.patch_embed.proj.bias": (C,),
    }

    def block(prefix: str, d: int, qk_norm: bool, ls: bool, heads: int) -> None:
        s[f"{prefix}.norm1.weight"] = s[f"{prefix}.norm1.bias"] = (d,)
        s[f"{prefix}.attn.qkv.weight"], s[f"{prefix}.attn.qkv.bias"] = (3 * d, d), (3 * d,)
        s[f"{prefix}.attn.proj.weight"], s[f"{prefix}.attn.proj.bias"] = (d, d), (d,)
        if qk_norm:
            for n in ("q_norm", "k_norm"):
                s[f"{prefix}.attn.{n}.weight"] = s[f"{prefix}.attn.{n}.bias"] = (d // heads,)
        if ls:
            s[f"{prefix}.ls1.gamma"] = (d,)
        s[f"{prefix}.norm2.weight"] = s[f"{prefix}.norm2.bias"] = (d,)
        s[f"{prefix}.mlp.fc1.weight"], s[f"{prefix}.mlp.fc1.bias"] = (mlp(d), d), (mlp(d),)
        s[f"{prefix}.mlp.fc2.weight"], s[f"{prefix}.mlp.fc2.bias"] = (d, mlp(d)), (d,)
        if ls:
            s[f"{prefix}.ls2.gamma"] = (d,)

    for i in range(cfg.enc_depth):
        block(f"encoder.blocks.{i}", C, qk_norm=False, ls=True, heads=cfg.enc_heads)
    s["encoder.norm.weight"] = s["encoder.norm.bias"] = (C,)
    for i in range(cfg.dec_depth):
        block(f"decoder.{i}", D, qk_norm=True, ls=True, heads=cfg.dec_heads)
    for name, out in (("point_decoder", Hd), ("conf_decoder", Hd), ("camera_decoder", Dz)):
        s[f"{name}.projects.weight"], s[f"{name}.projects.bias"] = (Hd, 2 * D), (Hd,)
        for i in range(cfg.head_depth):
            block(f"{name}.blocks.{i}", Hd, qk_norm=False, ls=False, heads=cfg.head_heads)
        s[f"{name}.linear_out.weight"], s[f"{name}.linear_out.bias"] = (out, Hd), (out,)
        if name == "point_decoder":
            s["point_head.proj.weight"], s["point_head.proj.bias"] = (3 * p * p, Hd), (3 * p * p,)
        if name == "conf_decoder":
            s["conf_head.proj.weight"], s["conf_head.proj.bias"] = (p * p, Hd), (p * p,)
    for i in range(2):
        for j in (1, 2, 3):
            s[f"camera_head.res_conv.{i}.res_conv{j}.weight"] = (Dz, Dz)
            s[f"camera_head.res_conv.{i}.res_conv{j}.bias"] = (Dz,)
    for i in (0, 2):
        s[f"camera_head.more_mlps.{i}.weight"], s[f"camera_head.more_mlps.{i}.bias"] = (Dz, Dz), (Dz,)
    s["camera_head.fc_t.weight"], s["camera_head.fc_t.bias"] = (3, Dz), (3,)
    s["camera_head.fc_rot.weight"], s["camera_head.fc_rot.bias"] = (9, Dz), (9,)
    return s


@dataclass
class LoadReport:
    source: str
    sha256: str
    loaded: list[str] = field(default_factory=list)
    fresh: list[str] = field(default_factory=list)  # ours, not in the checkpoint
    shape_mismatch: list[dict] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)  # in the checkpoint, not ours

    def summary(self) -> dict:
        d = asdict(self)
        fresh_modules = sorted({k.split(".")[0] for k in self.fresh})
        d.update(
            n_loaded=len(self.loaded),
            n_fresh=len(self.fresh),
            fresh_modules=fresh_modules,
            n_shape_mismatch=len(self.shape_mismatch),
            n_unexpected=len(self.unexpected),
        )
        return d


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A safetensors file, or a plain tensor-only ``.pth`` through torch's
    restricted ``weights_only`` unpickler (no code from the file runs)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{str(path)!r}: no such checkpoint file")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    if path.suffix in (".pth", ".pt", ".bin"):
        state = torch.load(str(path), map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
            state = state["model"]
        return state
    raise CheckpointError(f"{str(path)!r}: unknown checkpoint type {path.suffix!r} (.safetensors or .pth)")


def load_pi3(model: ABotRecon, path: str | Path) -> LoadReport:
    """Copy every tensor of a Pi3 checkpoint whose name and shape exist in
    ``model``; report what loaded, what stays freshly initialised and any key
    that did not fit."""
    state = read_state_dict(path)
    report = LoadReport(source=str(path), sha256=file_sha256(path))
    own = model.state_dict()
    with torch.no_grad():
        for k, v in state.items():
            if k not in own:
                report.unexpected.append(k)
            elif tuple(own[k].shape) != tuple(v.shape):
                report.shape_mismatch.append({"key": k, "checkpoint": list(v.shape), "model": list(own[k].shape)})
            else:
                own[k].copy_(v.to(own[k].dtype))
                report.loaded.append(k)
    report.fresh = [k for k in own if k not in state]
    log.info(
        "pi3 %s: loaded %d, fresh %d, mismatched %d, unexpected %d",
        path,
        len(report.loaded),
        len(report.fresh),
        len(report.shape_mismatch),
        len(report.unexpected),
    )
    return report


def blend_checkpoints(start: str | Path, tuned: str | Path, alpha: float, out: str | Path) -> Path:
    """Weight-space interpolation ``(1 - alpha) * start + alpha * tuned`` of two
    checkpoints of one config (WiSE-FT, Wortsman et al. 2022: a fine-tune
    blended with its starting point keeps more of what the start knew while
    keeping much of the fine-tune's gain). Integer buffers come from ``tuned``.
    The result is an ordinary checkpoint whose ``extra`` names both parents."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"{alpha=} must be in [0, 1]")
    a, ea = load_checkpoint(start)
    b, eb = load_checkpoint(tuned)
    if a.cfg != b.cfg:
        raise ValueError(f"configs differ: {a.cfg.name} and {b.cfg.name}; blend checkpoints of one model")
    sa, sb = a.state_dict(), b.state_dict()
    mixed = {k: ((1 - alpha) * sa[k] + alpha * v) if v.is_floating_point() else v for k, v in sb.items()}
    b.load_state_dict(mixed)
    extra = {
        "blend": {"start": file_sha256(start), "tuned": file_sha256(tuned), "alpha": alpha},
        "stage": eb.get("stage", ea.get("stage")),
    }
    return save_checkpoint(b, out, extra)
