"""``abot-edge`` command line. Only this module prints."""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

from .errors import AbotEdgeError, InputError

log = logging.getLogger("abot_edge")


def _need_export():
    try:
        import abot_export  # noqa: F401
        import torch  # noqa: F401
    except ImportError as e:
        raise AbotEdgeError(
            f"this command needs the export extra ({e.name} missing): pip install 'abot-edge[export]'"
        ) from None


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _Progress:
    """tqdm when installed, else a line to stderr every few seconds."""

    def __init__(self, total: int | None, desc: str):
        self.n, self.t0, self.last = 0, time.perf_counter(), 0.0
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, dynamic_ncols=True)
        except ImportError:
            self.bar = None
        self.desc = desc

    def update(self, **postfix) -> None:
        self.n += 1
        if self.bar is not None:
            self.bar.update(1)
            if postfix:
                self.bar.set_postfix(postfix, refresh=False)
        elif time.perf_counter() - self.last > 5:
            self.last = time.perf_counter()
            fps = self.n / (self.last - self.t0)
            print(f"{self.desc}: {self.n} frames, {fps:.1f} fps", file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _sigterm_to_interrupt() -> None:
    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, handler)


def run_stream(args) -> dict:
    """The body of ``abot-edge run``; every completed frame is on disk even
    when the run is interrupted (Ctrl-C, SIGTERM, a source that dies)."""
    import numpy as np
    from abot_devices import open_source

    from .mapping import VoxelMap
    from .reconstructor import StreamingReconstructor
    from .writers import TrajectoryWriter, write_frame_npz, write_ply

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rec = StreamingReconstructor(
        args.model,
        provider=args.provider,
        pose_only=args.pose_only,
        dense_every=args.dense_every,
        fallback_to_cpu=args.fallback_cpu,
        threads=args.threads,
        keep_image=not args.pose_only,
    )
    vmap = None if args.pose_only else VoxelMap(voxel_size=args.voxel, conf_threshold=args.conf)
    traj = TrajectoryWriter(out / "trajectory_tum.txt", out / "trajectory_kitti.txt")
    source = open_source(args.source)
    status, error = "completed", None
    t0 = time.perf_counter()
    progress = _Progress(args.max_frames, "abot-edge run")
    n_in = 0
    _sigterm_to_interrupt()
    try:
        with source:
            for frame in source:
                if args.max_frames is not None and rec.stats["frames"] >= args.max_frames:
                    break
                n_in += 1
                if (n_in - 1) % args.stride:
                    continue
                try:
                    res = rec.step(frame.image, timestamp=frame.t_ns * 1e-9)
                except InputError as e:
                    log.warning("frame %d skipped: %s", frame.index, e)
                    continue
                traj.write(res.T_world_cam, res.timestamp)
                if vmap is not None and res.points_world is not None:
                    vmap.insert(res.points_world, res.conf, res.image)
                if args.npz:
                    write_frame_npz(out / "frames", res)
                progress.update()
    except KeyboardInterrupt as e:
        status = f"interrupted ({e or 'Ctrl-C'})"
    except AbotEdgeError as e:
        status, error = "source failed", str(e)
    finally:
        progress.close()
        traj.close()
        elapsed = time.perf_counter() - t0
        if vmap is not None and len(vmap):
            pts, cols = vmap.points()
            write_ply(out / "map.ply", pts, cols)
        summary = {
            "status": status,
            "error": error,
            "source": args.source,
            "model": str(args.model),
            "provider": args.provider,
            "pose_only": args.pose_only,
            "frames": rec.stats["frames"],
            "skipped": rec.stats["skipped"],
            "source_stats": getattr(source, "stats", {}),
            "fps": rec.stats["frames"] / elapsed if elapsed > 0 else 0.0,
            "latency_ms": rec.graph_latency_ms(),
            "peak_rss_mb": _peak_rss_mb(),
            "map_points": len(vmap) if vmap is not None else 0,
            "outputs": sorted(p.name for p in out.iterdir()),
            "final_position": np.asarray(rec.chain.T_world_cur[:3, 3]).tolist(),
        }
        tmp = out / "summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        tmp.replace(out / "summary.json")
    return summary


