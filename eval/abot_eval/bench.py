"""``abot-edge bench``: the paper's runtime protocol on a model package.

Frames are generated (or read) and converted to the package resolution
before timing; 64 untimed warm-up frames; reset; one timed pass. Memory is
the process RSS (CPU) sampled along the stream; with ``heap=True`` also the
Python heap (tracemalloc) at the same checkpoints. In the same run and on the
same frames: the PyTorch reference ``step`` (eager) and a no-cache baseline
that recomputes the whole K-frame window for every frame, when torch and the
export extra are installed.
"""

from __future__ import annotations

import gc
import os
import time

import numpy as np
from abot_edge.reconstructor import StreamingReconstructor, lookahead_threads
from abot_edge.tracks import WINDOW_FRAMES


def rss_mb() -> float:
    try:
        with open(f"/proc/{os.getpid()}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:  # not Linux: peak instead of current
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def gemm_gflops(n: int = 1024, reps: int = 8) -> float:
    """This machine's measured fp32 GEMM rate (numpy's BLAS, its threads)."""
    a = np.random.default_rng(0).random((n, n), dtype=np.float32)
    b = a.T.copy()
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9


def make_frames(n: int, H: int, W: int, seed: int = 0) -> np.ndarray:
    """A moving smooth texture at the package resolution, uint8 ``[n, H, W, 3]``."""
    import cv2

    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.random((H * 2, W * 2, 3)).astype(np.float32), (0, 0), 3)
    big = ((big - big.min()) / np.ptp(big) * 255).astype(np.uint8)
    out = np.empty((n, H, W, 3), np.uint8)
    for i in range(n):
        dy = int((H / 2) * (1 + np.sin(i / 23)) / 2)
        dx = int((W / 2) * (1 + np.sin(i / 37)) / 2)
        out[i] = big[dy : dy + H, dx : dx + W]
    return out


