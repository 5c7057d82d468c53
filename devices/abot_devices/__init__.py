"""Camera and robot-link adapters on the SDK's source protocol."""

from abot_edge.source import Frame, FrameSource

from .datasets import LAYOUTS, PosedLayout, open_layout
from .opencv_source import FolderSource, OpenCVSource, open_source

__all__ = [
    "LAYOUTS",
    "PosedLayout",
    "open_layout",
    "Frame",
    "FrameSource",
    "FolderSource",
    "OpenCVSource",
    "open_source",
]