def cmd_run(args) -> int:
    summary = run_stream(args)
    print(json.dumps(summary, indent=2))
    return 0 if summary["status"] == "completed" else 1


def cmd_export(args) -> int:
    _need_export()
    from abot_export.checkpoint import file_sha256, load_checkpoint
    from abot_export.config import get_config
    from abot_export.model import build_model
    from abot_export.onnx_export import export_package

    if bool(args.checkpoint) == bool(args.random_init):
        raise AbotEdgeError("pass exactly one of --checkpoint PATH or --random-init [--seed N]")
    if args.checkpoint:
        model, _ = load_checkpoint(args.checkpoint)
        if args.config and args.config != model.cfg.name:
            log.warning("--config %s ignored: the checkpoint says %s", args.config, model.cfg.name)
        source = {"kind": "checkpoint", "file": Path(args.checkpoint).name, "sha256": file_sha256(args.checkpoint)}
        cfg = model.cfg
    else:
        cfg = get_config(args.config or "tiny")
        source = {"kind": "random-init", "seed": args.seed, "init": "unit"}
    if args.height or args.width:
        cfg = cfg.with_(img_h=args.height or cfg.img_h, img_w=args.width or cfg.img_w)
        if args.checkpoint:
            state = model.state_dict()
            model = build_model(cfg)
            model.load_state_dict(state, strict=True)
    if not args.checkpoint:
        model = build_model(cfg, seed=args.seed, init="unit")
    t0 = time.perf_counter()
    manifest = export_package(
        model, args.out, args.precision, source, progress=lambda g, s: print(f"  {g}: {s:.1f}s", file=sys.stderr)
    )
    sizes = {f: (Path(args.out) / f).stat().st_size for f in manifest["files"]}
    print(
        json.dumps(
            {
                "out": args.out,
                "config": cfg.name,
                "precision": args.precision,
                "seconds": round(time.perf_counter() - t0, 1),
                "peak_rss_mb": _peak_rss_mb(),
                "file_bytes": sizes,
                "params": manifest["params"]["total"],
            },
            indent=2,
        )
    )
    return 0


def cmd_verify(args) -> int:
    _need_export()
    from abot_export.verify import verify_package

    report = verify_package(args.model_dir, frames=args.frames, checkpoint=args.checkpoint, provider=args.provider)
    print(json.dumps(report, indent=2))
    return 0 if report["ok"] else 1


def cmd_model_info(args) -> int:
    _need_export()
    from abot_export.config import get_config
    from abot_export.info import model_info

    print(json.dumps(model_info(get_config(args.config)), indent=2))
    return 0


def cmd_demo(args) -> int:
    """End-to-end on this machine: export a tiny package (random weights
    until a trained default model ships), verify it against PyTorch, then
    stream a video through the SDK."""
    out = Path(args.out)
    model_dir = out / "model_tiny_random"
    if not (model_dir / "manifest.json").is_file():
        print(f"[1/3] exporting the tiny model (random weights, seed 0) to {model_dir}", file=sys.stderr)
        cmd_export(
            argparse.Namespace(
                checkpoint=None,
                random_init=True,
                config="tiny",
                seed=0,
                height=None,
                width=None,
                precision="fp32",
                out=str(model_dir),
            )
        )
    print("[2/3] verifying the ONNX package against the PyTorch reference", file=sys.stderr)
    _need_export()
    from abot_export.verify import synthetic_frames, verify_package

    report = verify_package(model_dir, frames=36)
    print(json.dumps({"verify_ok": report["ok"], "max_abs_error": report["max_abs_error"]}, indent=2))
    source = args.source
    if source is None:
        import cv2

        frames = synthetic_frames(args.max_frames, 280, 504, seed=1)
        src_dir = out / "synthetic_frames"
        src_dir.mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(frames):
            cv2.imwrite(str(src_dir / f"{i:05d}.png"), f[..., ::-1])
        source = str(src_dir)
    print(f"[3/3] streaming {source} through the SDK", file=sys.stderr)
    ns = argparse.Namespace(
        source=source,
        model=str(model_dir),
        out=str(out / "run"),
        provider="cpu",
        pose_only=False,
        dense_every=1,
        fallback_cpu=False,
        threads=None,
        voxel=0.05,
        conf=0.1,
        max_frames=args.max_frames,
        stride=1,
        npz=False,
    )
    summary = run_stream(ns)
    print(json.dumps(summary, indent=2))
    print(
        "NOTE: the model has random weights (no trained default model ships yet): poses and points are "
        "not meaningful; the run shows the pipeline export -> verify -> stream works end to end.",
        file=sys.stderr,
    )
    return 0 if report["ok"] and summary["status"] == "completed" else 1


