"""``abot-edge verify``: a package against the PyTorch reference, frame by frame."""

from __future__ import annotations

import numpy as np
import torch

from .checkpoint import file_sha256, load_checkpoint
from .config import ModelConfig
from .geometry import compose_chain
from .model import build_model


def reference_for(package, checkpoint: str | None = None):
    """Rebuild the torch model a package was exported from."""
    src = package.manifest.get("source", {})
    cfg = ModelConfig.from_dict(package.config)
    if checkpoint is not None:
        model, _ = load_checkpoint(checkpoint)
        want = src.get("sha256")
        if want and file_sha256(checkpoint) != want:
            raise ValueError(f"{checkpoint=} sha256 differs from the package's source checkpoint {want}")
        if model.refiner is not None and not cfg.use_refiner:  # exported without its (untrained) refiner
            from .model import without_refiner

            model = without_refiner(model)
        return model
    if src.get("kind") != "random-init":
        raise ValueError(f"package was exported from {src.get('kind')!r}; pass --checkpoint PATH")
    return build_model(cfg, seed=int(src["seed"]), init=src.get("init", "unit"))


def rel_err(sdk: np.ndarray, ref: np.ndarray) -> float:
    """The largest error of any component of the last axis's vectors (points
    ``[..., 3]``, a translation ``[3]``), relative to its vector's length plus
    one: absolute for outputs under a unit, relative for large ones (a point
    118 m away or a 5 m step carries fp16's error at that magnitude)."""
    d = np.abs(np.asarray(sdk, np.float64) - np.asarray(ref, np.float64))
    return float((d / (np.linalg.norm(ref, axis=-1, keepdims=True) + 1.0)).max())


def verify_package(
    model_dir, frames: int = 36, checkpoint: str | None = None, provider: str = "cpu", seed: int = 0
) -> dict:
    from abot_edge import StreamingReconstructor
    from abot_eval.bench import make_frames

    rec = StreamingReconstructor(model_dir, provider=provider)
    pkg = rec.package
    model = reference_for(pkg, checkpoint)
    imgs = make_frames(frames, pkg.height, pkg.width, seed)
    state = model.init_state()
    err = dict.fromkeys(("points_abs", "points_rel", "conf", "pose", "rot", "trans", "trans_rel", "dw", "ds"), 0.0)
    T_ref, T_sdk = [], []
    with torch.no_grad():
        for i in range(frames):
            r = rec.step(imgs[i])
            x = torch.from_numpy(rec._images[r.index % 2].copy())  # the exact model input the SDK built (its slot)
            o, state = model.step(x, state)
            p_ref = o["points"][0].numpy()
            d = np.abs(r.points_cam - p_ref)
            err["points_abs"] = max(err["points_abs"], float(d.max()))
            err["points_rel"] = max(err["points_rel"], rel_err(r.points_cam, p_ref))
            err["conf"] = max(err["conf"], float(np.abs(r.conf - torch.sigmoid(o["conf"][0]).numpy()).max()))
            if i > 0:
                T = o["T_prev_cur"][0].double().numpy()
                T_ref.append(T)
                T_sdk.append(r.T_prev_cur)
                err["rot"] = max(err["rot"], float(np.abs(r.T_prev_cur[:3, :3] - T[:3, :3]).max()))
                err["trans"] = max(err["trans"], float(np.abs(r.T_prev_cur[:3, 3] - T[:3, 3]).max()))
                err["trans_rel"] = max(err["trans_rel"], rel_err(r.T_prev_cur[:3, 3], T[:3, 3]))
                dw_sdk = np.zeros(3) if r.dw is None else r.dw  # a package without a refiner: dw = 0
                err["dw"] = max(err["dw"], float(np.abs(dw_sdk - o["dw"][0].numpy()).max()))
                ds_sdk = 0.0 if r.ds is None else r.ds  # a refiner that does not correct the length: ds = 0
                err["ds"] = max(err["ds"], abs(ds_sdk - float(o["ds"][0, 0])))
    err["pose"] = max(err["rot"], err["trans_rel"])  # rotation entries are unit-scale already
    traj_ref = compose_chain(torch.from_numpy(np.stack(T_ref))[None])[0].numpy()
    traj_sdk = compose_chain(torch.from_numpy(np.stack(T_sdk))[None])[0].numpy()
    err["trajectory"] = float(np.abs(traj_ref - traj_sdk).max())
    tol = pkg.tolerance
    checks = {
        "pose": err["pose"] <= tol["pose"],
        "points_rel": err["points_rel"] <= tol["points_rel"],
        "conf": err["conf"] <= tol["conf"],
        "dw": err["dw"] <= tol["dw"],
        "ds": err["ds"] <= tol.get("ds", tol["dw"]),  # the refiner's other residual (dw's tolerance unless stated)
        "trajectory": err["trajectory"] <= tol["trajectory"],
    }
    return {
        "model_dir": str(model_dir),
        "frames": frames,
        "precision": pkg.precision,
        "window": pkg.window,
        "max_abs_error": err,
        "tolerance": tol,
        "checks": checks,
        "ok": all(checks.values()),
        "latency_ms": rec.graph_latency_ms(),
    }
