"""Camera calibrations and undistortion to a pinhole, for any frame source.

``load_calibration(path)`` reads the files robotics users calibrate into,
with OpenCV's own ``FileStorage`` (no YAML library needed):

- ROS ``camera_info`` YAML (``camera_calibration``, ``camera_info_manager``):
  ``image_width``, ``image_height``, ``camera_matrix: {data: [...]}``,
  ``distortion_model``, ``distortion_coefficients: {data: [...]}``;
- OpenCV's calibration output (YAML, XML or JSON): ``camera_matrix`` or
  ``K`` as an ``opencv-matrix``, ``distortion_coefficients`` or ``D``,
  ``image_width`` / ``image_height``;
- Kalibr camchains (``cam0: {camera_model, intrinsics: [fu, fv, pu, pv],
  distortion_model: radtan | equidistant, distortion_coeffs, resolution}``;
  the first camera unless ``FILE#camN``) and EuRoC's ``sensor.yaml``.

``Undistorter`` maps a frame onto a pinhole of the calibration's resolution
with square pixels and every output pixel valid (the model has never seen
anisotropic pixels or black borders); the dataset layouts, ROS bags, OAK
cameras and ``Calibrated`` (any other source) share it, so ``focal_px`` is
known before the first frame.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from abot_edge.errors import SourceError
from abot_edge.source import Frame, FrameSource

FISHEYE_MODELS = ("equidistant", "fisheye", "equi", "kannala_brandt")
PINHOLE_MODELS = ("plumb_bob", "radtan", "rational_polynomial", "radial-tangential", "none", "")
ASPECT_TOL = 0.01


@dataclass(frozen=True)
class Calibration:
    """A camera's intrinsics ``K`` ``[3, 3]`` and distortion ``D`` (OpenCV's
    order; fisheye: k1..k4) at the resolution ``size`` = ``(w, h)``."""

    K: np.ndarray
    D: np.ndarray = field(default_factory=lambda: np.zeros(0))
    size: tuple[int, int] | None = None
    fisheye: bool = False
    origin: str = ""

    def __post_init__(self):
        K = np.asarray(self.K, np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise SourceError(f"{self.origin or 'calibration'}: K must be a 3x3 matrix with positive focal lengths")
        D = np.asarray(self.D, np.float64).ravel()
        if not np.isfinite(D).all():
            raise SourceError(f"{self.origin or 'calibration'}: distortion coefficients must be finite")
        if self.fisheye and len(D) < 4:
            raise SourceError(f"{self.origin or 'calibration'}: a fisheye (equidistant) model needs k1..k4")
        if not self.fisheye and len(D) not in (0, 4, 5, 8, 12, 14):
            raise SourceError(
                f"{self.origin or 'calibration'}: {len(D)} distortion coefficients; OpenCV's pinhole model takes "
                "4, 5, 8, 12 or 14 (k1 k2 p1 p2 [k3 ...])"
            )
        if self.size is not None and (len(self.size) != 2 or min(self.size) < 2):
            raise SourceError(f"{self.origin or 'calibration'}: image size {self.size} is not a width and a height")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "D", D)
        if self.size is not None:
            object.__setattr__(self, "size", (int(self.size[0]), int(self.size[1])))

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.D))

    def at(self, w: int, h: int) -> np.ndarray:
        """``K`` for frames of ``w x h`` (the same camera, resized: the aspect
        must match the calibration's; raises ``SourceError`` otherwise)."""
        if self.size is None or self.size == (w, h):
            return self.K.copy()
        cw, ch = self.size
        if abs((w / h) / (cw / ch) - 1) > ASPECT_TOL:
            raise SourceError(
                f"{self.origin or 'the calibration'} is of {cw}x{ch} images; frames of {w}x{h} have another aspect "
                "ratio (cropped?): calibrate the camera at the resolution it streams"
            )
        s = np.array([[w / cw], [h / ch], [1.0]])
        K = self.K * s
        K[0, 2], K[1, 2] = (self.K[0, 2] + 0.5) * w / cw - 0.5, (self.K[1, 2] + 0.5) * h / ch - 0.5
        return K

    def to_dict(self) -> dict:
        return {
            "K": self.K.tolist(),
            "D": self.D.tolist(),
            "size": None if self.size is None else list(self.size),
            "model": "fisheye" if self.fisheye else "pinhole",
            "origin": self.origin,
        }


def pinhole_of(calib: Calibration, w: int, h: int) -> np.ndarray:
    """The undistorted pinhole ``K`` ``[3, 3]`` of frames of ``w x h``: square
    pixels (the larger focal of the all-valid pinhole, about the principal
    point), or the calibration's own ``K`` where there is no distortion."""
    K = calib.at(w, h)
    if not calib.distorted:
        return K
    if calib.fisheye:
        Kn = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, calib.D[:4], (w, h), np.eye(3), balance=0.0)
    else:
        Kn, _ = cv2.getOptimalNewCameraMatrix(K, calib.D, (w, h), 0.0, (w, h))
    f = float(max(Kn[0, 0], Kn[1, 1]))
    return np.array([[f, 0, K[0, 2]], [0, f, K[1, 2]], [0, 0, 1.0]])