def _torch_rates(model, frames: np.ndarray, threads: int | None, K: int) -> dict:
    """The PyTorch reference ``model`` (``abot_export.verify.reference_for``)
    stepped with its own cache, and re-run on the whole window every frame."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float().div(255)  # [N, 3, H, W]
    n = len(x)
    with torch.no_grad():
        st = model.init_state()
        for i in range(min(8, n)):
            _, st = model.step(x[i : i + 1], st)
        st = model.init_state()
        t = time.perf_counter()
        for i in range(n):
            _, st = model.step(x[i : i + 1], st)
        torch_fps = n / (time.perf_counter() - t)
        m = min(n, 2 * K)
        t = time.perf_counter()
        for i in range(m):
            model.forward_sequence(x[max(0, i - K + 1) : i + 1][None])  # the whole window, every frame
        nocache_fps = m / (time.perf_counter() - t)
    return {"torch_fps": torch_fps, "nocache_fps": nocache_fps, "torch_frames": n, "nocache_frames": m}


def run_bench(
    model_dir,
    frames: int = 300,
    pose_only: bool = False,
    provider: str = "cpu",
    threads: int | None = None,
    warmup: int = 64,
    torch_frames: int = 100,
    heap: bool = False,
    checkpoints: int = 10,
    reference=None,
    torch_note: str | None = None,
    track_refine: str | None = None,
    lookahead: bool = False,
) -> dict:
    """``lookahead``: the timed pass feeds ``StreamingReconstructor.stream``
    (the next frame encoded beside this one's decoder step) instead of
    calling ``step`` per frame, at ``reconstructor.lookahead_threads`` unless
    ``threads`` says otherwise. The torch baseline runs at ``threads``
    (None: torch's own count) either way."""
    rec = StreamingReconstructor(
        model_dir,
        provider=provider,
        pose_only=pose_only,
        threads=lookahead_threads(pose_only, track_refine, threads) if lookahead else threads,
        track_refine=track_refine,
    )
    pkg = rec.package
    data = make_frames(frames + warmup, pkg.height, pkg.width)
    for _ in rec.stream(data[:warmup]) if lookahead else (rec.step(x) for x in data[:warmup]):
        pass
    rec.reset()
    rec.reset_latency()
    gc.collect()
    if heap:
        import tracemalloc

        tracemalloc.start()
    every = max(1, frames // checkpoints)
    mem, heap_mb, at = [], [], []
    base_rss = rss_mb()
    t = time.perf_counter()
    feed = rec.stream(data[warmup:]) if lookahead else (rec.step(x) for x in data[warmup:])
    for i, _ in enumerate(feed):
        if (i + 1) % every == 0 or i == frames - 1:
            mem.append(round(rss_mb(), 2))
            at.append(i + 1)
            if heap:
                heap_mb.append(round(tracemalloc.get_traced_memory()[0] / 2**20, 4))
    elapsed = time.perf_counter() - t
    if heap:
        tracemalloc.stop()
    fps = frames / elapsed
    flops = pkg.manifest.get("flops_per_frame", {})
    model_gflops = (flops.get("pose_only") if pose_only else flops.get("total")) or 0
    gemm = gemm_gflops()
    out = {
        "model": str(model_dir),
        "provider": provider,
        "pose_only": pose_only,
        "track_refine": track_refine,
        "feed": "stream (lookahead)" if lookahead else "step",
        "session_threads": rec.rc.threads,
        "frames": frames,
        "precision": pkg.precision,
        "resolution": [pkg.height, pkg.width],
        "fps": fps,
        "ms_per_frame": {"total": 1e3 / fps, **rec.graph_latency_ms()},
        "peak_memory_mb": max(mem),
        "baseline_rss_mb": round(base_rss, 2),
        "memory_mb_along_stream": mem,
        "memory_checkpoints": at,
        "gemm_gflops": gemm,
        "model_gflops_per_frame": model_gflops / 1e9,
        "achieved_gflops": model_gflops / 1e9 * fps,
    }
    out["fraction_of_gemm_rate"] = out["achieved_gflops"] / gemm if gemm else None
    if heap:
        out["python_heap_mb_along_stream"] = heap_mb
    rec.close()
    if torch_note is not None:  # why there is no reference to time (the caller says)
        out["torch_note"] = torch_note
    if reference is not None:
        tr = _torch_rates(reference, data[warmup : warmup + min(torch_frames, frames)], threads, pkg.window)
        out.update(tr)
        if tr.get("torch_fps"):
            out["speedup_vs_torch"] = fps / tr["torch_fps"]
            out["speedup_vs_nocache"] = fps / tr["nocache_fps"]
    for k in ("torch_fps", "nocache_fps", "speedup_vs_torch", "speedup_vs_nocache"):
        out.setdefault(k, None)
    return out


PIPELINE_STAGES = ("step", "map", "writers")


def run_pipeline_bench(
    model_dir,
    frames: int = 300,
    provider: str = "cpu",
    threads: int | None = None,
    warmup: int = 32,
    out_dir=None,
    fps_in: float = 30.0,
    lookahead: bool = False,
    track_direction: str = "tracks",
    track_window: int = WINDOW_FRAMES,
    camera_size: tuple[int, int] = (480, 640),
) -> dict:
    """``run``'s pipeline as a user runs it, source decoding excluded: the
    frames are made beforehand at the camera's size (``camera_size`` h, w:
    640x480 by default; a wide one is tracked on its whole view,
    ``TrackConfig.full_view`` "auto"; fitted by the SDK each step); then
    per frame the step with its defaults (KLT tracks,
    the still check, the package's step filter, the dense head), the voxel
    map and the trajectory writers. ``pipeline_fps`` and the mean latency of
    each stage (``ms_per_frame``: ``step`` split into its graphs and the
    tracks (the wait for the KLT thread and the solve: the tracking itself
    runs beside the graphs), ``map`` (handing the frame to the map's thread:
    the insert runs beside the next step), ``writers``). ``lookahead``: the
    frames go through ``StreamingReconstructor.stream`` (``step`` then is the
    wait for each result), at ``reconstructor.lookahead_threads`` unless
    ``threads`` says otherwise. ``track_direction``, ``track_window``: ``run
    --track-direction``, ``--track-window``."""
    import tempfile
    from pathlib import Path

    from abot_edge.mapping import MapInserter, VoxelMap
    from abot_edge.tracks import track_setting
    from abot_edge.writers import TrajectoryWriter

    tracks = track_setting("direction", direction=track_direction, window=track_window)
    rec = StreamingReconstructor(
        model_dir,
        provider=provider,
        threads=lookahead_threads(False, tracks, threads) if lookahead else threads,
        track_refine=tracks,
        step_smooth_s="auto",
    )
    vmap = VoxelMap(conf_threshold=rec.package.map_conf)
    inserter = MapInserter(vmap)  # as run builds its map: beside the next frame's step
    h, w = (int(x) for x in camera_size)
    if h < 16 or w < 16:
        raise ValueError(f"camera_size={camera_size!r}: at least 16x16 pixels")
    data = make_frames(frames + warmup, h, w)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(out_dir or tmp)
        root.mkdir(parents=True, exist_ok=True)
        traj = TrajectoryWriter(root / "trajectory_tum.txt", root / "trajectory_kitti.txt")

        def feed(first: int, n: int):
            items = ((data[first + i], i / fps_in) for i in range(n))
            return (r for _, r in rec.stream(items)) if lookahead else (rec.step(*x) for x in items)

        for _ in feed(0, warmup):
            pass
        rec.reset()
        rec.reset_latency()
        ms = dict.fromkeys(PIPELINE_STAGES, 0.0)
        gc.collect()
        t0 = time.perf_counter()
        results = feed(warmup, frames)
        for _ in range(frames):
            a = time.perf_counter()
            res = next(results)
            b = time.perf_counter()
            if res.points_world is not None:
                inserter.put(res.points_world, res.conf, res.image)
            c = time.perf_counter()
            traj.write(res.T_world_cam, res.timestamp)
            d = time.perf_counter()
            ms["step"] += (b - a) * 1e3
            ms["map"] += (c - b) * 1e3
            ms["writers"] += (d - c) * 1e3
        inserter.close()  # the last frames' inserts count in the elapsed time
        elapsed = time.perf_counter() - t0
        traj.close()
    out = {
        "model": str(model_dir),
        "provider": provider,
        "frames": frames,
        "camera_size": [h, w],
        "pipeline": {
            "track_refine": "direction",
            "track_direction": rec.track_cfg.direction,
            "track_window": rec.track_cfg.window_frames,
            "track_whole_view": rec.track_whole_view,
            "step_smooth_s": rec.step_filter.tau_s if rec.step_filter else None,
        },
        "feed": "stream (lookahead)" if lookahead else "step",
        "session_threads": rec.rc.threads,
        "pipeline_fps": frames / elapsed,
        "ms_per_frame": {
            "total": 1e3 * elapsed / frames,
            **{k: v / frames for k, v in ms.items()},
            "step_parts": rec.graph_latency_ms(),
        },
        "map_points": len(vmap),
        "peak_memory_mb": round(rss_mb(), 2),
    }
    rec.close()
    return out
