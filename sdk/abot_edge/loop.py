"""Optional loop closure beside the stream: place retrieval, model-verified
loop constraints and a keyframe pose graph, all in a background worker so
``StreamingReconstructor.step`` never waits for it.

- Descriptor: the mean of the encoder's patch tokens (``FrameResult.descriptor``).
  The encoder sees one frame (plus its predecessor in early-fusion packages),
  never the temporal window, so a place seen again minutes later gets the
  same descriptor whatever the motion before it. Raw pooled ViT features
  share one dominant direction; a PCA whitening fitted online on the first
  keyframes (refitted as they double, then frozen) removes it. SALAD-style
  aggregation weights cannot be had here.
- Retrieval: FAISS inner-product index over whitened, L2-normalised keyframe
  descriptors; the temporal exclusion window is an ID range the search never
  sees; top-k candidates are re-scored by a sequence score (mean similarity of
  the last ``seq_len`` keyframes against the keyframes before the candidate,
  SeqSLAM-style: one street corner looks like the next, a run of them does not);
  score threshold; non-maximum suppression after an accepted loop.
- Verification: the model runs on a joint window (context frames before j,
  then frame i): its T_j<-i and frame i's depth in j's context. The shipped
  model's own T_j<-i between two views of one place sits at its motion prior
  (forward and backward estimates disagree by two typical steps), so the
  measurement is PnP-RANSAC of frame i's model depth (placed on the rays of
  the focal fitted to its point map) against ORB matches in frame j; the same
  the other way round (context before i, then j). Accepted only when both
  have enough inliers, agree (T_j<-i T_i<-j near identity) and frame i's
  points, moved by the result into j, land on the same image content (NCC
  over enough overlap). Depth ratios between the windows and the stream give
  the edge in j's stream units and the relative scale (Sim(3) edges).
- Pose graph (GTSAM): keyframe nodes, odometry edges from the stream's chain,
  loop edges; Pose3 or Similarity3 (monocular scale drift); Levenberg-
  Marquardt after each accepted loop, in a child process (GTSAM keeps the GIL
  while it solves: in-process it stalled the stream thread 0.28 s at 3000
  keyframes); loops whose residual is far above the others' are dropped.
  Frames between keyframes follow their keyframe rigidly; frames after the
  last optimised keyframe follow the newest correction.

Memory: per keyframe a descriptor (<= 128 floats) and a pose; images for
re-inference (context + 1 frames, uint8 model input) and a small point sample
only under ``budget_mb`` (oldest keyframes thinned first). The per-frame pose
log (12 float64) is the trajectory itself.

Needs the ``loop`` extra (gtsam, faiss-cpu); imported lazily.
"""

from __future__ import annotations

import collections
import logging
import os
import queue
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .errors import AbotEdgeError
from .pinhole import focal_from_points, points_on_rays
from .se3 import inv_T, relative_steps, so3_exp, so3_log

log = logging.getLogger(__name__)


def _need_loop_extra():
    try:
        import faiss  # noqa: F401
        import gtsam  # noqa: F401
    except ImportError as e:
        raise AbotEdgeError(f"loop closure needs the loop extra: pip install 'abot-edge[loop]' ({e})") from e


@dataclass
class LoopConfig:
    kf_every: int = 3  # a keyframe every n frames
    context: int = 2  # frames before j (and before i) in the verification windows
    exclude_frames: int = 90  # never match the last n frames
    top_k: int = 10  # candidates a query takes from the index
    seq_len: int = 6  # keyframes in the sequence score
    # a candidate's score: the mean of its single and sequence similarity
    # (whitened cosines). On simulated and 7-Scenes revisits the true place
    # ranked first in 22-25% of the queries and within the top 10 in 69-100%
    # (measured), so the threshold is low and the checks below do the rest
    min_score: float = 0.2
    neighbours: int = 1  # keyframes either side of the best candidates also checked
    precheck_per_query: int = 6  # candidates whose ORB matches are checked (fundamental-matrix RANSAC)
    verify_per_query: int = 2  # of those, how many the model verifies (the expensive part)
    min_f_inliers: int = 20  # fundamental-matrix inliers of the pre-check (false pairs: <= 17, measured)
    retry_keyframes: int = 10  # a candidate that failed is not tried again by the next n queries
    nms_keyframes: int = 4  # after an accepted loop, skip this many keyframes' queries
    whiten_after: int = 40  # keyframes before the whitening is fitted (no queries before)
    whiten_cap: int = 1024  # refit as keyframes double, up to this many; then frozen
    max_dim: int = 128  # whitened descriptor size
    # Thresholds measured on true and false revisits (simulated loop scene and
    # 7-Scenes; docs/results/loop_checks.json): true pairs that PnP verified
    # disagree forward/backward by <= 10.3 deg and <= 0.18 median depths, the
    # model's own rotation differs from PnP's by <= 18 deg (it stays near its
    # motion prior across a 9-19 deg view change on real footage), NCC >= 0.77;
    # false pairs never got more than 7 PnP inliers or 17 fundamental inliers
    max_rot_deg: float = 8.0  # forward/backward rotation disagreement
    max_trans_depth: float = 0.25  # forward/backward translation disagreement, in median depths of frame i
    max_model_pnp_deg: float = 30.0  # the model's own joint-window rotation against PnP's
    min_inliers: int = 20  # PnP-RANSAC inliers each way
    reproj_px: float = 2.0
    min_ncc: float = 0.7  # photometric agreement of the warped point map
    min_overlap: float = 0.3  # share of confident pixels of i that land inside j
    # PnP / photometric pixels: confidence >= this times the frame's median. With
    # a trained confidence, 0.5 also dropped the textured edges where ORB finds
    # its keypoints (loop seed 1000123: PnP inliers 37-64 instead of 80-149,
    # loop-closed ATE 0.84 m instead of 0.61); 0.25 keeps them and drops sky
    conf_rel: float = 0.25
    budget_mb: float = 256.0  # keyframe images + point samples
    points_per_keyframe: int = 3000
    model: str = "se3"  # se3 | sim3
    odom_rot_sigma: float = 0.01  # rad per frame between keyframes
    odom_trans_sigma: float = 0.1  # share of the step length
    loop_rot_sigma: float = 0.05  # rad
    loop_trans_sigma: float = 1.0  # median odometry steps
    loop_scale_sigma: float = 0.05  # log-scale, Sim(3) loop edges
    loop_huber_k: float = 3.0  # Huber kernel of the final pass (whitened units)
    loop_outlier_ratio: float = 10.0  # a loop whose residual exceeds this many times the median is dropped
    queue_size: int = 8  # pending queries; when full the oldest is dropped (counted)
    query_log: int = 2000  # queries kept (with their candidates' results) for loops.json
    graph_process: bool = True  # optimise in a child process (GTSAM holds the GIL while it solves)
    worker_nice: int = 10  # where SCHED_IDLE is not available, the worker thread's nice value

    def __post_init__(self):
        if self.model not in ("se3", "sim3"):
            raise ValueError(f"loop model {self.model!r}: se3 or sim3")
        if self.kf_every < 1 or self.context < 0 or self.seq_len < 1:
            raise ValueError("kf_every >= 1, context >= 0, seq_len >= 1")


