import json
import os
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return SHARED


@pytest.fixture(scope="session")
def tiny_package(tmp_path_factory) -> Path:
    """A tiny fp32 package with random (unit) weights, exported once per session."""
    from abot_export.config import get_config
    from abot_export.model import build_model
    from abot_export.onnx_export import export_package

    out = tmp_path_factory.mktemp("pkg") / "tiny_fp32"
    model = build_model(get_config("tiny"), seed=7, init="unit")
    export_package(model, out, "fp32", source={"kind": "random-init", "seed": 7, "init": "unit"})
    return out


@pytest.fixture
def frames():
    from abot_eval.bench import make_frames

    return make_frames(40, 150, 260, seed=3)


def read_manifest(pkg: Path) -> dict:
    return json.loads((pkg / "manifest.json").read_text())


@pytest.fixture
def rng():
    return np.random.default_rng(0)
