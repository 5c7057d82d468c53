"""``abot-edge`` command line. Only this module prints."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

from .errors import AbotEdgeError, InputError
from .package import check_step_smooth
from .stepfilter import DEFAULT_TAU_S as DEFAULT_STEP_SMOOTH_S
from .tracks import MODES as TRACK_MODES

log = logging.getLogger("abot_edge")
MAP_FEW_CONFIDENT = 0.01  # below this share of confident pixels, run's summary warns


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


@contextlib.contextmanager
def _whole_frame():
    """Hold Ctrl-C / SIGTERM while one frame's trajectory lines are written:
    the signal is delivered right after, so no file ends on half a frame and
    the summary's count matches the files (a SIGTERM between the TUM line and
    the count once made them differ by one)."""
    sigs = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _track_mode(args) -> str | None:
    mode = getattr(args, "track_refine", None)
    return None if mode in (None, "off") else mode


def _step_smooth(args, default: float | str | None = None) -> float | str | None:
    """``--step-smooth`` as told (0: off), else ``default`` (``run``, ``demo``:
    "auto", the package's own ``step_smooth_s`` or ``stepfilter.DEFAULT_TAU_S``)."""
    v = getattr(args, "step_smooth", None)
    if v is None:
        return default
    try:
        return check_step_smooth(v) or None
    except ValueError as e:
        raise InputError(f"--step-smooth {v}: {e}") from None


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
    loop = getattr(args, "loop_closure", False)
    rec = StreamingReconstructor(
        args.model,
        provider=args.provider,
        pose_only=args.pose_only,
        dense_every=args.dense_every,
        fallback_to_cpu=args.fallback_cpu,
        threads=args.threads,
        keep_image=loop or not args.pose_only,
        descriptors=loop,
        track_refine=_track_mode(args),
        step_smooth_s=_step_smooth(args, default="auto"),
    )
    lc = None
    if loop:
        from .loop import LoopClosure, LoopConfig
        from .runtime import PROVIDERS

        lc = LoopClosure(
            args.model,
            LoopConfig(model=args.lc_model, budget_mb=args.lc_budget_mb, kf_every=args.lc_keyframe_every),
            provider={ep: name for name, ep in PROVIDERS.items()}.get(rec.provider_active, "cpu"),
        )
        # the corrected trajectory is rewritten (atomically) after every optimisation
        lc.on_update = lambda lc_: lc_.write(out, with_map=False, with_log=False)
    conf = rec.package.map_conf if args.conf is None else args.conf  # the package's own threshold unless told
    vmap = None if args.pose_only else VoxelMap(voxel_size=args.voxel, conf_threshold=conf)
    traj = TrajectoryWriter(out / "trajectory_tum.txt", out / "trajectory_kitti.txt")
    source = open_source(args.source, layout=getattr(args, "layout", None), topic=getattr(args, "topic", None))
    max_frames = getattr(args, "max_frames", None)
    if hasattr(source, "render") and max_frames is not None:
        source.n_frames = min(source.n_frames, max_frames * args.stride)  # render only what is used
    # the simulator and the dataset layouts with poses: ground truth beside the estimate
    has_gt = getattr(source, "has_gt", hasattr(source, "gt"))
    gt_writer = TrajectoryWriter(out / "groundtruth_tum.txt") if has_gt else None
    sink = None
    if getattr(args, "serial", None):
        from abot_devices.serial_link import SerialOdometrySink

        port, baud = _port_baud(args.serial)
        sink = SerialOdometrySink(port, baud, fmt=args.serial_format)
    rerun = None
    if getattr(args, "rerun", None):
        from .rerun_sink import RerunRecorder

        rerun = RerunRecorder(args.rerun)
    fox = None
    if getattr(args, "mcap", None) or getattr(args, "live", None):
        from .foxglove_sink import FoxgloveSink

        fox = FoxgloveSink(args.mcap, args.live, conf_threshold=conf)
        if fox.port is not None:
            from .foxglove_sink import parse_host_port

            host = parse_host_port(args.live)[0]
            print(f"abot-edge: live view on ws://{host}:{fox.port} (Foxglove: Open connection)", file=sys.stderr)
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
                gt = source.gt(frame.index) if gt_writer is not None else None  # None: no pose for this frame
                with _whole_frame():
                    traj.write(res.T_world_cam, res.timestamp)
                    if gt is not None:
                        gt_writer.write(gt["T_world_cam"], res.timestamp)
                if sink is not None:
                    sink.put(res, None if res.conf is None else float(res.conf.mean()))
                if rerun is not None:
                    rerun.log(res)
                if fox is not None:
                    fox.log(res)
                if vmap is not None and res.points_world is not None:
                    with _whole_frame():  # the map is never left with half a frame in it
                        vmap.insert(res.points_world, res.conf, res.image)
                if args.npz:
                    write_frame_npz(out / "frames", res)
                if lc is not None:
                    lc.push(res)
                    progress.update(loops=lc.stats["accepted"])
                else:
                    progress.update()
    except KeyboardInterrupt as e:
        status = f"interrupted ({e or 'Ctrl-C'})"
    except AbotEdgeError as e:
        status, error = "source failed", str(e)
    finally:
        progress.close()
        traj.close()
        if gt_writer is not None:
            gt_writer.close()
        if sink is not None:
            sink.close()
        if rerun is not None:
            rerun.close()
        if fox is not None:
            fox.close()
        elapsed = time.perf_counter() - t0
        if lc is not None:
            # a finished stream waits for the last verifications; an interrupted one does not
            lc.close(drain=status == "completed")
            lc.write(out)
        if vmap is not None and len(vmap):
            pts, cols = vmap.points()
            write_ply(out / "map.ply", pts, cols)
        summary = {
            "status": status,
            "error": error,
            "source": args.source,
            "model": str(args.model),
            "units": rec.package.units,
            "provider": args.provider,
            "pose_only": args.pose_only,
            "track_refine": rec.track_cfg.mode if rec.track_cfg is not None else None,
            "track_fallbacks": rec.stats["track_fallbacks"],
            "track_steps_shrunk": rec.stats["track_steps_shrunk"],  # the parallax check: a still camera
            "step_smooth_s": rec.step_filter.tau_s if rec.step_filter is not None else None,
            "frames": traj.n,  # written to the trajectory files (a frame interrupted mid-step is not)
            "skipped": rec.stats["skipped"],
            "source_stats": getattr(source, "stats", {}),
            "fps": rec.stats["frames"] / elapsed if elapsed > 0 else 0.0,
            "latency_ms": rec.graph_latency_ms(),
            "peak_rss_mb": _peak_rss_mb(),
            "map_points": len(vmap) if vmap is not None else 0,
            "map_confident_fraction": vmap.confident_fraction() if vmap is not None else None,
            "map_conf": conf if vmap is not None else None,
            "serial": sink.stats if sink is not None else None,
            "foxglove": fox.stats if fox is not None else None,
            "outputs": sorted(p.name for p in out.iterdir()),
            "final_position": np.asarray(rec.chain.T_world_cur[:3, 3]).tolist(),
            "loop_closure": lc.summary() if lc is not None else None,
        }
        if gt_writer is not None and gt_writer.n >= 3:
            summary["eval"] = _eval_against_gt(out)
        summary["metric_check"] = rec.package.metric_check
        summary["scale_warning"] = rec.package.scale_warning()
        if summary["scale_warning"]:
            print(f"abot-edge: warning: {summary['scale_warning']}", file=sys.stderr)
        cf = summary["map_confident_fraction"]
        if cf is not None and cf < MAP_FEW_CONFIDENT:
            # e.g. the simulator-trained default on real footage: an empty map says nothing by itself
            summary["warning"] = (
                f"the map kept {100 * cf:.2f}% of the pixels: the model's confidence was below --conf "
                f"{conf} almost everywhere (footage unlike what it was trained on?); its points are "
                "unreliable here; to map them anyway, lower --conf (e.g. --conf 0.01)"
            )
            print(f"abot-edge: warning: {summary['warning']}", file=sys.stderr)
        tmp = out / "summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        tmp.replace(out / "summary.json")
    return summary


def _port_baud(spec: str) -> tuple[str, int]:
    """``/dev/ttyUSB0:921600`` -> (port, 921600); ``loop://`` -> (loop://, 115200)."""
    head, _, tail = spec.rpartition(":")
    if head and tail.isdigit():
        return head, int(tail)
    return spec, 115200


def cmd_serial_listen(args) -> int:
    from abot_devices.serial_link import listen

    port, baud = _port_baud(args.port)
    for f in listen(port, baud, max_frames=args.max_frames, timeout_s=args.timeout):
        print(
            json.dumps(
                {
                    "seq": f.sequence,
                    "t_ns": f.t_ns,
                    "position": f.position,
                    "quat_xyzw": f.quat_xyzw,
                    "flags": f.flags,
                    "quality": f.quality,
                }
            ),
            flush=True,
        )
    return 0


def _eval_against_gt(out: Path) -> dict:
    """ATE/RPE of the run against the simulator's ground truth, plus the
    constant-velocity baseline (the first true step repeated) for scale."""

    from .metrics import constant_velocity, evaluate
    from .plot import plot_trajectories
    from .trajectory import read_tum

    t_gt, T_gt = read_tum(out / "groundtruth_tum.txt")
    t_est, T_est = read_tum(out / "trajectory_tum.txt")
    res = evaluate(t_gt, T_gt, t_est, T_est, "sim3", deltas=(1, 5), max_diff=1e-3)
    series = res.pop("_series")
    base = evaluate(t_gt, T_gt, t_gt, constant_velocity(T_gt), "sim3", deltas=(1, 5), max_diff=1e-3)
    base.pop("_series")
    plot_trajectories(
        out / "trajectory.png",
        series["gt"][:, :3, 3],
        series["aligned"][:, :3, 3],
        series["ate"],
        title=f"ATE {res['ate_rmse']:.3g} m (sim3)",
        rpe_r=series.get("rpe_r"),
    )
    keep = ("n_poses", "ate_rmse", "rpe_t", "rpe_r", "scale")
    report = {
        "model": {k: res[k] for k in keep},
        "constant_velocity": {k: base[k] for k in keep},
        "plot": str(out / "trajectory.png"),
    }
    if (out / "trajectory_lc_tum.txt").is_file():
        t_lc, T_lc = read_tum(out / "trajectory_lc_tum.txt")
        lcr = evaluate(t_gt, T_gt, t_lc, T_lc, "sim3", deltas=(1, 5), max_diff=1e-3)
        lcr.pop("_series")
        report["model_loop_closed"] = {k: lcr[k] for k in keep}
    return report


def cmd_run(args) -> int:
    if args.list_topics:
        from abot_devices.bag import list_topics

        for t in list_topics(args.source):
            print(f"{t['topic']}\t{t['msgtype']}\t{t['messages']}")
        return 0
    if args.model is None or args.out is None:
        raise AbotEdgeError("run needs --model DIR and --out DIR")
    summary = run_stream(args)
    print(json.dumps(summary, indent=2))
    return 0 if summary["status"] == "completed" else 1


def cmd_export(args) -> int:
    _need_export()
    from abot_export.checkpoint import file_sha256, load_checkpoint
    from abot_export.config import get_config
    from abot_export.model import build_model, without_refiner
    from abot_export.onnx_export import export_package

    if bool(args.checkpoint) == bool(args.random_init):
        raise AbotEdgeError("pass exactly one of --checkpoint PATH or --random-init [--seed N]")
    if args.checkpoint:
        model, extra = load_checkpoint(args.checkpoint)
        if args.config and args.config != model.cfg.name:
            log.warning("--config %s ignored: the checkpoint says %s", args.config, model.cfg.name)
        source = {"kind": "checkpoint", "file": Path(args.checkpoint).name, "sha256": file_sha256(args.checkpoint)}
        untrained = extra.get("stage") in ("P", "I")  # the refiner trains in stage II
        if model.refiner is not None and (args.refiner == "drop" or (args.refiner == "auto" and untrained)):
            log.warning(
                "the package leaves out the refiner (%s): poses are the initial estimate; --refiner keep to ship it",
                f"untrained: checkpoint of stage {extra['stage']}" if untrained else "--refiner drop",
            )
            model = without_refiner(model)
            source["refiner"] = "left out"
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
        model,
        args.out,
        args.precision,
        source,
        progress=lambda g, s: print(f"  {g}: {s:.1f}s", file=sys.stderr),
        map_conf=args.map_conf,
        step_smooth_s=args.step_smooth,
        input_fit=args.input_fit,
        metric_check=_metric_check(args.metric_check),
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


def _metric_check(path: str | None) -> dict | None:
    """``export --metric-check VALIDATE.json`` -> the manifest's ``metric_check``."""
    if path is None:
        return None
    from .package import metric_check_from

    try:
        return metric_check_from(json.loads(Path(path).read_text()))
    except (OSError, ValueError) as e:
        raise AbotEdgeError(f"--metric-check {path!r}: {e} (write one with `abot-edge validate --out FILE`)") from None


def cmd_blend(args) -> int:
    """A fine-tune blended in weight space with the checkpoint it started from."""
    _need_export()
    from abot_export.checkpoint import blend_checkpoints

    try:
        out = blend_checkpoints(args.start, args.tuned, args.alpha, args.out)
    except (ValueError, FileNotFoundError) as e:
        raise AbotEdgeError(f"blend: {e}") from None
    print(json.dumps({"out": str(out), "alpha": args.alpha}))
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


def default_model() -> Path:
    """Where the bundled default package is: ``$ABOT_EDGE_MODEL``, the source
    tree's ``models/default`` (a clone or an editable install), or the copy a
    wheel installs under ``<prefix>/share/abot-edge/models/default``."""
    env = os.environ.get("ABOT_EDGE_MODEL")
    cands = [Path(env)] if env else []
    cands += [
        Path(__file__).resolve().parents[2] / "models" / "default",
        Path(sys.prefix) / "share" / "abot-edge" / "models" / "default",
    ]
    return next((c for c in cands if (c / "manifest.json").is_file()), cands[0])


DEFAULT_MODEL = default_model()


def cmd_demo(args) -> int:
    """The README's main job: a model package streams a simulated sequence
    with ground truth; prints ATE against it and writes a trajectory PNG.
    Uses models/default when a trained package ships there; otherwise exports
    the tiny model with random weights (and says so)."""
    out = Path(args.out)
    model_dir = Path(args.model) if args.model else DEFAULT_MODEL
    trained = (model_dir / "manifest.json").is_file()
    if not trained:
        model_dir = out / "model_tiny_random"
        if not (model_dir / "manifest.json").is_file():
            print(
                f"[demo] no trained package in {DEFAULT_MODEL}; exporting the tiny model with random weights "
                f"(seed 0) to {model_dir}",
                file=sys.stderr,
            )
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
                    map_conf=None,
                    step_smooth=None,
                    input_fit="cover",
                    metric_check=None,
                )
            )
        print("[demo] verifying the ONNX package against the PyTorch reference", file=sys.stderr)
        _need_export()
        from abot_export.verify import verify_package

        report = verify_package(model_dir, frames=36)
        print(json.dumps({"verify_ok": report["ok"], "max_abs_error": report["max_abs_error"]}, indent=2))
        if not report["ok"]:
            return 1
    print(f"[demo] streaming {args.source} ({args.max_frames} frames) through the SDK", file=sys.stderr)
    ns = argparse.Namespace(
        source=args.source,
        model=str(model_dir),
        out=str(out / "run"),
        provider="cpu",
        pose_only=False,
        dense_every=1,
        fallback_cpu=False,
        threads=None,
        voxel=0.05,
        conf=None,  # the package's map_conf
        max_frames=args.max_frames,
        stride=1,
        npz=False,
        track_refine=args.track_refine,
        step_smooth=args.step_smooth,
    )
    summary = run_stream(ns)
    print(json.dumps(summary, indent=2))
    ev = summary.get("eval")
    if ev:
        print(
            f"[demo] ATE (Sim(3)-aligned) {ev['model']['ate_rmse']:.4f} m over {ev['model']['n_poses']} frames; "
            f"constant-velocity baseline {ev['constant_velocity']['ate_rmse']:.4f} m; plot: {ev['plot']}",
            file=sys.stderr,
        )
    if not trained:
        print(
            "[demo] NOTE: random weights (no trained default model ships yet): the figures show the pipeline "
            "export -> verify -> stream -> evaluate working, not the model's accuracy.",
            file=sys.stderr,
        )
    return 0 if summary["status"] == "completed" else 1


