"""Training data: posed sequences, clip sampling (paper appendix "Temporal
Sampling"), and the simulated camera as one such dataset.

A real dataset plugs in by implementing ``PosedSequence``: ``len(seq)`` and
``seq.frame(i) -> {"image": uint8 [H, W, 3], "depth": float32 [H, W] (0 =
invalid), "K": [3, 3], "T_world_cam": [4, 4]}``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch

SAMPLERS = ("forward", "adaptive", "foldback")


class PosedSequence(Protocol):
    def __len__(self) -> int: ...

    def frame(self, i: int) -> dict: ...


def sample_clip(
    n_frames: int, clip_len: int, mode: str, interval: tuple[int, int], rng: np.random.Generator, per_step: bool = False
) -> list[int]:
    """Frame indices of one clip from a sequence of ``n_frames``.

    forward: one stride from ``interval`` for the whole clip, chronological.
    adaptive: forward only; the stride's upper bound shrinks until the clip
      fits; ``per_step`` draws each step's stride independently.
    foldback: walk with a stride from ``interval``; at a boundary turn round
      and draw a new stride (long clips from short sequences, no jumps).
    """
    a, b = interval
    if not 1 <= a <= b:
        raise ValueError(f"{interval=} must satisfy 1 <= a <= b")
    if mode not in SAMPLERS:
        raise ValueError(f"unknown {mode=}; one of {SAMPLERS}")
    if n_frames < 2:
        raise ValueError(f"sequence of {n_frames} frames is too short")
    if mode == "forward":
        feasible = [s for s in range(a, b + 1) if (clip_len - 1) * s < n_frames]
        if not feasible:
            raise ValueError(f"no stride in {interval} fits {clip_len} frames in {n_frames}; use foldback")
        s = int(rng.choice(feasible))
        start = int(rng.integers(0, n_frames - (clip_len - 1) * s))
        return [start + k * s for k in range(clip_len)]
    if mode == "adaptive":
        hi = b
        while hi > 1 and (clip_len - 1) * hi >= n_frames:
            hi -= 1
        lo = min(a, hi)
        if (clip_len - 1) * lo >= n_frames:
            raise ValueError(f"{clip_len} frames do not fit in {n_frames} even at stride {lo}; use foldback")
        if per_step:
            steps = rng.integers(lo, hi + 1, clip_len - 1)
            while steps.sum() >= n_frames:
                steps[np.argmax(steps)] -= 1
        else:
            steps = np.full(clip_len - 1, int(rng.integers(lo, hi + 1)))
        start = int(rng.integers(0, n_frames - int(steps.sum())))
        return [start, *(start + np.cumsum(steps)).tolist()]
    # foldback
    idx = [int(rng.integers(0, n_frames))]
    direction = 1 if rng.random() < 0.5 else -1
    s = int(rng.integers(a, b + 1))
    while len(idx) < clip_len:
        nxt = idx[-1] + direction * s
        if not 0 <= nxt < n_frames:
            direction = -direction
            s = int(rng.integers(a, b + 1))
            nxt = idx[-1] + direction * s
            nxt = min(max(nxt, 0), n_frames - 1)
        idx.append(nxt)
    return idx


def apply_hold(idx: list[int], rng: np.random.Generator, p: float) -> list[int]:
    """With probability ``p`` the camera stops inside the clip: a run of
    2..len/2 frames repeats one frame (a still camera must give zero steps)."""
    if p <= 0 or rng.random() >= p or len(idx) < 4:
        return idx
    n = int(rng.integers(2, len(idx) // 2 + 1))
    k = int(rng.integers(1, len(idx) - n + 1))
    return idx[:k] + [idx[k - 1]] * n + idx[k : len(idx) - n]


class SimSequence:
    """A simulated-camera sequence as a ``PosedSequence`` (frames rendered on demand)."""

    def __init__(
        self,
        scene: str,
        trajectory: str | None,
        n_frames: int,
        width: int,
        height: int,
        seed: int,
        fps: float = 15.0,
        fov_deg: float = 70.0,
    ):
        from abot_sim import SimCamera

        self.cam = SimCamera(
            scene, trajectory, n_frames=n_frames, fps=fps, width=width, height=height, seed=seed, fov_deg=fov_deg
        )

    def __len__(self) -> int:
        return self.cam.n_frames

    def frame(self, i: int) -> dict:
        return self.cam.frame_with_gt(i)


TRAIN_MIX = (
    ("room", "handheld"),
    ("room", "quadruped"),
    ("street", "drive"),
    ("street", "quadruped"),
    ("field", "quadruped"),
    ("field", "handheld"),
    ("loop", "orbit"),
)
# + recorded trajectories (TUM fr1/xyz, EuRoC V1_02) from seed-drawn points in
# them: lateral and vertical translations with rotation that the synthetic
# walks lack. The held-out fr2_desk recording is not among them.
TRAIN_MIX_REAL = TRAIN_MIX + (
    ("room", "real:fr1_xyz@*"),
    ("room", "real:euroc_v102@*"),
    ("field", "real:fr1_xyz@*"),
)
# street drives only: a curriculum / probe for the driving case; and the
# synthetic mix with three times its drives (a third of the clips)
TRAIN_MIX_DRIVES = (("street", "drive"),)
TRAIN_MIX_DRIVE_HEAVY = TRAIN_MIX + 2 * TRAIN_MIX_DRIVES
# the same with drives whose speed changes and stops (sim "drive-varied"):
# the constant-speed drives let a model learn a street's speed as a prior
# instead of measuring it (docs/training_log.md)
TRAIN_MIX_VARIED = tuple(("street", "drive-varied") if m == ("street", "drive") else m for m in TRAIN_MIX)
TRAIN_MIX_VARIED_HEAVY = TRAIN_MIX_VARIED + 2 * (("street", "drive-varied"),)
# with-real and varied together: the recorded trajectories, the constant-speed
# drives and as many drives whose speed changes (a refiner that corrects the
# step's length must see steady and changing speeds alike)
TRAIN_MIX_REAL_VARIED = TRAIN_MIX_REAL + (("street", "drive-varied"),)
# with-real-varied and handheld captures at real handheld speeds (sim
# "handheld-slow": 0.1-0.8 m/s, twice the looking around), so that a walking
# speed is not the answer to every handheld clip
TRAIN_MIX_REAL_VARIED_SLOW = TRAIN_MIX_REAL_VARIED + (("room", "handheld-slow"), ("field", "handheld-slow"))
# with-real-varied and cameras that scan a place (sim "handheld-scan": they look at
# a point while they move, sideways most, 0.1-0.8 m/s), so that the step's
# direction is measured, not the walks' "forward" (real handheld steps are 10%
# forward, the walks' 99%; docs/training_log.md)
TRAIN_MIX_REAL_VARIED_SCAN = TRAIN_MIX_REAL_VARIED + (
    ("room", "handheld-scan"),
    ("room", "handheld-scan"),
    ("field", "handheld-scan"),
)
# the same with a third of the simulated clips scanning (6 scans to 11 other kinds)
TRAIN_MIX_REAL_VARIED_SCAN_HEAVY = TRAIN_MIX_REAL_VARIED + 2 * TRAIN_MIX_REAL_VARIED_SCAN[-3:]
MIXES = {
    "synthetic": TRAIN_MIX,
    "with-real": TRAIN_MIX_REAL,
    "drives": TRAIN_MIX_DRIVES,
    "drive-heavy": TRAIN_MIX_DRIVE_HEAVY,
    "varied": TRAIN_MIX_VARIED,
    "varied-heavy": TRAIN_MIX_VARIED_HEAVY,
    "with-real-varied": TRAIN_MIX_REAL_VARIED,
    "with-real-varied-slow": TRAIN_MIX_REAL_VARIED_SLOW,
    "with-real-varied-scan": TRAIN_MIX_REAL_VARIED_SCAN,
    "with-real-varied-scan-heavy": TRAIN_MIX_REAL_VARIED_SCAN_HEAVY,
}
# mixes drawn as interleaved streams: with --batch 2, every step holds one
# clip of each (a drive and a clip of the synthetic mix), so the gradient
# never trades the drives against the rest from one step to the next
STREAMS = {"drive-paired": ("drives", "synthetic")}
STREAM_SEED_STRIDE = 50_000  # stream i draws seeds seed_base + i * stride + k


class SimClips:
    """Endless clips from freshly generated simulated sequences.

    Seeds ``seed_base + k`` for k = 0, 1, ...: training uses one seed range,
    held-out evaluation another, so textures, layouts and paths never repeat.
    """

    def __init__(
        self,
        width: int,
        height: int,
        clip_len: int,
        seed_base: int = 0,
        seqs_live: int = 6,
        frames_per_seq: int = 240,
        interval: tuple[int, int] = (1, 3),
        mix=TRAIN_MIX,
        rng_seed: int = 0,
        reuse: int = 20,
        fps: float = 15.0,
        fov: tuple[float, float] | None = None,
        hold: float = 0.0,
    ):
        self.W, self.H, self.clip_len = width, height, clip_len
        self.seed_base, self.seqs_live, self.frames_per_seq, self.interval = (
            seed_base,
            seqs_live,
            frames_per_seq,
            interval,
        )
        self.mix, self.reuse = mix, reuse
        # frame rate of the simulated camera: a higher rate gives smaller motions per frame (a curriculum)
        self.fps = fps
        # horizontal field of view drawn per sequence (from its seed: a resumed run renders the same)
        self.fov, self.hold = fov, hold
        self.rng = np.random.default_rng(rng_seed)
        self.k = 0
        self.live: list[list] = []

    def _new_seq(self, k: int | None = None) -> list:
        k = self.k if k is None else k
        scene, traj = self.mix[k % len(self.mix)]
        seed = self.seed_base + k
        fov = 70.0 if self.fov is None else float(np.random.default_rng(seed + 7).uniform(*self.fov))
        seq = SimSequence(scene, traj, self.frames_per_seq, self.W, self.H, seed, fps=self.fps, fov_deg=fov)
        if k == self.k:
            self.k += 1
        return [seq, 0, k]

    def state(self) -> dict:
        """Everything needed to continue the exact same stream of clips."""
        return {"rng": self.rng.bit_generator.state, "k": self.k, "live": [[k, used] for _, used, k in self.live]}

    def load_state(self, st: dict) -> None:
        self.rng.bit_generator.state = st["rng"]
        self.live = []
        for k, used in st["live"]:
            seq = self._new_seq(k)
            seq[1] = used
            self.live.append(seq)
        self.k = st["k"]

    def next_clip(self) -> dict[str, torch.Tensor]:
        while len(self.live) < self.seqs_live:
            self.live.append(self._new_seq())
        slot = int(self.rng.integers(len(self.live)))
        seq, used, _ = self.live[slot]
        if used >= self.reuse:  # retire a sequence after `reuse` clips: keep the data fresh
            self.live[slot] = self._new_seq()
            seq, used, _ = self.live[slot]
        self.live[slot][1] = used + 1
        mode = str(self.rng.choice(["adaptive", "foldback"]))
        idx = apply_hold(sample_clip(len(seq), self.clip_len, mode, self.interval, self.rng), self.rng, self.hold)
        return collate([seq.frame(i) for i in idx])


class Interleaved:
    """Round-robin over several clip streams (``SimClips``): clip n comes from
    stream n mod len(streams); its state holds every stream's, so a resumed
    run continues the same clips."""

    def __init__(self, streams: list):
        if not streams:
            raise ValueError("Interleaved needs at least one stream")
        self.streams, self.i = list(streams), 0

    def next_clip(self) -> dict[str, torch.Tensor]:
        s = self.streams[self.i % len(self.streams)]
        self.i += 1
        return s.next_clip()

    def state(self) -> dict:
        return {"i": self.i, "streams": [s.state() for s in self.streams]}

    def load_state(self, st: dict) -> None:
        if len(st["streams"]) != len(self.streams):
            raise ValueError(f"saved data state has {len(st['streams'])} streams, this run {len(self.streams)}")
        self.i = st["i"]
        for s, ss in zip(self.streams, st["streams"], strict=True):
            s.load_state(ss)


def make_clips(mix: str, width: int, height: int, clip_len: int, seed_base: int = 0, **kw):
    """The training clip source of ``--mix``: one ``SimClips`` over a mix of
    MIXES, or an ``Interleaved`` set of them for a mix of STREAMS."""
    if mix in STREAMS:
        rng_seed = kw.pop("rng_seed", 0)
        return Interleaved(
            [
                SimClips(
                    width,
                    height,
                    clip_len,
                    mix=MIXES[m],
                    seed_base=seed_base + i * STREAM_SEED_STRIDE,
                    rng_seed=rng_seed + i,
                    **kw,
                )
                for i, m in enumerate(STREAMS[mix])
            ]
        )
    if mix not in MIXES:
        raise ValueError(f"unknown mix {mix!r}: one of {sorted(MIXES) + sorted(STREAMS)}")
    return SimClips(width, height, clip_len, mix=MIXES[mix], seed_base=seed_base, **kw)


def collate(frames: list[dict]) -> dict[str, torch.Tensor]:
    """Frames of one clip -> tensors with a batch axis of 1."""
    img = np.stack([f["image"] for f in frames]).astype(np.float32) / 255.0  # [S, H, W, 3]
    return {
        "images": torch.from_numpy(img).permute(0, 3, 1, 2)[None].contiguous(),  # [1, S, 3, H, W]
        "depth": torch.from_numpy(np.stack([f["depth"] for f in frames]))[None].float(),  # [1, S, H, W]
        "K": torch.from_numpy(np.stack([f["K"] for f in frames]))[None].float(),  # [1, S, 3, 3]
        "T_world_cam": torch.from_numpy(np.stack([f["T_world_cam"] for f in frames]))[None].double(),  # [1, S, 4, 4]
    }