@dataclass
class LoopEdge:
    i: int  # keyframe id (later)
    j: int  # keyframe id (earlier)
    frame_i: int
    frame_j: int
    T_j_i: np.ndarray  # maps keyframe i's camera into keyframe j's (j's stream units)
    score: float
    checks: dict = field(default_factory=dict)
    scale: float = 1.0  # s_i / s_j: how much larger i's stream units are than j's (Sim(3) edges)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["T_j_i"] = np.asarray(self.T_j_i).tolist()
        return d


# ------------------------------------------------------------------ retrieval
class PlaceIndex:
    """Whitened keyframe descriptors in a FAISS inner-product index."""

    def __init__(self, cfg: LoopConfig):
        import faiss

        self.cfg, self._faiss = cfg, faiss
        self.raw: list[np.ndarray] = []  # kept until the whitening is frozen
        self._white = np.empty((0, 0), np.float32)  # capacity doubles; rows [:n] are used
        self.index = None
        self.mu = self.P = None
        self.n = 0
        self.frozen = False
        self.fits = 0

    def _whiten(self, X: np.ndarray) -> np.ndarray:
        Y = (X - self.mu) @ self.P
        return (Y / np.maximum(np.linalg.norm(Y, axis=1, keepdims=True), 1e-12)).astype(np.float32)

    def _fit(self) -> None:
        X = np.stack(self.raw).astype(np.float64)
        self.mu = X.mean(0)
        C = np.cov((X - self.mu).T)
        w, U = np.linalg.eigh(C)
        w, U = w[::-1], U[:, ::-1]
        d = int(min(self.cfg.max_dim, X.shape[1], max(8, len(X) // 2)))
        reg = 1e-2 * w[:d].mean()
        self.P = U[:, :d] / np.sqrt(w[:d] + reg)
        W = self._whiten(X)
        self._white = np.empty((max(2 * len(W), 64), d), np.float32)
        self._white[: len(W)] = W
        self.index = self._faiss.IndexFlatIP(d)
        self.index.add(W)
        self.fits += 1
        if len(X) >= self.cfg.whiten_cap:
            self.frozen, self.raw = True, []

    def add(self, desc: np.ndarray) -> int:
        """-> the keyframe's id (0, 1, ...)."""
        desc = np.asarray(desc, np.float64).reshape(-1)
        kid = self.n
        self.n += 1
        if not self.frozen:
            self.raw.append(desc)
        n_fit = self.cfg.whiten_after * 2**self.fits
        if not self.frozen and self.n >= min(n_fit, self.cfg.whiten_cap):
            self._fit()
        elif self.index is not None:
            w = self._whiten(desc[None])
            if kid >= len(self._white):
                grown = np.empty((2 * len(self._white), self._white.shape[1]), np.float32)
                grown[:kid] = self._white[:kid]
                self._white = grown
            self._white[kid] = w[0]
            self.index.add(w)
        return kid

    @property
    def white(self) -> np.ndarray:
        """Whitened, normalised descriptors of the keyframes added so far."""
        return self._white[: self.n] if self.index is not None else self._white[:0]

    @property
    def ready(self) -> bool:
        return self.index is not None

    def seq_score(self, i: int, j: int) -> float:
        L = min(self.cfg.seq_len, j + 1, i + 1)
        a, b = self.white[i - L + 1 : i + 1], self.white[j - L + 1 : j + 1]
        return float((a * b).sum(1).mean())

    def score(self, i: int, j: int) -> tuple[float, float, float]:
        """-> (score, sequence score, single score) of keyframes (i, j)."""
        single = float(self.white[i] @ self.white[j])
        seq = self.seq_score(i, j)
        return 0.5 * (single + seq), seq, single

    def query(self, i: int, last_allowed: int) -> list[tuple[int, float, float, float]]:
        """The ``top_k`` nearest keyframes to ``i`` among ids ``<= last_allowed``:
        ``(j, score, sequence score, single score)``, best score first."""
        if not self.ready or last_allowed < 0:
            return []
        faiss = self._faiss
        k = min(self.cfg.top_k, last_allowed + 1)
        params = faiss.SearchParameters(sel=faiss.IDSelectorRange(0, last_allowed + 1))
        _, idx = self.index.search(self.white[i : i + 1], k, params=params)
        out = [(int(j), *self.score(i, int(j))) for j in idx[0] if j >= 0]
        return sorted(out, key=lambda c: -c[1])

    def nbytes(self) -> int:
        return self._white.nbytes + sum(r.nbytes for r in self.raw)


# --------------------------------------------------------------- verification
def photometric_check(
    img_i: np.ndarray,
    img_j: np.ndarray,
    points_i: np.ndarray,
    conf_i: np.ndarray,
    T_j_i: np.ndarray,
    conf_min: float,
    focal: float | None = None,
) -> dict:
    """Frame i's points moved into j and projected (pinhole ``focal``, fitted
    to the points when not given): NCC of the intensities there against frame
    i's own, and the share that lands inside j."""
    import cv2

    H, W = points_i.shape[:2]
    mask = (conf_i >= conf_min) & np.isfinite(points_i).all(-1)
    f = focal_from_points(points_i, mask) if focal is None else focal
    if not np.isfinite(f) or f <= 0:
        return {"ncc": -1.0, "overlap": 0.0, "focal": f}
    X = points_i.reshape(-1, 3) @ T_j_i[:3, :3].T + T_j_i[:3, 3]
    z = X[:, 2]
    zs = np.where(z > 1e-6, z, 1.0)
    u = (f * X[:, 0] / zs + W / 2 - 0.5).reshape(H, W).astype(np.float32)
    v = (f * X[:, 1] / zs + H / 2 - 0.5).reshape(H, W).astype(np.float32)
    inside = mask & (z.reshape(H, W) > 1e-6) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    gi, gj = _gray(img_i).astype(np.float32), _gray(img_j).astype(np.float32)
    warped = cv2.remap(gj, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    overlap = float(inside.sum() / max(mask.sum(), 1))
    if inside.sum() < 64:
        return {"ncc": -1.0, "overlap": overlap, "focal": f}
    a, b = gi[inside] - gi[inside].mean(), warped[inside] - warped[inside].mean()
    ncc = float((a * b).sum() / max(np.sqrt((a * a).sum() * (b * b).sum()), 1e-9))
    return {"ncc": ncc, "overlap": overlap, "focal": f}


def _gray(im: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2GRAY)


def pnp_on_points(
    img_a: np.ndarray, img_b: np.ndarray, points_a: np.ndarray, mask_a: np.ndarray, focal: float, reproj_px: float = 2.0
) -> tuple[np.ndarray | None, dict]:
    """ORB matches a -> b, frame a's model points at a's keypoints, PnP-RANSAC
    in b -> (T_b_a or None, {matches, inliers})."""
    import cv2

    H, W = points_a.shape[:2]
    ka, da = orb_features(img_a)
    kb, db = orb_features(img_b)
    info = {"matches": 0, "inliers": 0}
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        return None, info
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    pa = ka[[m.queryIdx for m in good]].astype(np.float64).reshape(-1, 2)
    pb = kb[[m.trainIdx for m in good]].astype(np.float64).reshape(-1, 2)
    ia = np.clip(np.round(pa - 0.5).astype(int), 0, [W - 1, H - 1])
    ok = mask_a[ia[:, 1], ia[:, 0]]
    obj, img = points_a[ia[ok, 1], ia[ok, 0]].astype(np.float64), pb[ok]
    info["matches"] = int(len(obj))
    if len(obj) < 8:
        return None, info
    Kc = np.array([[focal, 0, W / 2 - 0.5], [0, focal, H / 2 - 0.5], [0, 0, 1.0]])
    found, rvec, tvec, inl = cv2.solvePnPRansac(
        obj, img, Kc, None, reprojectionError=reproj_px, iterationsCount=300, confidence=0.999, flags=cv2.SOLVEPNP_EPNP
    )
    if not found or inl is None or len(inl) < 6:
        return None, info
    inl = inl.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], Kc, None, rvec, tvec)
    info["inliers"] = int(len(inl))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3)
    return T, info


def _median_depth(points: np.ndarray | None, conf: np.ndarray | None) -> float | None:
    """Median depth of the confident half of a point map (a scale probe)."""
    if points is None or conf is None:
        return None
    z, c = points[::4, ::4, 2], conf[::4, ::4]  # a 1/16 subsample is plenty for a median
    m = (c >= np.median(c)) & np.isfinite(z) & (z > 1e-6)
    return float(np.median(z[m])) if m.any() else None


class LoopVerifier:
    """Runs the model on joint windows with its own ONNX sessions."""

    def __init__(self, model_dir, cfg: LoopConfig, provider: str = "cpu", threads: int = 1, stop=None):
        from .reconstructor import StreamingReconstructor

        self.cfg = cfg
        self.stop = stop or (lambda: False)  # checked between model steps: a shutdown waits for one step at most
        self.rec = StreamingReconstructor(
            model_dir, provider=provider, threads=threads, verify_checksums=False, fallback_to_cpu=True
        )

    def window(self, context: np.ndarray, target: np.ndarray):
        """Context frames, then ``target`` -> (T_last_target, points, conf of
        the target, median depth of the last context frame), all in the joint
        window's units."""
        self.rec.reset()
        z_last = None
        for k, im in enumerate(context):
            self._check_stop()
            r = self.rec.step(im, dense=k == len(context) - 1)
            z_last = _median_depth(r.points_cam, r.conf)
        self._check_stop()
        r = self.rec.step(target, dense=True)
        return r.T_prev_cur, r.points_cam, r.conf, z_last

    def _check_stop(self) -> None:
        if self.stop():
            raise _Stopped

    def _measure(self, ctx_b: np.ndarray, img_a: np.ndarray, img_b: np.ndarray):
        """Joint window (b's context, then a): the model's T_b_a, a's point map,
        PnP of a's points in b, and the window's median depths of a and b."""
        T_model, pts, conf, z_b = self.window(ctx_b, img_a)
        z_a = _median_depth(pts, conf)
        mask = (conf >= self.cfg.conf_rel * float(np.median(conf))) & np.isfinite(pts).all(-1) & (pts[..., 2] > 1e-6)
        f = focal_from_points(pts, mask)
        T_pnp, info = (None, {"matches": 0, "inliers": 0})
        if np.isfinite(f) and f > 0:
            pts = points_on_rays(pts[..., 2], f)
            T_pnp, info = pnp_on_points(img_a, img_b, pts, mask, f, self.cfg.reproj_px)
        return T_model, T_pnp, pts, conf, f, info, z_a, z_b

    def verify(
        self,
        imgs_i: np.ndarray,
        imgs_j: np.ndarray,
        step_len: float,
        z_stream_i: float | None = None,
        z_stream_j: float | None = None,
    ) -> tuple[bool, np.ndarray, float, dict]:
        """``imgs_*``: [context + 1, H, W, 3] uint8, the keyframe last;
        ``z_stream_*``: the keyframes' median depth as the stream saw them
        (None in pose-only streams). -> (accepted, T_j_i in j's stream units,
        relative scale s_i / s_j, checks).

        Forward: frames before j, then i: the model's T_j<-i and i's point map,
        which PnP-RANSAC against j's image turns into a measured T_j<-i.
        Backward: frames before i, then j: the same for T_i<-j. Accepted when
        both measurements exist, agree (their product is near identity, the
        backward one brought to the forward window's units by frame i's depth
        in both) and frame i's points, moved by the result, land on the same
        image content in j (NCC) over enough overlap. Units: the forward
        window's depth of j against the stream's gives the factor into j's
        stream units, and the same for i gives the relative scale (Sim(3))."""
        cfg = self.cfg
        Tm_j_i, Tp_j_i, pts_i, conf_i, f_i, inf_f, zf_i, zf_j = self._measure(imgs_j, imgs_i[-1], imgs_j[-1])
        Tm_i_j, Tp_i_j, _, _, f_j, inf_b, _, zb_i = self._measure(imgs_i, imgs_j[-1], imgs_i[-1])
        # window units -> j's stream units (1 when the stream has no depth)
        rho_j = zf_j / z_stream_j if (zf_j and z_stream_j) else 1.0
        rho_i = zf_i / z_stream_i if (zf_i and z_stream_i) else 1.0
        scale = rho_i / rho_j
        k_bf = zf_i / zb_i if (zf_i and zb_i) else 1.0  # backward window -> forward window units
        unit = max(step_len, 1e-9) * rho_j  # one stream step in forward-window units
        Em = Tm_j_i @ Tm_i_j
        checks = {
            "model_rot_disagree_deg": float(np.degrees(np.linalg.norm(so3_log(Em[:3, :3])))),
            "model_trans_disagree_steps": float(np.linalg.norm(Em[:3, 3]) / max(step_len, 1e-9)),
            "inliers_fwd": inf_f["inliers"],
            "inliers_bwd": inf_b["inliers"],
            "matches_fwd": inf_f["matches"],
            "matches_bwd": inf_b["matches"],
            "focal_i": f_i,
            "focal_j": f_j,
            "scale_i_over_j": scale,
            "scale_measured": bool(z_stream_i and z_stream_j),
        }
        checks["pnp_found"] = Tp_j_i is not None and Tp_i_j is not None
        if not checks["pnp_found"]:
            T = Tm_j_i
        else:
            Tb = Tp_i_j.copy()
            Tb[:3, 3] *= k_bf
            E = Tp_j_i @ Tb
            z_i = zf_i or 1.0  # translations in the forward window's median depths of frame i
            checks.update(
                rot_disagree_deg=float(np.degrees(np.linalg.norm(so3_log(E[:3, :3])))),
                trans_disagree_depth=float(np.linalg.norm(E[:3, 3]) / z_i),
                trans_disagree_steps=float(np.linalg.norm(E[:3, 3]) / unit),
                model_pnp_rot_deg=float(np.degrees(np.linalg.norm(so3_log(Tm_j_i[:3, :3].T @ Tp_j_i[:3, :3])))),
                pnp_trans_depth=float(np.linalg.norm(Tp_j_i[:3, 3]) / z_i),
            )
            # both directions measure the same edge: average them
            T = _average_T(Tp_j_i, inv_T(Tb))
        photo = photometric_check(
            imgs_i[-1], imgs_j[-1], pts_i, conf_i, T, self.cfg.conf_rel * float(np.median(conf_i)), f_i
        )
        checks.update(ncc=photo["ncc"], overlap=photo["overlap"])
        reasons = judge(checks, cfg)
        checks["reasons"] = reasons
        T = T.copy()
        T[:3, 3] /= rho_j
        return not reasons, T, scale, checks

    def close(self):
        self.rec.close()


def judge(checks: dict, cfg: LoopConfig) -> list[str]:
    """The verifier's decision from its measurements: the reasons a pair is
    rejected (empty: accepted). Every gate is separate, so each can be tested
    alone: PnP inliers both ways, forward/backward agreement (rotation,
    translation in depths), the model's own rotation against PnP's, and the
    warped point map's photometric agreement and overlap."""
    reasons = []
    if not checks.get("pnp_found") or min(checks["inliers_fwd"], checks["inliers_bwd"]) < cfg.min_inliers:
        reasons.append("too few PnP inliers")
    if checks.get("pnp_found"):
        if checks["rot_disagree_deg"] > cfg.max_rot_deg:
            reasons.append("rotation disagreement")
        if checks["trans_disagree_depth"] > cfg.max_trans_depth:
            reasons.append("translation disagreement")
        if checks["model_pnp_rot_deg"] > cfg.max_model_pnp_deg:
            reasons.append("model disagrees with PnP")
    if checks["ncc"] < cfg.min_ncc:
        reasons.append("photometric")
    if checks["overlap"] < cfg.min_overlap:
        reasons.append("overlap")
    return reasons


def fundamental_inliers(img_a: np.ndarray, img_b: np.ndarray, feats_a=None, feats_b=None) -> tuple[int, int]:
    """The cheap pre-check of a candidate pair: ORB matches (ratio test) and
    how many of them a fundamental matrix explains (RANSAC, 1 px) -> (matches,
    inliers). ``feats_*``: ``orb_features`` already computed."""
    import cv2

    ka, da = feats_a if feats_a is not None else orb_features(img_a)
    kb, db = feats_b if feats_b is not None else orb_features(img_b)
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        return 0, 0
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if len(good) < 8:
        return len(good), 0
    pa = ka[[m.queryIdx for m in good]]
    pb = kb[[m.trainIdx for m in good]]
    F, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 1.0, 0.999)
    return len(good), int(mask.sum()) if F is not None and mask is not None else 0