def cmd_train(args) -> int:
    _need_export()
    import torch
    from abot_export.train.data import make_clips
    from abot_export.train.trainer import TrainConfig, fit

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.init and args.init_pi3:
        raise AbotEdgeError("pass at most one of --init CKPT and --init-pi3 FILE")
    if not (args.data == "sim" or args.data.startswith("sim:")):
        raise AbotEdgeError(
            f"--data {args.data!r}: the simulated clips are sim[:SEED_BASE]; real recordings go in --real DIR"
        )
    seed_base = int(args.data.split(":", 1)[1]) if ":" in args.data else 0
    out = Path(args.out)
    resume = (out / "last" / "state.json").is_file()
    if args.reinit and not args.init:
        raise AbotEdgeError("--reinit needs --init CKPT (it re-initialises part of a trained model)")
    reinit_groups = [g for g in (args.reinit or "").split(",") if g]
    if args.extend and not args.init:
        raise AbotEdgeError("--extend needs --init CKPT (it grows a trained model into --config)")
    if args.stage == "P":
        return _train_motion(args, out, resume, seed_base)
    model, info = _train_model(args, resume, args.init_pi3, reinit_groups)
    if resume:
        from abot_export.checkpoint import load_checkpoint

        model, _ = load_checkpoint(out / "last" / "model.safetensors")
    elif args.units and args.units != model.cfg.units:
        # e.g. a relative-unit checkpoint fine-tuned to metres: the checkpoint
        # (and so the package's manifest) says which unit its outputs are in
        info["units"] = {"from": model.cfg.units, "to": args.units}
        model.cfg = model.cfg.with_(units=args.units)
    try:
        tc = TrainConfig(
            stage=args.stage,
            steps=args.steps,
            lr=args.lr,
            lr_refiner=args.lr_refiner,
            clip_len=args.clip_len or 12,
            batch=args.batch,
            warmup=args.warmup,
            seed=args.seed,
            ckpt_every=args.ckpt_every,
            adjacent_only=args.adjacent_only,
            refiner_only=args.refiner_only or args.length_only,
            length_only=args.length_only,
            cpu_bf16=args.cpu_bf16,
            weight_decay=args.weight_decay,
            w_pose=args.w_pose,
            w_len=args.w_len,
            w_len_rel=args.w_len_rel,
            conf_tau=args.conf_tau,
            conf_align=args.conf_align,
            w_flow=args.w_flow,
            ema=args.ema,
        )
    except ValueError as e:
        raise AbotEdgeError(f"train: {e}") from None
    torch.manual_seed(args.seed + int(os.environ.get("RANK", 0)))
    if int(os.environ.get("WORLD_SIZE", 1)) > 1:
        import torch.distributed as dist

        dist.init_process_group("nccl" if args.device == "cuda" else "gloo")
    data = make_clips(
        args.mix,
        model.cfg.img_w,
        model.cfg.img_h,
        tc.clip_len,
        seed_base=seed_base,
        interval=_interval(args.interval),
        fps=args.sim_fps,
        rng_seed=args.seed + 7919 * int(os.environ.get("RANK", 0)),
        **_sim_extras(args),
    )
    data = _with_real(args, data, model.cfg, tc.clip_len)
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps({"args": vars(args) | {"fn": None}, "init": info}, indent=1, default=str))
    probe_init = _probe_beside(args.init)
    tr = fit(model, tc, data, out, resume=resume, device=args.device, probe_init=probe_init, stop_at=args.stop_at)
    print(json.dumps({"out": str(out), "step": tr.step, "stage": args.stage}))
    return 0


