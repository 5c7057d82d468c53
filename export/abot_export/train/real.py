"""Real imagery in training: clips from recorded posed sequences (the dataset
layouts of ``abot_devices.datasets``), fitted to the model's input exactly as
the SDK fits a camera frame; sim-to-real photometric augmentation; and a
mixed stream that draws real and simulated clips with a fixed share.

The sensor depth supervises the point map where it is valid (0 = a hole, a
saturated reading or the clipped far field); the pose loss uses the true
poses. Clip strides scale with the recording's frame rate so that a 30 Hz
handheld recording and a 10 Hz one give steps of similar duration.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import torch

from .data import apply_hold, collate, sample_clip

log = logging.getLogger(__name__)


class Augment:
    """Photometric sim-to-real augmentation of a clip (one draw per clip, so
    the frames of a clip stay consistent as a real camera's are): exposure,
    gamma, white balance, sensor noise, blur, JPEG, vignetting, grey."""

    def __init__(self, p: float = 0.8):
        self.p = p

    def __call__(self, frames: list[np.ndarray], rng: np.random.Generator) -> list[np.ndarray]:
        if rng.random() >= self.p:
            return frames
        H, W = frames[0].shape[:2]
        gain = float(np.exp(rng.uniform(-0.5, 0.4)))
        gamma = float(np.exp(rng.uniform(-0.3, 0.3)))
        wb = np.exp(rng.uniform(-0.12, 0.12, 3)).astype(np.float32)
        noise = float(rng.uniform(0, 0.03)) if rng.random() < 0.6 else 0.0
        blur = float(rng.uniform(0.3, 1.2)) if rng.random() < 0.3 else 0.0
        jpeg = int(rng.integers(30, 90)) if rng.random() < 0.4 else 0
        grey = rng.random() < 0.1
        vig = None
        if rng.random() < 0.4:
            yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
            r2 = ((xx - W / 2) / (W / 2)) ** 2 + ((yy - H / 2) / (H / 2)) ** 2
            vig = (1 - float(rng.uniform(0.1, 0.4)) * r2 / 2)[..., None]
        out = []
        for f in frames:
            x = f.astype(np.float32) / 255.0
            x = np.clip(x * gain * wb, 0, 1) ** gamma
            if vig is not None:
                x = x * vig
            if blur:
                x = cv2.GaussianBlur(x, (0, 0), blur)
            if noise:
                x = x + rng.normal(0, noise, x.shape).astype(np.float32)
            if grey:
                x = np.repeat(x.mean(-1, keepdims=True), 3, -1)
            u8 = (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)
            if jpeg:
                ok, buf = cv2.imencode(".jpg", u8, [cv2.IMWRITE_JPEG_QUALITY, jpeg])
                u8 = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if ok else u8
            out.append(u8)
        return out


class RealClips:
    """Endless clips from recorded posed sequences (``DIR[@A:B[:S]]`` specs in a
    dataset layout), each frame, depth and intrinsics fitted to ``height x
    width`` with the SDK's ``fit`` (``abot_edge.preprocess``)."""

    def __init__(
        self,
        specs: list[str],
        width: int,
        height: int,
        clip_len: int,
        interval: tuple[int, int] = (1, 2),
        base_fps: float = 15.0,
        fit: str = "cover",
        rng_seed: int = 0,
        hold: float = 0.0,
        augment: Augment | None = None,
        own_interval: bool = False,
    ):
        from abot_devices.datasets import open_layout

        if not specs:
            raise ValueError("RealClips needs at least one recording")
        self.W, self.H, self.clip_len, self.fit = width, height, clip_len, fit
        self.seqs = [open_layout(s) for s in specs]
        for s, seq in zip(specs, self.seqs, strict=True):
            if seq.poses is None:
                raise ValueError(f"{s!r}: the {seq.layout} recording has no ground-truth poses to train on")
        # a 30 Hz recording steps twice per simulated 15 Hz frame interval; ``own_interval``:
        # strides in each recording's own frames (e.g. 1,4: a 30 Hz camera's own steps too)
        self.mult = [1 if own_interval else max(1, int(round(seq.fps / base_fps))) for seq in self.seqs]
        self.interval, self.hold, self.augment = interval, hold, augment
        self.rng = np.random.default_rng(rng_seed)
        self._cache: list[dict[int, dict]] = [{} for _ in self.seqs]
        self.specs = list(specs)

    def _frame(self, s: int, i: int) -> dict:
        from abot_edge.preprocess import fit_depth, fit_intrinsics, fit_to

        c = self._cache[s]
        if i not in c:
            f = self.seqs[s].frame(i)
            h, w = f["image"].shape[:2]
            img = fit_to(f["image"].astype(np.float32) / 255.0, self.H, self.W, self.fit)
            c[i] = {
                "image": (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8),
                "depth": fit_depth(f["depth"], self.H, self.W, self.fit),
                "K": fit_intrinsics(f["K"], h, w, self.H, self.W, self.fit),
                "T_world_cam": f["T_world_cam"],
            }
        return c[i]

    def state(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state(self, st: dict) -> None:
        self.rng.bit_generator.state = st["rng"]

    def next_clip(self) -> dict[str, torch.Tensor]:
        for _ in range(100):
            s = int(self.rng.integers(len(self.seqs)))
            seq, m = self.seqs[s], self.mult[s]
            a, b = self.interval
            mode = str(self.rng.choice(["adaptive", "foldback"]))
            try:
                idx = sample_clip(len(seq), self.clip_len, mode, (a * m, b * m), self.rng)
            except ValueError:
                continue
            idx = apply_hold(idx, self.rng, self.hold)
            if all(np.isfinite(seq.poses[i]).all() for i in idx):  # 7-Scenes marks lost tracking
                frames = [self._frame(s, i) for i in idx]
                if self.augment is not None:
                    imgs = self.augment([f["image"] for f in frames], self.rng)
                    frames = [{**f, "image": im} for f, im in zip(frames, imgs, strict=True)]
                return collate(frames)
        raise ValueError(f"no clip of {self.clip_len} posed frames found in {self.specs}")


class RollAugment:
    """The camera turned about its optical axis, frame by frame (a roll that
    the simulated walks and drives hardly have and real handheld, quadruped
    and drone footage has): with probability ``p`` per clip, frame i's image
    and depth rotate about the principal point by theta_i, a random walk of
    ``step_deg`` (standard deviation) per frame about the clip's mean, its
    pose by the same roll (``T_world_cam R_z(theta_i)^T``), and the whole clip
    is zoomed by one factor so that no frame shows a border (the focal in
    ``K`` with it). Exact for the pinhole: a rotation about the optical axis
    moves no point in depth."""

    def __init__(self, p: float = 0.5, step_deg: float = 1.0):
        if not (0 <= p <= 1 and step_deg > 0):
            raise ValueError(f"roll augmentation: p={p} must be in [0, 1], step_deg={step_deg} > 0")
        self.p, self.step = p, float(np.radians(step_deg))

    def __call__(self, clip: dict[str, torch.Tensor], rng: np.random.Generator) -> dict[str, torch.Tensor]:
        if rng.random() >= self.p:
            return clip
        imgs, depth, K, T = clip["images"][0], clip["depth"][0], clip["K"][0], clip["T_world_cam"][0]
        S, _, H, W = imgs.shape
        theta = np.cumsum(rng.normal(0.0, self.step, S))
        theta -= theta.mean()
        c, s_ = np.cos(theta), np.sin(theta)
        # the zoom that keeps every output corner inside its source frame
        corners = np.array([[W / 2, H / 2], [W / 2, -H / 2]])
        zoom = 1.0
        for ci, si in zip(c, s_, strict=True):
            back = corners @ np.array([[ci, si], [-si, ci]])  # A^T d for each corner offset d
            zoom = max(zoom, float(np.max(np.abs(back[:, 0]) / (W / 2))), float(np.max(np.abs(back[:, 1]) / (H / 2))))
        out_img, out_d, out_K, out_T = [], [], K.clone(), T.clone()
        for i in range(S):
            A = zoom * np.array([[c[i], -s_[i]], [s_[i], c[i]]])
            pp = K[i, :2, 2].double().numpy() - 0.5  # K's pixel centres are at +0.5; OpenCV's at 0
            M = np.hstack([A, (pp - A @ pp)[:, None]])
            im = imgs[i].permute(1, 2, 0).numpy()
            out_img.append(cv2.warpAffine(im, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101))
            out_d.append(cv2.warpAffine(depth[i].numpy(), M, (W, H), flags=cv2.INTER_NEAREST, borderValue=0.0))
            out_K[i, 0, 0] *= zoom
            out_K[i, 1, 1] *= zoom
            R = torch.eye(4, dtype=T.dtype)
            R[0, 0], R[0, 1], R[1, 0], R[1, 1] = c[i], -s_[i], s_[i], c[i]
            out_T[i] = T[i] @ R.T
        return {
            **clip,
            "images": torch.from_numpy(np.stack(out_img)).permute(0, 3, 1, 2)[None].contiguous(),
            "depth": torch.from_numpy(np.stack(out_d))[None].float(),
            "K": out_K[None],
            "T_world_cam": out_T[None],
        }


class Mixed:
    """Clips drawn from ``real`` with probability ``share``, else from ``sim``
    (whose clips get ``augment``); ``roll`` turns clips of both about the
    optical axis (``RollAugment``); resumes the same stream exactly."""

    def __init__(
        self,
        sim,
        real: RealClips | None,
        share: float,
        rng_seed: int = 0,
        augment: Augment | None = None,
        roll: RollAugment | None = None,
    ):
        if real is not None and not 0 <= share <= 1:
            raise ValueError(f"{share=} must be in [0, 1]")
        self.sim, self.real, self.share, self.augment = sim, real, share if real is not None else 0.0, augment
        self.roll = roll
        self.rng = np.random.default_rng(rng_seed + 104729)
        self.roll_rng = np.random.default_rng(rng_seed + 7919)
        self.counts = {"real": 0, "sim": 0}

    def next_clip(self) -> dict[str, torch.Tensor]:
        clip = self._next_clip()
        return clip if self.roll is None else self.roll(clip, self.roll_rng)

    def _next_clip(self) -> dict[str, torch.Tensor]:
        if self.real is not None and self.rng.random() < self.share:
            self.counts["real"] += 1
            return self.real.next_clip()
        self.counts["sim"] += 1
        clip = self.sim.next_clip()
        if self.augment is not None:
            u8 = (clip["images"][0].permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)  # [S, H, W, 3]
            aug = self.augment(list(u8), self.rng)
            img = np.stack(aug).astype(np.float32) / 255.0
            clip["images"] = torch.from_numpy(img).permute(0, 3, 1, 2)[None].contiguous()
        return clip

    def state(self) -> dict:
        return {
            "rng": self.rng.bit_generator.state,
            "roll_rng": self.roll_rng.bit_generator.state,
            "counts": dict(self.counts),
            "sim": self.sim.state(),
            "real": self.real.state() if self.real is not None else None,
        }

    def load_state(self, st: dict) -> None:
        if "sim" not in st:  # a checkpoint of a sim-only run: its state is the sim stream's
            self.sim.load_state(st)
            return
        self.rng.bit_generator.state = st["rng"]
        if "roll_rng" in st:
            self.roll_rng.bit_generator.state = st["roll_rng"]
        self.counts = dict(st["counts"])
        self.sim.load_state(st["sim"])
        if self.real is not None and st.get("real") is not None:
            self.real.load_state(st["real"])
