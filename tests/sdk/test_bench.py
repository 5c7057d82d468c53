import pytest
from abot_eval.bench import run_bench

FIELDS = (
    "fps",
    "ms_per_frame",
    "peak_memory_mb",
    "memory_mb_along_stream",
    "torch_fps",
    "nocache_fps",
    "speedup_vs_torch",
    "speedup_vs_nocache",
    "gemm_gflops",
    "model_gflops_per_frame",
)


def test_bench_small_has_every_field(tiny_package):
    from abot_edge.package import load_package
    from abot_export.verify import reference_for

    ref = reference_for(load_package(tiny_package))
    r = run_bench(tiny_package, frames=30, warmup=8, torch_frames=6, checkpoints=5, reference=ref)
    for k in FIELDS:
        assert r[k] is not None, k
    assert set(r["ms_per_frame"]) >= {"total", "encoder", "decoder_step", "dense_head", "refiner"}
    assert len(r["memory_mb_along_stream"]) == 5 == len(r["memory_checkpoints"])
    assert r["speedup_vs_torch"] == pytest.approx(r["fps"] / r["torch_fps"])
    assert r["speedup_vs_nocache"] == pytest.approx(r["fps"] / r["nocache_fps"])
    assert r["model_gflops_per_frame"] > 0 and r["gemm_gflops"] > 0


@pytest.mark.slow
def test_memory_flat_over_5000_frames_pose_only(tiny_package):
    """RSS and Python heap between frame 200 and frame 5,000 grow < 5 MB."""
    r = run_bench(tiny_package, frames=5000, pose_only=True, heap=True, checkpoints=25)
    at = r["memory_checkpoints"]
    i200 = at.index(200)
    rss, heap = r["memory_mb_along_stream"], r["python_heap_mb_along_stream"]
    assert max(rss[i200:]) - rss[i200] < 5.0, rss
    assert max(heap[i200:]) - heap[i200] < 5.0, heap


def test_bench_with_track_refinement_times_the_tracks(tiny_package):
    """Pose-only with tracks still runs the dense head (the depth), and the
    per-frame total covers every stage timed."""
    r = run_bench(tiny_package, frames=12, warmup=4, pose_only=True, track_refine="rotation")
    ms = r["ms_per_frame"]
    assert r["track_refine"] == "rotation" and {"dense_head", "tracks"} <= set(ms)
    assert ms["total"] >= sum(v for k, v in ms.items() if k != "total")


def test_pipeline_bench_reports_every_stage_of_runs_pipeline(tiny_package, tmp_path):
    """``bench --pipeline``: the stages add up to the frame time measured in
    the same run, the step's parts include the tracks (run's default), and
    the trajectory and map it kept are real."""
    from abot_eval.bench import PIPELINE_STAGES, run_pipeline_bench

    r = run_pipeline_bench(tiny_package, frames=12, warmup=3, out_dir=tmp_path)
    ms = r["ms_per_frame"]
    assert set(PIPELINE_STAGES) <= set(ms) and {"encoder", "decoder_step", "dense_head", "tracks"} <= set(
        ms["step_parts"]
    )
    parts = sum(ms[k] for k in PIPELINE_STAGES)
    assert 0.9 * ms["total"] <= parts <= ms["total"]
    assert abs(r["pipeline_fps"] * ms["total"] / 1e3 - 1) < 1e-6
    assert sum(ms["step_parts"].values()) <= ms["step"] * 1.05
    rows = [ln for ln in (tmp_path / "trajectory_tum.txt").read_text().splitlines() if not ln.startswith("#")]
    assert len(rows) == 12 and r["map_points"] > 0
    assert r["pipeline"]["track_direction"] == "tracks" and r["pipeline"]["track_window"] == 10  # run's default
    assert r["camera_size"] == [480, 640] and r["pipeline"]["track_whole_view"] is True  # 4:3: the whole view
    wide = run_pipeline_bench(tiny_package, frames=4, warmup=2, camera_size=(188, 620))
    assert wide["camera_size"] == [188, 620] and wide["pipeline"]["track_whole_view"] is True  # KITTI's shape
    assert wide["ms_per_frame"]["step_parts"]["tracks"] > 0


def test_gpu_check_script_dry_run_on_cpu(tmp_path):
    """scripts/gpu_check.sh, the one command for a GPU machine, run as its
    dry run (tiny, fp32, the CPU provider): every file it promises, verify
    passed, a measured fps."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "CONFIG": "tiny", "PRECISION": "fp32", "PROVIDER": "cpu", "FRAMES": "12", "OUT": str(tmp_path)}
    env.update(ABOT=str(bin_dir / "abot-edge"), PYTHON=sys.executable)
    out = subprocess.run(["bash", str(root / "scripts" / "gpu_check.sh")], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads(out.stdout)
    assert summary["verify_ok"] and summary["fps"] > 0 and summary["provider"] == "cpu"
    for name in ("export", "verify", "bench", "gpu"):
        assert (tmp_path / f"{name}.json").is_file(), name