def _sim_extras(args) -> dict:
    """The simulated clips' field of view and stopping share from ``train``'s flags."""
    kw = {"hold": args.hold}
    if args.fov:
        try:
            lo, hi = (float(v) for v in args.fov.split(","))
        except ValueError:
            raise AbotEdgeError(f"--fov {args.fov!r}: expected LO,HI in degrees, e.g. 45,100") from None
        if not 10 <= lo <= hi < 170:
            raise AbotEdgeError(f"--fov {args.fov!r}: need 10 <= LO <= HI < 170 degrees")
        kw["fov"] = (lo, hi)
    return kw


def _with_real(args, sim, cfg, clip_len: int):
    """``sim`` alone, or mixed with ``--real`` recordings and augmented (``--augment``)."""
    if not args.real and args.augment <= 0:
        return sim
    from abot_export.train.real import Augment, Mixed, RealClips

    aug = Augment(args.augment) if args.augment > 0 else None
    rank = int(os.environ.get("RANK", 0))
    real = None
    if args.real:
        try:
            real = RealClips(
                args.real,
                cfg.img_w,
                cfg.img_h,
                clip_len,
                interval=_interval(args.real_interval or args.interval),
                own_interval=args.real_interval is not None,
                base_fps=args.sim_fps,
                rng_seed=args.seed + 31 + rank,
                hold=args.hold,
                augment=aug,
            )
        except ValueError as e:
            raise AbotEdgeError(f"--real: {e}") from None
    return Mixed(sim, real, args.real_share, rng_seed=args.seed + rank, augment=aug)