class Undistorter:
    """Frames of any size of a calibrated camera -> undistorted pinhole frames
    at ``size`` (the calibration's resolution unless given), ``K`` known up
    front; one ``cv2.remap`` per frame (a plain resize, or nothing, where
    there is no distortion)."""

    def __init__(self, calib: Calibration, size: tuple[int, int] | None = None):
        self.calib = calib
        self.size = size or calib.size
        if self.size is None:
            raise SourceError(f"{calib.origin or 'the calibration'} does not say its image size")
        self.K = pinhole_of(calib, *self.size)
        self._maps: dict[tuple[int, int], tuple] = {}

    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])

    def __call__(self, img: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """One frame (or, with ``cv2.INTER_NEAREST``, a depth map) ``[h, w, ...]`` -> ``[H, W, ...]``."""
        h, w = img.shape[:2]
        W, H = self.size
        if not self.calib.distorted:
            if (w, h) == (W, H):
                return img
            self.calib.at(w, h)  # the aspect check
            if interpolation == cv2.INTER_LINEAR and w > W:
                interpolation = cv2.INTER_AREA
            return cv2.resize(img, (W, H), interpolation=interpolation)
        maps = self._maps.get((w, h))
        if maps is None:
            K_in, D = self.calib.at(w, h), self.calib.D
            if self.calib.fisheye:
                maps = cv2.fisheye.initUndistortRectifyMap(K_in, D[:4], np.eye(3), self.K, (W, H), cv2.CV_32FC1)
            else:
                maps = cv2.initUndistortRectifyMap(K_in, D, None, self.K, (W, H), cv2.CV_32FC1)
            self._maps[(w, h)] = maps
        return cv2.remap(img, *maps, interpolation)


def write_camera_info(path: str | Path, K: np.ndarray, size: tuple[int, int], name: str = "camera") -> None:
    """A pinhole without distortion (frames already undistorted) as a ROS
    camera_info YAML that ``load_calibration`` (and ROS) read back."""
    K = np.asarray(K, np.float64)
    P = np.hstack([K, np.zeros((3, 1))])

    def row(a):
        return "[" + ", ".join(repr(float(v)) for v in np.ravel(a)) + "]"

    Path(path).write_text(
        f"image_width: {int(size[0])}\nimage_height: {int(size[1])}\ncamera_name: {name}\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {row(K)}\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.0, 0.0, 0.0, 0.0, 0.0]\n"
        f"rectification_matrix:\n  rows: 3\n  cols: 3\n  data: {row(np.eye(3))}\n"
        f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: {row(P)}\n"
    )


def _kalibr_indent(text: str) -> str:
    """Block sequences written at their key's own indentation (as Kalibr and
    PyYAML write them) indented one step, for OpenCV's YAML parser."""
    out, key_indent = [], None
    for ln in text.splitlines():
        item = re.match(r"^(\s*)- ", ln)
        if item and key_indent is not None and len(item.group(1)) == key_indent:
            ln = "  " + ln
        elif not item:
            key = re.match(r"^(\s*)[^\s#][^:]*:\s*$", ln)
            key_indent = len(key.group(1)) if key else None
        out.append(ln)
    return "\n".join(out) + "\n"


def _numbers(node) -> np.ndarray | None:
    """A FileNode holding numbers: an opencv-matrix, a ``{data: [...]}`` map or a sequence."""
    if node is None or node.empty() or node.isNone():
        return None
    if node.isMap():
        if node.getNode("data").isSeq() and node.getNode("dt").empty():
            node = node.getNode("data")
        else:
            m = node.mat()
            return None if m is None else np.asarray(m, np.float64).ravel()
    if node.isSeq():
        vals = []
        for i in range(node.size()):
            sub = node.at(i)
            if sub.isSeq():  # rows of a matrix
                vals.extend(sub.at(j).real() for j in range(sub.size()))
            elif sub.isReal() or sub.isInt():
                vals.append(sub.real())
            else:
                return None
        return np.array(vals, np.float64)
    if node.isReal() or node.isInt():
        return np.array([node.real()])
    return None


def _first(node, *keys):
    for k in keys:
        sub = node.getNode(k)
        if not sub.empty() and not sub.isNone():
            return sub
    return None


def read_storage(path: str | Path) -> cv2.FileStorage:
    """A YAML / XML / JSON file opened with OpenCV's ``FileStorage`` (Kalibr's
    block sequences indented first); a clear ``SourceError`` for a file that
    is missing or does not parse."""
    p = Path(path)
    if not p.is_file():
        raise SourceError(f"calibration file {str(path)!r} does not exist")
    text = p.read_text(errors="replace")
    if p.suffix.lower() in (".yaml", ".yml") or not text.lstrip().startswith(("<", "{")):
        text = _kalibr_indent(text)
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        ok = fs.isOpened()
    except (cv2.error, SystemError) as e:
        msg = str(getattr(e, "__cause__", None) or e).strip().splitlines()[-1][:160]
        raise SourceError(f"calibration file {str(path)!r} does not parse ({msg})") from None
    if not ok:
        raise SourceError(f"calibration file {str(path)!r} does not parse (YAML, XML or JSON expected)")
    return fs


def storage_numbers(fs: cv2.FileStorage, key: str) -> np.ndarray | None:
    """The numbers under a top-level ``key`` (a sequence, ``{data: [...]}``, an opencv-matrix), or None."""
    return _numbers(_first(fs.root(), key))


def load_calibration(spec: str | Path) -> Calibration:
    """A calibration file (``FILE`` or ``FILE#camN`` for one camera of a
    Kalibr camchain) -> ``Calibration``; a clear ``SourceError`` for a file
    that is missing, does not parse or lacks the intrinsics."""
    spec = str(spec)
    path, _, cam = spec.partition("#") if "#" in spec and not Path(spec).exists() else (spec, "", "")
    fs = read_storage(path)
    root = fs.root()
    if cam:
        node = root.getNode(cam)
        if not node.isMap():
            raise SourceError(f"{path!r} has no camera {cam!r} (cameras: {', '.join(root.keys()) or 'none'})")
    elif _first(root, "camera_matrix", "K", "intrinsics", "cameraMatrix") is None:
        cams = [k for k in root.keys() if root.getNode(k).isMap() and _first(root.getNode(k), "intrinsics", "K")]
        if not cams:
            raise SourceError(
                f"{path!r} holds no camera intrinsics (camera_matrix / K / intrinsics): a ROS camera_info YAML, "
                "an OpenCV calibration file or a Kalibr camchain is expected"
            )
        node, cam = root.getNode(cams[0]), cams[0]
    else:
        node = root
    origin = f"{path}#{cam}" if cam else path
    mat = _numbers(_first(node, "camera_matrix", "K", "cameraMatrix"))
    if mat is not None:
        if mat.size != 9:
            raise SourceError(f"{origin}: the camera matrix has {mat.size} numbers, not 9")
        K = mat.reshape(3, 3)
    else:
        fc = _numbers(_first(node, "intrinsics"))
        if fc is None or fc.size != 4:
            raise SourceError(f"{origin}: 'intrinsics' must be [fu, fv, pu, pv]")
        K = np.array([[fc[0], 0, fc[2]], [0, fc[1], fc[3]], [0, 0, 1.0]])
    D = _numbers(_first(node, "distortion_coefficients", "D", "distortion_coeffs", "dist_coeffs", "distCoeffs"))
    model_node = _first(node, "distortion_model")
    model = model_node.string().strip().lower() if model_node is not None else ""
    cam_model = _first(node, "camera_model")
    if cam_model is not None and cam_model.string().strip().lower() not in ("pinhole", ""):
        raise SourceError(
            f"{origin}: camera model {cam_model.string()!r} is not supported (pinhole with radtan or equidistant)"
        )
    if model not in FISHEYE_MODELS + PINHOLE_MODELS:
        raise SourceError(
            f"{origin}: distortion model {model!r} is not supported ({', '.join(PINHOLE_MODELS[:4])}, "
            f"{', '.join(FISHEYE_MODELS)})"
        )
    size = None
    res = _numbers(_first(node, "resolution"))
    if res is not None and res.size == 2:
        size = (int(res[0]), int(res[1]))
    else:
        wn, hn = _first(node, "image_width", "width"), _first(node, "image_height", "height")
        if wn is not None and hn is not None and wn.real() > 0 and hn.real() > 0:
            size = (int(wn.real()), int(hn.real()))
    return Calibration(K, np.zeros(0) if D is None else D, size, model in FISHEYE_MODELS, origin)


class Calibrated(FrameSource):
    """Any source's frames undistorted by a ``Calibration`` (``Undistorter``:
    frames come out at the calibration's resolution, ``focal_px`` its
    pinhole's). Timestamps, indices, ``live`` and the source's ``stats``
    pass through; a frame of another aspect ratio stops the stream with a
    ``SourceError`` that says so."""

    def __init__(self, source: FrameSource, calib: Calibration):
        if getattr(source, "focal_px", None):
            raise SourceError(
                f"{type(source).__name__} carries its own intrinsics; a calibration file is for videos, image "
                "folders, cameras and bags"
            )
        self.source, self.calib = source, calib
        self.undistort = Undistorter(calib)
        self.live = getattr(source, "live", False)
        self.stats = getattr(source, "stats", {})
        self.stats["calibration"] = {**calib.to_dict(), "K_pinhole": self.undistort.K.tolist()}

    @property
    def intrinsics(self) -> np.ndarray:
        return self.undistort.K.copy()

    def open(self) -> Calibrated:
        self.source.open()
        return self

    def close(self) -> None:
        self.source.close()

    def __iter__(self):
        for f in self.source:
            yield Frame(self.undistort(f.image), f.t_ns, f.index)
