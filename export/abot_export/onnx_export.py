"""Model package export: the four graphs, their manifest and checksums."""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from datetime import datetime, timezone
from pathlib import Path

import torch

from .config import ModelConfig
from .graphs import WRAPPERS, example_inputs, graph_specs
from .info import graph_flops, param_counts
from .model import ABotRecon

log = logging.getLogger(__name__)

PACKAGE_FORMAT = "abot-edge-package"
OPSET = 20
PRECISIONS = ("fp32", "fp16", "int8")
# Per-precision tolerances checked by `abot-edge verify`: the rotation's and
# the refiner's errors absolute; translations and points relative to their
# vector's length plus one (verify.rel_err: absolute under a unit). fp16:
# `large` (1.0B parameters, random init) measured over 3 frames: translation
# 0.034 on 5.7-unit steps (relative 5e-3), points 0.36 at up to 118 units (a
# 3e-3 share; 0.056 per coordinate against that coordinate alone), rotation
# 4.2e-3, conf 6.4e-3; PyTorch's own fp16 model against its fp32 errs as much
# on the same frames (translation 0.023, rotation 4.9e-3, points 0.75), and
# norms, softmax and reductions kept in fp32 change little (translation 0.027,
# points 0.31): this is fp16's resolution, not a fault of the conversion.
TOLERANCE = {
    "fp32": {"pose": 1e-4, "points_rel": 1e-4, "conf": 1e-3, "dw": 1e-4, "trajectory": 1e-3},
    # tiny fp16 measured: pose 1.9e-3, points_rel 5.0e-3, conf 3.0e-3, dw 4.1e-4, trajectory 1.6e-2 (36 frames)
    "fp16": {"pose": 1e-2, "points_rel": 2e-2, "conf": 2e-2, "dw": 5e-3, "trajectory": 1e-1},
    # int8 (dynamic: MatMul weights as int8, activations at run time), the default
    # checkpoint measured over 36 frames with every graph quantized: pose 1.1e-3,
    # points_rel 3.2e-2, conf 5.3e-2, dw 5.1e-4, ds 2.5e-2 (the step length's log
    # residual), trajectory 1.0e-2; about twice that. With INT8_GRAPHS (the
    # default): pose 4.8e-5, points_rel 2.7e-2, conf 5.5e-2, dw 1.5e-5, ds 1.5e-3,
    # trajectory 3.8e-4 (docs/results/int8_default.json)
    "int8": {"pose": 5e-3, "points_rel": 6e-2, "conf": 1e-1, "dw": 5e-3, "ds": 5e-2, "trajectory": 5e-2},
}
SIZE_EXTERNAL = 1 << 30  # models over 1 GiB of fp32 weights use external data (protobuf limit 2 GiB)


def _convert_fp16(path: Path, external: bool) -> None:
    import onnx
    from onnxruntime.transformers.float16 import convert_float_to_float16

    m = onnx.load(str(path), load_external_data=True)
    m16 = convert_float_to_float16(m, keep_io_types=True, disable_shape_infer=True)
    del m
    _remove(path)
    _save_proto(m16, path, external)


# The graphs an int8 package quantizes by default. The decoder step (the pose
# path) stays fp32: quantized, its per-frame pose moved by 0.06 deg and 0.4%
# (median) from fp32's, which the held-out street drives integrate into +30-80%
# ATE (mean +20%); with the encoder and the dense head alone quantized the
# held-out mean ATE is within 1% (docs/results/int8_default.json).
INT8_GRAPHS = ("encoder", "dense_head")


