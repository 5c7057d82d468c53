"""Posed dataset layouts as frame sources: 7-Scenes, TartanAir, EuRoC ASL,
KITTI odometry and TUM RGB-D, one reader per layout.

Every reader gives frames with the layout's own timestamps (``t_ns``), the
colour camera's intrinsics ``K_px`` after undistortion, and, where the layout
has it, the ground-truth camera-to-world pose in OpenCV camera axes
(``gt(i)``) and the sensor depth in metres (``frame(i)``, the training side's
``PosedSequence``). Depth and mask images are never streamed as frames.

``DIR@A:B`` selects frames A..B-1 of a layout and ``DIR@A:B:S`` every S-th
of them (as Python slices do; a keyframe or low-rate recording made from a
full one: the timestamps stay the recording's).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import cv2
import numpy as np
from abot_edge.errors import SourceError
from abot_edge.se3 import make_T, quat_xyzw_to_rot
from abot_edge.source import Frame, FrameSource

from .calibration import Calibration, Undistorter, load_calibration, read_storage, storage_numbers

log = logging.getLogger(__name__)
LAYOUTS = ("sevenscenes", "tartanair", "euroc", "kitti", "tum")
IMAGE_EXT = (".png", ".jpg", ".jpeg")

# TartanAir poses are of a body in NED axes (x forward, y right, z down); the
# camera's OpenCV axes are x right, y down, z forward: p_cam = NED_TO_CV @ p_body
NED_TO_CV = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
# TUM RGB-D colour cameras (the dataset's published calibration: fx fy cx cy, k1 k2 p1 p2 k3)
TUM_CAMERAS = {
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
}
TUM_DEFAULT = ((525.0, 525.0, 319.5, 239.5), (0.0, 0.0, 0.0, 0.0, 0.0))


def imread_rgb(path: Path) -> np.ndarray | None:
    """Any 8/16-bit gray, RGB or RGBA image file -> RGB uint8 ``[H, W, 3]`` (None if unreadable)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    if img.dtype != np.uint8:
        img = (img / (65535.0 if img.dtype == np.uint16 else img.max() or 1) * 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _numbers(path: Path) -> list[list[float]]:
    """Rows of numbers of a text file (``#`` comments, commas or blanks between)."""
    if not path.is_file():
        raise SourceError(f"{str(path)!r} is missing")
    rows = []
    for ln in path.read_text().splitlines():
        ln = ln.split("#", 1)[0].strip()
        if ln:
            try:
                rows.append([float(v) for v in re.split(r"[,\s]+", ln) if v])
            except ValueError:
                raise SourceError(f"{str(path)!r}: not a row of numbers: {ln[:60]!r}") from None
    return rows


def _K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def _pose_rows_tum(rows: list[list[float]]) -> tuple[np.ndarray, np.ndarray]:
    """``t tx ty tz qx qy qz qw`` rows -> times (s) ``[N]``, camera-to-world ``[N, 4, 4]``."""
    a = np.asarray(rows, np.float64)
    if a.ndim != 2 or a.shape[1] != 8:
        raise SourceError(f"TUM trajectory rows must have 8 columns, got shape {a.shape}")
    T = np.stack([make_T(quat_xyzw_to_rot(r[4:8]), r[1:4]) for r in a])
    return a[:, 0], T


def _nearest(t_query: np.ndarray, t_ref: np.ndarray, max_dt: float) -> np.ndarray:
    """Index into sorted ``t_ref`` of the nearest time of each query, -1 beyond ``max_dt``."""
    if not len(t_ref):
        return np.full(len(t_query), -1)
    j = np.clip(np.searchsorted(t_ref, t_query), 1, len(t_ref) - 1) if len(t_ref) > 1 else np.zeros(len(t_query), int)
    if len(t_ref) > 1:
        j = np.where(np.abs(t_ref[j - 1] - t_query) <= np.abs(t_ref[j] - t_query), j - 1, j)
    return np.where(np.abs(t_ref[j] - t_query) <= max_dt, j, -1)


class PosedLayout(FrameSource):
    """A recorded sequence with timestamps, intrinsics and (maybe) ground truth.

    Subclasses fill ``images`` (paths), ``t_ns`` ``[N]``, ``K_px`` (of the
    image as streamed, after undistortion), and optionally ``poses``
    (``[N, 4, 4]`` camera-to-world, NaN where the layout has no pose for a
    frame), ``depths`` (paths, None where missing) with ``depth_scale`` (metres
    per unit) and ``depth_max_m`` (readings at or beyond it are invalid), and
    ``undistort`` (``(map1, map2)`` for ``cv2.remap``).
    """

    layout = "?"
    rate_hz = 30.0

    def __init__(self, root: Path):
        self.root = Path(root)
        self.images: list[Path] = []
        self.t_ns = np.zeros(0, np.int64)
        self.K_px = np.eye(3)
        self.poses: np.ndarray | None = None
        self.depths: list[Path | None] | None = None
        self.depth_scale = 1e-3
        self.depth_max_m = float("inf")
        self.undistort = None
        self.stats = {"frames": 0, "unreadable": 0, "layout": self.layout}

    # selection --------------------------------------------------------------
    def select(self, a: int | None, b: int | None, step: int | None = None) -> PosedLayout:
        sel = f"{'' if a is None else a}:{'' if b is None else b}" + ("" if step is None else f":{step}")
        if step is not None and step < 1:
            raise SourceError(f"{str(self.root)!r}@{sel}: the step must be a whole number >= 1 (time runs forward)")
        sl = slice(a, b, step)
        self.images = self.images[sl]
        self.t_ns = self.t_ns[sl]
        if self.poses is not None:
            self.poses = self.poses[sl]
        if self.depths is not None:
            self.depths = self.depths[sl]
        if not self.images:
            raise SourceError(f"{str(self.root)!r}@{sel} selects no frames (the layout has fewer)")
        return self

    def __len__(self) -> int:
        return len(self.images)

    @property
    def n_frames(self) -> int:
        return len(self.images)

    @property
    def has_gt(self) -> bool:
        return self.poses is not None and bool(np.isfinite(self.poses).all(axis=(1, 2)).any())

    @property
    def fps(self) -> float:
        if len(self.t_ns) > 1:
            return float(1e9 * (len(self.t_ns) - 1) / max(1, self.t_ns[-1] - self.t_ns[0]))
        return self.rate_hz

    # frames -----------------------------------------------------------------
    def image(self, i: int) -> np.ndarray | None:
        img = imread_rgb(self.images[i])
        if img is not None and self.undistort is not None:
            img = self.undistort(img)
        return img

    def depth_m(self, i: int) -> np.ndarray | None:
        """Sensor depth in metres ``[H, W]`` float32 (0 = invalid), or None."""
        if self.depths is None or self.depths[i] is None:
            return None
        p = self.depths[i]
        d = np.load(p) if p.suffix == ".npy" else cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if d is None:
            return None
        d = d.astype(np.float32) * (1.0 if p.suffix == ".npy" else self.depth_scale)
        d[~np.isfinite(d) | (d >= self.depth_max_m) | (d < 0)] = 0
        if self.undistort is not None:
            d = self.undistort(d, cv2.INTER_NEAREST)
        return d

    @property
    def intrinsics(self) -> np.ndarray | None:
        """K of the frames as they come out (after any undistortion)."""
        return self.K_px.copy() if self.K_px[0, 0] > 1.0 else None

    def gt(self, i: int) -> dict | None:
        """Ground truth of frame ``i``: ``T_world_cam``, ``K``, ``t`` (None without a pose)."""
        if self.poses is None or not np.isfinite(self.poses[i]).all():
            return None
        return {"T_world_cam": self.poses[i].copy(), "K": self.K_px.copy(), "t": float(self.t_ns[i]) * 1e-9}

    def frame(self, i: int) -> dict:
        """The training side's ``PosedSequence`` frame (raises where there is no image or pose)."""
        img = self.image(i)
        if img is None:
            raise SourceError(f"{str(self.images[i])!r} is unreadable")
        g = self.gt(i)
        if g is None:
            raise SourceError(f"{self.layout} frame {i} has no ground-truth pose")
        d = self.depth_m(i)
        return {
            "image": img,
            "depth": d if d is not None else np.zeros(img.shape[:2], np.float32),
            "K": self.K_px.copy(),
            "T_world_cam": g["T_world_cam"],
        }

    def __iter__(self):
        for i in range(len(self.images)):
            img = self.image(i)
            if img is None:
                self.stats["unreadable"] += 1
                log.warning("unreadable image %s skipped", self.images[i])
                continue
            self.stats["frames"] += 1
            yield Frame(img, int(self.t_ns[i]), i)

    def _set_undistort(self, size_wh: tuple[int, int], dist: np.ndarray) -> None:
        """Undistort to a pinhole of the same size (``calibration.Undistorter``:
        square pixels, every output pixel valid)."""
        if not np.any(dist):
            return
        self.undistort = Undistorter(Calibration(self.K_px, dist, size_wh, origin=f"{self.layout} {self.root}"))
        self.K_px = self.undistort.K


class SevenScenes(PosedLayout):
    """``frame-NNNNNN.color.{png,jpg}``, ``.pose.txt`` (4x4 camera-to-world), ``.depth.png`` (mm)."""

    layout, rate_hz = "sevenscenes", 30.0

    def __init__(self, root):
        super().__init__(root)
        self.images = sorted(p for p in self.root.glob("frame-*.color.*") if p.suffix.lower() in IMAGE_EXT)
        if not self.images:
            raise SourceError(f"{str(self.root)!r}: no frame-*.color.* images (7-Scenes layout)")
        stems = [p.name.split(".color.")[0] for p in self.images]
        self.t_ns = np.round(np.arange(len(stems)) * 1e9 / self.rate_hz).astype(np.int64)  # 7-Scenes has no clock
        kfile = self.root / "camera-intrinsics.txt"
        self.K_px = np.asarray(_numbers(kfile), np.float64).reshape(3, 3) if kfile.is_file() else _K(585, 585, 320, 240)
        poses = []
        for s in stems:
            pf = self.root / f"{s}.pose.txt"
            T = np.asarray(_numbers(pf), np.float64) if pf.is_file() else np.full((4, 4), np.nan)
            if T.shape != (4, 4) or not np.isfinite(T).all():  # 7-Scenes marks lost tracking with inf
                T = np.full((4, 4), np.nan)
            poses.append(T)
        self.poses = np.stack(poses)
        self.depths = [d if (d := self.root / f"{s}.depth.png").is_file() else None for s in stems]
        self.depth_max_m = 65.0  # 65535 = no reading


class TartanAir(PosedLayout):
    """``image_left/NNNNNN_left.{png,jpg}``, ``pose_left.txt`` (NED), ``depth_left/`` (.npy metres or .png mm)."""

    layout, rate_hz = "tartanair", 10.0

    def __init__(self, root):
        super().__init__(root)
        self.images = sorted(p for p in (self.root / "image_left").glob("*") if p.suffix.lower() in IMAGE_EXT)
        if not self.images:
            raise SourceError(f"{str(self.root)!r}: image_left/ holds no images (TartanAir layout)")
        self.t_ns = np.round(np.arange(len(self.images)) * 1e9 / self.rate_hz).astype(np.int64)
        self.K_px = _K(320.0, 320.0, 320.0, 240.0)
        pf = self.root / "pose_left.txt"
        if pf.is_file():
            rows = np.asarray(_numbers(pf), np.float64)
            if rows.shape != (len(self.images), 7):
                raise SourceError(
                    f"{str(pf)!r}: {rows.shape} rows; expected {len(self.images)} x 7 (tx ty tz qx qy qz qw)"
                )
            T_ned = np.stack([make_T(quat_xyzw_to_rot(r[3:7]), r[:3]) for r in rows])
            self.poses = ned_to_cv(T_ned)
        ddir = self.root / "depth_left"
        if ddir.is_dir():
            self.depths = []
            for p in self.images:
                stem = p.stem
                cands = [ddir / f"{stem}_depth.npy", ddir / f"{stem}_depth.png"]
                self.depths.append(next((c for c in cands if c.is_file()), None))
            self.depth_max_m = 65.0  # the PNG excerpt clips the far field / sky at 65.535 m


def ned_to_cv(T_world_body_ned: np.ndarray) -> np.ndarray:
    """TartanAir's NED body poses ``[N, 4, 4]`` -> camera-to-world in OpenCV axes (world axes rotated alike)."""
    return NED_TO_CV @ T_world_body_ned @ NED_TO_CV.T


class EuRoC(PosedLayout):
    """EuRoC ASL: ``mav0/cam0/data.csv`` + ``data/``, ``sensor.yaml`` (pinhole, radial-tangential, ``T_BS``);
    ground truth from ``mav0/state_groundtruth_estimate0/data.csv`` (body, composed with ``T_BS``) or a TUM
    file of the camera beside ``mav0`` (``groundtruth*.txt``)."""

    layout = "euroc"

    def __init__(self, root, cam: str = "cam0"):
        super().__init__(root)
        mav = self.root / "mav0" if (self.root / "mav0").is_dir() else self.root
        cdir = mav / cam
        rows = []
        csv = cdir / "data.csv"
        if not csv.is_file():
            raise SourceError(f"{str(csv)!r} is missing (EuRoC layout)")
        for ln in csv.read_text().splitlines():
            if ln.startswith("#") or not ln.strip():
                continue
            t, name = (v.strip() for v in ln.split(",")[:2])
            rows.append((int(t), cdir / "data" / name))
        if not rows:
            raise SourceError(f"{str(csv)!r} lists no images")
        self.t_ns = np.array([r[0] for r in rows], np.int64)
        self.images = [r[1] for r in rows]
        sensor = cdir / "sensor.yaml"  # pinhole, radial-tangential (calibration.load_calibration reads it)
        if not sensor.is_file():
            raise SourceError(f"{str(sensor)!r} is missing (EuRoC layout: mav0/cam0/sensor.yaml)")
        calib, fs = load_calibration(sensor), read_storage(sensor)
        rate = storage_numbers(fs, "rate_hz")
        self.rate_hz = float(rate[0]) if rate is not None and rate.size == 1 else 20.0
        first = imread_rgb(self.images[0])
        if first is None:
            raise SourceError(f"{str(self.images[0])!r} is unreadable")
        self.K_px = calib.at(first.shape[1], first.shape[0])
        self._set_undistort((first.shape[1], first.shape[0]), calib.D)
        T_BS = storage_numbers(fs, "T_BS")
        T_BS = T_BS.reshape(4, 4) if T_BS is not None and T_BS.size == 16 else np.eye(4)
        t = self.t_ns * 1e-9
        body = mav / "state_groundtruth_estimate0" / "data.csv"
        tum = sorted(self.root.glob("groundtruth*.txt"))
        if body.is_file():
            a = np.asarray(_numbers(body), np.float64)  # t_ns, p xyz, q wxyz, ...
            tg = a[:, 0] * 1e-9
            T = np.stack([make_T(quat_xyzw_to_rot(r[[5, 6, 7, 4]]), r[1:4]) @ T_BS for r in a])
            self.poses = self._match(t, tg, T)
        elif tum:
            tg, T = _pose_rows_tum(_numbers(tum[0]))
            self.poses = self._match(t, tg, T)

    def _match(self, t, tg, T) -> np.ndarray:
        order = np.argsort(tg)
        j = _nearest(t, tg[order], max_dt=0.5 / self.rate_hz)
        out = np.full((len(t), 4, 4), np.nan)
        out[j >= 0] = T[order][j[j >= 0]]
        return out


class KITTI(PosedLayout):
    """KITTI odometry: ``image_0/`` (gray, cam0) or ``image_2/`` (colour, cam2), ``times.txt``, ``calib.txt``
    (``P0:`` / ``P2:``); poses of cam0 from ``poses.txt`` beside them or ``../../poses/NN.txt``."""

    layout, rate_hz = "kitti", 10.0

    def __init__(self, root, camera: int | None = None):
        super().__init__(root)
        cams = [c for c in (2, 0, 3, 1) if (self.root / f"image_{c}").is_dir()] if camera is None else [camera]
        if not cams or not (self.root / f"image_{cams[0]}").is_dir():
            raise SourceError(f"{str(self.root)!r}: no image_0/ or image_2/ (KITTI odometry layout)")
        cam = cams[0]
        self.images = sorted(p for p in (self.root / f"image_{cam}").glob("*") if p.suffix.lower() in IMAGE_EXT)
        if not self.images:
            raise SourceError(f"{str(self.root / f'image_{cam}')!r} holds no images")
        times = self.root / "times.txt"
        if times.is_file():
            t = np.asarray(_numbers(times), np.float64).reshape(-1)
            if len(t) < len(self.images):
                raise SourceError(f"{str(times)!r} has {len(t)} times for {len(self.images)} images")
            self.t_ns = np.round(t[: len(self.images)] * 1e9).astype(np.int64)
        else:
            self.t_ns = np.round(np.arange(len(self.images)) * 1e9 / self.rate_hz).astype(np.int64)
        calib = {}
        for ln in (self.root / "calib.txt").read_text().splitlines() if (self.root / "calib.txt").is_file() else []:
            if ":" in ln:
                k, v = ln.split(":", 1)
                calib[k.strip()] = np.array([float(x) for x in v.split()])
        P = calib.get(f"P{cam}")
        if P is None or len(P) != 12:
            raise SourceError(f"{str(self.root / 'calib.txt')!r}: no 'P{cam}:' row of 12 numbers")
        P = P.reshape(3, 4)
        self.K_px = P[:, :3].copy()
        # P_c = K [I | t_c]: camera c sits at -t_c in the rectified cam0 frame
        T_cam0_cam = make_T(np.eye(3), -np.linalg.solve(self.K_px, P[:, 3]))
        pf = self.root / "poses.txt"
        if not pf.is_file():
            pf = self.root.parent.parent / "poses" / f"{self.root.name}.txt"
        if pf.is_file():
            a = np.asarray(_numbers(pf), np.float64)
            if a.ndim != 2 or a.shape[1] != 12:
                raise SourceError(f"{str(pf)!r}: KITTI poses are rows of 12 numbers (3x4, row-major)")
            T0 = np.tile(np.eye(4), (len(a), 1, 1))
            T0[:, :3, :] = a.reshape(-1, 3, 4)
            poses = np.full((len(self.images), 4, 4), np.nan)
            n = min(len(a), len(self.images))
            poses[:n] = T0[:n] @ T_cam0_cam
            # world = cam0's first frame, as KITTI's ground truth is
            self.poses = poses


class TUMRGBD(PosedLayout):
    """TUM RGB-D: ``rgb.txt``, ``depth.txt`` (associated by time within 20 ms), ``groundtruth.txt``;
    intrinsics and distortion of the freiburg camera named in the folder (else the dataset's defaults)."""

    layout, rate_hz = "tum", 30.0

    def __init__(self, root):
        super().__init__(root)

        def listing(name):
            f = self.root / name
            if not f.is_file():
                return np.zeros(0), []
            t, files = [], []
            for ln in f.read_text().splitlines():
                if ln.startswith("#") or not ln.strip():
                    continue
                a, b = ln.split()[:2]
                t.append(float(a))
                files.append(self.root / b)
            return np.array(t), files

        t_rgb, self.images = listing("rgb.txt")
        if not self.images:
            raise SourceError(f"{str(self.root)!r}: rgb.txt is missing or empty (TUM RGB-D layout)")
        self.t_ns = np.round(t_rgb * 1e9).astype(np.int64)
        cam = next((c for k, c in TUM_CAMERAS.items() if k in self.root.name), TUM_DEFAULT)
        self.K_px = _K(*cam[0])
        t_d, dfiles = listing("depth.txt")
        if dfiles:
            j = _nearest(t_rgb, t_d, 0.02)
            self.depths = [dfiles[k] if k >= 0 else None for k in j]
            self.depth_scale = 1.0 / 5000.0
        first = imread_rgb(self.images[0])
        if first is None:
            raise SourceError(f"{str(self.images[0])!r} is unreadable")
        self._set_undistort((first.shape[1], first.shape[0]), np.array(cam[1]))
        gtf = self.root / "groundtruth.txt"
        if gtf.is_file():
            tg, T = _pose_rows_tum(_numbers(gtf))
            j = _nearest(t_rgb, tg, 0.02)
            self.poses = np.full((len(t_rgb), 4, 4), np.nan)
            self.poses[j >= 0] = T[j[j >= 0]]


READERS = {"sevenscenes": SevenScenes, "tartanair": TartanAir, "euroc": EuRoC, "kitti": KITTI, "tum": TUMRGBD}


def detect_layout(root: Path) -> str | None:
    """The layout a folder is in, or None for a plain folder of images."""
    root = Path(root)
    if any(root.glob("frame-*.color.*")):
        return "sevenscenes"
    if (root / "image_left").is_dir():
        return "tartanair"
    if (root / "mav0" / "cam0" / "data.csv").is_file() or (root / "cam0" / "data.csv").is_file():
        return "euroc"
    if any((root / f"image_{c}").is_dir() for c in range(4)) and (root / "calib.txt").is_file():
        return "kitti"
    if (root / "rgb.txt").is_file():
        return "tum"
    return None


def parse_range(spec: str) -> tuple[str, int | None, int | None, int | None]:
    """``DIR[@A:B[:S]]`` -> (DIR, A, B, S); a bare ``DIR`` selects everything."""
    m = re.fullmatch(r"(.*)@(-?\d*):(-?\d*)(?::(-?\d*))?", spec)
    if not m:
        return spec, None, None, None
    a, b, s = (int(g) if g else None for g in m.group(2, 3, 4))
    return m.group(1), a, b, s


def open_layout(spec: str, layout: str | None = None) -> PosedLayout:
    """A dataset folder (``DIR[@A:B[:S]]``) as a ``PosedLayout``; ``layout`` forces one of LAYOUTS."""
    root, a, b, step = parse_range(spec)
    path = Path(root)
    if not path.is_dir():
        raise SourceError(f"{root!r} is not a folder")
    name = layout or detect_layout(path)
    if name is None:
        raise SourceError(f"{root!r} is in none of the dataset layouts {LAYOUTS}; pass --layout NAME")
    if name not in READERS:
        raise SourceError(f"unknown layout {name!r}; one of {LAYOUTS} (or 'folder')")
    src = READERS[name](path)
    return src.select(a, b, step) if (a, b, step) != (None, None, None) else src
