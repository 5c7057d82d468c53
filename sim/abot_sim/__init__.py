"""Simulated camera: procedurally textured 3-D scenes rendered along trajectories,
with ground-truth ``T_world_cam``, z-depth and intrinsics for every frame.

Scenes are built from textured planar quads (rooms, streets with facades,
fields of boxes) and rasterised with OpenCV: each visible quad is mapped
into the image by its exact plane-to-image homography, clipped at the near
plane, and z-tested per pixel against an analytic depth, so depth and poses
are exact (no approximation beyond pixel sampling). Deterministic by seed.

World frame: x east, y north, z up (metres). Camera: OpenCV axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from abot_edge.errors import SourceError
from abot_edge.source import Frame, FrameSource

NEAR = 0.05
TEX = 512  # texture side in pixels
TEX_PX_PER_M = 128.0


# ----------------------------------------------------------------- textures
def _noise(rng, size: int, octaves: int = 5) -> np.ndarray:
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        n = 4 * 2**o
        base = rng.random((n, n)).astype(np.float32)
        base = np.tile(base, (2, 2))  # tileable
        up = cv2.resize(base, (2 * size, 2 * size), interpolation=cv2.INTER_CUBIC)[:size, :size]
        out += amp * up
        total += amp
        amp *= 0.55
    out /= total
    return (out - out.min()) / (np.ptp(out) + 1e-6)


def make_texture(rng, kind: str) -> np.ndarray:
    """RGB float32 ``[TEX, TEX, 3]`` in [0, 1], tileable-ish, rich in detail."""
    n = _noise(rng, TEX)
    fine = _noise(rng, TEX, octaves=3)
    base = rng.uniform(0.25, 0.85, 3).astype(np.float32)
    alt = rng.uniform(0.1, 0.9, 3).astype(np.float32)
    t = (0.6 * n + 0.4 * fine)[..., None]
    img = base * (1 - t) + alt * t
    # high-frequency grain and scattered marks: the detail a network matches between frames
    grain = cv2.GaussianBlur(rng.random((TEX, TEX)).astype(np.float32), (0, 0), 1.2)
    img = img * (0.8 + 0.4 * (grain - grain.mean()) / (grain.std() + 1e-6) * 0.25)[..., None]
    for _ in range(int(rng.integers(20, 60))):
        c = tuple(float(v) for v in rng.random(3))
        p = tuple(int(v) for v in rng.integers(0, TEX, 2))
        if rng.random() < 0.5:
            cv2.circle(img, p, int(rng.integers(2, 9)), c, -1)
        else:
            q = tuple(int(v) for v in (np.array(p) + rng.integers(-30, 30, 2)))
            cv2.line(img, p, q, c, int(rng.integers(1, 4)))
    yy, xx = np.mgrid[0:TEX, 0:TEX]
    if kind == "brick":
        bh, bw = int(rng.integers(24, 48)), int(rng.integers(56, 110))
        row = yy // bh
        mortar = ((yy % bh) < 3) | (((xx + (row % 2) * bw // 2) % bw) < 3)
        img = np.where(mortar[..., None], 0.85 * np.ones(3, np.float32), img * rng.uniform(0.7, 1.1, 3))
    elif kind == "tile":
        s = int(rng.integers(48, 128))
        check = ((yy // s + xx // s) % 2).astype(np.float32)[..., None]
        img = img * (0.75 + 0.35 * check)
        img[(yy % s < 2) | (xx % s < 2)] = 0.2
    elif kind == "asphalt":
        img = 0.25 + 0.25 * img.mean(-1, keepdims=True) + 0.1 * (fine[..., None] - 0.5)
        img = np.repeat(img, 3, -1)
        img[(np.abs(xx - TEX // 2) < 6) & ((yy // 64) % 2 == 0)] = 0.95
    elif kind == "grass":
        img = img * np.array([0.5, 1.0, 0.4], np.float32) + 0.15 * (fine[..., None] - 0.5)
    elif kind == "poster":
        for _ in range(int(rng.integers(6, 14))):
            c = tuple(float(v) for v in rng.random(3))
            p = tuple(int(v) for v in rng.integers(0, TEX, 2))
            if rng.random() < 0.5:
                cv2.circle(img, p, int(rng.integers(10, 80)), c, -1)
            else:
                q = tuple(int(v) for v in rng.integers(0, TEX, 2))
                cv2.rectangle(img, p, q, c, -1)
    return np.clip(img, 0, 1).astype(np.float32)


@dataclass
class Quad:
    """Rectangle ``P0 + s*e1 + t*e2``, s,t in [0,1]; textured with tiling."""

    P0: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    tex: int
    shade: float = 1.0
    one_sided: bool = False  # back-face culled (faces of closed boxes seen from outside)

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.e1, self.e2)
        return n / np.linalg.norm(n)

    def corners(self) -> np.ndarray:
        return np.stack([self.P0, self.P0 + self.e1, self.P0 + self.e1 + self.e2, self.P0 + self.e2])


LIGHT = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])


def _quad(P0, e1, e2, tex) -> Quad:
    q = Quad(np.asarray(P0, float), np.asarray(e1, float), np.asarray(e2, float), tex)
    q.shade = 0.55 + 0.45 * abs(float(q.normal @ LIGHT))
    return q


TILE_M = 8.0  # a multiple of the texture period (TEX / TEX_PX_PER_M = 4 m), so tiles join seamlessly


def tile(q: Quad, size: float = TILE_M) -> list[Quad]:
    """Split a large quad into <= ``size`` tiles so each gets its own mip level."""
    l1, l2 = np.linalg.norm(q.e1), np.linalg.norm(q.e2)
    n1, n2 = int(np.ceil(l1 / size)), int(np.ceil(l2 / size))
    if n1 == n2 == 1:
        return [q]
    u1, u2 = q.e1 / l1, q.e2 / l2
    out = []
    for i in range(n1):
        for j in range(n2):
            a1, a2 = i * size, j * size
            P0 = q.P0 + a1 * u1 + a2 * u2
            t = Quad(P0, u1 * min(size, l1 - a1), u2 * min(size, l2 - a2), q.tex, q.shade, q.one_sided)
            out.append(t)
    return out


def box_quads(lo, hi, tex: int, top: bool = True, inward: bool = False) -> list[Quad]:
    """Side faces (and the top) of an axis-aligned box, normals e1 x e2
    pointing out of the box (into it for ``inward``, e.g. a room's walls)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    dx, dy, dz = hi - lo
    X, Y, Z = np.array([dx, 0, 0]), np.array([0, dy, 0]), np.array([0, 0, dz])
    faces = [(lo, X, Z), (lo + Y, Z, X), (lo, Z, Y), (lo + X, Y, Z)]  # -y, +y, -x, +x
    if top:
        faces.append((lo + Z, X, Y))
    qs = []
    for P0, e1, e2 in faces:
        if inward:
            e1, e2 = e2, e1
        q = _quad(P0, e1, e2, tex)
        q.one_sided = True
        qs += tile(q) if inward else [q]  # a room's walls are tiled; a box's faces stay whole (speed)
    return qs


# ------------------------------------------------------------------ scenes
@dataclass
class Scene:
    name: str
    quads: list[Quad]
    textures: list[np.ndarray]
    sky: tuple[float, float, float] | None  # None: closed scene
    bounds: tuple[np.ndarray, np.ndarray]  # free space for the camera path
    revisits: bool = False
    meta: dict = field(default_factory=dict)


def _path_clear(path_xy: np.ndarray, lo, hi, margin: float) -> bool:
    lo, hi = np.asarray(lo)[:2] - margin, np.asarray(hi)[:2] + margin
    inside = (path_xy >= lo) & (path_xy <= hi)
    return not inside.all(1).any()


CITY_HALF = 60.0  # the street scene's half-size (m) for paths that fit
VIEW_AHEAD = 25.0  # scene kept around a path (m): no view runs off the world's edge


def build_scene(name: str, seed: int, path_xy: np.ndarray | None = None) -> Scene:
    rng = np.random.default_rng(seed)
    # outdoor worlds grow so that a long path keeps VIEW_AHEAD m of scene around it
    reach = 0.0 if path_xy is None else float(np.abs(path_xy).max()) + VIEW_AHEAD
    kinds = ["brick", "tile", "asphalt", "grass", "poster", "plain"]
    textures = [make_texture(rng, k) for k in kinds for _ in range(2)]
    tid = {k: [2 * i, 2 * i + 1] for i, k in enumerate(kinds)}
    pick = lambda k: int(rng.choice(tid[k]))  # noqa: E731
    quads: list[Quad] = []
    if name == "room":
        L, Wd, Hh = 10.0, 8.0, 3.0
        lo, hi = np.array([-L / 2, -Wd / 2, 0]), np.array([L / 2, Wd / 2, Hh])
        quads += tile(_quad(lo, [L, 0, 0], [0, Wd, 0], pick("tile")))  # floor
        quads += tile(_quad(lo + [0, 0, Hh], [0, Wd, 0], [L, 0, 0], pick("plain")))  # ceiling
        for q in box_quads(lo, hi, pick("poster"), top=False, inward=True):
            quads.append(q)
        for q in quads[-4:]:
            q.tex = pick(str(rng.choice(["poster", "brick", "plain"])))
        for _ in range(10):
            c = rng.uniform(lo[:2] + 0.5, hi[:2] - 0.5)
            s = rng.uniform([0.4, 0.4, 0.4], [1.4, 1.4, 2.0])
            blo, bhi = np.r_[c - s[:2] / 2, 0], np.r_[c + s[:2] / 2, s[2]]
            if path_xy is None or _path_clear(path_xy, blo, bhi, 0.6):
                quads += box_quads(blo, bhi, pick(str(rng.choice(["poster", "plain", "brick"]))))
        return Scene(name, quads, textures, None, (lo + [1.0, 1.0, 0.3], hi - [1.0, 1.0, 0.6]))
    if name in ("street", "loop"):
        S = CITY_HALF + 20.0 * np.ceil(max(0.0, reach - CITY_HALF) / 20.0)  # whole blocks
        lo, hi = np.array([-S, -S, 0.0]), np.array([S, S, 0.0])
        quads += tile(_quad(lo, [2 * S, 0, 0], [0, 2 * S, 0], pick("asphalt")), 24.0)
        # city blocks on a grid: streets along x = k*20 and y = k*20
        for bx in np.arange(-S + 4, S - 4, 20.0):
            for by in np.arange(-S + 4, S - 4, 20.0):
                for _ in range(2):
                    o = rng.uniform(0, 4, 2)
                    sz = rng.uniform([5, 5, 4], [11, 11, 18])
                    blo = np.r_[bx + o[0], by + o[1], 0]
                    bhi = np.r_[np.minimum(blo[:2] + sz[:2], [bx + 16, by + 16]), sz[2]]
                    if path_xy is None or _path_clear(path_xy, blo, bhi, 1.5):
                        quads += box_quads(blo, bhi, pick(str(rng.choice(["brick", "poster", "plain"]))))
        return Scene(name, quads, textures, (0.6, 0.75, 0.95), (lo + 5, hi - 5), revisits=name == "loop")
    if name == "field":
        S = max(40.0, np.ceil(reach))
        lo, hi = np.array([-S, -S, 0.0]), np.array([S, S, 0.0])
        quads += tile(_quad(lo, [2 * S, 0, 0], [0, 2 * S, 0], pick("grass")), 16.0)
        for _ in range(70):
            c = rng.uniform(lo[:2] + 2, hi[:2] - 2)
            s = rng.uniform([0.5, 0.5, 0.3], [3.0, 3.0, 3.5])
            blo, bhi = np.r_[c - s[:2] / 2, 0], np.r_[c + s[:2] / 2, s[2]]
            if path_xy is None or _path_clear(path_xy, blo, bhi, 1.0):
                quads += box_quads(blo, bhi, pick(str(rng.choice(["brick", "plain", "poster"]))))
        return Scene(name, quads, textures, (0.7, 0.8, 0.95), (lo + 3, hi - 3))
    raise ValueError(f"unknown scene {name=}; one of {sorted(SCENES)}")


# -------------------------------------------------------------- trajectories
def look_rotation(forward: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """R_world_cam for a camera looking along ``forward`` (OpenCV axes)."""
    f = forward / np.linalg.norm(forward)
    r = np.cross(f, up)
    r /= np.linalg.norm(r) + 1e-12
    d = np.cross(f, r)
    return np.stack([r, d, f], axis=1)


def _rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    from abot_edge.se3 import so3_exp

    return so3_exp(np.asarray(axis, float) * angle)


def _poses_from_path(pos: np.ndarray, yaw_jitter=None, pitch=None, roll=None, heading=None) -> np.ndarray:
    """Poses looking along the heading (given, or from the path's direction)."""
    n = len(pos)
    T = np.tile(np.eye(4), (n, 1, 1))
    if heading is None:
        d = np.gradient(pos[:, :2], axis=0)
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    for i in range(n):
        R = look_rotation(np.array([np.cos(heading[i]), np.sin(heading[i]), 0.0]))
        if yaw_jitter is not None:
            R = _rot_axis([0, 0, 1], yaw_jitter[i]) @ R
        if pitch is not None:
            R = R @ _rot_axis([1, 0, 0], pitch[i])
        if roll is not None:
            R = R @ _rot_axis([0, 0, 1], roll[i])
        T[i, :3, :3] = R
        T[i, :3, 3] = pos[i]
    return T


def _smooth_noise(rng, n: int, scale: float, corr: int) -> np.ndarray:
    x = rng.normal(size=n + 4 * corr)
    k = np.exp(-0.5 * (np.arange(-2 * corr, 2 * corr + 1) / corr) ** 2)
    y = np.convolve(x, k / np.sqrt((k**2).sum()), mode="same")[2 * corr : 2 * corr + n]
    return y * scale


# free area for walking paths: (half extent x, half extent y) around the origin
WALK_AREA = {"room": (3.2, 2.2), "field": (25.0, 25.0), "street": (40.0, 1.0), "loop": (40.0, 1.0)}


def _walk(rng, n: int, fps: float, speed: float, scene_name: str, turn: float) -> tuple[np.ndarray, np.ndarray]:
    """A smooth walk that steers to stay in the free area. Returns positions
    ``[n, 3]`` and headings ``[n]``; the turn rate is limited (<= 60 deg/s)
    so no frame ever jumps."""
    ax, ay = WALK_AREA[scene_name]
    street = scene_name in ("street", "loop")
    pos, head = np.zeros((n, 3)), np.zeros(n)
    p = np.array([0.0, -2.0 if street else 0.0])
    h = float(rng.choice([0.0, np.pi])) if street else rng.uniform(-np.pi, np.pi)
    wobble = _smooth_noise(rng, n, turn, int(fps))
    max_turn = np.radians(60.0) / fps
    for i in range(n):
        pos[i, :2], head[i] = p, h
        if street:  # keep to the street's centre line y = -2, in either direction
            base = 0.0 if np.cos(h) >= 0 else np.pi
            target = base - np.sign(np.cos(h)) * 0.3 * np.tanh(p[1] + 2.0)
            dh = 0.1 * np.angle(np.exp(1j * (target - h))) + wobble[i] * 0.3
        else:
            dh = wobble[i]
            ahead = p + 2.0 * np.array([np.cos(h), np.sin(h)])
            if abs(ahead[0]) > ax or abs(ahead[1]) > ay:  # heading out: turn toward the centre
                dh += 0.3 * np.angle(np.exp(1j * (np.arctan2(-p[1], -p[0]) - h)))
        h += float(np.clip(dh, -max_turn, max_turn))
        p = p + speed / fps * np.array([np.cos(h), np.sin(h)])
    return pos, head


def _speed_profile(rng, n: int, fps: float, v_max: float = 10.0, accel: float = 2.5) -> np.ndarray:
    """A car's speed per frame (m/s): it drives to a drawn target speed at
    most ``accel`` m/s^2 (a normal car's braking and pulling away), holds it
    1-4 s, then draws the next (a quarter of them a stop). Starts anywhere in
    ``[0, v_max]``, stopped included."""
    v = float(rng.uniform(0.0, v_max)) if rng.random() < 0.8 else 0.0
    out, target, left = np.zeros(n), v, 0
    for i in range(n):
        if left <= 0:
            target = 0.0 if rng.random() < 0.25 else float(rng.uniform(1.0, v_max))
            left = int((abs(target - v) / accel + rng.uniform(1.0, 4.0)) * fps)  # get there, then hold
        v += float(np.clip(target - v, -accel / fps, accel / fps))
        out[i], left = v, left - 1
    return out


TRAJECTORIES = ("drive", "drive-varied", "handheld", "handheld-slow", "handheld-scan", "quadruped", "orbit")
# (and real:NAME, the recorded trajectories of REAL)

# real handheld captures' speeds (m/s; 7-Scenes: ~0.2 median), drawn log-uniform
HANDHELD_SPEED = (0.1, 0.8)


def _handheld_speed(rng) -> float:
    return float(np.exp(rng.uniform(*np.log(HANDHELD_SPEED))))


# handheld-scan: where the camera looks from its own centre, per scene: the distance of
# the point it keeps looking at (m), and how far the camera wanders about its centre (m)
SCAN_LOOK = {"room": (1.5, 3.5, 1.2), "field": (2.0, 8.0, 3.0)}


def _scan(rng, n: int, fps: float, scene_name: str) -> np.ndarray:
    """A camera scanning a place as people film one: it keeps looking at a point
    that drifts slowly while it moves in any direction, sideways most. The step in
    the camera's frame is then mostly lateral, as on real handheld recordings
    (7-Scenes: mean |x| 0.70, |y| 0.37, |z| 0.42 of the unit step, 10% forward),
    where the walks look where they go (99% forward). Speed log-uniform in
    0.1-0.8 m/s, vertical motion at half the horizontal."""
    if scene_name not in SCAN_LOOK:
        raise ValueError(f"handheld-scan needs an enclosed or open scene: one of {sorted(SCAN_LOOK)}")
    near, far, wander = SCAN_LOOK[scene_name]
    ax, ay = WALK_AREA[scene_name]
    speed = _handheld_speed(rng)
    corr = int(fps * rng.uniform(1.0, 2.5))
    path = np.stack([_smooth_noise(rng, n, 1.0, corr) for _ in range(3)], 1) * [1.0, 1.0, 0.5]
    v = np.linalg.norm(np.diff(path, axis=0), axis=1) * fps
    path *= speed / max(float(np.median(v)), 1e-9)
    centre = np.r_[rng.uniform(-0.5, 0.5, 2) * [ax, ay], 1.4]
    lim = np.array([ax, ay, 0.5])
    pos = centre + lim * np.tanh(path / lim)  # inside the free area's box, softly
    pos[:, :2] = centre[:2] + np.clip(pos[:, :2] - centre[:2], -wander, wander)  # and near its centre
    yaw = rng.uniform(-np.pi, np.pi) + _smooth_noise(rng, n, 0.6, int(fps * 3))
    dist = rng.uniform(near, far)
    look = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(n)], 1) * dist
    look[:, 2] = _smooth_noise(rng, n, 0.5, int(fps * 3)) - 0.4 * rng.random()
    target = centre + look
    T = np.tile(np.eye(4), (n, 1, 1))
    shake = [_smooth_noise(rng, n, a, int(fps / 2)) for a in (0.08, 0.06, 0.05)]
    for i in range(n):
        R = look_rotation(target[i] - pos[i])
        for axis, angle in zip(np.eye(3)[[1, 0, 2]], shake, strict=True):  # yaw, pitch, roll shake
            R = R @ _rot_axis(axis, angle[i])
        T[i, :3, :3], T[i, :3, 3] = R, pos[i]
    return T


