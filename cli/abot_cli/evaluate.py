"""``heldout``, ``validate``, ``bench``, ``loop-bench``, ``eval``: measurements against ground truth."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from abot_edge.errors import AbotEdgeError, InputError
from abot_edge.pinhole import FOCAL_MODES
from abot_edge.tracks import DIRECTIONS, WINDOW_FRAMES
from abot_edge.tracks import MODES as TRACK_MODES

from .common import (
    STEP_SMOOTH_HELP,
    WINDOW_SCALE_HELP,
    check_track_scale,
    check_track_window,
    check_window_scale,
    full_view_arg,
    step_smooth,
    track_mode,
)


def _emit(res: dict, out: str | None) -> int:
    """Print a JSON report (and write it to ``out`` when given)."""
    text = json.dumps(res, indent=2)
    if out:
        Path(out).write_text(text + "\n")
    print(text)
    return 0


def _camera(spec: str | None, fov: bool = True) -> tuple | None:
    """``WxH@HFOV`` (e.g. 620x188@81) -> (width, height, hfov_deg); without
    ``fov`` (``bench --camera``), ``WxH`` -> (width, height)."""
    if spec is None:
        return None
    import re

    m = re.fullmatch(r"(\d+)x(\d+)@([\d.]+)" if fov else r"(\d+)x(\d+)", spec)
    if not m or (fov and not 10 <= float(m.group(3)) < 170) or min(int(m.group(1)), int(m.group(2))) < 16:
        want = "WIDTHxHEIGHT@HFOV_DEG, e.g. 620x188@81" if fov else "WIDTHxHEIGHT, e.g. 1241x376"
        raise AbotEdgeError(f"--camera {spec!r}: expected {want}")
    return (int(m.group(1)), int(m.group(2)), float(m.group(3))) if fov else (int(m.group(1)), int(m.group(2)))


def cmd_heldout(args) -> int:
    from abot_eval.heldout import heldout_table

    res = heldout_table(
        args.model,
        n_frames=args.frames,
        seeds=args.seeds,
        vo=not args.no_vo,
        recon_every=args.recon_every,
        refiner=not args.no_refiner,
        fps=args.fps,
        track_refine=track_mode(getattr(args, "track_refine", None)),
        track_scale=check_track_scale(args.track_scale),
        track_direction=args.track_direction,
        track_window=check_track_window(args.track_window),
        window_scale=check_window_scale(args.window_scale, args.track_window),
        focal=args.focal,
        full_view=args.track_full_view,
        step_smooth_s=step_smooth(args.step_smooth),
        camera=_camera(args.camera),
        **({"seed_base": args.seed_base} if args.seed_base is not None else {}),
        **({"sequences": _sequences(args.sequences)} if args.sequences else {}),
    )
    return _emit(res, args.out)


def cmd_validate(args) -> int:
    """Real recordings with ground truth: model alone and run's pipeline against the baselines."""
    from abot_eval.realval import markdown, validate

    recs = []
    for spec in args.recording:
        name, _, path = spec.partition("=") if "=" in spec else ("", "", spec)
        recs.append((name or Path(path.split("@")[0]).name + (f"@{path.split('@')[1]}" if "@" in path else ""), path))
    done = []

    def progress(row):
        done.append(row["name"])
        print(f"abot-edge validate: {row['name']} done ({len(done)}/{len(recs)})", file=sys.stderr)

    scale = check_track_scale(args.track_scale)
    try:
        kw = {"track_scale": scale, "track_direction": args.track_direction}
        kw["track_window"] = check_track_window(args.track_window)
        kw["window_scale"] = check_window_scale(args.window_scale, kw["track_window"])
        kw["focal"] = args.focal
        kw["full_view"] = args.track_full_view
        kw["aspect"] = args.aspect
        res = validate(args.model, recs, vo=not args.no_vo, progress=progress, **kw)
    except ValueError as e:
        raise AbotEdgeError(f"validate: {e}") from None
    res["markdown"] = markdown(res)
    print(res["markdown"], file=sys.stderr)
    return _emit(res, args.out)


