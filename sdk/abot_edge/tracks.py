"""Track refinement: the model's relative pose corrected by KLT tracks.

Per frame pair: Shi-Tomasi corners of the previous frame tracked into the
current one (pyramidal Lucas-Kanade, forward-backward checked), lifted to 3D
with the model's own depth of the previous frame, then a few Gauss-Newton
steps on their reprojection error in the current frame with the model's
pose as a prior. The model's depth is wrong by tens of percent, and the
error has structure (streets worst), so each point's depth is a noise
term, not a fact: its 2x2 pixel covariance is
``sigma_px^2 I + (depth_rel z)^2 j j^T`` with ``j = d uv / d z`` (zero for a
pure rotation), fixed at the model's pose for the whole solve (re-evaluated
at each iterate, a larger translation widens every covariance and looks
cheaper: the solve ran away by degrees). ``depth_rel`` 8, chosen on
validation sequences (docs/training_log.md): at 1 the street depth's structured error leaked
into a steady yaw drift (0.06 deg/frame); from 4 up the rotation comes out
of the epipolar geometry and the depth only breaks ties.

The prior on the model's translation is loose along its own direction (its
step *length* is its weakest output: a third of the truth on held-out
drives) and tight across it (0.05 x the step, also chosen on validation
sequences: at 0.3 a lateral slip of the translation traded against yaw and
left street walks drifting). ``sigma_px`` 1 with ``gate`` 3 (chosen on
validation): the same pixel thresholds as the earlier 0.5 px / 6, but the
tracks weigh a quarter as much against the prior. Their errors are
correlated (one texture, one lens), so as independent 0.5-px measurements
they outvoted the model on street walks, where the parallax is small
(validation RPE_t 0.016 / 0.023 / 0.028 -> 0.013 / 0.019 / 0.020, level
with the bare model).

Modes: ``rotation`` keeps the refined rotation and the model's translation
(in the previous frame); ``direction`` the refined translation direction at
the model's step length (``run``'s default: the best of the three on the
validation and the held-out means); ``full`` the refined translation too
(right where the depth is: fields, rooms seen from a distance, and on
recorded motion that changes speed, where the model's own step length does
not follow; wrong on the simulator's fast constant-speed drives). The
figures per mode are in ``models/MODEL_CARD.md``.

Wide baselines (keyframes, dropped frames, a low camera rate, a fast turn):
the solve starts at the model's pose, and a rotation the model got several
degrees wrong puts most tracks outside the mistrack bound and holds the
solve near the model (0.5-1.4 deg left of a 6-deg error). Where fewer than
``anchor_below`` of the tracks agree with the model's pose, a PnP-RANSAC fit
of the tracks on the model's depth becomes the pose the solve starts from
and the prior's centre (the model's step length kept, except in ``full``)
when it explains clearly more tracks and its rotation explains the tracks
without depth at least as well as the start's (``anchor_epipolar``): on
real footage the model's depth can be wrong enough for PnP to find a
rotation 12-19 deg off on a third of the tracks (TartanAir's every second
frame), which the previous step's rotation then carried for several frames.

The model's step direction is a prior, not a measurement, on real handheld
and fast footage (it points forward; docs/training_log.md), and a wrong
direction held by the tight prior across it bends the rotation: on
TartanAir the refined rotation was 2.1 deg off (median) with the model's
direction and 0.5 with the true one. Where the tracks show enough parallax
for their own essential matrix to fix a direction, and that direction is
far from the model's and explains the tracks clearly better than the
model's does at any rotation, it replaces the model's in the prior
(``TrackConfig.direction``, default ``"tracks"``; the model's step length
kept). Judged at the essential matrix's own rotation the model's direction
lost to a yaw taken for a sideways step on the simulator's street drives;
at the rotation that suits it best it does not, and the consecutive
15-fps sequences, where the model's direction is right, never switch
(docs/evaluation.md). Where the essential matrix cannot say (too little
parallax, too few inliers, a direction the model's fits as well), the
previous step's direction is the better guess on real footage: it becomes
the prior's where it fits the tracks better than the model's (each at the
rotation that suits it best), and the tests above start from it. Likewise
the previous step's rotation (a constant angular velocity) is the pose the
solve starts from, and the prior's centre, where it leaves the tracks less
motion than the model's rotation does (``TrackConfig.rotation_previous``):
on real footage unlike its training the model's rotation is the noisier
guess (TartanAir: 2.3 deg per frame of yaw noise).

The window depth: the model's depth is a prior with the wrong shape on real
footage (a tilt, a room's far wall), and with ``depth_rel`` 8 the solve
hardly uses it. The previous frame's corners are tracked back into the frame
``window_frames`` before it (10: the oldest of the model's KV window) and
triangulated with the trajectory's own poses between the two; where at
least ``window_min_points`` triangulate well (``window_depth``) and the
camera moved at least ``window_min_angle_deg`` off its optical axis between
them, the solve lifts those corners on that depth (in the model depth's
units, each with its own standard deviation) instead. Forwards (a car, a
walking robot) the corners near the focus of expansion have no parallax,
the trajectory's degree of error moves that point by more pixels than the
rest triangulate with, and the model's forward direction is right: there
it stays off (measured on the simulator's drives and walks, where the
window cost RPE_t; docs/evaluation.md). The same triangulation can also
give the step length metres: ``TrackConfig.window_scale_tau_s`` (off by
default). numpy + OpenCV only.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .se3 import inv_T, skew, so3_exp

MODES = ("rotation", "direction", "full")
DIRECTIONS = ("tracks", "model")
WINDOW_FRAMES = 10  # the oldest frame of the model's KV window (11 frames) before the previous one
MIN_GEOMETRY_TRACKS = 15  # the fewest tracks an essential matrix or a rotation is judged on


@dataclass(frozen=True)
class TrackConfig:
    """Corners: up to ``max_corners`` Shi-Tomasi corners of at least
    ``quality`` of the strongest, ``min_distance_px`` apart; where that finds
    fewer than ``few_corners`` (a low-texture frame: bare walls, a road) the
    frame is searched again down to ``quality_few`` (0: never).

    ``sigma_px``: tracking noise (px). ``depth_rel``: the model depth's
    relative standard deviation. The model pose's standard deviations:
    ``prior_rot_rad`` per axis; across its translation direction
    ``prior_trans_rel`` x step length + ``prior_trans_m``, along it
    ``prior_length_rel`` x step length + ``prior_trans_m``. ``gate``: Huber
    threshold on the Mahalanobis residual; tracks beyond ``4 x gate`` at the
    model pose are dropped as mistracks.

    The parallax check (modes ``rotation`` and ``direction``, which keep the
    model's step length): the tracks' median parallax (their motion left
    after the refined rotation) against the median the model's step would
    make on its own depth. Where that step would move them at least
    ``parallax_min_px`` but they moved less than ``parallax_ratio`` of it
    (a stopped car that the model still sees driving), the step shrinks by
    ``observed / (parallax_ratio x expected)``; 0 turns the check off. Tracks
    that move no more than a still camera's do (``still_px``) make the step
    zero: real handheld footage moves more on all but a few percent of its
    frames (7-Scenes: 5th percentile 0.135 px), while a real still camera's
    track noise (EuRoC) is 0.07-0.21 px, so some of its frames still pass
    (docs/training_log.md).

    The anchor (see the module docstring): where fewer than ``anchor_below``
    of the tracks land within the mistrack bound's pixels (``4 gate
    sigma_px``) of where the model's pose puts them, PnP-RANSAC on
    them (``anchor_px`` reprojection threshold) replaces the model's pose as
    the solve's start and the prior's centre when its inliers are at least
    ``min_tracks`` and 1.5x the tracks the model's pose kept and, with
    ``anchor_epipolar`` (on by default), its rotation's epipolar fit to the
    tracks (``rotation_fit_px2``: the direction that suits it best, no
    depth) is no worse than the start's; 0 turns it off. Where fewer than
    ``min_tracks`` tracks lie within the mistrack bound of the start all the
    same (a rotation many degrees off on a frame with few tracks), with
    ``rescue_essential`` (on by default) the tracks' essential matrix's pose
    (its rotation and direction at the start's step length) becomes the
    start if enough lie within the bound of it; else the model's pose comes
    back unchanged, as it does without the rescue.

    ``direction``: the direction the prior holds the translation to:
    ``"tracks"`` (the default; see the module docstring) the tracks'
    essential matrix's where its RANSAC keeps at least
    ``direction_min_inliers`` of the tracks, their parallax after its
    rotation is at least ``direction_parallax_px`` (median), its direction
    is more than ``direction_min_deg`` from the model's and fits the tracks
    at least twice as well (Sampson distance) as the model's at the
    rotation that suits the model's best (and, where
    ``direction_homography_max`` > 0, a homography explains fewer than that
    share of its inliers: off by default), at the model's step length,
    else the model's; ``"model"`` always the model's own. With
    ``direction_previous`` (on by default, ``"tracks"`` only), the
    direction those tests start from is the previous step's instead of the
    model's where it fits the tracks better at the rotation that suits it
    best (``direction_fit_px2`` from the model's rotation): a camera's motion
    changes little from one frame to the next, and on real footage the
    model's direction is the weaker guess. Measured on the real recordings
    (consecutive and wide-baseline) and the simulator's tables in
    docs/evaluation.md.

    ``rotation_previous`` (on by default): the previous step's rotation (a
    constant angular velocity) replaces the model's as the pose the solve
    starts from and the prior's centre where it leaves the tracks less
    motion (``rotation_parallax_px``, median) than the model's does.

    The window depth (see the module docstring): ``window_frames`` back
    (0: off), a corner's depth held where it triangulates to at most
    ``window_depth_rel_max`` relative error at ``window_sigma_px`` of track
    noise, reprojects within twice that, and is within ``window_ratio`` of
    the model's depth after the median scale; used where at least
    ``window_min_points`` corners hold it and the motion between the two
    frames is at least ``window_min_angle_deg`` off the optical axis.

    ``full_view``: the tracks run on the camera's whole field of view, not
    only on the window of it the model sees (a 4:3 camera's top and bottom
    eighths, 46% of a KITTI frame's width): ``True``, ``False`` or
    ``"auto"`` (the default: where the window shows less than
    ``full_view_auto_share`` of the frame, ``whole_view``); where the tracks
    inside the window moved at least ``full_view_min_px`` (median; a wide
    baseline, a fast camera) those outside it join the essential matrix,
    the rotation and direction tests, the anchor's epipolar check and the
    solve, at the median depth of those inside and the same ``depth_rel``
    (the solve hardly uses depth), but not the anchor's PnP, the window
    depth or the parallax check, which need the model's depth. On real
    frames cut to KITTI's 3.3:1 (54% of the width in the window) it more
    than halves ATE; on 4:3 cameras (75%) it lowers RPE_t and RPE_r on wide
    baselines and keeps ATE level, hence the share of 0.8: 4:3 and wider
    get the whole view, 3:2, EuRoC's 752x480 and 16:9 the window
    (docs/evaluation.md, "The camera's whole field of view").

    ``gain_match`` (0: off): an exposure step breaks the brightness
    constancy LK assumes (a 30% step loses 93% of the tracks on a textured
    pair, the rest 0.9 px off). Where the tracked corners' 7x7 means say the
    current image is more than this share brighter or darker than the
    previous one (the images' means where fewer than 8 tracks survived), the
    corners are tracked again on the current image scaled back, and that
    pass is kept where more tracks survive it. On the recordings here it
    changes little (eleven 4:3 sets level, TartanAir 0.524 -> 0.507 m);
    under a simulated exposure walk it keeps the pipeline near its figures
    without one (docs/evaluation.md, "Exposure changes"). The window
    depth's back-tracking does not use it.

    ``window_scale_tau_s`` (0: off, the default): metres for the step length
    from the model's depth. Where the solve lifts the corners on the window
    depth (the same gate: sideways motion only), the median ratio of the
    depth they triangulate with the trajectory's poses to the model's depth
    says how many times too long the trajectory's steps over the window were; the
    step filter (``stepfilter.StepLengthFilter.rescale``) puts the inverse
    on every step length from then on, set by the first measurement and
    followed with this time constant. The metres are then the model depth's
    (docs/evaluation.md: 7-Scenes' steps 2.9-7.5x too long over 40-frame
    stretches -> 0.67-1.85x; in a simulated room, where the model's depth is
    1.65x too near, 0.54-0.65x)."""

    mode: str = "direction"
    max_corners: int = 400
    quality: float = 0.01
    few_corners: int = 100
    quality_few: float = 0.001
    min_distance_px: int = 5
    window_px: int = 15
    levels: int = 3
    fb_px: float = 0.5
    sigma_px: float = 1.0
    depth_rel: float = 8.0
    prior_rot_rad: float = 0.012
    prior_trans_rel: float = 0.05
    prior_trans_m: float = 0.005
    prior_length_rel: float = 3.0
    gate: float = 3.0
    iterations: int = 6
    min_tracks: int = 12
    parallax_ratio: float = 0.3
    parallax_min_px: float = 0.3
    still_px: float = 0.1
    anchor_below: float = 0.5
    anchor_px: float = 2.0
    anchor_epipolar: bool = True
    rescue_essential: bool = True
    direction: str = "tracks"
    direction_parallax_px: float = 1.5
    direction_min_deg: float = 30.0
    direction_min_inliers: float = 0.4
    direction_previous: bool = True
    rotation_previous: bool = True
    direction_homography_max: float = 0.0
    max_scale: int = 1
    full_view: bool | str = "auto"
    full_view_min_px: float = 3.0
    full_view_auto_share: float = 0.8
    gain_match: float = 0.05
    window_frames: int = WINDOW_FRAMES
    window_sigma_px: float = 0.5
    window_depth_rel_max: float = 0.3
    window_ratio: float = 3.0
    window_min_points: int = 30
    window_min_angle_deg: float = 30.0
    window_scale_tau_s: float = 0.0

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"unknown {self.mode=}; one of {MODES}")
        if self.direction not in DIRECTIONS:
            raise ValueError(f"unknown {self.direction=}; one of {DIRECTIONS}")
        if not (isinstance(self.max_scale, int) and 1 <= self.max_scale <= 8):
            raise ValueError(f"max_scale={self.max_scale!r} must be an integer from 1 to 8")
        if not (isinstance(self.window_frames, int) and 0 <= self.window_frames <= 64):
            raise ValueError(f"window_frames={self.window_frames!r} must be an integer from 0 (off) to 64")
        if not (np.isfinite(self.window_scale_tau_s) and self.window_scale_tau_s >= 0):
            raise ValueError(f"window_scale_tau_s={self.window_scale_tau_s!r} must be seconds >= 0 (0: off)")
        if self.window_scale_tau_s > 0 and self.window_frames == 0:
            raise ValueError("window_scale_tau_s needs the window depth (window_frames > 0)")
        if not (isinstance(self.few_corners, int) and self.few_corners >= 0):
            raise ValueError(f"few_corners={self.few_corners!r} must be a whole number of corners (0: never)")
        if self.few_corners and not (0 < self.quality_few <= self.quality):
            raise ValueError(f"quality_few={self.quality_few!r} must be in (0, quality={self.quality}]")
        if not (0 <= self.direction_min_inliers <= 1):
            raise ValueError(
                f"direction_min_inliers={self.direction_min_inliers!r} must be a share of the tracks in [0, 1]"
            )
        if not (isinstance(self.full_view, (bool, np.bool_)) or self.full_view == "auto"):
            raise ValueError(f"full_view={self.full_view!r} must be True, False or 'auto'")
        if not (np.isfinite(self.gain_match) and self.gain_match >= 0):
            raise ValueError(f"gain_match={self.gain_match!r} must be a share >= 0 (0: off)")
        if not (0 <= self.full_view_auto_share <= 1):
            raise ValueError(f"full_view_auto_share={self.full_view_auto_share!r} must be a share in [0, 1]")
        if not (np.isfinite(self.full_view_min_px) and self.full_view_min_px >= 0):
            raise ValueError(f"full_view_min_px={self.full_view_min_px!r} must be pixels >= 0")
        if not (0 <= self.direction_homography_max):
            raise ValueError(f"direction_homography_max={self.direction_homography_max!r} must be >= 0 (0: off)")

    def scale_for(self, h: int, w: int, H: int, W: int) -> int:
        """The factor over the ``H x W`` model input the tracks of a ``h x w``
        camera frame run at: as much of the camera's own resolution as it has
        (the whole factor ``1 / fit scale``, rounded down), at most ``max_scale``."""
        return int(max(1, min(self.max_scale, np.floor(min(h / H, w / W) + 1e-9))))

    def whole_view(self, h: int, w: int, H: int, W: int, fit: str) -> bool:
        """Whether a ``h x w`` camera frame fitted to the ``H x W`` input by
        ``fit`` is tracked on its whole view (``full_view``; ``"auto"``: the
        input's window shows less than ``full_view_auto_share`` of it)."""
        if self.full_view != "auto":
            return bool(self.full_view)
        from .preprocess import fit_geometry

        _, new_h, new_w, _, _ = fit_geometry(h, w, H, W, fit)
        return min(H, new_h) * min(W, new_w) < self.full_view_auto_share * new_h * new_w

    def as_dict(self) -> dict:
        return asdict(self)


def track_setting(
    mode: str | None,
    max_scale: int = 1,
    direction: str = "tracks",
    window: int = WINDOW_FRAMES,
    window_scale: float = 0.0,
    full_view: bool | str = "auto",
) -> str | TrackConfig | None:
    """The reconstructor's ``track_refine`` for a mode (None / "off": no
    tracks), a track resolution (``TrackConfig.max_scale``), the prior's
    direction (``TrackConfig.direction``), the window depth's reach
    (``TrackConfig.window_frames``, 0: off) and the time constant of the
    step length's gain from it (``TrackConfig.window_scale_tau_s``, 0: off)
    and whether the tracks see the camera's whole view
    (``TrackConfig.full_view``: True, False or "auto")."""
    if mode in (None, "off"):
        return None
    if (max_scale, direction, window, window_scale) == (1, "tracks", WINDOW_FRAMES, 0.0) and full_view == "auto":
        return mode
    return TrackConfig(
        mode,
        max_scale=max_scale,
        direction=direction,
        window_frames=window,
        window_scale_tau_s=float(window_scale),
        full_view=full_view,
    )


def to_gray_u8(frame: np.ndarray) -> np.ndarray:
    """Model input ``[H, W, 3]`` float RGB in [0, 1] -> ``[H, W]`` uint8."""
    import cv2

    return cv2.cvtColor(np.clip(frame * 255.0 + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)


@dataclass(frozen=True)
class TrackImage:
    """The grey image the tracks run on: the camera frame at ``scale``
    times the model input's resolution, with the input's window at
    ``origin`` (x, y, in its pixels; 0 where it is that window alone, not
    ``TrackConfig.full_view``)."""

    gray: np.ndarray
    scale: int = 1
    origin: tuple[int, int] = (0, 0)


def track_image(rgb: np.ndarray, H: int, W: int, fit: str, cfg: TrackConfig) -> TrackImage:
    """The ``TrackImage`` of a float RGB camera frame for an ``H x W`` model
    input fitted by ``fit`` (``preprocess.fit_to``): at ``cfg.scale_for``
    times the input, the whole frame where ``cfg.whole_view``, else the
    input's window."""
    from .preprocess import fit_resize, fit_to

    k = cfg.scale_for(rgb.shape[0], rgb.shape[1], H, W)
    if not cfg.whole_view(rgb.shape[0], rgb.shape[1], H, W, fit):
        return TrackImage(to_gray_u8(fit_to(rgb, k * H, k * W, fit)), k)
    whole, x0, y0 = fit_resize(rgb, k * H, k * W, fit)
    return TrackImage(to_gray_u8(whole), k, (x0, y0))


def _same_geometry(x, y) -> bool:
    """Two ``TrackImage``s of one size, scale and window."""
    return (
        isinstance(x, TrackImage)
        and isinstance(y, TrackImage)
        and x.gray.shape == y.gray.shape
        and (x.scale, tuple(x.origin)) == (y.scale, tuple(y.origin))
    )


def _lk_both_ways(g0: np.ndarray, g1: np.ndarray, p0: np.ndarray, cfg: TrackConfig, scale: int):
    """Pyramidal LK of the points ``p0`` ``[N, 1, 2]`` float32 from ``g0`` into
    ``g1`` and back: where they went and which came back to within ``fb_px``."""
    p1, ok = _lk(g0, g1, p0, cfg, scale)
    pb, ok2 = _lk(g1, g0, p1.astype(np.float32).reshape(-1, 1, 2), cfg, scale)
    back = np.linalg.norm(pb - p0.reshape(-1, 2), axis=1)
    return p1, ok & ok2 & (back < cfg.fb_px * scale)


def _lk(g0: np.ndarray, g1: np.ndarray, p0: np.ndarray, cfg: TrackConfig, scale: int):
    """One pyramidal LK pass of ``p0`` ``[N, 1, 2]`` float32 from ``g0`` into
    ``g1`` at the config's window and levels: ``([N, 2], found [N])``."""
    import cv2

    win = cfg.window_px * scale
    p1, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, winSize=(win, win), maxLevel=cfg.levels)
    return p1.reshape(-1, 2), st.ravel() == 1


def _track_gain(g0: np.ndarray, g1: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> float:
    """The brightness ratio of ``g1`` to ``g0`` where the tracks ``p0 -> p1``
    see the same surface: the median ratio of their 7x7 means."""
    import cv2

    if len(p0) < 8:  # the step lost nearly every track: the images' mean brightness instead
        m0, m1 = float(np.mean(g0)), float(np.mean(g1))
        return m1 / m0 if m0 >= 1.0 and m1 >= 1.0 else 1.0

    def at(g, p):  # the 7x7 mean at each point, the box filter straight from the uint8 image
        m = cv2.boxFilter(g, cv2.CV_32F, (7, 7))
        return cv2.remap(m, p[:, :1].astype(np.float32), p[:, 1:].astype(np.float32), cv2.INTER_LINEAR).ravel()

    a, b = at(g0, p0), at(g1, p1)
    use = (a > 8) & (a < 247) & (b > 8) & (b < 247)
    return float(np.median(b[use] / a[use])) if use.sum() >= 8 else 1.0


def _to_input(p: np.ndarray, scale: int, origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Pixels of the image at ``scale`` times the model input, whose window
    is at ``origin`` in it -> the input's (pixel centres: model pixel i is at
    i, so u = (u_s - x0 + 0.5) / s - 0.5)."""
    p = p.astype(np.float64) - np.asarray(origin, np.float64)
    return p if scale == 1 else (p + 0.5) / scale - 0.5


def klt_tracks(
    gray_prev: np.ndarray | TrackImage,
    gray_cur: np.ndarray | TrackImage,
    cfg: TrackConfig,
    scale: int = 1,
    origin: tuple[int, int] = (0, 0),
) -> tuple[np.ndarray, np.ndarray]:
    """Corners of ``gray_prev`` and where they went in ``gray_cur``: two
    ``[N, 2]`` float64 arrays in OpenCV pixel coordinates (pixel i's centre at
    i); only tracks that come back to within ``fb_px`` of their start.
    ``scale``: the images are the model input at ``scale`` times its size
    (``TrackConfig.scale_for``): the corner spacing, the window and
    ``fb_px`` scale with them, and the tracks come back in the model input's
    pixels; ``origin``: where the input's window is in the images (tracks
    outside it come back outside ``[0, W) x [0, H)``). Two ``TrackImage``s
    bring their own scale and origin. Two images of different sizes give no
    tracks."""
    import cv2

    empty = np.zeros((0, 2))
    if isinstance(gray_prev, TrackImage) or isinstance(gray_cur, TrackImage):
        if not _same_geometry(gray_prev, gray_cur):
            return empty, empty
        gray_prev, gray_cur, scale, origin = gray_prev.gray, gray_cur.gray, gray_cur.scale, gray_cur.origin
    if gray_prev.shape != gray_cur.shape:
        return empty, empty
    p0 = cv2.goodFeaturesToTrack(gray_prev, cfg.max_corners, cfg.quality, cfg.min_distance_px * scale)
    if cfg.few_corners and (p0 is None or len(p0) < cfg.few_corners):  # a low-texture frame: fainter corners too
        p0 = cv2.goodFeaturesToTrack(gray_prev, cfg.max_corners, cfg.quality_few, cfg.min_distance_px * scale)
    if p0 is None:
        return empty, empty
    p1, ok = _lk_both_ways(gray_prev, gray_cur, p0, cfg, scale)
    if cfg.gain_match > 0:  # an exposure step: track again on the current image brought to the previous one's
        gain = _track_gain(gray_prev, gray_cur, p0.reshape(-1, 2)[ok], p1[ok])
        if abs(gain - 1.0) > cfg.gain_match:
            p1_g, ok_g = _lk_both_ways(gray_prev, cv2.convertScaleAbs(gray_cur, alpha=1.0 / gain), p0, cfg, scale)
            if ok_g.sum() > ok.sum():
                p1, ok = p1_g, ok_g
    return _to_input(p0.reshape(-1, 2)[ok], scale, origin), _to_input(p1[ok], scale, origin)


def klt_back(
    gray_prev: np.ndarray | TrackImage,
    gray_old: np.ndarray | TrackImage,
    a: np.ndarray,
    cfg: TrackConfig,
    scale: int = 1,
    origin: tuple[int, int] = (0, 0),
) -> tuple[np.ndarray, np.ndarray]:
    """The corners ``a`` (``klt_tracks``' starts, the model input's pixels)
    tracked from ``gray_prev`` back into an older frame ``gray_old``: where
    they were ``[N, 2]`` and which of them LK found there (``[N]`` bool; none
    where the sizes differ). One way only: the triangulation judges them
    (``window_depth``: its residual, the ratio to the model's depth), and the
    way back would double the cost (5 ms for 350 corners at 224x126) for no
    gain (7-Scenes 800-999: 0.049 / 0.0083 with it, 0.045 / 0.0082 without).
    ``scale``, ``origin``: as ``klt_tracks``'."""
    if isinstance(gray_prev, TrackImage) or isinstance(gray_old, TrackImage):
        if not _same_geometry(gray_prev, gray_old):
            return np.zeros((len(a), 2)), np.zeros(len(a), bool)
        gray_prev, gray_old, scale, origin = gray_prev.gray, gray_old.gray, gray_prev.scale, gray_prev.origin
    if gray_old.shape != gray_prev.shape or not len(a):
        return np.zeros((len(a), 2)), np.zeros(len(a), bool)
    p0 = (a * scale + 0.5 * (scale - 1) + np.asarray(origin)).astype(np.float32).reshape(-1, 1, 2)
    p1, ok = _lk(gray_prev, gray_old, p0, cfg, scale)
    return _to_input(p1, scale, origin), ok


def off_axis_deg(t: np.ndarray) -> float:
    """The angle (deg) between a camera's motion ``t`` and its optical axis,
    forwards or backwards (0 for no motion)."""
    n = float(np.linalg.norm(t))
    return float(np.degrees(np.arccos(min(1.0, abs(t[2]) / n)))) if n > 0 else 0.0


def window_depth(
    a: np.ndarray, a_old: np.ndarray, ok: np.ndarray, T_old_prev: np.ndarray, K: np.ndarray, z_model: np.ndarray, cfg
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The corners ``a`` (previous frame, pixels) triangulated with where they
    were ``window_frames`` back (``a_old``, tracked where ``ok``) and the
    chain's pose between the two frames (``X_old = T_old_prev X_prev``):
    their depth in the previous camera, brought to the model depth's units
    (``z_model``, at the same corners) by the median ratio, its relative
    standard deviation from ``window_sigma_px`` of track noise, and which
    corners hold it: tracked, in front, at most ``window_depth_rel_max``,
    reprojected within 2 ``window_sigma_px`` and within ``window_ratio`` of
    the model's depth after the scale. ``(z, rel, good, scale)``: ``[N]``
    each and the median ratio of the triangulated depth to the model's (how
    many times the chain's translation between the two frames is longer than
    the model's depth makes it; nan where no corner is good); no corner good
    where fewer than ``window_min_points`` are before the ratio test."""
    f = K[0, 0]
    xp, xo = _normalised(a, K), _normalised(a_old, K)
    R, t = T_old_prev[:3, :3], T_old_prev[:3, 3]
    rx = xp @ R.T  # the corners' rays in the old camera
    c, d = np.cross(xo, rx), np.cross(xo, t)
    with np.errstate(all="ignore"):
        z = -(c * d).sum(1) / np.maximum((c * c).sum(1), 1e-18)  # least squares of xo x (z R xp + t) = 0

        def proj(z):
            X = z[:, None] * rx + t
            return f * X[:, :2] / X[:, 2:]

        uv = proj(z)
        px_per_z = np.linalg.norm(proj(z * 1.01) - uv, axis=1) / (0.01 * np.abs(z))
        rel = cfg.window_sigma_px / (px_per_z * np.abs(z))
        res = np.linalg.norm(uv - f * xo[:, :2], axis=1)
        good = ok & np.isfinite(z) & (z > 0) & np.isfinite(rel) & (rel < cfg.window_depth_rel_max)
        good &= (res < 2 * cfg.window_sigma_px) & np.isfinite(z_model) & (z_model > 1e-3)
    if good.sum() < cfg.window_min_points:
        return z, rel, np.zeros(len(a), bool), float("nan")
    s = float(np.median(z[good] / z_model[good]))
    with np.errstate(all="ignore"):
        r = z / (s * np.where(good, z_model, 1.0))
        good &= (r > 1 / cfg.window_ratio) & (r < cfg.window_ratio)
    return z / s, rel, good, s


def _normalised(p: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``[N, 2]`` -> homogeneous normalised image coordinates ``[N, 3]`` at ``K``."""
    return np.c_[p, np.ones(len(p))] @ np.linalg.inv(K).T


def _sampson_px2(E: np.ndarray, x1: np.ndarray, x2: np.ndarray, f: float) -> float:
    """Median Sampson distance (px^2 at focal ``f``) of normalised homogeneous
    ``x1 -> x2`` under ``x2^T E x1 = 0``."""
    return float(np.median(_sampson_signed(E, x1, x2) ** 2)) * f * f


def _sampson_terms(E: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Sampson distance's numerator ``x2^T E x1`` and squared
    denominator of ``x1 -> x2`` ``[N, 3]`` under ``E`` ``[..., 3, 3]`` (any
    batch of matrices) -> two ``[..., N]``."""
    Ex1, Etx2 = x1 @ np.swapaxes(E, -1, -2), x2 @ E
    den = Ex1[..., 0] ** 2 + Ex1[..., 1] ** 2 + Etx2[..., 0] ** 2 + Etx2[..., 1] ** 2
    return np.sum(x2 * Ex1, -1), np.maximum(den, 1e-18)


def _sampson_signed(E: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Signed Sampson distances (normalised units) of ``x1 -> x2`` under ``E`` ``[..., 3, 3]``."""
    num, den = _sampson_terms(E, x1, x2)
    return num / np.sqrt(den)


def direction_fit_px2(
    x1: np.ndarray, x2: np.ndarray, d: np.ndarray, starts: list[np.ndarray], f: float, enough: float = 0.0
) -> float:
    """How well the motion direction ``d`` (unit, previous camera) explains
    the normalised tracks ``x1 -> x2`` with the rotation that suits it best:
    the median Sampson distance (px^2 at focal ``f``) after a few
    Gauss-Newton steps on the rotation (``X_cur = R X_prev``) from each of
    ``starts``, the best of them, each start's own fit included (the first
    at or under ``enough`` ends the search). A direction judged at another
    hypothesis's rotation is judged unfairly: a yaw and a sideways step move
    distant points alike, so a small rotation error turns a right forward
    step into a bad fit."""

    best = np.inf
    for R0 in starts:
        best = min(best, float(_fit_directions(x1, x2, d[None], R0, f, enough)[0]))
        if best <= enough:
            break
    return best


def _fit_directions(
    x1: np.ndarray, x2: np.ndarray, D: np.ndarray, R0: np.ndarray, f: float, enough: float = 0.0
) -> np.ndarray:
    """``direction_fit_px2`` from one start ``R0`` for each unit direction in
    ``D`` ``[k, 3]`` at once -> ``[k]`` (px^2): each direction's own
    Gauss-Newton steps on the rotation (finite differences), the start's fit
    included; every residual of one iteration in one batch."""
    k, eps = len(D), 1e-6
    probe = np.vstack([np.zeros(3), eps * np.eye(3)])  # [4, 3]: w and the three finite-difference steps

    def res(W):
        """Residuals ``[k, 4, N]`` at each direction's ``W [k, 3]`` and its steps."""
        R = so3_exp(W[:, None] + probe) @ R0  # [k, 4, 3, 3]
        return _sampson_signed(skew(-(R @ D[:, None, :, None])[..., 0]) @ R, x1, x2)

    def med(r):  # [k, N] -> [k]
        return np.median(r**2, axis=-1) * f * f

    W = np.zeros((k, 3))
    rb = res(W)
    start = med(rb[:, 0])
    active = start > enough  # a start already good enough ends that direction's search
    for it in range(8):
        if not active.any():
            break
        if it:
            rb = res(W)
        for i in np.flatnonzero(active):
            r = rb[i, 0]
            J = ((rb[i, 1:] - r) / eps).T  # [N, 3]
            try:
                dw = -np.linalg.solve(J.T @ J, J.T @ r)
            except np.linalg.LinAlgError:  # no rotation moves the residuals (degenerate tracks)
                active[i] = False
                continue
            W[i] = W[i] + dw
            if np.abs(dw).max() < 1e-6:  # 0.2 arc seconds
                active[i] = False
    return np.minimum(start, med(res(W)[:, 0]))


def rotation_fit_px2(x1: np.ndarray, x2: np.ndarray, R: np.ndarray, f: float, samples: int = 64) -> float:
    """How well the rotation ``R`` (``X_cur = R X_prev``) explains the
    normalised homogeneous tracks ``x1 -> x2`` with the motion direction
    that suits it best, without depth: their median Sampson distance (px^2
    at focal ``f``). For a fixed rotation each track is one linear
    constraint on the direction (``t . (R x1 x x2) = 0``), so two tracks
    give a direction: the best of ``samples`` pairs (a fixed draw: the same
    tracks give the same answer) and of the least-squares direction of all
    the tracks, refined twice on the better half (Sampson-weighted)."""
    m = np.cross(x1 @ R.T, x2)  # [N, 3]
    if len(m) < 2:
        return float("inf")
    i, j = np.random.default_rng(0).integers(0, len(m), (2, samples))
    D = np.vstack([np.cross(m[i], m[j]), np.linalg.svd(m, full_matrices=False)[2][-1:]])
    D = D[np.linalg.norm(D, axis=1) > 1e-12]
    num, den = _sampson_terms(skew(D / np.linalg.norm(D, axis=1, keepdims=True)) @ R, x1, x2)  # [k, N]
    r2 = num**2 / den
    k = int(np.argmin(np.median(r2, axis=1)))
    best, r2, den = float(np.median(r2[k])), r2[k], den[k]
    for _ in range(2):
        use = r2 <= np.median(r2)
        t = np.linalg.svd(m[use] / np.sqrt(den[use])[:, None], full_matrices=False)[2][-1]
        num, den = _sampson_terms(skew(t) @ R, x1, x2)
        r2 = num**2 / den
        best = min(best, float(np.median(r2)))
    return best * f * f


def rotation_parallax_px(a: np.ndarray, b: np.ndarray, K: np.ndarray, R: np.ndarray) -> float:
    """Median distance (px) between the tracks' ends ``b`` and where the
    rotation ``R`` alone (``X_cur = R X_prev``) takes their starts ``a``: the
    image motion that only a translation can make."""
    rot = np.c_[a, np.ones(len(a))] @ (K @ R @ np.linalg.inv(K)).T  # homogeneous pixels
    return float(np.median(np.linalg.norm(rot[:, :2] / rot[:, 2:] - b, axis=1)))


@dataclass(frozen=True)
class Epipolar:
    """The tracks' own essential matrix (5-point RANSAC, 1 px) at the pinhole
    ``K``: what ``_tracks_direction`` needs that does not depend on the model,
    so the reconstructor computes it on the tracks' thread beside the graphs
    (``epipolar``). ``n``: its inliers (0: none found); ``x1``, ``x2``: the
    inliers normalised; ``d``: the camera's motion direction (unit, previous
    camera); ``R``: ``X_cur = R X_prev``; ``parallax_px``: the inliers'
    motion left after ``R`` (median); ``fit_px2``: E's median Sampson
    distance on them."""

    K: np.ndarray
    tracks: int
    n: int
    x1: np.ndarray | None = None
    x2: np.ndarray | None = None
    d: np.ndarray | None = None
    R: np.ndarray | None = None
    parallax_px: float = 0.0
    fit_px2: float = 0.0

    def fits(self, K: np.ndarray, tracks: int) -> bool:
        """Computed for these tracks at this pinhole."""
        return self.tracks == tracks and np.array_equal(self.K, K)


def epipolar(a: np.ndarray, b: np.ndarray, K: np.ndarray) -> Epipolar:
    """The tracks' essential matrix ``a -> b`` at ``K`` (see ``Epipolar``)."""
    import cv2

    none = Epipolar(K, len(a), 0)
    if len(a) < 5:
        return none
    try:
        E, m = cv2.findEssentialMat(a, b, K, cv2.RANSAC, 0.999, 1.0)
        if E is None or E.shape != (3, 3):
            return none
        n, R, t, m = cv2.recoverPose(E, a, b, K, mask=m)
    except cv2.error:  # degenerate: no parallax, too few distinct tracks
        return none
    if n == 0:
        return none
    inl = m.ravel() > 0
    x1, x2 = _normalised(a[inl], K), _normalised(b[inl], K)
    t = t.ravel() / np.linalg.norm(t)  # X_cur = R X_prev + t
    par = rotation_parallax_px(a[inl], b[inl], K, R)
    fit = max(_sampson_px2(skew(t) @ R, x1, x2, K[0, 0]), 0.05**2)
    return Epipolar(K, len(a), int(n), x1, x2, -R.T @ t, R, par, fit)


def _tracks_direction(
    a: np.ndarray,
    b: np.ndarray,
    K: np.ndarray,
    d_model: np.ndarray,
    cfg,
    R_model: np.ndarray | None = None,
    geometry: Epipolar | None = None,
) -> np.ndarray | None:
    """The camera's motion direction (unit, previous camera) from the tracks'
    essential matrix where it is measured and the model's ``d_model`` is not
    (see ``TrackConfig``), else None. ``R_model``: the model's rotation
    (``X_cur = R X_prev``), a start for the rotation that suits ``d_model``;
    ``geometry``: ``epipolar(a, b, K)`` when already computed."""
    import cv2

    if len(a) < max(MIN_GEOMETRY_TRACKS, cfg.min_tracks):
        return None
    g = geometry if geometry is not None and geometry.fits(K, len(a)) else epipolar(a, b, K)
    n = g.n
    if n == 0 or n < cfg.direction_min_inliers * len(a):
        return None
    if g.parallax_px < cfg.direction_parallax_px:
        return None
    if np.degrees(np.arccos(np.clip(g.d @ d_model, -1.0, 1.0))) <= cfg.direction_min_deg:
        return None
    # the model's direction at the rotation that suits it best (from the
    # essential matrix's and the model's own): judged at E's alone, a yaw E
    # took for a sideways step left a right forward step a bad fit (the
    # simulator's street drives at 4 and 15 fps)
    starts = [g.R] if R_model is None else [g.R, R_model]
    if direction_fit_px2(g.x1, g.x2, d_model, starts, K[0, 0], 4.0 * g.fit_px2) <= 4.0 * g.fit_px2:
        return None
    if cfg.direction_homography_max > 0:
        # a homography that explains nearly as many tracks (a plane: the
        # ground, a wall) can leave the essential matrix's translation
        # ambiguous; off by default: on real walls and desks the directions
        # it refused were right (docs/evaluation.md)
        _, mh = cv2.findHomography(a, b, cv2.RANSAC, 1.0)
        if mh is not None and mh.sum() >= cfg.direction_homography_max * n:
            return None
    return g.d


def _previous_fits_better(
    a: np.ndarray, b: np.ndarray, K: np.ndarray, d_model: np.ndarray, d_prev: np.ndarray, T_model: np.ndarray
) -> bool:
    """Whether the previous step's direction ``d_prev`` explains the tracks
    ``a -> b`` better than the model's ``d_model`` (both unit, previous
    camera), each at the rotation that suits it best from the model's
    (``direction_fit_px2``)."""
    n = float(np.linalg.norm(d_prev))
    if not (np.isfinite(n) and n > 1e-12) or len(a) < MIN_GEOMETRY_TRACKS:
        return False
    x1, x2 = _normalised(a, K), _normalised(b, K)
    fit_prev, fit_model = _fit_directions(x1, x2, np.stack([d_prev / n, d_model]), T_model[:3, :3].T, K[0, 0])
    return bool(fit_prev < fit_model)


def _rotation_fits_as_well(a: np.ndarray, b: np.ndarray, K: np.ndarray, R: np.ndarray, w_start: np.ndarray) -> bool:
    """Whether the rotation ``R`` (``X_cur = R X_prev``) explains the tracks
    ``a -> b`` at least as well as the start's (Rodrigues vector ``w_start``
    of the same) does, each with its best direction (``rotation_fit_px2``)."""
    import cv2

    x1, x2 = _normalised(a, K), _normalised(b, K)
    R0 = cv2.Rodrigues(np.asarray(w_start, np.float64))[0]
    return rotation_fit_px2(x1, x2, R, K[0, 0]) <= rotation_fit_px2(x1, x2, R0, K[0, 0])


def _model_kept(info: dict) -> dict:
    """``info`` of a solve that gave up: the model's pose comes back as it was."""
    info["rotation_from_previous"] = False
    info["direction_from_previous"] = False
    info["direction_from_tracks"] = False
    info["anchored"] = 0
    info["window_points"] = 0
    return info


def _pnp_anchor(X: np.ndarray, b: np.ndarray, K: np.ndarray, px: float) -> tuple[np.ndarray, int]:
    """PnP-RANSAC of the points ``X`` (previous camera) on their tracks ``b``,
    refined on its inliers: ``(rvec, tvec)`` of ``T_cur_prev`` as one
    6-vector, and the inlier count (0 where it fails)."""
    import cv2

    try:
        ok, rv, tv, inl = cv2.solvePnPRansac(
            X, b, K, None, iterationsCount=200, reprojectionError=px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP
        )
        if not ok or inl is None or len(inl) < 6:
            return np.zeros(6), 0
        inl = inl.ravel()
        ok, rv, tv = cv2.solvePnP(X[inl], b[inl], K, None, rv, tv, useExtrinsicGuess=True)
    except cv2.error:  # degenerate (collinear, all points at one spot)
        return np.zeros(6), 0
    x = np.concatenate([rv.ravel(), tv.ravel()]).astype(np.float64)
    return (x, int(len(inl))) if ok and np.isfinite(x).all() else (np.zeros(6), 0)


def _inside(a: np.ndarray, H: int, W: int) -> np.ndarray:
    """Which track starts ``a`` lie on the ``H x W`` model input (its pixels
    reach half a pixel beyond their centres), not outside it in the rest of
    the camera's view (``TrackConfig.full_view``)."""
    return (a[:, 0] >= -0.5) & (a[:, 0] <= W - 0.5) & (a[:, 1] >= -0.5) & (a[:, 1] <= H - 0.5)


def track_pinhole(focal_px: float, H: int, W: int) -> np.ndarray:
    """The pinhole ``refine_step`` works at: ``focal_px``, the principal
    point at the centre of the ``H x W`` input."""
    return np.array([[focal_px, 0, W / 2 - 0.5], [0, focal_px, H / 2 - 0.5], [0, 0, 1.0]])


def refine_step(
    gray_prev: np.ndarray,
    gray_cur: np.ndarray,
    depth_prev: np.ndarray,
    focal_px: float,
    T_prev_cur: np.ndarray,
    cfg: TrackConfig,
    tracks: tuple[np.ndarray, np.ndarray] | None = None,
    window: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    d_prev: np.ndarray | None = None,
    geometry: Epipolar | None = None,
    R_prev: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """The model's ``T_prev_cur`` ``[4, 4]`` refined by tracks (see the module
    docstring). ``depth_prev`` ``[H, W]``: the previous frame's depth (model
    units); ``focal_px``: the pinhole focal at this resolution, principal
    point at the image centre; ``tracks``: ``klt_tracks(gray_prev, gray_cur,
    cfg)`` when already computed (the reconstructor tracks while the graphs
    run); ``d_prev``: the previous step's direction (unit, in this step's
    first camera: ``TrackConfig.direction_previous``), None where there is
    none; ``geometry``: ``epipolar(tracks, K)`` when already computed (used
    only where it is for these tracks at this focal); ``R_prev``: the
    previous step's rotation (``TrackConfig.rotation_previous``). Returns the
    refined pose and ``{tracks, used, rot_change_deg, anchored,
    rotation_from_previous, direction_from_previous, direction_from_tracks}``
    (``anchored``: the PnP anchor's inliers, 0 where the solve started at the
    model's pose; ``rescued``, only where ``rescue_essential`` restarted it:
    the essential matrix's inliers; ``rotation_from_previous``: it started from the previous
    step's rotation; ``direction_from_previous``: the tests of the tracks'
    direction started from the previous step's; ``direction_from_tracks``:
    the prior held the tracks' direction); with fewer than ``min_tracks``
    usable tracks the model's pose comes back unchanged (``used`` 0)."""
    import cv2

    H, W = depth_prev.shape
    info = {"tracks": 0, "used": 0, "rot_change_deg": 0.0, "anchored": 0}
    info.update(rotation_from_previous=False, direction_from_previous=False, direction_from_tracks=False)
    info["window_points"] = 0
    if not (np.isfinite(focal_px) and focal_px > 0):
        return T_prev_cur, info
    a, b = klt_tracks(gray_prev, gray_cur, cfg) if tracks is None else tracks
    inside = _inside(a, H, W)
    if not inside.all() and (
        not inside.any() or np.median(np.linalg.norm(b[inside] - a[inside], axis=1)) < cfg.full_view_min_px
    ):  # TrackConfig.full_view: the tracks outside the model's window only where the image moved enough
        a, b = a[inside], b[inside]
        if window is not None:
            window = (window[0][inside], window[1][inside], window[2])
        inside = inside[inside]
    info["tracks"] = n_all = len(a)
    if len(a) < cfg.min_tracks:
        return T_prev_cur, info
    K = track_pinhole(focal_px, H, W)
    cx, cy = K[0, 2], K[1, 2]  # the image centre in OpenCV pixel coordinates
    T_model = T_prev_cur
    if (
        cfg.rotation_previous
        and R_prev is not None
        and len(a) >= MIN_GEOMETRY_TRACKS
        and rotation_parallax_px(a, b, K, R_prev.T) < rotation_parallax_px(a, b, K, T_prev_cur[:3, :3].T)
    ):
        T_prev_cur = T_prev_cur.copy()
        T_prev_cur[:3, :3] = R_prev
        info["rotation_from_previous"] = True
    length = np.linalg.norm(T_prev_cur[:3, 3])
    if cfg.direction == "tracks" and length > 1e-12:
        d_start = T_prev_cur[:3, 3] / length
        if (
            cfg.direction_previous
            and d_prev is not None
            and _previous_fits_better(a, b, K, d_start, d_prev, T_prev_cur)
        ):
            d_start = d_prev / np.linalg.norm(d_prev)
            info["direction_from_previous"] = True
        d = _tracks_direction(a, b, K, d_start, cfg, T_prev_cur[:3, :3].T, geometry)
        if d is not None or info["direction_from_previous"]:
            T_prev_cur = T_prev_cur.copy()
            T_prev_cur[:3, 3] = (d_start if d is None else d) * length
            info["direction_from_tracks"] = d is not None
    z = cv2.remap(
        np.ascontiguousarray(depth_prev, np.float32),
        a[:, :1].astype(np.float32),
        a[:, 1:].astype(np.float32),
        cv2.INTER_LINEAR,
    ).ravel()
    # (inside: the model's depth is known inside its window only)
    rel = np.full(len(z), cfg.depth_rel)
    if window is not None and off_axis_deg(window[2][:3, 3]) >= cfg.window_min_angle_deg:
        z_w, rel_w, good, w_scale = window_depth(a, *window, K, z, cfg)
        good &= inside
        if good.sum() >= cfg.window_min_points:
            z, rel = np.where(good, z_w, z), np.where(good, rel_w, rel)
            info["window_points"] = int(good.sum())
            info["window_scale"] = w_scale  # the step filter's to use (TrackConfig.window_scale_tau_s)
    ok = np.isfinite(z) & (z > 1e-3) & inside
    if (~inside).any() and ok.any():  # outside: the median depth inside, as uncertain as any model depth
        z = np.where(inside, z, np.median(z[ok]))
        ok |= ~inside
    a, b, z, rel, inside = a[ok], b[ok], z[ok].astype(np.float64), rel[ok], inside[ok]
    if len(a) < cfg.min_tracks:
        return T_model, _model_kept(info)
    X = np.stack([(a[:, 0] - cx) / focal_px * z, (a[:, 1] - cy) / focal_px * z, z], 1)  # [N, 3] previous camera
    # unknowns: Rodrigues vector and translation of T_cur_prev (what projectPoints takes)
    T_cp = inv_T(T_prev_cur)
    x_m = np.concatenate([cv2.Rodrigues(T_cp[:3, :3])[0].ravel(), T_cp[:3, 3]])
    step = np.linalg.norm(x_m[3:])

    def project(x):
        uv, J = cv2.projectPoints(X, x[:3], x[3:], K, None)
        return uv.reshape(-1, 2), J[:, :6].reshape(-1, 2, 6)  # [N, 2], [N, 2, 6]

    def at(x):
        """The projection, its Jacobian, each point's depth direction ``jz``
        (``d uv / d z``) and the depth's weight ``kappa`` at pose ``x``: the
        depth's share of each covariance is fixed there for the whole solve
        (re-evaluated at every iterate, a larger translation would widen
        every covariance and so look cheaper: the solve ran away)."""
        uv, J = project(x)
        eps = 1e-3
        uv_z = cv2.projectPoints(X * (1 + eps), x[:3], x[3:], K, None)[0].reshape(-1, 2)
        jz = (uv_z - uv) / (eps * z[:, None])  # [N, 2]
        # C = sigma^2 I + s_z^2 j j^T, inverted by Sherman-Morrison:
        # C^-1 = (I - kappa j j^T) / sigma^2, kappa = s_z^2 / (sigma^2 + s_z^2 |j|^2)
        s2 = (rel * z) ** 2  # [N] the depth's variance
        return uv, J, jz, s2 / (cfg.sigma_px**2 + s2 * (jz * jz).sum(1))

    uv, J, jz, kappa = at(x_m)
    # agreement in plain pixels: the depth-discounted residual forgives a
    # wrong rotation along the epipolar lines, where depth_rel 8 explains
    # almost any shift
    # (inside the model's window only: outside, the depth is a guess)
    agree = int(((((uv - b) ** 2).sum(1) < (4 * cfg.gate * cfg.sigma_px) ** 2) & inside).sum())
    if cfg.anchor_below > 0 and agree < cfg.anchor_below * inside.sum():
        x_pnp, n_pnp = _pnp_anchor(X[inside], b[inside], K, cfg.anchor_px)
        if n_pnp >= max(cfg.min_tracks, 1.5 * agree) and (
            not cfg.anchor_epipolar or _rotation_fits_as_well(a, b, K, cv2.Rodrigues(x_pnp[:3])[0], x_m[:3])
        ):
            if cfg.mode != "full":  # the tracks' direction at the model's step length
                n = np.linalg.norm(x_pnp[3:])
                x_pnp[3:] = x_pnp[3:] / n * step if n > 1e-12 else x_m[3:]
            x_m = x_pnp
            step = np.linalg.norm(x_m[3:])
            info["anchored"] = n_pnp
            uv, J, jz, kappa = at(x_m)

    def kept(uv, jz, kappa):
        """The tracks within the mistrack bound (``4 gate``, Mahalanobis) at a start."""
        r = uv - b
        jr = (jz * r).sum(1)
        return ((r * r).sum(1) - kappa * jr**2) / cfg.sigma_px**2 < (4 * cfg.gate) ** 2

    keep = kept(uv, jz, kappa)  # mistracks, judged at the start (the model's pose or the anchor)
    if keep.sum() < cfg.min_tracks and cfg.rescue_essential and n_all >= MIN_GEOMETRY_TRACKS:
        g = geometry if geometry is not None and geometry.fits(K, n_all) else epipolar(a, b, K)
        if g.n >= MIN_GEOMETRY_TRACKS:
            x_E = np.r_[cv2.Rodrigues(g.R)[0].ravel(), -g.R @ (g.d * step)]
            uv_E, J_E, jz_E, kappa_E = at(x_E)
            keep_E = kept(uv_E, jz_E, kappa_E)
            if keep_E.sum() >= cfg.min_tracks:
                x_m, uv, J, jz, kappa, keep = x_E, uv_E, J_E, jz_E, kappa_E, keep_E
                info["rescued"] = int(g.n)
    if keep.sum() < cfg.min_tracks:
        return T_model, _model_kept(info)
    I_m = np.zeros((6, 6))
    I_m[:3, :3] = np.eye(3) / cfg.prior_rot_rad**2
    d = x_m[3:] / step if step > 1e-12 else np.zeros(3)
    along = np.outer(d, d)
    s_across = cfg.prior_trans_rel * step + cfg.prior_trans_m
    s_along = cfg.prior_length_rel * step + cfg.prior_trans_m
    I_m[3:, 3:] = (np.eye(3) - along) / s_across**2 + along / s_along**2
    x = x_m.copy()
    for it in range(cfg.iterations):
        if it:
            uv, J = project(x)
        r = uv - b  # [N, 2]
        jr = (jz * r).sum(1)  # [N]
        m2 = ((r * r).sum(1) - kappa * jr**2) / cfg.sigma_px**2  # [N] squared Mahalanobis residual
        w = np.where(m2 < cfg.gate**2, 1.0, cfg.gate / np.sqrt(np.maximum(m2, 1e-12))) * keep  # [N] Huber
        Jj = np.einsum("nki,nk->ni", J, jz)  # [N, 6]
        Jw = (J * w[:, None, None]).reshape(-1, 6)  # [2N, 6]
        A = (Jw.T @ J.reshape(-1, 6) - (Jj * (w * kappa)[:, None]).T @ Jj) / cfg.sigma_px**2 + I_m
        g = (Jw.T @ r.reshape(-1) - Jj.T @ (w * kappa * jr)) / cfg.sigma_px**2 + I_m @ (x - x_m)
        dx = -np.linalg.solve(A, g)
        x = x + dx
        if np.abs(dx).max() < 1e-8:
            break
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(x[:3])[0]
    T[:3, 3] = x[3:]
    out = inv_T(T)
    if cfg.mode == "rotation":
        out[:3, 3] = T_model[:3, 3]
    elif cfg.mode == "direction":
        n = np.linalg.norm(out[:3, 3])
        out[:3, 3] = out[:3, 3] / n * step if n > 1e-12 else T_prev_cur[:3, 3]
    if cfg.mode != "full" and cfg.parallax_ratio > 0 and (keep & inside).any():
        # parallax: the tracks' motion beyond the refined rotation (depth-free),
        # observed and as the model's translation would make it on its depth
        k = keep & inside
        uv_rot = cv2.projectPoints(X[k], x[:3], np.zeros(3), K, None)[0].reshape(-1, 2)
        uv_step = cv2.projectPoints(X[k], x[:3], x_m[3:], K, None)[0].reshape(-1, 2)
        p_obs = float(np.median(np.linalg.norm(b[k] - uv_rot, axis=1)))
        p_exp = float(np.median(np.linalg.norm(uv_step - uv_rot, axis=1)))
        info["parallax_px"] = [p_obs, p_exp]
        info["step_before_check_m"] = float(np.linalg.norm(out[:3, 3]))
        if p_obs <= cfg.still_px and p_exp > p_obs:
            out[:3, 3] = 0.0  # the image did not move: a still camera
            info["length_scale"] = 0.0
        elif p_exp >= cfg.parallax_min_px and p_obs < cfg.parallax_ratio * p_exp:
            f = p_obs / (cfg.parallax_ratio * p_exp)
            out[:3, 3] *= f
            info["length_scale"] = f
    dR = T_prev_cur[:3, :3].T @ out[:3, :3]
    info["used"] = int(keep.sum())
    info["rot_change_deg"] = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0))))
    return out, info
