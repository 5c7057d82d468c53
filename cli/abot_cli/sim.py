"""``sim`` and ``record``: the simulated camera's catalogue; raw frames from any source into a folder."""

from __future__ import annotations

import json
from pathlib import Path

from .common import _Progress, _sigterm_to_interrupt


def cmd_sim(args) -> int:
    from abot_sim import REAL, SCENES, TRAJECTORIES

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
    """Raw frames and their timestamps into a folder the folder source
    replays; where the source knows its camera (a calibration, a bag's
    CameraInfo, an OAK, a dataset, the simulator), its pinhole beside them
    (``camera_info.yaml``: the frames are written undistorted)."""
    import cv2
    from abot_devices import open_source
    from abot_devices.calibration import write_camera_info
    from abot_devices.opencv_source import CAMERA_INFO

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    src = open_source(args.source, calibration=args.calib)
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
                    K = getattr(src, "intrinsics", None) if n == 0 else None
                    if K is not None:
                        h, w = frame.image.shape[:2]
                        write_camera_info(out / CAMERA_INFO, K, (w, h), name=str(args.source))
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


def add_commands(sub) -> None:
    sm = sub.add_parser("sim", help="the simulated camera's scenes and trajectories")
    sm.add_argument("--list", action="store_true")
    sm.set_defaults(fn=cmd_sim)

    rc = sub.add_parser("record", help="capture raw frames + timestamps from any source into a folder")
    rc.add_argument("source")
    rc.add_argument("--out", required=True)
    rc.add_argument("--max-frames", type=int, default=None)
    rc.add_argument(
        "--calib",
        default=None,
        metavar="FILE[#camN]",
        help="the camera's calibration (as run --calib): the frames are recorded undistorted, its pinhole beside them",
    )
    rc.set_defaults(fn=cmd_record)