def _quantize_int8(path: Path) -> None:
    """Dynamic int8 quantization (onnxruntime.quantization): the MatMul
    weights stored as int8 (one scale per tensor: per channel, the dense
    head's points were 2.7x further from fp32's on the default checkpoint),
    activations quantized at run time; everything else (norms, softmax,
    RoPE, the heads' small layers) stays fp32."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    q = path.with_name(path.stem + ".int8.onnx")
    quantize_dynamic(
        str(path),
        str(q),
        weight_type=QuantType.QInt8,
        op_types_to_quantize=["MatMul"],
        extra_options={"MatMulConstBOnly": True},
    )
    _remove(path)
    os.replace(q, path)


def _remove(path: Path) -> None:
    for f in (path, path.with_name(path.name + ".data")):
        if f.exists():
            f.unlink()


def _save_proto(proto, path: Path, external: bool) -> None:
    import onnx

    if external:  # protobuf cannot serialise a message over 2 GiB
        onnx.save_model(
            proto,
            str(path),
            save_as_external_data=True,
            all_tensors_to_one_file=True,
            location=path.name + ".data",
            size_threshold=1024,
        )
    else:
        onnx.save_model(proto, str(path))


def export_package(
    model: ABotRecon,
    out_dir: str | Path,
    precision: str = "fp32",
    source: dict | None = None,
    progress=None,
    map_conf: float | None = None,
    step_smooth_s: float | None = None,
    input_fit: str = "cover",
    metric_check: dict | None = None,
    int8_graphs: tuple[str, ...] | None = None,
) -> dict:
    """Export ``model`` as a package in ``out_dir``; returns the manifest.
    ``map_conf``: the confidence threshold this model's maps should keep
    (measured by ``abot-edge heldout --recon-every``; ``run --conf`` defaults
    to it). ``step_smooth_s``: the step-length filter's time constant this
    model's ``run`` should use (measured on validation sequences;
    ``run --step-smooth`` defaults to it). ``input_fit``: how the SDK fits a
    frame to the input (``abot_edge.preprocess.FITS``; the way the model's
    real training frames were fitted). ``metric_check``: how far the metres
    held on real recordings (``abot_edge.package.metric_check_from``).
    ``int8_graphs``: with ``precision="int8"``, the graphs to quantize (the
    rest stay fp32; None: ``INT8_GRAPHS``)."""
    import onnx
    from abot_edge.package import SCHEMA_VERSION, check_map_conf, check_step_smooth, sha256_file

    if precision not in PRECISIONS:
        raise ValueError(f"unknown {precision=}; one of {PRECISIONS}")
    if map_conf is not None:
        map_conf = check_map_conf(map_conf)  # before minutes of export, not after
    if step_smooth_s is not None:
        step_smooth_s = check_step_smooth(step_smooth_s)
    from abot_edge.preprocess import FITS

    if input_fit not in FITS:
        raise ValueError(f"unknown {input_fit=}; one of {FITS}")
    cfg: ModelConfig = model.cfg
    specs = graph_specs(cfg)
    if precision == "int8":
        int8_graphs = INT8_GRAPHS if int8_graphs is None else tuple(int8_graphs)
        unknown = sorted(set(int8_graphs) - set(specs))
        if unknown or not int8_graphs:
            raise ValueError(f"int8_graphs {unknown or '(none)'}: name some of {tuple(specs)}")
    out = Path(out_dir)
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    model = model.eval().float()
    # counted on the meta device: there attention decomposes into matmuls the
    # counter sees (CPU's fused SDPA kernel would be missed)
    with torch.device("meta"):
        meta_model = ABotRecon(cfg)
    flops = graph_flops(meta_model)
    graphs, timings = {}, {}
    external = sum(p.numel() for p in model.parameters()) * 4 > SIZE_EXTERNAL
    for name, spec in specs.items():
        t0 = time.perf_counter()
        wrapper = WRAPPERS[name](model).eval()
        path = tmp / f"{name}.onnx"
        with torch.no_grad():
            prog = torch.onnx.export(
                wrapper,
                example_inputs(cfg, name),
                dynamo=True,
                opset_version=OPSET,
                optimize=True,
                input_names=list(spec["inputs"]),
                output_names=list(spec["outputs"]),
                verbose=False,
            )
        _remove(path)
        prog.save(str(path), external_data=external)
        del prog
        if precision == "fp16":
            _convert_fp16(path, external)
        elif precision == "int8" and name in int8_graphs:
            _quantize_int8(path)
        ext = [p.name for p in tmp.glob(f"{name}.onnx.data")]
        graphs[name] = {
            "file": path.name,
            "external_data": ext,
            "inputs": {k: {"shape": v, "dtype": "float32"} for k, v in spec["inputs"].items()},
            "outputs": {k: {"shape": v, "dtype": "float32"} for k, v in spec["outputs"].items()},
            "flops": flops[name],
        }
        timings[name] = round(time.perf_counter() - t0, 2)
        log.info("exported %s in %.1fs", name, timings[name])
        if progress:
            progress(name, timings[name])
    files = {p.name: sha256_file(p) for p in sorted(tmp.iterdir()) if p.is_file()}
    manifest = {
        "format": PACKAGE_FORMAT,
        "schema_version": SCHEMA_VERSION,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "config": cfg.to_dict(),
        "resolution": [cfg.img_h, cfg.img_w],
        "window": cfg.window,
        "tokens_per_frame": cfg.tokens_per_frame,
        "precision": precision,
        "io_dtype": "float32",
        "opset": OPSET,
        "kv_layout": "slot-major [K, Lg, 2, heads, T, dh]; K-1 valid slots + 1 spare written in place",
        "graphs": graphs,
        "files": files,
        "source": source or {"kind": "unknown"},
        "params": param_counts(model),
        "flops_per_frame": {"total": flops["per_frame"], "pose_only": flops["per_frame_pose_only"]},
        "tolerance": TOLERANCE[precision],
        **({"int8_graphs": [g for g in specs if g in int8_graphs]} if precision == "int8" else {}),
        "exporter": {"torch": torch.__version__, "onnx": onnx.__version__, "export_seconds": timings},
    }
    if map_conf is not None:
        manifest["map_conf"] = map_conf
    if step_smooth_s is not None:
        manifest["step_smooth_s"] = step_smooth_s
    manifest["input_fit"] = input_fit
    if metric_check is not None:
        manifest["metric_check"] = metric_check
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)  # a failed export never leaves a half package under the final name
    return manifest
