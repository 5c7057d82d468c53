"""abot-edge: streaming ABot-Recon on onnxruntime (numpy + onnxruntime + OpenCV only)."""

from .errors import AbotEdgeError, InputError, PackageError, ProviderError, SourceError
from .package import ModelPackage, load_package
from .reconstructor import FrameResult, KVRing, StreamingReconstructor
from .se3 import PoseChain

__version__ = "0.1.0"
__all__ = [
    "AbotEdgeError",
    "InputError",
    "PackageError",
    "ProviderError",
    "SourceError",
    "ModelPackage",
    "load_package",
    "FrameResult",
    "KVRing",
    "StreamingReconstructor",
    "PoseChain",
    "__version__",
]
