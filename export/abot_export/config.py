"""Model configuration: one frozen dataclass, presets in one dict.

Parameter counts beside each preset are measured by ``abot-edge model-info``
(and asserted for ``large`` in tests/export/test_model.py).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

UNITS = ("relative", "metric")


@dataclass(frozen=True)
class ModelConfig:
    """Every module of ABot-Recon takes this config.

    Token layout of one frame in the decoder: ``[register(n_register),
    camera(n_camera), patches(P)]``; ``T = n_register + n_camera + P``.
    """

    name: str = "tiny"
    img_h: int = 112
    img_w: int = 196
    patch: int = 14
    # early fusion: the patch embedding also sees the previous frame (6 input
    # channels); the encoder graph then takes ``image_prev``. Small presets only.
    stem_prev: bool = False
    # with stem_prev: a second, coarse view of the fused pair (2x average-pooled,
    # a 2-patch-wide kernel at the same token grid, summed into the patch
    # embedding) that sees displacements up to a patch, where the fine stem
    # sees about half of one (fast motion at 15 fps)
    stem_coarse: bool = False
    # with stem_prev: radius r of an explicit local correlation of the pair
    # (fixed random half-resolution features, (2r+1)^2 displacements + their
    # soft-argmax, pooled onto the patch grid; 0 = none). See model.CorrStem.
    stem_corr: int = 0
    # encoder (DINOv2-style ViT with registers)
    enc_dim: int = 64
    enc_depth: int = 2
    enc_heads: int = 2
    enc_registers: int = 4
    enc_pos_grid: int = 37  # pretrained pos-embed grid (DINOv2: 518 / 14)
    # decoder (alternating frame / windowed causal temporal attention)
    dec_dim: int = 64
    dec_depth: int = 4
    dec_heads: int = 2
    n_register: int = 5
    n_camera: int = 4
    window: int = 12  # K: the current frame plus K-1 cached frames
    rope_freq: float = 100.0
    mlp_ratio: float = 4.0
    # point / conf / camera decoders (Pi3 TransformerDecoder)
    head_dim: int = 64
    head_depth: int = 1
    head_heads: int = 2
    camera_dim: int = 32  # camera decoder output width = pose descriptor width Dz
    pose_hidden: int = 128
    # rotation refiner
    refiner_dim: int = 32
    refiner_heads: int = 2
    refiner_kernel: int = 3
    refiner_dilations: tuple[int, ...] = (1, 2, 4)
    use_refiner: bool = True
    # ours: the refiner's window also corrects each step's length (a log
    # residual ds; the refiner graph takes the initial translation, gives ds)
    refiner_scale: bool = False
    # what a unit of the outputs (points, translations) is: "relative" = the
    # training clip's mean depth (Pi3/DUSt3R), so it drifts with the scene
    # along a stream; "metric" = metres of the training data (the paper's
    # unit-normalised datasets), so steps compose at one scale
    units: str = "relative"

    def __post_init__(self) -> None:
        if self.stem_coarse and not (self.stem_prev and self.patch % 2 == 0):
            raise ValueError("stem_coarse needs stem_prev=True and an even patch size")
        if self.stem_corr and not (self.stem_prev and self.patch % 2 == 0 and self.stem_corr > 0):
            raise ValueError("stem_corr (a radius > 0) needs stem_prev=True and an even patch size")
        if self.refiner_scale and not self.use_refiner:
            raise ValueError("refiner_scale is part of the refiner: it needs use_refiner=True")
        if self.units not in UNITS:
            raise ValueError(f"unknown units={self.units!r}; one of {UNITS}")
        if self.img_h % self.patch or self.img_w % self.patch:
            raise ValueError(f"{self.img_h=} and {self.img_w=} must be multiples of {self.patch=}")
        for dim, heads, what in (
            (self.enc_dim, self.enc_heads, "enc"),
            (self.dec_dim, self.dec_heads, "dec"),
            (self.head_dim, self.head_heads, "head"),
            (self.refiner_dim, self.refiner_heads, "refiner"),
        ):
            if dim % heads:
                raise ValueError(f"{what}_dim={dim} is not divisible by {what}_heads={heads}")
        if self.dec_depth % 2:
            raise ValueError(f"{self.dec_depth=} must be even (frame / temporal pairs)")
        if self.window < 2:
            raise ValueError(f"{self.window=} must be >= 2")
        if (self.dec_dim // self.dec_heads) % 4:
            raise ValueError("decoder head dim must be a multiple of 4 for 2-D RoPE")

    # derived sizes -------------------------------------------------------
    @property
    def grid_h(self) -> int:
        return self.img_h // self.patch

    @property
    def grid_w(self) -> int:
        return self.img_w // self.patch

    @property
    def n_patches(self) -> int:
        return self.grid_h * self.grid_w

    @property
    def n_special(self) -> int:
        return self.n_register + self.n_camera

    @property
    def tokens_per_frame(self) -> int:
        return self.n_special + self.n_patches

    @property
    def n_temporal_layers(self) -> int:
        return self.dec_depth // 2

    @property
    def dec_head_dim(self) -> int:
        return self.dec_dim // self.dec_heads

    @property
    def dense_dim(self) -> int:
        """Width of the dense tokens G (concat of the last two decoder blocks)."""
        return 2 * self.dec_dim

    @property
    def desc_dim(self) -> int:
        return self.camera_dim

    @property
    def pair_dim(self) -> int:
        """Width of the pairwise descriptor q = R(z_prev, z) = [x, y, y-x, x*y]."""
        return 4 * self.camera_dim

    @property
    def receptive_field(self) -> int:
        """Frames back (exclusive of the current one) that can influence frame i.

        Each temporal layer reaches K-1 frames further through the cached KV of
        frames that themselves attended K-1 frames back; the refiner's window
        of K pairwise features reaches K more (pair i-K+1 needs frame i-K).
        """
        return (self.window - 1) * self.n_temporal_layers + (self.window if self.use_refiner else 1)

    def with_(self, **changes) -> ModelConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["refiner_dilations"] = list(self.refiner_dilations)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}; known: {sorted(known)}")
        d = dict(d)
        if "refiner_dilations" in d:
            d["refiner_dilations"] = tuple(d["refiner_dilations"])
        return cls(**d)


# The product's presets (parameter counts: PARAM_COUNTS below, checked by the tests).
PRODUCT_PRESETS: dict[str, ModelConfig] = {
    # 112x196, 121 tokens/frame: tests and CPU smoke runs
    "tiny": ModelConfig(),
    # 126x224, 153 tokens/frame
    "small": ModelConfig(
        name="small",
        img_h=126,
        img_w=224,
        enc_dim=192,
        enc_depth=6,
        enc_heads=3,
        dec_dim=192,
        dec_depth=8,
        dec_heads=3,
        head_dim=192,
        head_depth=2,
        head_heads=3,
        camera_dim=128,
        pose_hidden=384,
        refiner_dim=64,
        refiner_heads=2,
    ),
    # a DINOv2 ViT-B/14-like encoder, 504x280
    "base": ModelConfig(
        name="base",
        img_h=280,
        img_w=504,
        enc_dim=768,
        enc_depth=12,
        enc_heads=12,
        dec_dim=768,
        dec_depth=24,
        dec_heads=12,
        head_dim=768,
        head_depth=3,
        head_heads=12,
        camera_dim=384,
        pose_hidden=2048,
        refiner_dim=192,
        refiner_heads=4,
    ),
    # the edge size, 126x224, early fusion stem (the previous frame in the encoder's stem)
    "edge": ModelConfig(
        name="edge",
        img_h=126,
        img_w=224,
        stem_prev=True,
        enc_dim=128,
        enc_depth=4,
        enc_heads=4,
        dec_dim=128,
        dec_depth=4,
        dec_heads=4,
        head_dim=128,
        head_depth=1,
        head_heads=4,
        camera_dim=64,
        pose_hidden=256,
        refiner_dim=64,
        refiner_heads=2,
    ),
    # the paper: ViT-L/14 with 4 registers, 36-block 1024-d decoder, 16 heads, Pi3 heads
    # (998.0M without the refiner, paper 996M; the refiner 4.75M, paper 4.75M)
    "large": ModelConfig(
        name="large",
        img_h=280,
        img_w=504,
        enc_dim=1024,
        enc_depth=24,
        enc_heads=16,
        dec_dim=1024,
        dec_depth=36,
        dec_heads=16,
        n_register=5,
        n_camera=4,
        window=12,
        head_dim=1024,
        head_depth=5,
        head_heads=16,
        camera_dim=512,
        pose_hidden=5120,
        refiner_dim=232,
        refiner_heads=4,
    ),
}

# the shipped model's (models/default): edge + a refiner that also corrects each step's length
PRODUCT_PRESETS["edge-scale"] = PRODUCT_PRESETS["edge"].with_(name="edge-scale", refiner_scale=True)
SHIPPED = "edge-scale"

# Experiment variants: loadable (their checkpoints name them), not offered as products.
EXPERIMENT_PRESETS: dict[str, ModelConfig] = {
    # edge + the coarse fused stem: a wider motion reach for the same tokens
    "edge-coarse": PRODUCT_PRESETS["edge"].with_(name="edge-coarse", stem_coarse=True),
}
# + an explicit correlation of the pair: tokens that say how far the image moved
EXPERIMENT_PRESETS["edge-corr"] = EXPERIMENT_PRESETS["edge-coarse"].with_(name="edge-corr", stem_corr=4)

PRESETS: dict[str, ModelConfig] = {**PRODUCT_PRESETS, **EXPERIMENT_PRESETS}

# Measured parameter counts (total, and without the refiner); tests rebuild each
# preset on the meta device and assert these.
PARAM_COUNTS: dict[str, tuple[int, int]] = {
    "tiny": (767_135, 709_660),
    "small": (10_576_415, 10_283_548),
    "base": (338_516_511, 335_471_388),
    "edge": (3_160_351, 2_934_812),
    "edge-coarse": (3_311_007, 3_085_468),
    "edge-corr": (3_321_759, 3_096_220),
    "edge-scale": (3_169_056, 2_934_812),
    "large": (1_002_787_775, 998_033_180),
}


def get_config(name: str) -> ModelConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown config {name=}; presets: {sorted(PRESETS)}") from None
