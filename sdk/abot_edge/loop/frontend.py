"""``LoopClosure``: the non-blocking front end beside the stream (keyframes,
the worker thread, queries within a budget, corrections, outputs)."""

from __future__ import annotations

import collections
import logging
import os
import queue
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import AbotEdgeError
from ..se3 import inv_T
from .config import LoopConfig, LoopEdge, _need_loop_extra
from .graph import _GraphProcess, optimise_pose_graph
from .index import PlaceIndex
from .verify import LoopVerifier, _Stopped, fundamental_inliers, median_depth, orb_features

log = logging.getLogger(__name__)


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
                    kf = _Keyframe(kid, n, np.stack([*ctx, img]), pts, col, median_depth(res.points_cam, res.conf))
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
            feats = (self._query_features(kid), orb_features(kj.images[-1]))  # computed once for both checks
            matches, inl = fundamental_inliers(self._kf[kid].images[-1], kj.images[-1], *feats)
            c.update(f_matches=matches, f_inliers=inl)
            if inl < cfg.min_f_inliers:
                c["result"] = "pre-check: too few fundamental inliers"
                self._failed[j] = kid
                self.stats["prechecked_out"] += 1
                continue
            verified += 1
            edge = self.try_loop(kid, j, score, feats)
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

    def try_loop(self, i: int, j: int, score: float = float("nan"), feats: tuple | None = None) -> LoopEdge | None:
        """Verify keyframes (i, j) with the model; on success add the edge and
        re-optimise. Public so a caller (or a test) can propose a pair;
        ``feats``: the two keyframes' ORB features when already computed."""
        if self._verifier is None:
            self._verifier = LoopVerifier(self.model_dir, self.cfg, self.provider, self.threads, lambda: self._abort)
        ki, kj = self._kf[i], self._kf[j]
        imgs_i, imgs_j = ki.images, kj.images  # the budget may drop them meanwhile; these stay valid
        if imgs_i is None or imgs_j is None:
            return None
        t0 = time.perf_counter()
        ok, T_j_i, scale, checks = self._verifier.verify(imgs_i, imgs_j, self._step_len(), ki.depth, kj.depth, feats)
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
        from ..mapping import VoxelMap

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

        from ..writers import write_ply, write_trajectory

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