def _probe_beside(init: str | None) -> Path | None:
    """Stage P's probes of an --init checkpoint: DIR/probe.safetensors, or beside the given file."""
    if not init:
        return None
    p = Path(init)
    return p / "probe.safetensors" if p.is_dir() else p.with_name("probe.safetensors")


def _interval(spec: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in spec.split(","))
    except ValueError:
        raise AbotEdgeError(f"--interval {spec!r}: expected A,B (frame strides, e.g. 1,3)") from None
    if not 1 <= a <= b:
        raise AbotEdgeError(f"--interval {spec!r}: need 1 <= A <= B")
    return a, b


def _train_model(args, resume: bool, init_pi3, reinit_groups):
    """The model ``train`` starts from (``--init`` unless resuming), with
    ``--extend`` / ``--reinit`` applied; a checkpoint that does not fit is a clear error."""
    from abot_export.config import get_config
    from abot_export.train.trainer import make_model

    try:
        return make_model(
            get_config(args.config), None if resume else args.init, init_pi3, args.seed, reinit_groups, args.extend
        )
    except ValueError as e:
        raise AbotEdgeError(str(e)) from None


def _train_motion(args, out: Path, resume: bool, seed_base: int) -> int:
    """``train --stage P``: motion pretraining of the early-fusion encoder (see abot_export.train.motion)."""
    from abot_export.train.data import make_clips
    from abot_export.train.motion import MotionConfig, fit_motion

    if args.init_pi3 or args.reinit or args.adjacent_only:
        raise AbotEdgeError("--stage P takes --init CKPT at most (no --init-pi3, --reinit, --adjacent-only)")
    model, info = _train_model(args, resume, None, None)
    mc = MotionConfig(
        steps=args.steps,
        lr=args.lr,
        warmup=args.warmup,
        weight_decay=args.weight_decay,
        clips=args.batch if args.batch > 1 else MotionConfig.clips,
        clip_len=args.clip_len or MotionConfig.clip_len,
        ckpt_every=args.ckpt_every,
    )
    import torch

    torch.manual_seed(args.seed)
    data = make_clips(
        args.mix,
        model.cfg.img_w,
        model.cfg.img_h,
        mc.clip_len,
        seed_base=seed_base,
        rng_seed=args.seed,
        interval=_interval(args.interval),
        fps=args.sim_fps,
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps({"args": vars(args) | {"fn": None}, "init": info}, indent=1, default=str))
    try:
        probe_init = _probe_beside(args.init)
        step = fit_motion(model, mc, data, out, stop_at=args.stop_at, probe_init=probe_init)
    except ValueError as e:
        raise AbotEdgeError(str(e)) from None
    print(json.dumps({"out": str(out), "step": step, "stage": "P"}))
    return 0


def cmd_sim(args) -> int:
    from abot_devices.sim import REAL, SCENES, TRAJECTORIES

    if args.list:
        print(
            json.dumps(
                {
                    "scenes": {k: {"default_trajectory": v[1], "revisits": k == "loop"} for k, v in SCENES.items()},
                    "trajectories": [*TRAJECTORIES, *[f"real:{r}" for r in REAL]],
                    "spec": "sim | sim:SCENE | sim:SCENE:TRAJECTORY (e.g. sim:room:real:fr2_desk)",
                },
                indent=2,
            )
        )
    return 0