def orb_features(img: np.ndarray):
    """-> (keypoint positions [n, 2] float32, ORB descriptors [n, 32] uint8 or None)."""
    kp, des = _orb().detectAndCompute(_gray(img), None)
    return np.array([k.pt for k in kp], np.float32).reshape(-1, 2), des


def _orb():
    import cv2

    return cv2.ORB_create(nfeatures=1000, scaleFactor=1.2, nlevels=4, edgeThreshold=11, patchSize=15, fastThreshold=10)


class _Stopped(Exception):
    """The loop closure is shutting down: the job in hand is dropped."""


def _average_T(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = A[:3, :3] @ so3_exp(0.5 * so3_log(A[:3, :3].T @ B[:3, :3]))
    T[:3, 3] = 0.5 * (A[:3, 3] + B[:3, 3])
    return T


# ----------------------------------------------------------------- pose graph
def optimise_pose_graph(
    T_kf: np.ndarray, frames: np.ndarray, loops: list[LoopEdge], cfg: LoopConfig, step_len: float
) -> tuple[np.ndarray, dict]:
    """Keyframe poses ``T_kf`` [N, 4, 4] (raw chain) + loop edges -> corrected
    world-from-camera transforms [N, 4, 4] (the first keyframe fixed; under
    sim3 ``[sR, t]``, the scale applying to what follows the keyframe) and a report."""
    import gtsam

    N = len(T_kf)
    sim3 = cfg.model == "sim3"
    graph, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
    key = lambda k: gtsam.symbol("x", k)  # noqa: E731

    def pose(T):
        return gtsam.Pose3(T)

    def sim(T, s=1.0):
        # the normalised similarity [s R, t] is gtsam's (R, t / s, s)
        return gtsam.Similarity3(gtsam.Rot3(T[:3, :3]), T[:3, 3] / s, s)

    dof = 7 if sim3 else 6
    for k in range(N):
        init.insert(key(k), sim(T_kf[k]) if sim3 else pose(T_kf[k]))
    prior = gtsam.noiseModel.Isotropic.Sigma(dof, 1e-6)
    if sim3:
        graph.add(gtsam.PriorFactorSimilarity3(key(0), sim(T_kf[0]), prior))
    else:
        graph.add(gtsam.PriorFactorPose3(key(0), pose(T_kf[0]), prior))

    def sigmas(rot, trans, scale):
        s = [rot] * 3 + [trans] * 3
        # gtsam's Similarity3 tangent: [w (3), u (3), lambda]
        return np.array(s + [scale] if sim3 else s, float)

    def add_between(a, b, T_ab, sig, scale=1.0, robust=False):
        noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
        if robust:
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(cfg.loop_huber_k), noise)
        if sim3:
            graph.add(gtsam.BetweenFactorSimilarity3(key(a), key(b), sim(T_ab, scale), noise))
        else:
            graph.add(gtsam.BetweenFactorPose3(key(a), key(b), pose(T_ab), noise))

    for k, T_ab in enumerate(relative_steps(T_kf), start=1):
        n = max(int(frames[k] - frames[k - 1]), 1)
        rs = cfg.odom_rot_sigma * np.sqrt(n)
        ts = cfg.odom_trans_sigma * max(np.linalg.norm(T_ab[:3, 3]), 0.2 * step_len * n) + 1e-6
        add_between(k - 1, k, T_ab, sigmas(rs, ts, 0.01 * np.sqrt(n)))
    odometry = gtsam.NonlinearFactorGraph(graph)

    def with_loops(keep: list[bool], robust: bool = False):
        nonlocal graph
        graph = gtsam.NonlinearFactorGraph(odometry)
        first = graph.size()
        for e, k in zip(loops, keep, strict=True):
            if k:
                add_between(
                    e.j,
                    e.i,
                    e.T_j_i,
                    sigmas(cfg.loop_rot_sigma, cfg.loop_trans_sigma * step_len, cfg.loop_scale_sigma),
                    e.scale,
                    robust,
                )
        return graph, first

    t0 = time.perf_counter()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    # The first closure after a long drift lies far outside any robust
    # kernel's basin (a Cauchy kernel weighed it to nothing and the drift
    # stayed: measured), so: solve with plain Gaussians; with three loops or
    # more, drop those whose residual is far above the others' (they disagree
    # with the rest, the odometry included) and solve again; then polish with
    # a Huber kernel on the loops.
    keep = [True] * len(loops)
    g, first = with_loops(keep)
    opt = gtsam.LevenbergMarquardtOptimizer(g, init, params)
    res = opt.optimize()
    chi2 = [g.at(first + k).error(res) for k in range(len(loops))]
    dropped = []
    if len(loops) >= 3:
        med = float(np.median(chi2))
        keep = [c <= max(cfg.loop_outlier_ratio * med, 1.0) for c in chi2]
        dropped = [k for k, ok in enumerate(keep) if not ok]
        if dropped:
            g, first = with_loops(keep)
            res = gtsam.LevenbergMarquardtOptimizer(g, init, params).optimize()
    if loops:
        # polish from the Gaussian solution with a Huber kernel on the loops:
        # inside its basin now, it only tempers loops that still pull hard
        g, first = with_loops(keep, robust=True)
        opt = gtsam.LevenbergMarquardtOptimizer(g, res, params)
        res = opt.optimize()
    out = np.empty_like(T_kf)
    for k in range(N):
        v = res.atSimilarity3(key(k)) if sim3 else res.atPose3(key(k))
        if sim3:
            # gtsam's [R t; 0 1/s] is the similarity p -> s (R p + t) = [sR, st]
            sc = float(v.scale())
            T = np.eye(4)
            T[:3, :3] = sc * v.rotation().matrix()
            T[:3, 3] = sc * np.asarray(v.translation()).reshape(3)
            out[k] = T
        else:
            out[k] = v.matrix()
    report = {
        "keyframes": N,
        "loops": len(loops),
        "loops_dropped": dropped,
        "loop_chi2": [float(c) for c in chi2],
        "error_before": float(graph.error(init)),
        "error_after": float(graph.error(res)),
        "iterations": int(opt.iterations()),
        "ms": 1000 * (time.perf_counter() - t0),
    }
    return out, report