def cmd_train(args) -> int:
    _need_export()
    import torch
    from abot_export.config import get_config
    from abot_export.train.data import SimClips
    from abot_export.train.trainer import TrainConfig, fit, make_model

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.init and args.init_pi3:
        raise AbotEdgeError("pass at most one of --init CKPT and --init-pi3 FILE")
    if not (args.data == "sim" or args.data.startswith("sim:")):
        raise AbotEdgeError(f"--data {args.data!r}: this version trains on the simulated camera: sim[:SEED_BASE]")
    seed_base = int(args.data.split(":", 1)[1]) if ":" in args.data else 0
    out = Path(args.out)
    resume = (out / "last" / "state.json").is_file()
    model, info = make_model(get_config(args.config), None if resume else args.init, args.init_pi3, args.seed)
    if resume:
        from abot_export.checkpoint import load_checkpoint

        model, _ = load_checkpoint(out / "last" / "model.safetensors")
    tc = TrainConfig(
        stage=args.stage,
        steps=args.steps,
        lr=args.lr,
        clip_len=args.clip_len,
        batch=args.batch,
        warmup=args.warmup,
        seed=args.seed,
        ckpt_every=args.ckpt_every,
        adjacent_only=args.adjacent_only,
        cpu_bf16=args.cpu_bf16,
    )
    torch.manual_seed(args.seed + int(os.environ.get("RANK", 0)))
    if int(os.environ.get("WORLD_SIZE", 1)) > 1:
        import torch.distributed as dist

        dist.init_process_group("nccl" if args.device == "cuda" else "gloo")
    data = SimClips(
        model.cfg.img_w,
        model.cfg.img_h,
        args.clip_len,
        seed_base=seed_base,
        rng_seed=args.seed + 7919 * int(os.environ.get("RANK", 0)),
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps({"args": vars(args) | {"fn": None}, "init": info}, indent=1, default=str))
    tr = fit(model, tc, data, out, resume=resume, device=args.device)
    print(json.dumps({"out": str(out), "step": tr.step, "stage": args.stage}))
    return 0


def cmd_eval(args) -> int:
    from .metrics import evaluate
    from .plot import plot_trajectories
    from .trajectory import read_trajectory

    t_gt, T_gt = read_trajectory(args.gt, args.gt_format)
    t_est, T_est = read_trajectory(args.pred, args.pred_format)
    by_stamp = not ("kitti" in (args.gt_format, args.pred_format) or _is_kitti(args.gt) or _is_kitti(args.pred))
    res = evaluate(
        t_gt,
        T_gt,
        t_est,
        T_est,
        args.align,
        deltas=tuple(args.deltas),
        max_diff=args.max_diff,
        associate_stamps=by_stamp,
    )
    series = res.pop("_series")
    if args.plot:
        plot_trajectories(
            args.plot,
            series["gt"][:, :3, 3],
            series["aligned"][:, :3, 3],
            series["ate"],
            title=f"ATE {res['ate_rmse']:.4g} ({args.align})",
        )
        res["plot"] = args.plot
    print(json.dumps(res, indent=2))
    return 0


