"""Camera and robot-link adapters on the SDK's source protocol."""

from .base import Frame, FrameSource
from .opencv_source import FolderSource, OpenCVSource, open_source

__all__ = ["Frame", "FrameSource", "FolderSource", "OpenCVSource", "open_source"]
