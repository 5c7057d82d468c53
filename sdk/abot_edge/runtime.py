"""onnxruntime sessions: provider choice by name, thread settings."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

from .errors import ProviderError

log = logging.getLogger(__name__)

PROVIDERS = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
    "migraphx": "MIGraphXExecutionProvider",
    "rocm": "ROCMExecutionProvider",
}
INSTALL_HINT = {
    "cuda": "pip install 'abot-edge[gpu]' (onnxruntime-gpu) and a CUDA 12 runtime",
    "tensorrt": "pip install 'abot-edge[gpu]' (onnxruntime-gpu built with TensorRT) and TensorRT",
    "migraphx": "install onnxruntime built with MIGraphX (AMD's onnxruntime-migraphx wheel) and ROCm",
    "rocm": "install an onnxruntime-rocm wheel (ORT <= 1.22 ships the ROCm EP; newer ORT uses MIGraphX)",
}


@dataclass(frozen=True)
class RuntimeConfig:
    """Runtime options, layered on top of a package; never baked into it."""

    provider: str = "cpu"
    threads: int | None = None  # None: all cores, but at most 4 (more only adds contention here)
    fallback_to_cpu: bool = False
    device_id: int = 0


def resolve_providers(rc: RuntimeConfig) -> list:
    import onnxruntime as ort

    name = rc.provider.lower()
    if name not in PROVIDERS:
        raise ProviderError(f"unknown provider={rc.provider!r}; one of {sorted(PROVIDERS)}")
    available = ort.get_available_providers()
    want = PROVIDERS[name]
    if want not in available:
        if rc.fallback_to_cpu:
            log.warning("provider %s not available (%s); falling back to CPU", name, available)
            return ["CPUExecutionProvider"]
        raise ProviderError(
            f"provider={name!r} needs {want}, which this onnxruntime ({ort.__version__}) lacks "
            f"(available: {available}); {INSTALL_HINT.get(name, '')}; or pass fallback_to_cpu=True / --fallback-cpu"
        )
    if name == "cpu":
        return ["CPUExecutionProvider"]
    opts = {"device_id": rc.device_id}
    return [(want, opts), "CPUExecutionProvider"]


def default_threads() -> int:
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(4, n))


def make_session(path, rc: RuntimeConfig):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = rc.threads or default_threads()
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    # Four sessions run one after another every frame: spinning worker threads
    # of an idle session would steal the cores from the one that is running.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=resolve_providers(rc))