def make_trajectory(kind: str, n: int, fps: float, seed: int, scene_name: str, shared: Path | None = None):
    """Camera-to-world poses ``[n, 4, 4]`` and timestamps (s)."""
    rng = np.random.default_rng(seed + 1000)
    t = np.arange(n) / fps
    if kind in ("drive", "drive-varied"):
        speed = rng.uniform(4.0, 8.0)
        heading = np.cumsum(_smooth_noise(rng, n, 0.01, int(fps)))
        if scene_name in ("street", "loop"):  # follow the street grid
            heading = np.zeros(n) + rng.choice([0, np.pi / 2, np.pi, -np.pi / 2])
        if kind == "drive-varied":  # speeds that change: accelerating, braking, stopping
            speed = _speed_profile(rng, n, fps)[:, None]
        step = np.stack([np.cos(heading), np.sin(heading), np.zeros(n)], 1) * speed / fps
        start = np.array([-1.0 + 20 * rng.integers(-2, 2), 20 * rng.integers(-2, 2) - 2.0, 1.6])
        pos = start + np.cumsum(step, 0)
        if scene_name in ("street", "loop"):
            # keep the drive inside the city: centre it along its street, about the drawn start
            # as far as the length allows (a drive that left the 120-m city drove into the void
            # at the world's edge, seen as sky: nothing to measure the speed on)
            ax = int(abs(np.cos(heading[0])) < 0.5)  # 0: along x, 1: along y
            room = max(0.0, CITY_HALF - VIEW_AHEAD - 0.5 * np.ptp(pos[:, ax]))
            pos[:, ax] += float(np.clip(start[ax], -room, room)) - pos[:, ax].mean()
        # a stopped car keeps its heading (the path's direction is undefined there);
        # the constant-speed drives keep theirs from the path, bit for bit as before
        head = heading if kind == "drive-varied" else None
        return _poses_from_path(pos, pitch=_smooth_noise(rng, n, 0.01, 5), heading=head), t
    if kind in ("handheld", "handheld-slow"):
        # handheld-slow: a camera carried as real handheld captures are (7-Scenes:
        # 0.22 m/s median at 47 deg/s; the walk here 0.5-1.2 m/s at ~27 deg/s):
        # speeds log-uniform in 0.1-0.8 m/s, the look-around jitter twice as wide
        slow = kind == "handheld-slow"
        speed = _handheld_speed(rng) if slow else rng.uniform(0.5, 1.2)
        look = 2.0 if slow else 1.0
        pos, head = _walk(rng, n, fps, speed, scene_name, 0.03)
        pos += [0, 0, 1.5]
        pos[:, 2] += _smooth_noise(rng, n, 0.05, int(fps / 2))
        return _poses_from_path(
            pos,
            yaw_jitter=_smooth_noise(rng, n, 0.15 * look, int(fps / 2)),
            pitch=_smooth_noise(rng, n, 0.12 * look, int(fps / 2)),
            roll=_smooth_noise(rng, n, 0.05, int(fps / 2)),
            heading=head,
        ), t
    if kind == "handheld-scan":
        return _scan(rng, n, fps, scene_name), t
    if kind == "quadruped":
        speed = rng.uniform(0.6, 1.5)
        gait = rng.uniform(1.6, 2.6)  # Hz
        pos, head = _walk(rng, n, fps, speed, scene_name, 0.03)
        pos += [0, 0, 0.35]
        pos[:, 2] += 0.02 * np.sin(2 * np.pi * gait * t)
        return _poses_from_path(
            pos, pitch=0.03 * np.sin(2 * np.pi * gait * t + 0.5), roll=0.04 * np.sin(np.pi * gait * t), heading=head
        ), t
    if kind == "orbit":
        r = rng.uniform(8.0, 14.0) if scene_name != "room" else 2.5
        laps = max(1.0, n / fps * 0.8 / (2 * np.pi * r / 5.0))
        ang = np.linspace(0, 2 * np.pi * laps, n)
        pos = np.stack([r * np.cos(ang), r * np.sin(ang), np.full(n, 1.6)], 1)
        if scene_name in ("street", "loop"):  # a square loop around one block, along the streets
            side = 20.0
            per = np.linspace(0, 4 * laps, n) % 4
            seg, f = per.astype(int), per % 1
            corners = np.array([[-2, -2], [side - 2, -2], [side - 2, side - 2], [-2, side - 2], [-2, -2]], float)
            xy = corners[seg] * (1 - f[:, None]) + corners[seg + 1] * f[:, None]
            # round the corners: a car turns over ~1.5 s, not in one frame
            k = np.exp(-0.5 * (np.arange(-3 * int(fps), 3 * int(fps) + 1) / (0.5 * fps)) ** 2)
            k /= k.sum()
            xy = np.stack([np.convolve(np.pad(c, len(k) // 2, mode="edge"), k, mode="valid") for c in xy.T], 1)
            pos = np.c_[xy, np.full(n, 1.6)]
        return _poses_from_path(pos), t
    if kind.startswith("real:"):
        # real:NAME from the recording's start; real:NAME@S from S seconds in;
        # real:NAME@* from a seed-drawn point (training: many stretches of one recording)
        name, _, at = kind.split(":", 1)[1].partition("@")
        if at == "*":
            start = float(rng.uniform(0.0, 1.0))  # a fraction of the recording, turned into seconds below
        else:
            try:
                start = float(at) if at else 0.0
            except ValueError:
                raise ValueError(f"{kind=}: expected real:NAME, real:NAME@SECONDS or real:NAME@*") from None
        return real_trajectory(name, n, fps, shared, scene_name, start=start, start_fraction=at == "*"), t
    raise ValueError(f"unknown trajectory {kind=}; one of {', '.join(TRAJECTORIES)}, real:NAME")


TRAJECTORY_DIR = Path(__file__).resolve().parent / "data" / "trajectories"
REAL = {
    "kitti00": ("KITTI_00_gt.txt", "kitti"),
    "fr2_desk": ("fr2_desk_groundtruth.txt", "tum"),
    "fr1_xyz": ("freiburg1_xyz-groundtruth.txt", "tum"),
    "euroc_v102": ("V102_groundtruth.csv", "euroc"),
}
# camera axes (OpenCV) expressed in each source's body / camera frame
_KITTI_TO_ENU = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)  # world: x right, y down, z fwd -> ENU
_BODY_TO_CAM = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # columns: cam x,y,z in body (x fwd, z up)


def real_trajectory(
    name: str,
    n: int,
    fps: float,
    shared: Path | None,
    scene_name: str = "room",
    start: float = 0.0,
    start_fraction: bool = False,
) -> np.ndarray:
    """A recorded ground-truth trajectory sampled at ``fps`` by its own
    timestamps from ``start`` s in (a fraction of the recording's length when
    ``start_fraction``; ping-pong when the rest is shorter than ``n`` frames),
    moved to start in the scene's free area, scaled to fit it, with OpenCV
    camera axes."""
    from abot_edge.se3 import interpolate_poses
    from abot_edge.trajectory import read_trajectory

    if name not in REAL:
        raise ValueError(f"unknown real trajectory {name=}; one of {sorted(REAL)}")
    # shipped with the package (data/trajectories, with their licences); ``shared``: another data root
    folder = Path(shared) / "data" / "trajectories" if shared else TRAJECTORY_DIR
    path = folder / REAL[name][0]
    if not path.is_file():
        raise SourceError(f"{str(path)!r} missing: the recorded trajectories ship in {TRAJECTORY_DIR}")
    fmt = REAL[name][1]
    ts, T = read_trajectory(path, fmt)
    span = ts[-1] - ts[0]
    if start < 0 or (start_fraction and start > 1):
        raise ValueError(f"{start=} must be >= 0 (a fraction in [0, 1] when start_fraction)")
    want = ts[0] + (start * span if start_fraction else start) + np.arange(n) / fps
    if want[-1] > ts[-1]:  # ping-pong in time
        ph = (want - ts[0]) % (2 * span)
        want = ts[0] + np.where(ph > span, 2 * span - ph, ph)
    # interpolated, not the nearest sample: KITTI's 10 Hz poses sampled at 15 fps
    # gave every third step zero length (and the next one double)
    T = interpolate_poses(ts, T, want)
    out = np.tile(np.eye(4), (n, 1, 1))
    if fmt == "kitti":
        R, p = _KITTI_TO_ENU @ T[:, :3, :3], T[:, :3, 3] @ _KITTI_TO_ENU.T
    elif fmt == "euroc":
        R, p = T[:, :3, :3] @ _BODY_TO_CAM, T[:, :3, 3]
    else:
        R, p = T[:, :3, :3], T[:, :3, 3]
    p = p - p[0]
    ax, ay = WALK_AREA["field" if scene_name in ("street", "loop") else scene_name]
    ext = np.abs(p[:, :2]).max(0) + 1e-9
    scale = (
        min(1.0 if scene_name == "room" else 0.25, ax / ext[0], ay / ext[1])
        if fmt == "kitti"
        else min(2.0, ax / ext[0], ay / ext[1])
    )
    p = p * scale
    out[:, :3, :3] = R
    out[:, :3, 3] = p + [0.0, 0.0, 1.6 if fmt == "kitti" else 1.5]
    return out


SCENES = {
    # name: (scene, default trajectory, revisits)
    "room": ("room", "handheld"),
    "street": ("street", "drive"),
    "field": ("field", "quadruped"),
    "loop": ("loop", "orbit"),
}


# ------------------------------------------------------------------ camera
class SimCamera(FrameSource):
    """``for frame in SimCamera("street", n_frames=300): frame.image ...``;
    ground truth per frame in ``.gt(i)``: T_world_cam, depth, K."""

    def __init__(
        self,
        scene: str = "room",
        trajectory: str | None = None,
        n_frames: int = 300,
        fps: float = 15.0,
        width: int = 504,
        height: int = 280,
        fov_deg: float = 70.0,
        seed: int = 0,
        shared: Path | None = None,
    ):
        if scene not in SCENES:
            raise SourceError(f"unknown sim scene {scene!r}; `abot-edge sim --list` shows {sorted(SCENES)}")
        self.scene_name, self.trajectory = scene, trajectory or SCENES[scene][1]
        self.n_frames, self.fps, self.W, self.H, self.seed = n_frames, fps, width, height, seed
        f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
        self.K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
        self.poses, self.times = make_trajectory(self.trajectory, n_frames, fps, seed, SCENES[scene][0], shared)
        self.scene = build_scene(SCENES[scene][0], seed, self.poses[:, :2, 3])
        u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        self._uv = (u.astype(np.float32), v.astype(np.float32))
        self.stats = {"frames": 0}
        self._mips = [_pyramid(t) for t in self.scene.textures]
        qs = self.scene.quads
        self._corners = np.stack([q.corners() for q in qs])  # [N, 4, 3]
        self._normals = np.stack([q.normal for q in qs])  # [N, 3]
        self._one_sided = np.array([q.one_sided for q in qs])

    def __len__(self) -> int:
        return self.n_frames

    def render(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> RGB uint8 ``[H, W, 3]``, z-depth float32 ``[H, W]`` (0 = sky)."""
        H, W, K = self.H, self.W, self.K
        R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
        img = np.empty((H, W, 3), np.float32)
        sky = self.scene.sky or (0.2, 0.2, 0.2)
        img[:] = sky
        img[: H // 2] *= 1.05
        zbuf = np.full((H, W), np.inf, np.float32)
        Kinv = np.linalg.inv(K)
        uu, vv = self._uv
        Call = (self._corners - o) @ R  # [N, 4, 3] camera coords
        z = Call[..., 2]
        keep = (z >= NEAR).any(1)
        keep &= ~(self._one_sided & (((o - self._corners[:, 0]) * self._normals).sum(1) <= 0))
        front = (z >= NEAR).all(1)
        with np.errstate(divide="ignore", invalid="ignore"):
            xs = Call[..., 0] / z * K[0, 0] + K[0, 2]
            ys = Call[..., 1] / z * K[1, 1] + K[1, 2]
        off = (xs < 0).all(1) | (xs > W).all(1) | (ys < 0).all(1) | (ys > H).all(1)
        keep &= ~(front & off)
        idx = np.flatnonzero(keep)
        zmin = np.maximum(z[idx].min(1), NEAR)
        for qi, zq in zip(idx[np.argsort(zmin)], np.sort(zmin), strict=True):  # front to back
            q = self.scene.quads[qi]
            C = Call[qi]
            poly = _clip_near(C)
            if len(poly) < 3:
                continue
            px = poly[:, :2] / poly[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            x0, y0 = np.floor(px.min(0)).astype(int)
            x1, y1 = np.ceil(px.max(0)).astype(int)
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
            if x0 >= x1 or y0 >= y1:
                continue
            if zbuf[y0:y1, x0:x1].max() < zq:  # everything there is already nearer: occluded
                continue
            # depth of the plane n.X = d along each pixel ray r = K^-1 [u, v, 1]
            n_c = R.T @ q.normal
            d_c = float(n_c @ C[0])
            if abs(d_c) < 1e-6:  # the camera lies in the quad's plane: seen edge-on, invisible
                continue
            a = n_c @ Kinv  # n . (K^-1 [u v 1]) = a0 u + a1 v + a2
            denom = a[0] * uu[y0:y1, x0:x1] + a[1] * vv[y0:y1, x0:x1] + a[2]
            with np.errstate(divide="ignore", invalid="ignore"):
                z = d_c / denom
            mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
            cv2.fillConvexPoly(mask, np.round((px - [x0, y0]) * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
            sub = zbuf[y0:y1, x0:x1]
            upd = (mask > 0) & (z > NEAR) & (z < sub) & (z < 2000.0)
            if not upd.any():
                continue
            # texture pixel (s*L1*px_per_m, t*L2*px_per_m) -> image: H_img = K [e1/.., e2/.., P0 - o] in camera
            l1, l2 = np.linalg.norm(q.e1), np.linalg.norm(q.e2)
            A = np.stack([R.T @ q.e1 / (l1 * TEX_PX_PER_M), R.T @ q.e2 / (l2 * TEX_PX_PER_M), C[0]], 1)
            # mip level: texels per pixel at the quad's nearest point (tiles keep that range small)
            level = int(np.clip(np.floor(np.log2(max(1.0, TEX_PX_PER_M * zq / K[0, 0]))), 0, MIPS - 1))
            Hm = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ K @ A @ np.diag([2.0**level, 2.0**level, 1])
            tex = cv2.warpPerspective(
                self._mips[q.tex][level], Hm, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP
            )
            np.nan_to_num(tex, copy=False)  # the plane's vanishing line maps to infinity
            if q.shade != 1.0:
                tex *= np.float32(q.shade)
            np.copyto(img[y0:y1, x0:x1], tex, where=upd[..., None])
            np.copyto(sub, z.astype(np.float32), where=upd)
        hit = np.isfinite(zbuf)
        depth = np.where(hit, zbuf, 0).astype(np.float32)
        if self.scene.sky is not None:  # aerial perspective: far surfaces fade into the sky colour
            fog = np.exp(-depth / np.float32(150.0))[..., None]
            img = np.where(hit[..., None], img * fog + np.asarray(sky, np.float32) * (1 - fog), img)
        return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8), depth

    def gt(self, i: int) -> dict:
        return {"T_world_cam": self.poses[i].copy(), "K": self.K.copy(), "t": float(self.times[i])}

    @property
    def intrinsics(self) -> np.ndarray:
        """The simulated camera's K (pixels at ``width x height``); ``focal_px`` its fx."""
        return self.K.copy()

    def frame_with_gt(self, i: int) -> dict:
        img, depth = self.render(self.poses[i])
        return {"image": img, "depth": depth, **self.gt(i)}

    def __iter__(self):
        for i in range(self.n_frames):
            img, _ = self.render(self.poses[i])
            self.stats["frames"] += 1
            yield Frame(img, int(round(self.times[i] * 1e9)), i)


MIPS = 6


def _pyramid(tex: np.ndarray) -> list[np.ndarray]:
    out = [tex]
    for _ in range(MIPS - 1):
        out.append(cv2.pyrDown(out[-1], borderType=cv2.BORDER_REFLECT_101))
    return out


def _clip_near(C: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman against z = NEAR for a convex polygon ``[n, 3]``."""
    out = []
    n = len(C)
    for i in range(n):
        a, b = C[i], C[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out)


SIM_SPEC_OPTIONS = {"frames": ("n_frames", int), "seed": ("seed", int), "fps": ("fps", float)}


def parse_sim_spec(spec: str, **kw) -> SimCamera:
    """``sim`` | ``sim:SCENE`` | ``sim:SCENE:TRAJECTORY`` (e.g. ``sim:room:real:fr2_desk``),
    each optionally followed by ``?frames=N,seed=S,fps=F`` (e.g. ``sim:loop?frames=400,seed=7``)."""
    spec, _, opts = spec.partition("?")
    for item in filter(None, opts.split(",")):
        key, eq, value = item.partition("=")
        if key not in SIM_SPEC_OPTIONS or not eq:
            raise ValueError(f"sim option {item!r}: expected KEY=VALUE with KEY one of {sorted(SIM_SPEC_OPTIONS)}")
        name, kind = SIM_SPEC_OPTIONS[key]
        try:
            kw[name] = kind(value)
        except ValueError:
            what = "an int" if kind is int else "a number"
            raise ValueError(f"sim option {item!r}: {value!r} is not {what}") from None
    parts = spec.split(":")
    scene = parts[1] if len(parts) > 1 and parts[1] else "room"
    traj = ":".join(parts[2:]) or None
    return SimCamera(scene, traj, **kw)
