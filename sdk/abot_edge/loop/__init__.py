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

Needs the ``loop`` extra (gtsam, faiss-cpu); imported lazily."""

from __future__ import annotations

from ..pinhole import focal_from_points, points_on_rays
from .config import LoopConfig, LoopEdge
from .frontend import LoopClosure
from .graph import optimise_pose_graph
from .index import PlaceIndex
from .verify import (
    LoopVerifier,
    fundamental_inliers,
    judge,
    median_depth,
    orb_features,
    photometric_check,
    pnp_on_points,
)

__all__ = [
    "LoopClosure",
    "LoopConfig",
    "LoopEdge",
    "LoopVerifier",
    "PlaceIndex",
    "focal_from_points",
    "fundamental_inliers",
    "judge",
    "median_depth",
    "optimise_pose_graph",
    "orb_features",
    "photometric_check",
    "pnp_on_points",
    "points_on_rays",
]