class _GraphProcess:
    """``optimise_pose_graph`` in a child interpreter (``python -m
    abot_edge.loop --graph-worker``), length-prefixed pickles over its
    stdin/stdout. A plain subprocess, not multiprocessing: spawn would
    re-import the user's main script."""

    def __init__(self):
        import subprocess
        import sys

        self.p = subprocess.Popen(
            [sys.executable, "-m", "abot_edge.loop", "--graph-worker"], stdin=subprocess.PIPE, stdout=subprocess.PIPE
        )

    def call(self, *args):
        import pickle
        import struct

        data = pickle.dumps(args, protocol=pickle.HIGHEST_PROTOCOL)
        self.p.stdin.write(struct.pack("<Q", len(data)) + data)
        self.p.stdin.flush()
        res = pickle.loads(_read_exact(self.p.stdout, struct.unpack("<Q", _read_exact(self.p.stdout, 8))[0]))
        if isinstance(res, BaseException):
            raise res
        return res

    def kill(self) -> None:
        self.p.kill()

    def close(self) -> None:
        try:
            self.p.stdin.close()
            self.p.wait(timeout=10)
        except Exception:  # noqa: BLE001 - a stuck child is killed, whatever went wrong
            self.p.kill()


def _read_exact(f, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = f.read(n - len(buf))
        if not chunk:
            raise EOFError("pose-graph process closed its pipe")
        buf += chunk
    return buf


def _graph_worker_main() -> None:
    import pickle
    import struct
    import sys

    inp, out = sys.stdin.buffer, sys.stdout.buffer
    while True:
        head = inp.read(8)
        if len(head) < 8:
            return
        args = pickle.loads(_read_exact(inp, struct.unpack("<Q", head)[0]))
        try:
            res = optimise_pose_graph(*args)
        except Exception as e:  # noqa: BLE001 - handed back to the caller, who raises it
            res = e
        data = pickle.dumps(res, protocol=pickle.HIGHEST_PROTOCOL)
        out.write(struct.pack("<Q", len(data)) + data)
        out.flush()


# -------------------------------------------------------------- the frontend
@dataclass
class _Keyframe:
    kid: int
    frame: int
    images: np.ndarray | None  # [context + 1, H, W, 3] uint8
    points: np.ndarray | None  # [n, 3] float32 camera frame
    colors: np.ndarray | None  # [n, 3] uint8
    depth: float | None = None  # median depth as the stream saw it (a scale probe)

    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.images, self.points, self.colors) if a is not None)