def cmd_record(args) -> int:
    """Raw frames and their timestamps into a folder the folder source replays."""
    import cv2
    from abot_devices import open_source

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    src = open_source(args.source)
    if hasattr(src, "n_frames") and args.max_frames:
        src.n_frames = min(src.n_frames, args.max_frames)
    n, status = 0, "completed"
    _sigterm_to_interrupt()
    progress = _Progress(args.max_frames, "abot-edge record")
    with open(out / "timestamps.txt", "a", buffering=1) as ts:
        ts.write("# file t_ns\n")
        try:
            with src:
                for frame in src:
                    if args.max_frames is not None and n >= args.max_frames:
                        break
                    name = f"{frame.index:06d}.png"
                    cv2.imwrite(str(out / name), cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR))
                    ts.write(f"{name} {frame.t_ns}\n")
                    n += 1
                    progress.update()
        except KeyboardInterrupt:
            status = "interrupted"
        finally:
            progress.close()
    print(json.dumps({"out": str(out), "frames": n, "status": status, "source_stats": getattr(src, "stats", {})}))
    return 0


def _emit(res: dict, out: str | None) -> int:
    """Print a JSON report (and write it to ``out`` when given)."""
    text = json.dumps(res, indent=2)
    if out:
        Path(out).write_text(text + "\n")
    print(text)
    return 0


def _camera(spec: str | None) -> tuple[int, int, float] | None:
    """``WxH@HFOV`` (e.g. 620x188@81) -> (width, height, hfov_deg)."""
    if spec is None:
        return None
    import re

    m = re.fullmatch(r"(\d+)x(\d+)@([\d.]+)", spec)
    if not m or not 10 <= float(m.group(3)) < 170 or min(int(m.group(1)), int(m.group(2))) < 16:
        raise AbotEdgeError(f"--camera {spec!r}: expected WIDTHxHEIGHT@HFOV_DEG, e.g. 620x188@81")
    return int(m.group(1)), int(m.group(2)), float(m.group(3))


def cmd_heldout(args) -> int:
    from abot_devices.heldout import heldout_table

    res = heldout_table(
        args.model,
        n_frames=args.frames,
        seeds=args.seeds,
        vo=not args.no_vo,
        recon_every=args.recon_every,
        refiner=not args.no_refiner,
        fps=args.fps,
        track_refine=_track_mode(args),
        step_smooth_s=_step_smooth(args),
        camera=_camera(args.camera),
        **({"seed_base": args.seed_base} if args.seed_base is not None else {}),
        **({"sequences": _sequences(args.sequences)} if args.sequences else {}),
    )
    return _emit(res, args.out)


def cmd_validate(args) -> int:
    """Real recordings with ground truth: model alone and run's pipeline against the baselines."""
    from abot_devices.realval import markdown, validate

    recs = []
    for spec in args.recording:
        name, _, path = spec.partition("=") if "=" in spec else ("", "", spec)
        recs.append((name or Path(path.split("@")[0]).name + (f"@{path.split('@')[1]}" if "@" in path else ""), path))
    done = []

    def progress(row):
        done.append(row["name"])
        print(f"abot-edge validate: {row['name']} done ({len(done)}/{len(recs)})", file=sys.stderr)

    try:
        res = validate(args.model, recs, vo=not args.no_vo, progress=progress)
    except ValueError as e:
        raise AbotEdgeError(f"validate: {e}") from None
    res["markdown"] = markdown(res)
    print(res["markdown"], file=sys.stderr)
    return _emit(res, args.out)


def _sequences(spec: str) -> list[tuple[str, str]]:
    """``SCENE:TRAJECTORY[,...]`` (a trajectory may hold colons: ``street:real:kitti00@60``)."""
    from abot_devices.sim import SCENES

    out = []
    for item in filter(None, (x.strip() for x in spec.split(","))):
        scene, _, traj = item.partition(":")
        if scene not in SCENES or not traj:
            raise InputError(f"--sequences item {item!r}: expected SCENE:TRAJECTORY, SCENE one of {sorted(SCENES)}")
        out.append((scene, traj))
    return out


def cmd_bench(args) -> int:
    from .bench import run_bench, run_pipeline_bench

    if args.pipeline:
        return _emit(
            run_pipeline_bench(args.model, frames=args.frames, provider=args.provider, threads=args.threads), args.out
        )
    res = run_bench(
        args.model,
        frames=args.frames,
        pose_only=args.pose_only,
        provider=args.provider,
        threads=args.threads,
        warmup=args.warmup,
        torch_frames=args.torch_frames,
        heap=args.heap,
        with_torch=not args.no_torch,
        checkpoint=args.checkpoint,
        track_refine=_track_mode(args),
    )
    return _emit(res, args.out)


def cmd_loop_bench(args) -> int:
    """Loop closure on the simulated camera: per-frame stream latency with the
    backend off and on (same sequence, same process), ATE without and with it
    (the model's odometry and ground truth with injected drift), and a
    sequence that never revisits."""
    from abot_devices.loop_eval import run_loop_sequence

    def clean(r):
        r.pop("_lc", None)
        return r

    kw = {"n_frames": args.frames, "threads": args.threads}
    off = clean(run_loop_sequence(args.model, "loop", odometry="model", loop=False, **kw))
    on = clean(run_loop_sequence(args.model, "loop", odometry="model", loop=True, **kw))
    noisy = clean(run_loop_sequence(args.model, "loop", odometry="noisy", inject_wrong=True, **kw))
    room = clean(run_loop_sequence(args.model, "room", "handheld", odometry="noisy", **kw))
    street = clean(run_loop_sequence(args.model, "street", "drive", seed=1_000_007, odometry="noisy", **kw))
    lat = {k: on["latency_ms"][k] / off["latency_ms"][k] for k in ("mean", "median", "p95")}
    res = {
        "model": str(args.model),
        "frames": args.frames,
        "latency_ms_off": off["latency_ms"],
        "latency_ms_on": on["latency_ms"],
        "latency_ratio_on_off": lat,
        "model_odometry": on,
        "noisy_odometry": noisy,
        "noisy_odometry_room_handheld": room,
        "never_revisits": street,
        "ate_drop": {
            "model_odometry": 1 - on["lc"]["ate_rmse"] / on["raw"]["ate_rmse"],
            "noisy_odometry": 1 - noisy["lc"]["ate_rmse"] / noisy["raw"]["ate_rmse"],
            "noisy_odometry_room_handheld": 1 - room["lc"]["ate_rmse"] / room["raw"]["ate_rmse"],
        },
    }
    return _emit(res, args.out)


