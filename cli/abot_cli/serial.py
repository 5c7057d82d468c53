"""``serial-listen``: the robot side of the serial odometry link."""

from __future__ import annotations

import json

from .common import _port_baud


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


def add_commands(sub) -> None:
    sl = sub.add_parser("serial-listen", help="decode abot odometry frames from a port (robot-side reference)")
    sl.add_argument("port", help="PORT[:BAUD]")
    sl.add_argument("--max-frames", type=int, default=None)
    sl.add_argument("--timeout", type=float, default=None, help="stop after this many seconds")
    sl.set_defaults(fn=cmd_serial_listen)
