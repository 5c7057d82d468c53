"""The loop closure's settings and its loop edges."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import AbotEdgeError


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
