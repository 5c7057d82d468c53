"""The keyframe pose graph (GTSAM, Pose3 or Similarity3), solved in a child
interpreter (``python -m abot_edge.loop --graph-worker``): GTSAM keeps
the GIL while it solves."""

from __future__ import annotations

import time

import numpy as np

from ..se3 import relative_steps
from .config import LoopConfig, LoopEdge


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
            [sys.executable, "-m", "abot_edge.loop", "--graph-worker"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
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
