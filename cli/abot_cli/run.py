"""``run`` and ``demo``: a source through a model package, every completed frame on disk."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

from abot_edge.errors import AbotEdgeError, InputError
from abot_edge.stepfilter import DEFAULT_TAU_S as DEFAULT_STEP_SMOOTH_S
from abot_edge.tracks import DIRECTIONS, WINDOW_FRAMES
from abot_edge.tracks import MODES as TRACK_MODES

from .common import (
    FOCAL_DEFAULT,
    FOCAL_HELP,
    STEP_SMOOTH_HELP,
    WINDOW_SCALE_HELP,
    _need_export,
    _peak_rss_mb,
    _port_baud,
    _Progress,
    _sigterm_to_interrupt,
    focal_setting,
    full_view_arg,
    track_mode,
)
from .common import step_smooth as step_smooth_setting

log = logging.getLogger("abot_edge")


MAP_FEW_CONFIDENT = 0.01  # below this share of confident pixels, run's summary warns


@contextlib.contextmanager
def _whole_frame():
    """Hold Ctrl-C / SIGTERM while one frame's trajectory lines are written:
    the signal is delivered right after, so no file ends on half a frame and
    the summary's count matches the files (a SIGTERM between the TUM line and
    the count once made them differ by one). Held in Python, not with a
    thread's signal mask: with the SDK's worker threads running, the kernel
    hands a signal the main thread masks to one of them, and Python still
    runs its handler in the main thread, mid-write."""
    held = []
    old = {s: signal.signal(s, lambda signum, _frame: held.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if held:  # delivered now, by the handler that was there
            h = old[held[0]]
            if callable(h):
                h(held[0], None)
            else:
                signal.raise_signal(held[0])


def run_stream(
    source: str,
    model: str | Path,
    out: str | Path,
    *,
    provider: str = "cpu",
    fallback_cpu: bool = False,
    threads: int | None = None,
    pose_only: bool = False,
    dense_every: int = 1,
    track_refine: str | None = "direction",
    track_scale: int = 1,
    track_full_view: bool | str = "auto",
    track_direction: str = "tracks",
    track_window: int | None = None,
    window_scale: float = 0.0,
    focal: str = FOCAL_DEFAULT,
    calib: str | None = None,
    step_smooth: float | None = None,
    max_frames: int | None = None,
    stride: int = 1,
    layout: str | None = None,
    topic: str | None = None,
    voxel: float = 0.05,
    conf: float | None = None,
    npz: bool = False,
    serial: str | None = None,
    serial_format: str = "abot",
    rerun: str | None = None,
    mcap: str | None = None,
    live: str | None = None,
    loop_closure: bool = False,
    lc_model: str = "se3",
    lc_budget_mb: float = 256.0,
    lc_keyframe_every: int = 3,
    lookahead: str = "auto",
) -> dict:
    """``abot-edge run`` as a function: ``source`` (any ``open_source`` spec)
    through the package ``model`` into the folder ``out``; -> the summary
    (also written to ``out/summary.json``). Every completed frame is on disk
    even when the run is interrupted (Ctrl-C, SIGTERM, a source that dies).
    ``track_refine``: a ``tracks.MODES`` mode or None / "off"; ``step_smooth``:
    seconds (0: off; None: the package's own); ``conf``: the map threshold
    (None: the package's ``map_conf``); ``lookahead``: "on" feeds the
    frames through ``StreamingReconstructor.stream`` (the next frame encoded
    beside this one's decoder step; ``reconstructor.lookahead_threads``
    unless ``threads``), "off" steps frame by frame, "auto" is "on" for recorded
    sources and "off" for live ones (a camera's next frame is not there yet:
    lookahead would hold each pose back by a frame); the rest as
    ``abot-edge run --help``."""
    spec = source
    import numpy as np
    from abot_devices import open_source
    from abot_edge.mapping import MapInserter, VoxelMap
    from abot_edge.package import load_package
    from abot_edge.reconstructor import StreamingReconstructor, lookahead_threads
    from abot_edge.writers import TrajectoryWriter, write_frame_npz, write_ply

    if lookahead not in LOOKAHEAD:
        raise AbotEdgeError(f"lookahead={lookahead!r}: one of {', '.join(LOOKAHEAD)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    load_package(model, verify_checksums=False)  # a bad package is the first error, before the source's
    source = open_source(spec, layout=layout, topic=topic, calibration=calib)
    ahead = lookahead == "on" or (lookahead == "auto" and not getattr(source, "live", False))
    tracks = track_mode(track_refine, track_scale, track_direction, track_window, window_scale, track_full_view)
    focal_px, focal_from = focal_setting(focal, source)
    rec = StreamingReconstructor(
        model,
        provider=provider,
        pose_only=pose_only,
        dense_every=dense_every,
        fallback_to_cpu=fallback_cpu,
        threads=lookahead_threads(pose_only, tracks, threads) if ahead else threads,
        keep_image=loop_closure or not pose_only,
        descriptors=loop_closure,
        track_refine=tracks,
        step_smooth_s=step_smooth_setting(step_smooth, default="auto"),
        focal_px=focal_px,
    )
    lc = None
    if loop_closure:
        from abot_edge.loop import LoopClosure, LoopConfig
        from abot_edge.runtime import PROVIDERS

        lc = LoopClosure(
            model,
            LoopConfig(model=lc_model, budget_mb=lc_budget_mb, kf_every=lc_keyframe_every),
            provider={ep: name for name, ep in PROVIDERS.items()}.get(rec.provider_active, "cpu"),
        )
        # the corrected trajectory is rewritten (atomically) after every optimisation
        lc.on_update = lambda lc_: lc_.write(out, with_map=False, with_log=False)
    conf = rec.package.map_conf if conf is None else conf  # the package's own threshold unless told
    vmap = None if pose_only else VoxelMap(voxel_size=voxel, conf_threshold=conf)
    inserter = None if vmap is None else MapInserter(vmap)  # frame t's insert runs beside frame t+1's step
    traj = TrajectoryWriter(out / "trajectory_tum.txt", out / "trajectory_kitti.txt")
    if hasattr(source, "render") and max_frames is not None:
        source.n_frames = min(source.n_frames, max_frames * stride)  # render only what is used
    # the simulator and the dataset layouts with poses: ground truth beside the estimate
    has_gt = getattr(source, "has_gt", hasattr(source, "gt"))
    gt_writer = TrajectoryWriter(out / "groundtruth_tum.txt") if has_gt else None
    sink = None
    if serial:
        from abot_devices.serial_link import SerialOdometrySink

        port, baud = _port_baud(serial)
        sink = SerialOdometrySink(port, baud, fmt=serial_format)
    rr = None
    if rerun:
        from abot_edge.rerun_sink import RerunRecorder

        rr = RerunRecorder(rerun)
    fox = None
    if mcap or live:
        from abot_edge.foxglove_sink import FoxgloveSink

        fox = FoxgloveSink(mcap, live, conf_threshold=conf)
        if fox.port is not None:
            from abot_edge.foxglove_sink import parse_host_port

            host = parse_host_port(live)[0]
            print(f"abot-edge: live view on ws://{host}:{fox.port} (Foxglove: Open connection)", file=sys.stderr)
    status, error = "completed", None
    t0 = time.perf_counter()
    progress = _Progress(max_frames, "abot-edge run")
    _sigterm_to_interrupt()
    try:
        with source:
            if focal == "auto" and focal_from == "model" and getattr(source, "focal_px", None):
                focal_px, focal_from = focal_setting(focal, source)  # a camera's calibration, read as it opened
                rec.set_focal(focal_px)
            for index, res in _results(rec, source, stride, ahead, max_frames):
                gt = source.gt(index) if gt_writer is not None else None  # None: no pose for this frame
                with _whole_frame():
                    traj.write(res.T_world_cam, res.timestamp)
                    if gt is not None:
                        gt_writer.write(gt["T_world_cam"], res.timestamp)
                if sink is not None:
                    sink.put(res, None if res.conf is None else float(res.conf.mean()))
                if rr is not None:
                    rr.log(res)
                if fox is not None:
                    fox.log(res)
                if inserter is not None and res.points_world is not None:
                    with _whole_frame():  # handed over whole; the map's thread never sees a signal
                        inserter.put(res.points_world, res.conf, res.image)
                if npz:
                    write_frame_npz(out / "frames", res)
                if lc is not None:
                    lc.push(res)
                    progress.update(loops=lc.stats["accepted"])
                else:
                    progress.update()
                if max_frames is not None and traj.n >= max_frames:  # results written (stream() runs one ahead)
                    break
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
        if rr is not None:
            rr.close()
        if fox is not None:
            fox.close()
        elapsed = time.perf_counter() - t0
        if lc is not None:
            # a finished stream waits for the last verifications; an interrupted one does not
            lc.close(drain=status == "completed")
            lc.write(out)
        if inserter is not None:
            try:
                inserter.close()  # the frames handed over (at most two) go in before the map is written
            except Exception as e:  # noqa: BLE001 - the other outputs are written; the error is reported
                log.exception("map insert failed")
                error = error or f"map insert failed: {e}"
        if vmap is not None and len(vmap):
            pts, cols = vmap.points()
            write_ply(out / "map.ply", pts, cols)
        summary = {
            "status": status,
            "error": error,
            "source": spec,
            "model": str(model),
            "units": rec.package.units,
            "provider": provider,
            "pose_only": pose_only,
            "track_refine": rec.track_cfg.mode if rec.track_cfg is not None else None,
            "track_scale": rec.track_cfg.max_scale if rec.track_cfg is not None else None,
            "track_full_view": rec.track_cfg.full_view if rec.track_cfg is not None else None,
            "track_whole_view": rec.track_whole_view,  # what it came to for this camera (auto: its aspect)
            "track_direction": rec.track_cfg.direction if rec.track_cfg is not None else None,
            "track_window": rec.track_cfg.window_frames if rec.track_cfg is not None else None,
            "track_fallbacks": rec.stats["track_fallbacks"],
            "track_steps_shrunk": rec.stats["track_steps_shrunk"],  # the parallax check: a still camera
            "track_anchored": rec.stats["track_anchored"],  # solved from the tracks' PnP: a wide baseline
            # restarted from the tracks' essential matrix: the start had lost them
            "track_rescued": rec.stats["track_rescued"],
            # the solve started from the previous step's rotation / direction, not the model's
            "track_rotation_from_previous": rec.stats["track_rotation_from_previous"],
            "track_direction_from_previous": rec.stats["track_direction_from_previous"],
            "track_direction_from_tracks": rec.stats["track_direction_from_tracks"],  # the model's direction replaced
            "track_window_depth": rec.stats["track_window_depth"],  # lifted on depth triangulated over the window
            "window_scale_s": rec.track_cfg.window_scale_tau_s if rec.track_cfg is not None else None,
            "focal_px": rec.focal_px,  # the camera's focal the track solve worked at (None: the model's own)
            "focal_from": focal_from,
            # the gain the window's depth put on the model's step length (None: never measured or off)
            "window_scale_gain": rec.window_scale_gain(),
            "step_smooth_s": rec.step_filter.tau_s if rec.step_filter is not None else None,
            "lookahead": ahead,  # frames fed through stream(): the next one encoded beside this one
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
        summary["scale_warning"] = _with_window_scale(rec.package.scale_warning(), rec)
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
        if rec.track_cfg is not None:
            wide = wide_baseline_warning(rec.stats["track_anchored"], traj.n, rec.track_cfg.direction)
            if wide:
                summary["track_warning"] = wide
                print(f"abot-edge: warning: {wide}", file=sys.stderr)
        tmp = out / "summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        tmp.replace(out / "summary.json")
    return summary


def _with_window_scale(warning: str | None, rec) -> str | None:
    """The package's word on its metres, with what ``--window-scale`` did
    (or could do) about them on this run."""
    tau = rec.track_cfg.window_scale_tau_s if rec.track_cfg is not None else 0.0
    if tau > 0:
        gain = rec.window_scale_gain()
        if gain is None:
            return (warning + "; " if warning else "") + (
                "--window-scale never measured the scale (the camera never moved sideways enough over the window): "
                "the step lengths are the model's own"
            )
        return (
            f"{warning}; the step lengths took their metres from the model's depth (--window-scale: gain {gain:.3g}), "
            "as far as that depth is metric"
            if warning
            else None
        )
    if warning and rec.track_cfg is not None and rec.track_cfg.window_frames > 0 and rec.step_filter is not None:
        return warning + " (--window-scale 1 takes the step lengths' metres from the model's depth: docs/evaluation.md)"
    return warning


WIDE_BASELINE_SHARE = 0.2  # more of a run's frames than this solved from the tracks' PnP: say so


def wide_baseline_warning(anchored: int, frames: int, direction: str) -> str | None:
    """``run``'s word on a recording whose frames were often too far apart
    for the model's pose (the PnP anchor took over on more than
    ``WIDE_BASELINE_SHARE`` of at least 10 frames), else None."""
    if frames < 10 or anchored <= WIDE_BASELINE_SHARE * frames:
        return None
    hint = "" if direction == "tracks" else "; for handheld, scanning or keyframe footage try --track-direction tracks"
    return (
        f"{anchored} of {frames} frames were wide baselines (the model's pose missed most tracks and the step was "
        f"solved from the tracks' PnP): feed consecutive frames if you can{hint} (docs/evaluation.md)"
    )


def _results(rec, source, stride: int, ahead: bool, max_frames: int | None):
    """(source frame index, FrameResult) for every ``stride``-th frame of
    ``source``: through ``rec.stream`` with ``ahead`` (at most ``max_frames``
    good ones read), else ``rec.step`` per frame; a bad frame is logged and
    counted as skipped either way."""
    kept = (f for n, f in enumerate(source) if n % stride == 0)
    if ahead:
        yield from rec.stream(((f.image, f.t_ns * 1e-9, f.index) for f in kept), limit=max_frames)
        return
    for frame in kept:
        try:
            yield frame.index, rec.step(frame.image, timestamp=frame.t_ns * 1e-9)
        except InputError as e:
            log.warning("frame %d skipped: %s", frame.index, e)


def _eval_against_gt(out: Path) -> dict:
    """ATE/RPE of the run against the simulator's ground truth, plus the
    constant-velocity baseline (the first true step repeated) for scale."""

    from abot_edge.trajectory import read_tum
    from abot_eval.metrics import constant_velocity, evaluate
    from abot_eval.plot import plot_trajectories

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


LOOKAHEAD = ("auto", "on", "off")

RUN_OPTIONS = (
    "provider",
    "fallback_cpu",
    "threads",
    "pose_only",
    "dense_every",
    "track_refine",
    "track_scale",
    "track_full_view",
    "track_direction",
    "track_window",
    "window_scale",
    "focal",
    "calib",
    "step_smooth",
    "max_frames",
    "stride",
    "layout",
    "topic",
    "voxel",
    "conf",
    "npz",
    "serial",
    "serial_format",
    "rerun",
    "mcap",
    "live",
    "loop_closure",
    "lc_model",
    "lc_budget_mb",
    "lc_keyframe_every",
    "lookahead",
)  # run's flags that are run_stream's keyword arguments


def _run_options(args) -> dict:
    return {k: getattr(args, k) for k in RUN_OPTIONS}


def cmd_run(args) -> int:
    if args.list_topics:
        from abot_devices.bag import list_topics

        for t in list_topics(args.source):
            print(f"{t['topic']}\t{t['msgtype']}\t{t['messages']}")
        return 0
    if args.model is None or args.out is None:
        raise AbotEdgeError("run needs --model DIR and --out DIR")
    summary = run_stream(args.source, args.model, args.out, **_run_options(args))
    print(json.dumps(summary, indent=2))
    return 0 if summary["status"] == "completed" else 1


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
    from .model import export_model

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
            export_model(model_dir, config="tiny", random_init=True, seed=0)
        print("[demo] verifying the ONNX package against the PyTorch reference", file=sys.stderr)
        _need_export()
        from abot_export.verify import verify_package

        report = verify_package(model_dir, frames=36)
        print(json.dumps({"verify_ok": report["ok"], "max_abs_error": report["max_abs_error"]}, indent=2))
        if not report["ok"]:
            return 1
    print(f"[demo] streaming {args.source} ({args.max_frames} frames) through the SDK", file=sys.stderr)
    summary = run_stream(
        args.source,
        model_dir,
        out / "run",
        max_frames=args.max_frames,
        track_refine=args.track_refine,
        step_smooth=args.step_smooth,
    )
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


def add_commands(sub) -> None:
    r = sub.add_parser("run", help="stream a video / folder / webcam through a model package")
    r.add_argument(
        "source",
        help="file.mp4 | dir/ | a dataset folder (7-Scenes, TartanAir, EuRoC, KITTI, TUM RGB-D; DIR@A:B for frames "
        "A..B-1, DIR@A:B:S every S-th of them) | a ROS bag / MCAP file / ROS 2 bag folder (--topic) | webcam:N | "
        "rtsp://... | sim[:SCENE[:TRAJ]]",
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
        "--track-scale",
        type=int,
        default=1,
        metavar="N",
        help="track on the camera frame at up to N times the model input's resolution (default 1: the input; "
        "finer tracks stop a still camera dead and helped real handheld footage, not the simulator: "
        "docs/evaluation.md)",
    )
    r.add_argument(
        "--track-full-view",
        nargs="?",
        const=True,
        default="auto",
        type=full_view_arg,
        metavar="auto|on|off",
        help="track on the camera's whole field of view, not only the window the model sees, where the image "
        "moved 3 px or more: auto (the default) where the window shows less than 80%% of the frame (a KITTI-like "
        "3.3:1 camera shows 54%%, a 4:3 one 75%%, a 16:9 one all of it), on (the flag alone) or off "
        "(docs/evaluation.md)",
    )
    r.add_argument(
        "--track-direction",
        default="tracks",
        choices=DIRECTIONS,
        help="the direction the track correction holds each step to: the previous step's where it fits the "
        "tracks better than the model's, and the tracks' own where their parallax measures one that fits them "
        "clearly better (default: better on real footage and in the simulator) or always the model's own "
        "(docs/evaluation.md)",
    )
    r.add_argument(
        "--track-window",
        type=int,
        default=None,
        metavar="N",
        help="lift the tracked corners on the depth they triangulate with the frame N before the previous one and "
        f"the trajectory's poses between them, where enough do (default {WINDOW_FRAMES}, the model's KV window; "
        "0: the model's depth only; docs/evaluation.md)",
    )
    r.add_argument(
        "--focal", default=FOCAL_DEFAULT, metavar="auto|model|PX", help=FOCAL_HELP + f" (default {FOCAL_DEFAULT})"
    )
    r.add_argument(
        "--calib",
        default=None,
        metavar="FILE[#camN]",
        help="the camera's calibration for a video, image folder, webcam, stream, bag (in place of its CameraInfo) "
        "or OAK (in place of its factory one): a ROS camera_info YAML, OpenCV calibration YAML / XML / JSON or "
        "Kalibr camchain (#camN picks a camera); the frames are undistorted and --focal auto takes its focal",
    )
    r.add_argument(
        "--window-scale",
        type=float,
        default=0.0,
        metavar="S",
        help=WINDOW_SCALE_HELP + " (default 0: the model's own step length)",
    )
    r.add_argument(
        "--step-smooth",
        type=float,
        default=None,
        help=STEP_SMOOTH_HELP + f" (default: the package's step_smooth_s, else {DEFAULT_STEP_SMOOTH_S})",
    )
    r.add_argument("--max-frames", type=int, default=None)
    r.add_argument("--stride", type=int, default=1)
    r.add_argument(
        "--threads", type=int, default=None, help="threads per ONNX session (default: 1 with lookahead, dense)"
    )
    r.add_argument(
        "--lookahead",
        default="auto",
        choices=LOOKAHEAD,
        help="encode the next frame beside this one's decoder step (faster on 2+ cores; each result one frame "
        "later); auto: on for files, folders and recordings, off for cameras and streams",
    )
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

    d = sub.add_parser("demo", help="export -> verify -> stream, end to end on this machine")
    d.add_argument("--out", default="out/demo")
    d.add_argument("--model", default=None, help="model package (default: models/default)")
    d.add_argument("--source", default="sim:room", help="sim[:SCENE[:TRAJ]], a video or a folder")
    d.add_argument("--max-frames", type=int, default=150)
    d.add_argument("--track-refine", default="direction", choices=(*TRACK_MODES, "off"), help="as in run")
    d.add_argument("--step-smooth", type=float, default=None, help="as in run")
    d.set_defaults(fn=cmd_demo)