FOCAL_MODE_HELP = (
    "the focal length the track solve works at: the recording's camera's (its intrinsics, as run --focal auto "
    "takes it) or the one the model's point map implies (run --focal model)"
)
TRACK_DIRECTION_HELP = "the direction the track correction holds each step to (run --track-direction; default tracks)"
TRACK_FULL_VIEW_HELP = (
    "the KLT tracks on the camera's whole field of view, not only the window the model sees, where the image "
    "moved 3 px or more (run --track-full-view: auto, the default, where the window shows less than 80%% of "
    "the frame; on, the flag alone; off)"
)
FULL_VIEW_ARG = {"nargs": "?", "const": True, "default": "auto", "type": full_view_arg, "metavar": "auto|on|off"}
TRACK_SCALE_HELP = "the KLT tracks at up to N times the model input's resolution (run --track-scale; default 1)"
TRACK_WINDOW_HELP = (
    f"the tracked corners lifted on the depth they triangulate with the frame N before the previous one (run "
    f"--track-window; default {WINDOW_FRAMES}; 0: off)"
)


def _sequences(spec: str) -> list[tuple[str, str]]:
    """``SCENE:TRAJECTORY[,...]`` (a trajectory may hold colons: ``street:real:kitti00@60``)."""
    from abot_sim import SCENES

    out = []
    for item in filter(None, (x.strip() for x in spec.split(","))):
        scene, _, traj = item.partition(":")
        if scene not in SCENES or not traj:
            raise InputError(f"--sequences item {item!r}: expected SCENE:TRAJECTORY, SCENE one of {sorted(SCENES)}")
        out.append((scene, traj))
    return out


def _torch_reference(model_dir, checkpoint: str | None) -> tuple[object | None, str | None]:
    """The PyTorch model the package was exported from, for the bench's
    baselines -> (model, None), or (None, why there is none)."""
    try:
        from abot_export.verify import reference_for
    except ImportError:
        return None, "torch / export extra not installed"
    from abot_edge.package import load_package

    try:
        return reference_for(load_package(model_dir), checkpoint), None
    except ValueError as e:  # a checkpoint package without --checkpoint: no reference to time
        return None, str(e)


def cmd_bench(args) -> int:
    from abot_eval.bench import run_bench, run_pipeline_bench

    feed = {"frames": args.frames, "provider": args.provider, "threads": args.threads, "lookahead": args.lookahead}
    if args.pipeline:
        window = check_track_window(args.track_window)
        w, h = _camera(args.camera, fov=False)
        kw = {"track_direction": args.track_direction, "track_window": window, "camera_size": (h, w)}
        pipe = run_pipeline_bench(args.model, **feed, **kw)
        return _emit(pipe, args.out)
    reference, torch_note = (None, None) if args.no_torch else _torch_reference(args.model, args.checkpoint)
    res = run_bench(
        args.model,
        **feed,
        pose_only=args.pose_only,
        warmup=args.warmup,
        torch_frames=args.torch_frames,
        heap=args.heap,
        reference=reference,
        torch_note=torch_note,
        track_refine=track_mode(getattr(args, "track_refine", None)),
    )
    return _emit(res, args.out)


def cmd_loop_bench(args) -> int:
    """Loop closure on the simulated camera: per-frame stream latency with the
    backend off and on (same sequence, same process), ATE without and with it
    (the model's odometry and ground truth with injected drift), and a
    sequence that never revisits."""
    from abot_eval.loop_eval import measure_checks, run_loop_sequence

    if args.checks:
        try:
            exclude, radius, angle = (float(v) for v in args.revisit.split(","))
        except ValueError:
            raise InputError(f"--revisit {args.revisit!r}: FRAMES,METRES,DEGREES (e.g. 120,0.3,20)") from None
        res = {
            src: measure_checks(args.model, src, int(exclude), radius, angle, threads=args.threads)
            for src in args.checks
        }
        return _emit(res, args.out)

    def clean(r):
        r.pop("_lc", None)
        return r

    kw = {"n_frames": args.frames, "threads": args.threads}
    off = clean(run_loop_sequence(args.model, "loop", odometry="model", loop=False, **kw))
    # the backend behind the stream as `run` has it (its latency cost; queries dropped when behind)
    on = clean(run_loop_sequence(args.model, "loop", odometry="model", loop=True, wait=False, **kw))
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
    from abot_edge.trajectory import read_trajectory
    from abot_eval.metrics import evaluate
    from abot_eval.plot import plot_trajectories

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
    from abot_edge.trajectory import _rows

    return not str(path).endswith(".csv") and len(_rows(Path(path))[0]) == 12