def cmd_eval(args) -> int:
    import numpy as np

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
            rpe_r=series.get("rpe_r"),
        )
        res["plot"] = args.plot
    if args.series:
        res["series"] = {k: np.asarray(series[k]).round(6).tolist() for k in ("ate", "rpe_t", "rpe_r") if k in series}
    print(json.dumps(res, indent=2))
    return 0


def _is_kitti(path) -> bool:
    from .trajectory import _rows

    return not str(path).endswith(".csv") and len(_rows(Path(path))[0]) == 12


STEP_SMOOTH_HELP = (
    "time constant (s) of the step-length filter: each step keeps its direction, its length follows the "
    "filtered speed (abot_edge.stepfilter; 0: off; see models/MODEL_CARD.md)"
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="abot-edge", description="Streaming ABot-Recon on onnxruntime")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("run", help="stream a video / folder / webcam through a model package")
    r.add_argument(
        "source",
        help="file.mp4 | dir/ | a dataset folder (7-Scenes, TartanAir, EuRoC, KITTI, TUM RGB-D; DIR@A:B for frames "
        "A..B-1) | a ROS bag / MCAP file / ROS 2 bag folder (--topic) | webcam:N | rtsp://... | sim[:SCENE[:TRAJ]]",
    )
    r.add_argument(
        "--layout",
        default=None,
        choices=("sevenscenes", "tartanair", "euroc", "kitti", "tum", "folder"),
        help="read the folder in this dataset layout (default: recognised; folder: plain images)",
    )
    r.add_argument(
        "--mcap", default=None, help="also write an MCAP file for Foxglove (pose, /tf, image, confident points)"
    )
    r.add_argument(
        "--live",
        nargs="?",
        const="127.0.0.1:8765",
        default=None,
        metavar="[HOST:]PORT",
        help="serve the same channels live over the Foxglove WebSocket protocol (default 127.0.0.1:8765)",
    )
    r.add_argument("--topic", default=None, help="a bag's image topic (default: its only one)")
    r.add_argument("--list-topics", action="store_true", help="list a bag's topics and exit")
    r.add_argument("--model", default=None, help="model package directory (required but with --list-topics)")
    r.add_argument("--out", default=None, help="output directory (required but with --list-topics)")
    r.add_argument("--provider", default="cpu", help="cpu | cuda | tensorrt | migraphx | rocm")
    r.add_argument("--fallback-cpu", action="store_true", help="use CPU when the provider is missing")
    r.add_argument("--pose-only", action="store_true")
    r.add_argument("--dense-every", type=int, default=1)
    r.add_argument(
        "--track-refine",
        default="direction",
        choices=(*TRACK_MODES, "off"),
        help="correct each pose with KLT tracks on the model's depth (default direction; off: the model's poses as "
        "they are; see models/MODEL_CARD.md)",
    )
    r.add_argument(
        "--step-smooth",
        type=float,
        default=None,
        help=STEP_SMOOTH_HELP + f" (default: the package's step_smooth_s, else {DEFAULT_STEP_SMOOTH_S})",
    )
    r.add_argument("--max-frames", type=int, default=None)
    r.add_argument("--stride", type=int, default=1)
    r.add_argument("--threads", type=int, default=None)
    r.add_argument("--voxel", type=float, default=0.05, help="map voxel size (the package's units: metres when metric)")
    r.add_argument(
        "--conf",
        type=float,
        default=None,
        help="map confidence threshold (sigmoid; default: the package's map_conf, else 0.1)",
    )
    r.add_argument("--npz", action="store_true", help="also write frames/NNNNNN.npz per frame")
    r.add_argument("--serial", default=None, help="stream poses out: PORT[:BAUD] (e.g. /dev/ttyUSB0:921600)")
    r.add_argument("--serial-format", default="abot", choices=["abot", "mavlink"])
    r.add_argument("--rerun", default=None, help="record poses, images and points to FILE.rrd (viz extra)")
    r.add_argument(
        "--loop-closure",
        action="store_true",
        help="retrieval + model-verified loops + GTSAM pose graph beside the stream (loop extra); "
        "writes trajectory_lc_{tum,kitti}.txt, map_lc.ply, loops.json",
    )
    r.add_argument("--lc-model", default="se3", choices=["se3", "sim3"], help="pose graph: SE(3) or Sim(3)")
    r.add_argument("--lc-budget-mb", type=float, default=256.0, help="memory for keyframe images and points")
    r.add_argument("--lc-keyframe-every", type=int, default=3)
    r.set_defaults(fn=cmd_run)

    e = sub.add_parser("export", help="export a model package (needs the export extra)")
    e.add_argument("--config", default=None, help="preset: tiny | small | base | large")
    e.add_argument("--checkpoint", default=None)
    e.add_argument("--random-init", action="store_true")
    e.add_argument(
        "--refiner",
        default="auto",
        choices=["auto", "keep", "drop"],
        help="auto: leave the refiner graph out when the checkpoint never trained it (stage P/I)",
    )
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--precision", default="fp32", choices=["fp32", "fp16"])
    e.add_argument(
        "--map-conf",
        type=float,
        default=None,
        help="the map confidence threshold this model's `run` should default to (measure it: heldout --recon-every)",
    )
    e.add_argument(
        "--step-smooth",
        type=float,
        default=None,
        help="the step-length filter time constant (s) this model's `run` should default to "
        "(measure it on validation sequences with heldout --seed-base 500 --step-smooth S; 0: off)",
    )
    e.add_argument(
        "--input-fit",
        default="cover",
        choices=["cover", "width"],
        help="how the SDK fits a frame to the input: cover (scale to cover, centre-crop; the way training fits real "
        "frames) or width (resize to the width, crop or pad the height)",
    )
    e.add_argument(
        "--metric-check",
        default=None,
        metavar="VALIDATE.json",
        help="an `abot-edge validate --out` report: record in the manifest how far the metres held on real footage",
    )
    e.add_argument("--height", type=int, default=None)
    e.add_argument("--width", type=int, default=None)
    e.add_argument("--out", required=True)
    e.set_defaults(fn=cmd_export)

    bl = sub.add_parser(
        "blend",
        help="(1 - alpha) x START + alpha x TUNED in weight space (a fine-tune blended with its start; needs export)",
    )
    bl.add_argument("start", help="the checkpoint the fine-tune started from")
    bl.add_argument("tuned", help="the fine-tuned checkpoint (same config)")
    bl.add_argument("--alpha", type=float, default=0.5, help="weight of TUNED (0: START, 1: TUNED)")
    bl.add_argument("--out", required=True)
    bl.set_defaults(fn=cmd_blend)

    v = sub.add_parser("verify", help="check a package against the PyTorch reference")
    v.add_argument("model_dir")
    v.add_argument("--frames", type=int, default=36)
    v.add_argument("--checkpoint", default=None)
    v.add_argument("--provider", default="cpu")
    v.set_defaults(fn=cmd_verify)

    m = sub.add_parser("model-info", help="parameters, tokens and FLOPs of a preset")
    m.add_argument("--config", default="tiny")
    m.set_defaults(fn=cmd_model_info)

    t = sub.add_parser("train", help="train on the simulated camera and real recordings (needs the export extra)")
    t.add_argument("--config", default="edge")
    t.add_argument("--data", default="sim", help="sim[:SEED_BASE]")
    t.add_argument(
        "--stage",
        default="I",
        choices=["P", "I", "II", "III"],
        help="P: motion pretraining of the early-fusion encoder (flow + pose probes); I-III: the paper's stages",
    )
    t.add_argument("--steps", type=int, required=True, help="total steps (a resumed run continues to this)")
    t.add_argument(
        "--stop-at",
        type=int,
        default=None,
        help="checkpoint and stop at this step, on the --steps schedule (resume later)",
    )
    t.add_argument("--out", required=True)
    t.add_argument("--init", default=None, help="our checkpoint (file or training dir) to start from")
    t.add_argument("--init-pi3", default=None, help="Pi3 checkpoint (.safetensors / .pth)")
    t.add_argument("--lr", type=float, default=3e-4)
    t.add_argument("--warmup", type=int, default=100)
    t.add_argument("--clip-len", type=int, default=None, help="frames per clip (default 12; stage P: 4)")
    t.add_argument("--batch", type=int, default=1, help="clips per step (stage P: default 8)")
    t.add_argument(
        "--sim-fps", type=float, default=15.0, help="simulated camera frame rate (higher: smaller motions per frame)"
    )
    t.add_argument("--interval", default="1,3", help="A,B: frame strides inside a clip (a curriculum: 1,1 first)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--ckpt-every", type=int, default=100)
    t.add_argument("--threads", type=int, default=None)
    t.add_argument("--device", default="cpu")
    t.add_argument(
        "--mix",
        default="synthetic",
        choices=[
            "synthetic",
            "with-real",
            "drives",
            "drive-heavy",
            "drive-paired",
            "varied",
            "varied-heavy",
            "with-real-varied",
        ],
        help="simulated trajectories: synthetic walks/drives/orbits, + recorded ones (TUM fr1/xyz, EuRoC V1_02), "
        "street drives only, synthetic with 3x the drives, or a street drive and a synthetic clip in turn "
        "(with --batch 2: one of each in every step); varied / varied-heavy: synthetic / 3x drives, the drives "
        "with speeds that change and stop; with-real-varied: with-real plus as many varied drives as constant ones "
        "(stage P draws its clips from the mix too)",
    )
    t.add_argument(
        "--units",
        default=None,
        choices=["relative", "metric"],
        help="output unit: the clip's mean depth (relative) or metres (metric); default: the --init's, else relative",
    )
    t.add_argument(
        "--real",
        action="append",
        default=[],
        metavar="DIR[@A:B]",
        help="a recorded posed sequence in a dataset layout (7-Scenes, TartanAir, EuRoC, KITTI, TUM RGB-D) to "
        "train on, frames A..B-1 (repeatable; keep a validation split out)",
    )
    t.add_argument("--real-share", type=float, default=0.5, help="with --real: the share of clips drawn from them")
    t.add_argument(
        "--real-interval",
        default=None,
        help="A,B: strides in each recording's own frames (default: --interval scaled by the recording's rate "
        "over --sim-fps)",
    )
    t.add_argument(
        "--augment",
        type=float,
        default=0.0,
        help="probability of photometric sim-to-real augmentation per clip (exposure, gamma, white balance, "
        "noise, blur, JPEG, vignetting, grey)",
    )
    t.add_argument("--fov", default=None, help="LO,HI: the simulated camera's horizontal field of view in degrees")
    t.add_argument("--hold", type=float, default=0.0, help="probability that the camera stops inside a clip")
    t.add_argument("--adjacent-only", action="store_true", help="ablation: adjacent-pair pose loss only")
    t.add_argument(
        "--length-only",
        action="store_true",
        help="stage II: train only the refiner's step-length head (the rotation refiner and the rest frozen)",
    )
    t.add_argument("--lr-refiner", type=float, default=2.5e-4, help="stage II: the refiner's peak learning rate")
    t.add_argument(
        "--refiner-only",
        action="store_true",
        help="stage II: train the refiner alone, the rest frozen (e.g. a refiner grown with --extend)",
    )
    t.add_argument("--cpu-bf16", action="store_true")
    t.add_argument("--weight-decay", type=float, default=0.05, help="AdamW decoupled weight decay")
    t.add_argument("--w-pose", type=float, default=1.0, help="weight of the pose loss against points and normals")
    t.add_argument(
        "--w-len",
        type=float,
        default=0.0,
        help="stages I-II: weight of a log step-length loss (each adjacent step's relative length error)",
    )
    t.add_argument(
        "--w-len-rel",
        type=float,
        default=0.0,
        help="stages I-II: weight of the step-length ratio's wander inside a clip (its log less the clip's mean: "
        "the scale drift Sim(3)-aligned RPE_t sees, not the clip's own scale)",
    )
    t.add_argument(
        "--conf-tau",
        type=float,
        default=0.1,
        help="stage III: the confidence target is 'relative point error below this' (a weak model: raise it)",
    )
    t.add_argument(
        "--conf-align",
        action="store_true",
        help="stage III: score that error after one median depth scale per frame (as heldout does)",
    )
    t.add_argument(
        "--ema", type=float, default=0.999, help="EMA decay of the exported weights (short fine-tunes: 0.99)"
    )
    t.add_argument(
        "--w-flow",
        type=float,
        default=0.0,
        help="stages I-II: keep stage P's flow/pose probes on the encoder as an auxiliary loss of this weight",
    )
    t.add_argument(
        "--reinit", default=None, help="with --init: fresh weights for these groups (comma list of pose, refiner)"
    )
    t.add_argument(
        "--extend",
        action="store_true",
        help="with --init: grow the checkpoint into --config (a preset that adds modules, e.g. edge-coarse -> "
        "edge-corr); its tensors carry over, the new ones start at an init that changes nothing",
    )
    t.set_defaults(fn=cmd_train)

    sl = sub.add_parser("serial-listen", help="decode abot odometry frames from a port (robot-side reference)")
    sl.add_argument("port", help="PORT[:BAUD]")
    sl.add_argument("--max-frames", type=int, default=None)
    sl.add_argument("--timeout", type=float, default=None, help="stop after this many seconds")
    sl.set_defaults(fn=cmd_serial_listen)

    sm = sub.add_parser("sim", help="the simulated camera's scenes and trajectories")
    sm.add_argument("--list", action="store_true")
    sm.set_defaults(fn=cmd_sim)

    rc = sub.add_parser("record", help="capture raw frames + timestamps from any source into a folder")
    rc.add_argument("source")
    rc.add_argument("--out", required=True)
    rc.add_argument("--max-frames", type=int, default=None)
    rc.set_defaults(fn=cmd_record)

    ho = sub.add_parser("heldout", help="held-out simulated sequences: model vs constant velocity vs classical VO")
    ho.add_argument("--model", required=True)
    ho.add_argument("--frames", type=int, default=150)
    ho.add_argument("--seeds", type=int, default=1)
    ho.add_argument("--no-vo", action="store_true")
    ho.add_argument("--fps", type=float, default=15.0, help="camera rate (the published table is at 15)")
    ho.add_argument("--no-refiner", action="store_true", help="run the package without its refiner (ablation)")
    ho.add_argument("--recon-every", type=int, default=0, help="also score dense points every N-th frame")
    ho.add_argument(
        "--track-refine", default=None, choices=(*TRACK_MODES, "off"), help="the SDK's KLT track refinement"
    )
    ho.add_argument("--step-smooth", type=float, default=None, help=STEP_SMOOTH_HELP + " (default off)")
    ho.add_argument(
        "--sequences",
        default=None,
        help="SCENE:TRAJECTORY,... instead of the published five kinds (e.g. street:real:kitti00@60)",
    )
    ho.add_argument(
        "--seed-base",
        type=int,
        default=None,
        help="sequence k, seed s -> SEED_BASE + 100 k + s (default: the held-out range; 500: validation)",
    )
    ho.add_argument(
        "--camera",
        default=None,
        metavar="WxH@HFOV",
        help="the simulated camera's size and horizontal field of view (default 504x280@70; KITTI's: 620x188@81)",
    )
    ho.add_argument("--out", default=None)
    ho.set_defaults(fn=cmd_heldout)

    b = sub.add_parser("bench", help="FPS / latency / memory with the paper's protocol, vs torch and no-cache")
    b.add_argument("--model", required=True)
    b.add_argument("--frames", type=int, default=300)
    b.add_argument("--warmup", type=int, default=64)
    b.add_argument("--pose-only", action="store_true")
    b.add_argument(
        "--pipeline",
        action="store_true",
        help="run's pipeline as a user runs it (tracks, filter, dense, map, writers; decode excluded): pipeline_fps "
        "and the latency of each stage",
    )
    b.add_argument("--provider", default="cpu")
    b.add_argument("--threads", type=int, default=None)
    b.add_argument("--torch-frames", type=int, default=100, help="frames for the torch and no-cache baselines")
    b.add_argument("--no-torch", action="store_true", help="skip the torch baselines")
    b.add_argument("--checkpoint", default=None, help="the package's source checkpoint (for the torch baselines)")
    b.add_argument("--heap", action="store_true", help="also track the Python heap (tracemalloc; slower)")
    b.add_argument("--track-refine", default=None, choices=(*TRACK_MODES, "off"))
    b.add_argument("--out", default=None, help="also write the JSON here")
    b.set_defaults(fn=cmd_bench)

    lb = sub.add_parser("loop-bench", help="loop closure on the simulated camera: latency off/on, ATE without/with")
    lb.add_argument("--model", required=True)
    lb.add_argument("--frames", type=int, default=400)
    lb.add_argument("--threads", type=int, default=None)
    lb.add_argument("--out", default=None, help="also write the JSON here")
    lb.set_defaults(fn=cmd_loop_bench)

    va = sub.add_parser(
        "validate",
        help="real recordings with ground truth (dataset layouts): model alone and run's pipeline against constant "
        "velocity and classical VO; a still camera by how far each estimate wanders",
    )
    va.add_argument("--model", required=True)
    va.add_argument(
        "--recording",
        action="append",
        required=True,
        metavar="[NAME=]DIR[@A:B]",
        help="a dataset folder with ground truth, frames A..B-1 (repeatable)",
    )
    va.add_argument("--no-vo", action="store_true", help="skip the classical VO baseline")
    va.add_argument("--out", default=None, help="write the JSON report here too")
    va.set_defaults(fn=cmd_validate)

    ev = sub.add_parser("eval", help="ATE / RPE of a trajectory against ground truth")
    ev.add_argument("--pred", required=True)
    ev.add_argument("--gt", required=True)
    ev.add_argument("--align", default="sim3", choices=["sim3", "se3", "none"])
    ev.add_argument("--plot", default=None, help="PNG: aligned top view over the ground truth + error curve")
    ev.add_argument("--pred-format", default="auto", choices=["auto", "tum", "kitti", "euroc"])
    ev.add_argument("--gt-format", default="auto", choices=["auto", "tum", "kitti", "euroc"])
    ev.add_argument("--max-diff", type=float, default=0.01, help="timestamp association tolerance (s)")
    ev.add_argument("--deltas", type=int, nargs="+", default=[1, 5, 10], help="RPE frame gaps")
    ev.add_argument("--series", action="store_true", help="include per-frame ATE and running RPE (gap 1) lists")
    ev.set_defaults(fn=cmd_eval)

    d = sub.add_parser("demo", help="export -> verify -> stream, end to end on this machine")
    d.add_argument("--out", default="out/demo")
    d.add_argument("--model", default=None, help="model package (default: models/default)")
    d.add_argument("--source", default="sim:room", help="sim[:SCENE[:TRAJ]], a video or a folder")
    d.add_argument("--max-frames", type=int, default=150)
    d.add_argument("--track-refine", default="direction", choices=(*TRACK_MODES, "off"), help="as in run")
    d.add_argument("--step-smooth", type=float, default=None, help="as in run")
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