class LoopClosure:
    """``lc.push(result)`` after every ``rec.step`` (the reconstructor made with
    ``descriptors=True, keep_image=True``); ``lc.trajectory()`` gives the
    corrected poses of every frame so far; ``lc.close()`` drains the worker.

    Never blocks the caller: ``push`` copies a few arrays and queues a job;
    retrieval, verification and optimisation happen on the worker thread.
    """

    def __init__(self, model_dir, cfg: LoopConfig | None = None, provider: str = "cpu", threads: int = 1):
        _need_loop_extra()
        self.cfg = cfg or LoopConfig()
        self.model_dir, self.provider, self.threads = model_dir, provider, threads
        self.index = PlaceIndex(self.cfg)
        self._lock = threading.Lock()
        self._poses = np.empty((1024, 12))  # raw T_world_cam[:3, :4] of every frame
        self._times = np.empty(1024)
        self._anchor = np.empty(1024, np.int64)  # keyframe id each frame follows
        self.n_frames = 0
        self._kf_frames: list[int] = []
        self._kf: dict[int, _Keyframe] = {}
        self._with_images: collections.deque[int] = collections.deque()  # keyframes holding images, oldest first
        self._kf_bytes = 0
        self._recent: list[np.ndarray] = []  # last `context` model inputs (uint8)
        self._steps: list[float] = []  # odometry step lengths (robust scale of the model's units)
        self.loops: list[LoopEdge] = []
        self.rejected: list[dict] = []
        self.queries: list[dict] = []  # per query, each candidate and what became of it (the last `query_log`)
        self._failed: dict[int, int] = {}  # candidate keyframe -> the query keyframe it last failed for
        self._qfeat = None
        self._corr = None  # (corrected keyframe poses [n, 4, 4], n) from the last optimisation
        self._jobs: queue.Queue = queue.Queue(maxsize=self.cfg.queue_size)
        self._last_loop_kf = -(10**9)
        self.stats = {
            "keyframes": 0,
            "queries": 0,
            "candidates": 0,
            "prechecked_out": 0,
            "verified": 0,
            "accepted": 0,
            "rejected": 0,
            "jobs_dropped": 0,
            "jobs_stopped": 0,  # interrupted by a shutdown that did not wait for them
            "images_dropped": 0,
            "optimisations": 0,
            "optimise_ms": 0.0,
            "verify_ms": 0.0,
            "push_ms": 0.0,
            "worker_errors": 0,
        }
        self.on_update = None  # called (from the worker) after each optimisation
        self._verifier = None
        self._pool = None
        self._graph_in_process = False  # set when the child process failed (the config is the caller's)
        self._stop = False
        self._abort = False  # close(drain=False): the job in hand stops at its next model step
        self._worker = threading.Thread(target=self._run, name="abot-loop", daemon=True)
        self._worker.start()

    # ----------------------------------------------------------- stream side
    def push(self, res) -> None:
        t0 = time.perf_counter()
        if res.descriptor is None or res.image is None:
            raise AbotEdgeError(
                "loop closure needs FrameResult.descriptor and .image: "
                "StreamingReconstructor(..., descriptors=True, keep_image=True)"
            )
        n = self.n_frames
        if n >= len(self._poses):
            self._poses = np.concatenate([self._poses, np.empty_like(self._poses)])
            self._times = np.concatenate([self._times, np.empty_like(self._times)])
            self._anchor = np.concatenate([self._anchor, np.empty_like(self._anchor)])
        self._poses[n] = res.T_world_cam[:3, :4].reshape(-1)
        self._times[n] = np.nan if res.timestamp is None else res.timestamp
        if res.T_prev_cur is not None:
            self._steps.append(float(np.linalg.norm(res.T_prev_cur[:3, 3])))
            if len(self._steps) > 512:
                del self._steps[:256]
        img = np.clip(res.image * 255.0 + 0.5, 0, 255).astype(np.uint8)
        is_kf = n % self.cfg.kf_every == 0
        if is_kf:
            ctx = self._recent[-self.cfg.context :] if self.cfg.context else []
            if len(ctx) == self.cfg.context:
                pts = col = None
                if res.points_cam is not None and res.conf is not None:
                    pts, col = self._sample_points(res, img)
                with self._lock:
                    kid = self.index.add(res.descriptor)
                    self._kf_frames.append(n)
                    kf = _Keyframe(kid, n, np.stack([*ctx, img]), pts, col, _median_depth(res.points_cam, res.conf))
                    self._kf[kid] = kf
                    self._with_images.append(kid)
                    self._kf_bytes += kf.nbytes()
                    self.stats["keyframes"] += 1
                    self._enforce_budget()
                self._anchor[n] = kid
                self._enqueue(kid)
            else:
                is_kf = False
        if not is_kf:
            self._anchor[n] = len(self._kf_frames) - 1
        self._recent.append(img)
        del self._recent[: -max(self.cfg.context, 1)]
        self.n_frames = n + 1
        self.stats["push_ms"] += 1000 * (time.perf_counter() - t0)

    def _enqueue(self, kid: int) -> None:
        """Queue a keyframe's query; when the worker is behind, the oldest
        pending query goes (counted): a revisit is happening now, not then."""
        while True:
            try:
                self._jobs.put_nowait(kid)
                return
            except queue.Full:
                try:
                    self._jobs.get_nowait()
                    self._jobs.task_done()
                    self.stats["jobs_dropped"] += 1
                except queue.Empty:
                    pass

    def _sample_points(self, res, img):
        """The confident half of the point map, thinned evenly to ``points_per_keyframe``."""
        conf = res.conf.reshape(-1)
        z = res.points_cam.reshape(-1, 3)[:, 2]
        ok = np.flatnonzero((conf >= np.median(conf[::16])) & np.isfinite(z))
        sel = ok[:: max(1, len(ok) // self.cfg.points_per_keyframe)][: self.cfg.points_per_keyframe]
        return res.points_cam.reshape(-1, 3)[sel].astype(np.float32), img.reshape(-1, 3)[sel]

    def _enforce_budget(self) -> None:
        """Over budget: drop the images of every other keyframe in the oldest
        half of those that still have them (old places get sparser, recent
        ones stay dense); repeated until under budget. Amortised O(1)."""
        budget = self.cfg.budget_mb * 1e6
        while self._kf_bytes > budget and len(self._with_images) > 1:
            old = [self._with_images.popleft() for _ in range(len(self._with_images) // 2)]
            for n, kid in enumerate(old):
                if n % 2 == 0:
                    kf = self._kf[kid]
                    self._kf_bytes -= kf.images.nbytes
                    kf.images = None
                    self.stats["images_dropped"] += 1
            self._with_images.extendleft(reversed([k for n, k in enumerate(old) if n % 2]))

    # ----------------------------------------------------------- worker side
    def _step_len(self) -> float:
        return float(np.median(self._steps)) if self._steps else 1.0

    def _run(self) -> None:
        # the worker only gets the CPU the stream leaves idle (SCHED_IDLE; else nice)
        tid = threading.get_native_id()
        try:
            os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
        except (OSError, AttributeError):
            try:
                os.setpriority(os.PRIO_PROCESS, tid, self.cfg.worker_nice)
            except (OSError, AttributeError):
                pass
        while True:
            kid = self._jobs.get()
            try:
                if kid is None:
                    return
                self._process(kid)
            except _Stopped:
                self.stats["jobs_stopped"] += 1
            except Exception:  # the stream must go on; the error is logged and counted
                log.exception("loop closure worker: keyframe %d", kid)
                self.stats["worker_errors"] += 1
            finally:
                self._jobs.task_done()

    def _process(self, kid: int) -> None:
        cfg = self.cfg
        if kid - self._last_loop_kf <= cfg.nms_keyframes:
            return
        with self._lock:
            frame_i = self._kf_frames[kid]
            # last keyframe outside the exclusion window
            last = int(np.searchsorted(self._kf_frames, frame_i - cfg.exclude_frames, side="right")) - 1
            if last < cfg.seq_len or not self.index.ready:
                return
            self.stats["queries"] += 1
            cands = self.index.query(kid, last)
            cands = self._expand(kid, cands, last)
        q = {"keyframe": kid, "frame": frame_i, "candidates": []}
        self.queries.append(q)
        del self.queries[: -cfg.query_log]
        tried = 0
        verified = 0
        for j, score, seq, single in cands:
            c = {"keyframe": j, "frame": self._kf_frames[j], "score": round(score, 4)}
            c.update(seq=round(seq, 4), single=round(single, 4))
            q["candidates"].append(c)
            if score < cfg.min_score:
                c["result"] = "score below min_score"
                continue
            if kid - self._failed.get(j, -(10**9)) <= cfg.retry_keyframes:
                c["result"] = "failed recently"
                continue
            kj = self._kf.get(j)
            if kj is None or kj.images is None:
                c["result"] = "no images (memory budget)"
                continue
            if tried >= cfg.precheck_per_query or verified >= cfg.verify_per_query or self._abort:
                c["result"] = "over the query's budget"
                continue
            tried += 1
            self.stats["candidates"] += 1
            matches, inl = fundamental_inliers(self._kf[kid].images[-1], kj.images[-1], self._query_features(kid))
            c.update(f_matches=matches, f_inliers=inl)
            if inl < cfg.min_f_inliers:
                c["result"] = "pre-check: too few fundamental inliers"
                self._failed[j] = kid
                self.stats["prechecked_out"] += 1
                continue
            verified += 1
            edge = self.try_loop(kid, j, score)
            if edge is None:
                self._failed[j] = kid
                c["result"] = "rejected: " + ", ".join(self.rejected[-1]["checks"]["reasons"])
                continue
            c["result"] = "accepted"
            break

    def _expand(self, kid: int, cands: list, last: int) -> list:
        """The index's candidates, with the ``neighbours`` keyframes either side
        of the best three added (the best view of a place is often next to the
        best descriptor match), scored the same way, best first."""
        have = {c[0] for c in cands}
        extra = []
        for j, *_ in cands[:3]:
            for d in range(1, self.cfg.neighbours + 1):
                for n in (j - d, j + d):
                    if 0 <= n <= last and n not in have:
                        have.add(n)
                        extra.append((n, *self.index.score(kid, n)))
        return sorted(cands + extra, key=lambda c: -c[1])

    def _query_features(self, kid: int):
        """ORB features of the query keyframe, computed once per query."""
        if self._qfeat is None or self._qfeat[0] != kid:
            self._qfeat = (kid, orb_features(self._kf[kid].images[-1]))
        return self._qfeat[1]

    def try_loop(self, i: int, j: int, score: float = float("nan")) -> LoopEdge | None:
        """Verify keyframes (i, j) with the model; on success add the edge and
        re-optimise. Public so a caller (or a test) can propose a pair."""
        if self._verifier is None:
            self._verifier = LoopVerifier(self.model_dir, self.cfg, self.provider, self.threads, lambda: self._abort)
        ki, kj = self._kf[i], self._kf[j]
        imgs_i, imgs_j = ki.images, kj.images  # the budget may drop them meanwhile; these stay valid
        if imgs_i is None or imgs_j is None:
            return None
        t0 = time.perf_counter()
        ok, T_j_i, scale, checks = self._verifier.verify(imgs_i, imgs_j, self._step_len(), ki.depth, kj.depth)
        self.stats["verify_ms"] += 1000 * (time.perf_counter() - t0)
        self.stats["verified"] += 1
        edge = LoopEdge(i, j, ki.frame, kj.frame, T_j_i, score, checks, scale)
        if not ok:
            self.stats["rejected"] += 1
            self.rejected.append({k: v for k, v in edge.as_dict().items() if k != "T_j_i"})
            del self.rejected[: -self.cfg.query_log]
            log.info("loop %d<->%d rejected: %s", ki.frame, kj.frame, ", ".join(checks["reasons"]))
            return None
        self.stats["accepted"] += 1
        self.loops.append(edge)
        self._last_loop_kf = i
        log.info("loop %d<->%d accepted (score %.3f, ncc %.2f)", ki.frame, kj.frame, score, checks["ncc"])
        self.optimise()
        return edge

    def optimise(self) -> dict:
        with self._lock:
            n_kf = len(self._kf_frames)
            frames = np.asarray(self._kf_frames)
            T_kf = self._raw(frames)
            loops = [e for e in self.loops if e.i < n_kf]
        args = (T_kf, frames, loops, self.cfg, self._step_len())
        corr = None
        if self.cfg.graph_process and not self._graph_in_process:
            try:
                if self._pool is None:
                    self._pool = _GraphProcess()
                corr, report = self._pool.call(*args)  # waits on a pipe, without the GIL
            except (OSError, EOFError) as e:
                if self._abort:  # close(drain=False) ended the child mid-solve: the last trajectory stands
                    raise _Stopped from e
                log.warning("pose-graph process failed (%s); optimising in this process from now on", e)
                self.stats["worker_errors"] += 1
                self._pool, self._graph_in_process = None, True
        if corr is None:
            corr, report = optimise_pose_graph(*args)
        self._corr = (corr, n_kf)  # one reference swap: readers see old or new, never half
        self.stats["optimisations"] += 1
        self.stats["optimise_ms"] += report["ms"]
        self.last_report = report
        if self.on_update is not None:
            self.on_update(self)
        return report

    # ---------------------------------------------------------------- output
    def _raw(self, idx) -> np.ndarray:
        idx = np.asarray(idx)
        T = np.tile(np.eye(4), (len(idx), 1, 1))
        T[:, :3, :4] = self._poses[idx].reshape(-1, 3, 4)
        return T

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """-> (timestamps [n], corrected T_world_cam [n, 4, 4]) of every frame
        pushed so far (the raw chain where no loop has been closed yet)."""
        n = self.n_frames
        T = self._raw(np.arange(n))
        if self._corr is not None:
            corr, m = self._corr
            # frames after the last optimised keyframe follow the newest correction
            a = np.minimum(self._anchor[:n], m - 1)
            ok = a >= 0
            kf = np.asarray(self._kf_frames[:m])
            # frame -> its keyframe: corrected_kf @ raw_kf^-1 @ raw_frame (a similarity under sim3)
            delta = np.einsum("nij,njk->nik", corr, inv_T(self._raw(kf)))
            M = np.einsum("nij,njk->nik", delta[a[ok]], T[ok])
            s = np.cbrt(np.linalg.det(M[:, :3, :3]))
            M[:, :3, :3] /= s[:, None, None]
            T[ok] = M
        return self._times[:n].copy(), T

    def map_points(self, voxel_size: float = 0.05):
        """Keyframe point samples placed with the corrected poses, voxelised."""
        from .mapping import VoxelMap

        _, T = self.trajectory()
        vm = VoxelMap(voxel_size=voxel_size, conf_threshold=-1.0, max_points_per_frame=10**9)
        with self._lock:
            kfs = [k for k in self._kf.values() if k.points is not None and len(k.points)]
        if kfs:  # one insert of them all: one voxelisation, not one merge per keyframe
            p = np.concatenate([k.points @ T[k.frame][:3, :3].T + T[k.frame][:3, 3] for k in kfs])
            c = np.concatenate([k.colors for k in kfs]).astype(np.float32) / 255.0
            vm.insert(p, np.ones(len(p)), c)
        return vm.points()

    def write(
        self, out_dir: str | Path, prefix: str = "trajectory_lc", with_map: bool = True, with_log: bool = True
    ) -> dict:
        """``{prefix}_tum.txt``, ``{prefix}_kitti.txt``, ``loops.json`` (with
        the rejected pairs and every query's candidates when ``with_log``) and
        ``map_lc.ply`` (when point samples exist), each written atomically.
        Safe to call from the worker (``on_update``) while the stream runs."""
        import json

        from .writers import write_ply, write_trajectory

        out = Path(out_dir)
        t, T = self.trajectory()
        tum, kit = out / f"{prefix}_tum.txt", out / f"{prefix}_kitti.txt"
        write_trajectory(tum, kit, np.where(np.isfinite(t), t, np.arange(len(t), dtype=float)), T)
        files = [tum.name, kit.name]
        pts, cols = self.map_points() if with_map else (np.empty((0, 3)), None)
        if len(pts):
            write_ply(out / "map_lc.ply", pts, cols)
            files.append("map_lc.ply")
        info = {
            "config": asdict(self.cfg),
            "stats": self.summary(),
            "loops": [e.as_dict() for e in self.loops],
        }
        if with_log:  # the per-query log is for the end of the run, not for every update
            info.update(rejected=self.rejected, queries=self.queries)
        tmp = out / "loops.json.tmp"
        tmp.write_text(json.dumps(info, indent=2, default=float) + "\n")
        os.replace(tmp, out / "loops.json")
        return {"files": files + ["loops.json"]}

    def summary(self) -> dict:
        s = dict(self.stats)
        s["memory_mb"] = round((self._kf_bytes + self.index.nbytes()) / 1e6, 3)
        s["push_ms_mean"] = s["push_ms"] / max(self.n_frames, 1)
        return s

    def drain(self, timeout: float | None = None) -> bool:
        """Wait until every queued job is processed (-> True) or ``timeout``."""
        t0 = time.perf_counter()
        while self._jobs.unfinished_tasks:
            if timeout is not None and time.perf_counter() - t0 > timeout:
                return False
            time.sleep(0.01)
        return True

    def close(self, drain: bool = True) -> None:
        if self._stop:
            return
        self._stop = True
        if not drain:
            # a shutdown (Ctrl-C, SIGTERM): pending queries go, the job in hand
            # stops at its next model step, a pose-graph solve is ended (the last
            # optimised trajectory stands)
            self._abort = True
            while True:
                try:
                    self._jobs.get_nowait()
                    self._jobs.task_done()
                except queue.Empty:
                    break
            pool = self._pool
            if pool is not None:
                pool.kill()
        self._jobs.put(None)
        self._worker.join()
        if self._verifier is not None:
            self._verifier.close()
        if self._pool is not None:
            self._pool.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


if __name__ == "__main__" and "--graph-worker" in __import__("sys").argv:
    _graph_worker_main()