def add_commands(sub) -> None:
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
    ho.add_argument("--track-scale", type=int, default=1, metavar="N", help=TRACK_SCALE_HELP)
    ho.add_argument("--track-full-view", **FULL_VIEW_ARG, help=TRACK_FULL_VIEW_HELP)
    ho.add_argument("--track-direction", default="tracks", choices=DIRECTIONS, help=TRACK_DIRECTION_HELP)
    ho.add_argument("--track-window", type=int, default=WINDOW_FRAMES, metavar="N", help=TRACK_WINDOW_HELP)
    ho.add_argument("--window-scale", type=float, default=0.0, metavar="S", help=WINDOW_SCALE_HELP + " (default off)")
    ho.add_argument("--focal", default="camera", choices=FOCAL_MODES, help=FOCAL_MODE_HELP + " (default camera)")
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
    b.add_argument(
        "--camera",
        default="640x480",
        metavar="WxH",
        help="with --pipeline, the camera frame's size (default 640x480; a wide one, e.g. KITTI's 1241x376, is "
        "tracked on its whole view)",
    )
    b.add_argument(
        "--lookahead",
        action="store_true",
        help="feed the frames through the SDK's stream() (the next frame encoded beside this one's decoder step; "
        "one thread per session unless --threads) instead of step() per frame",
    )
    b.add_argument("--provider", default="cpu")
    b.add_argument("--threads", type=int, default=None)
    b.add_argument("--torch-frames", type=int, default=100, help="frames for the torch and no-cache baselines")
    b.add_argument("--no-torch", action="store_true", help="skip the torch baselines")
    b.add_argument("--checkpoint", default=None, help="the package's source checkpoint (for the torch baselines)")
    b.add_argument("--heap", action="store_true", help="also track the Python heap (tracemalloc; slower)")
    b.add_argument("--track-refine", default=None, choices=(*TRACK_MODES, "off"))
    b.add_argument(
        "--track-direction", default="tracks", choices=DIRECTIONS, help="with --pipeline, " + TRACK_DIRECTION_HELP
    )
    b.add_argument(
        "--track-window", type=int, default=WINDOW_FRAMES, metavar="N", help="with --pipeline, " + TRACK_WINDOW_HELP
    )
    b.add_argument("--out", default=None, help="also write the JSON here")
    b.set_defaults(fn=cmd_bench)

    lb = sub.add_parser("loop-bench", help="loop closure on the simulated camera: latency off/on, ATE without/with")
    lb.add_argument("--model", required=True)
    lb.add_argument("--frames", type=int, default=400)
    lb.add_argument("--threads", type=int, default=None)
    lb.add_argument(
        "--checks",
        action="append",
        default=[],
        metavar="SOURCE",
        help="instead: what the verifier's checks measure on true and false revisits of SOURCE (sim:... or a "
        "dataset folder with ground truth; repeatable): the figures LoopConfig's thresholds are set from",
    )
    lb.add_argument(
        "--revisit",
        default="90,2.0,30",
        help="with --checks: a true revisit is a keyframe more than FRAMES after a place it comes back to within "
        "METRES and DEGREES (default 90,2.0,30; 7-Scenes: 120,0.3,20)",
    )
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
        metavar="[NAME=]DIR[@A:B[:S]]",
        help="a dataset folder with ground truth, frames A..B-1 (every S-th of them: keyframes, a lower rate; "
        "repeatable)",
    )
    va.add_argument("--no-vo", action="store_true", help="skip the classical VO baseline")
    va.add_argument(
        "--aspect",
        type=float,
        default=None,
        metavar="R",
        help="crop every frame about its centre to width / height R first (e.g. 3.3: a 640x480 recording as seen "
        "by a KITTI-shaped 3.3:1 camera, the same focal; the intrinsics follow)",
    )
    va.add_argument("--track-scale", type=int, default=1, metavar="N", help="in the pipeline, " + TRACK_SCALE_HELP)
    va.add_argument("--track-full-view", **FULL_VIEW_ARG, help="in the pipeline, " + TRACK_FULL_VIEW_HELP)
    va.add_argument(
        "--track-direction", default="tracks", choices=DIRECTIONS, help="in the pipeline, " + TRACK_DIRECTION_HELP
    )
    va.add_argument(
        "--track-window", type=int, default=WINDOW_FRAMES, metavar="N", help="in the pipeline, " + TRACK_WINDOW_HELP
    )
    va.add_argument(
        "--window-scale", type=float, default=0.0, metavar="S", help="in the pipeline, " + WINDOW_SCALE_HELP
    )
    va.add_argument(
        "--focal",
        default="camera",
        choices=FOCAL_MODES,
        help="in the pipeline, " + FOCAL_MODE_HELP + " (default camera)",
    )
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
