"""Verification of a candidate pair: the fundamental-matrix pre-check, the
model's joint windows both ways, PnP on the model's depth, forward/backward
agreement, the model's own rotation and the photometric check, decided by
``judge``."""

from __future__ import annotations

import numpy as np

from ..pinhole import focal_from_points, points_on_rays
from ..se3 import inv_T, so3_exp, so3_log
from .config import LoopConfig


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
    img_a: np.ndarray,
    img_b: np.ndarray,
    points_a: np.ndarray,
    mask_a: np.ndarray,
    focal: float,
    reproj_px: float = 2.0,
    feats_a=None,
    feats_b=None,
) -> tuple[np.ndarray | None, dict]:
    """ORB matches a -> b, frame a's model points at a's keypoints, PnP-RANSAC
    in b -> (T_b_a or None, {matches, inliers}). ``feats_*``: ``orb_features``
    already computed."""
    import cv2

    H, W = points_a.shape[:2]
    info = {"matches": 0, "inliers": 0}
    pa, pb = ratio_matches(img_a, img_b, feats_a, feats_b)
    if len(pa) < 8:
        return None, info
    pa, pb = pa.astype(np.float64), pb.astype(np.float64)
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


def median_depth(points: np.ndarray | None, conf: np.ndarray | None) -> float | None:
    """Median depth of the confident half of a point map (a scale probe)."""
    if points is None or conf is None:
        return None
    z, c = points[::4, ::4, 2], conf[::4, ::4]  # a 1/16 subsample is plenty for a median
    m = (c >= np.median(c)) & np.isfinite(z) & (z > 1e-6)
    return float(np.median(z[m])) if m.any() else None


class LoopVerifier:
    """Runs the model on joint windows with its own ONNX sessions."""

    def __init__(self, model_dir, cfg: LoopConfig, provider: str = "cpu", threads: int = 1, stop=None):
        from ..reconstructor import StreamingReconstructor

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
            z_last = median_depth(r.points_cam, r.conf)
        self._check_stop()
        r = self.rec.step(target, dense=True)
        return r.T_prev_cur, r.points_cam, r.conf, z_last

    def _check_stop(self) -> None:
        if self.stop():
            raise _Stopped

    def _measure(self, ctx_b: np.ndarray, img_a: np.ndarray, img_b: np.ndarray, feats_a=None, feats_b=None):
        """Joint window (b's context, then a): the model's T_b_a, a's point map,
        PnP of a's points in b, and the window's median depths of a and b."""
        T_model, pts, conf, z_b = self.window(ctx_b, img_a)
        z_a = median_depth(pts, conf)
        mask = (conf >= self.cfg.conf_rel * float(np.median(conf))) & np.isfinite(pts).all(-1) & (pts[..., 2] > 1e-6)
        f = focal_from_points(pts, mask)
        T_pnp, info = (None, {"matches": 0, "inliers": 0})
        if np.isfinite(f) and f > 0:
            pts = points_on_rays(pts[..., 2], f)
            T_pnp, info = pnp_on_points(img_a, img_b, pts, mask, f, self.cfg.reproj_px, feats_a, feats_b)
        return T_model, T_pnp, pts, conf, f, info, z_a, z_b

    def verify(
        self,
        imgs_i: np.ndarray,
        imgs_j: np.ndarray,
        step_len: float,
        z_stream_i: float | None = None,
        z_stream_j: float | None = None,
        feats: tuple | None = None,
    ) -> tuple[bool, np.ndarray, float, dict]:
        """``imgs_*``: [context + 1, H, W, 3] uint8, the keyframe last;
        ``z_stream_*``: the keyframes' median depth as the stream saw them
        (None in pose-only streams); ``feats``: the two keyframes'
        ``orb_features`` when the caller has them. -> (accepted, T_j_i in j's stream units,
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
        fi, fj = feats if feats is not None else (orb_features(imgs_i[-1]), orb_features(imgs_j[-1]))
        Tm_j_i, Tp_j_i, pts_i, conf_i, f_i, inf_f, zf_i, zf_j = self._measure(imgs_j, imgs_i[-1], imgs_j[-1], fi, fj)
        Tm_i_j, Tp_i_j, _, _, f_j, inf_b, _, zb_i = self._measure(imgs_i, imgs_j[-1], imgs_i[-1], fj, fi)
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

    pa, pb = ratio_matches(img_a, img_b, feats_a, feats_b)
    if len(pa) < 8:
        return len(pa), 0
    F, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 1.0, 0.999)
    return len(pa), int(mask.sum()) if F is not None and mask is not None else 0


def ratio_matches(img_a, img_b, feats_a=None, feats_b=None) -> tuple[np.ndarray, np.ndarray]:
    """ORB matches a -> b that pass the ratio test (0.8): their positions in
    a and in b, ``[n, 2]`` float32 each (none when either frame has fewer
    than 8 keypoints). ``feats_*``: ``orb_features`` already computed."""
    import cv2

    ka, da = feats_a if feats_a is not None else orb_features(img_a)
    kb, db = feats_b if feats_b is not None else orb_features(img_b)
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    return ka[[m.queryIdx for m in good]].reshape(-1, 2), kb[[m.trainIdx for m in good]].reshape(-1, 2)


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
