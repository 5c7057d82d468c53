"""Fixtures of the training tests."""

import numpy as np
import pytest


@pytest.fixture
def sevenscenes_folder():
    """A maker of 7-Scenes folders (colour, depth in mm, poses) rendered by the simulator."""
    return _sevenscenes_folder


def _sevenscenes_folder(root, n=14):
    """A 7-Scenes folder (colour, depth in mm, poses) rendered at 4:3, 320x240."""
    import cv2
    from abot_sim import SimCamera

    cam = SimCamera("room", "handheld", n_frames=n, width=80, height=60, seed=5, fps=30.0)
    root.mkdir(parents=True)
    np.savetxt(root / "camera-intrinsics.txt", cam.K)
    for i in range(n):
        f = cam.frame_with_gt(i)
        cv2.imwrite(str(root / f"frame-{i:06d}.color.png"), cv2.cvtColor(f["image"], cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / f"frame-{i:06d}.depth.png"), np.round(f["depth"] * 1000).astype(np.uint16))
        np.savetxt(root / f"frame-{i:06d}.pose.txt", f["T_world_cam"])
    return root, cam