def _is_kitti(path) -> bool:
    from .trajectory import _rows

    return not str(path).endswith(".csv") and len(_rows(Path(path))[0]) == 12


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="abot-edge", description="Streaming ABot-Recon on onnxruntime")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("run", help="stream a video / folder / webcam through a model package")
    r.add_argument("source", help="file.mp4 | dir/ | webcam:N | rtsp://...")
    r.add_argument("--model", required=True, help="model package directory")
    r.add_argument("--out", required=True, help="output directory")
    r.add_argument("--provider", default="cpu", help="cpu | cuda | tensorrt | migraphx | rocm")
    r.add_argument("--fallback-cpu", action="store_true", help="use CPU when the provider is missing")
    r.add_argument("--pose-only", action="store_true")
    r.add_argument("--dense-every", type=int, default=1)
    r.add_argument("--max-frames", type=int, default=None)
    r.add_argument("--stride", type=int, default=1)
    r.add_argument("--threads", type=int, default=None)
    r.add_argument("--voxel", type=float, default=0.05, help="map voxel size (model units)")
    r.add_argument("--conf", type=float, default=0.1, help="map confidence threshold (sigmoid)")
    r.add_argument("--npz", action="store_true", help="also write frames/NNNNNN.npz per frame")
    r.set_defaults(fn=cmd_run)

    e = sub.add_parser("export", help="export a model package (needs the export extra)")
    e.add_argument("--config", default=None, help="preset: tiny | small | base | large")
    e.add_argument("--checkpoint", default=None)
    e.add_argument("--random-init", action="store_true")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--precision", default="fp32", choices=["fp32", "fp16"])
    e.add_argument("--height", type=int, default=None)
    e.add_argument("--width", type=int, default=None)
    e.add_argument("--out", required=True)
    e.set_defaults(fn=cmd_export)

    v = sub.add_parser("verify", help="check a package against the PyTorch reference")
    v.add_argument("model_dir")
    v.add_argument("--frames", type=int, default=36)
    v.add_argument("--checkpoint", default=None)
    v.add_argument("--provider", default="cpu")
    v.set_defaults(fn=cmd_verify)

    m = sub.add_parser("model-info", help="parameters, tokens and FLOPs of a preset")
    m.add_argument("--config", default="tiny")
    m.set_defaults(fn=cmd_model_info)

    t = sub.add_parser("train", help="train on the simulated camera (needs the export extra)")
    t.add_argument("--config", default="edge")
    t.add_argument("--data", default="sim", help="sim[:SEED_BASE]")
    t.add_argument("--stage", default="I", choices=["I", "II", "III"])
    t.add_argument("--steps", type=int, required=True, help="total steps (a resumed run continues to this)")
    t.add_argument("--out", required=True)
    t.add_argument("--init", default=None, help="our checkpoint (file or training dir) to start from")
    t.add_argument("--init-pi3", default=None, help="Pi3 checkpoint (.safetensors / .pth)")
    t.add_argument("--lr", type=float, default=3e-4)
    t.add_argument("--warmup", type=int, default=100)
    t.add_argument("--clip-len", type=int, default=12)
    t.add_argument("--batch", type=int, default=1)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--ckpt-every", type=int, default=100)
    t.add_argument("--threads", type=int, default=None)
    t.add_argument("--device", default="cpu")
    t.add_argument("--adjacent-only", action="store_true", help="ablation: adjacent-pair pose loss only")
    t.add_argument("--cpu-bf16", action="store_true")
    t.set_defaults(fn=cmd_train)

    ev = sub.add_parser("eval", help="ATE / RPE of a trajectory against ground truth")
    ev.add_argument("--pred", required=True)
    ev.add_argument("--gt", required=True)
    ev.add_argument("--align", default="sim3", choices=["sim3", "se3", "none"])
    ev.add_argument("--plot", default=None, help="PNG: aligned top view over the ground truth + error curve")
    ev.add_argument("--pred-format", default="auto", choices=["auto", "tum", "kitti", "euroc"])
    ev.add_argument("--gt-format", default="auto", choices=["auto", "tum", "kitti", "euroc"])
    ev.add_argument("--max-diff", type=float, default=0.01, help="timestamp association tolerance (s)")
    ev.add_argument("--deltas", type=int, nargs="+", default=[1, 5, 10], help="RPE frame gaps")
    ev.set_defaults(fn=cmd_eval)

    d = sub.add_parser("demo", help="export -> verify -> stream, end to end on this machine")
    d.add_argument("--out", default="out/demo")
    d.add_argument("--source", default=None, help="video or folder (default: a generated sequence)")
    d.add_argument("--max-frames", type=int, default=60)
    d.set_defaults(fn=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return args.fn(args)
    except AbotEdgeError as e:
        print(f"abot-edge: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"abot-edge: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
