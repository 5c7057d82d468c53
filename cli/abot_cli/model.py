"""``export``, ``blend``, ``verify``, ``model-info``: making and checking packages (export extra)."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

from abot_edge.errors import AbotEdgeError

from .common import _need_export, _peak_rss_mb

log = logging.getLogger("abot_edge")


def export_model(
    out: str | Path,
    *,
    checkpoint: str | None = None,
    config: str | None = None,
    random_init: bool = False,
    seed: int = 0,
    refiner: str = "auto",
    height: int | None = None,
    width: int | None = None,
    precision: str = "fp32",
    map_conf: float | None = None,
    step_smooth: float | None = None,
    input_fit: str = "cover",
    metric_check: str | None = None,
    int8_graphs: str | None = None,
    progress=None,
) -> dict:
    """``abot-edge export`` as a function: a package in ``out`` from a
    ``checkpoint`` or from ``random_init`` weights of the preset ``config``;
    ``metric_check``: an ``abot-edge validate`` JSON; ``int8_graphs``: with
    ``precision="int8"``, the graphs to quantize, comma-separated (default:
    ``onnx_export.INT8_GRAPHS``); -> the manifest."""
    _need_export()
    from abot_export.checkpoint import file_sha256, load_checkpoint
    from abot_export.config import get_config
    from abot_export.model import build_model, without_refiner
    from abot_export.onnx_export import export_package

    if bool(checkpoint) == bool(random_init):
        raise AbotEdgeError("pass exactly one of --checkpoint PATH or --random-init [--seed N]")
    if checkpoint:
        model, extra = load_checkpoint(checkpoint)
        if config and config != model.cfg.name:
            log.warning("--config %s ignored: the checkpoint says %s", config, model.cfg.name)
        source = {"kind": "checkpoint", "file": Path(checkpoint).name, "sha256": file_sha256(checkpoint)}
        untrained = extra.get("stage") in ("P", "I")  # the refiner trains in stage II
        if model.refiner is not None and (refiner == "drop" or (refiner == "auto" and untrained)):
            log.warning(
                "the package leaves out the refiner (%s): poses are the initial estimate; --refiner keep to ship it",
                f"untrained: checkpoint of stage {extra['stage']}" if untrained else "--refiner drop",
            )
            model = without_refiner(model)
            source["refiner"] = "left out"
        cfg = model.cfg
    else:
        cfg = get_config(config or "tiny")
        source = {"kind": "random-init", "seed": seed, "init": "unit"}
    if height or width:
        cfg = cfg.with_(img_h=height or cfg.img_h, img_w=width or cfg.img_w)
        if checkpoint:
            state = model.state_dict()
            model = build_model(cfg)
            model.load_state_dict(state, strict=True)
    if not checkpoint:
        model = build_model(cfg, seed=seed, init="unit")
    return export_package(
        model,
        out,
        precision,
        source,
        progress=progress,
        map_conf=map_conf,
        step_smooth_s=step_smooth,
        input_fit=input_fit,
        metric_check=_metric_check(metric_check),
        int8_graphs=_int8_graphs(int8_graphs, precision),
    )


def _int8_graphs(spec: str | None, precision: str) -> tuple[str, ...] | None:
    if spec is None:
        return None
    if precision != "int8":
        raise AbotEdgeError(f"--int8-graphs needs --precision int8 (got {precision})")
    return tuple(g.strip() for g in spec.split(",") if g.strip())


def cmd_export(args) -> int:
    t0 = time.perf_counter()
    manifest = export_model(
        args.out,
        checkpoint=args.checkpoint,
        config=args.config,
        random_init=args.random_init,
        seed=args.seed,
        refiner=args.refiner,
        height=args.height,
        width=args.width,
        precision=args.precision,
        map_conf=args.map_conf,
        step_smooth=args.step_smooth,
        input_fit=args.input_fit,
        metric_check=args.metric_check,
        int8_graphs=args.int8_graphs,
        progress=lambda g, s: print(f"  {g}: {s:.1f}s", file=sys.stderr),
    )
    sizes = {f: (Path(args.out) / f).stat().st_size for f in manifest["files"]}
    print(
        json.dumps(
            {
                "out": args.out,
                "config": manifest["config"]["name"],
                "precision": args.precision,
                "seconds": round(time.perf_counter() - t0, 1),
                "peak_rss_mb": _peak_rss_mb(),
                "file_bytes": sizes,
                "params": manifest["params"]["total"],
            },
            indent=2,
        )
    )
    return 0


def _metric_check(path: str | None) -> dict | None:
    """``export --metric-check VALIDATE.json`` -> the manifest's ``metric_check``."""
    if path is None:
        return None
    from abot_edge.package import metric_check_from

    try:
        return metric_check_from(json.loads(Path(path).read_text()))
    except (OSError, ValueError) as e:
        raise AbotEdgeError(f"--metric-check {path!r}: {e} (write one with `abot-edge validate --out FILE`)") from None


def cmd_blend(args) -> int:
    """A fine-tune blended in weight space with the checkpoint it started from."""
    _need_export()
    from abot_export.checkpoint import blend_checkpoints

    try:
        out = blend_checkpoints(args.start, args.tuned, args.alpha, args.out)
    except (ValueError, FileNotFoundError) as e:
        raise AbotEdgeError(f"blend: {e}") from None
    print(json.dumps({"out": str(out), "alpha": args.alpha}))
    return 0


def cmd_verify(args) -> int:
    _need_export()
    from abot_export.verify import verify_package

    report = verify_package(args.model_dir, frames=args.frames, checkpoint=args.checkpoint, provider=args.provider)
    print(json.dumps(report, indent=2))
    return 0 if report["ok"] else 1


def cmd_model_info(args) -> int:
    _need_export()
    from abot_export.config import get_config
    from abot_export.info import model_info

    print(json.dumps(model_info(get_config(args.config)), indent=2))
    return 0


def add_commands(sub) -> None:
    e = sub.add_parser("export", help="export a model package (needs the export extra)")
    e.add_argument(
        "--config", default=None, help="preset: tiny | small | base | edge | edge-scale (the shipped model's) | large"
    )
    e.add_argument("--checkpoint", default=None)
    e.add_argument("--random-init", action="store_true")
    e.add_argument(
        "--refiner",
        default="auto",
        choices=["auto", "keep", "drop"],
        help="auto: leave the refiner graph out when the checkpoint never trained it (stage P/I)",
    )
    e.add_argument("--seed", type=int, default=0)
    e.add_argument(
        "--precision",
        default="fp32",
        choices=["fp32", "fp16", "int8"],
        help="int8: dynamic quantization of the MatMul weights (onnxruntime.quantization) of the encoder and the "
        "dense head (--int8-graphs); its accuracy against fp32 is in docs/results/int8_default.json",
    )
    e.add_argument(
        "--int8-graphs",
        default=None,
        metavar="GRAPHS",
        help="with --precision int8: the graphs to quantize, comma-separated (encoder, decoder_step, dense_head, "
        "refiner; default encoder,dense_head: the decoder step quantized costs the street drives +30-80%% ATE)",
    )
    e.add_argument(
        "--map-conf",
        type=float,
        default=None,
        help="the map confidence threshold this model's `run` should default to (measure it: heldout --recon-every)",
    )
    e.add_argument(
        "--step-smooth",
        type=float,
        default=None,
        help="the step-length filter time constant (s) this model's `run` should default to "
        "(measure it on validation sequences with heldout --seed-base 500 --step-smooth S; 0: off)",
    )
    e.add_argument(
        "--input-fit",
        default="cover",
        choices=["cover", "width"],
        help="how the SDK fits a frame to the input: cover (scale to cover, centre-crop; the way training fits real "
        "frames) or width (resize to the width, crop or pad the height)",
    )
    e.add_argument(
        "--metric-check",
        default=None,
        metavar="VALIDATE.json",
        help="an `abot-edge validate --out` report: record in the manifest how far the metres held on real footage",
    )
    e.add_argument("--height", type=int, default=None)
    e.add_argument("--width", type=int, default=None)
    e.add_argument("--out", required=True)
    e.set_defaults(fn=cmd_export)

    bl = sub.add_parser(
        "blend",
        help="(1 - alpha) x START + alpha x TUNED in weight space (a fine-tune blended with its start; needs export)",
    )
    bl.add_argument("start", help="the checkpoint the fine-tune started from")
    bl.add_argument("tuned", help="the fine-tuned checkpoint (same config)")
    bl.add_argument("--alpha", type=float, default=0.5, help="weight of TUNED (0: START, 1: TUNED)")
    bl.add_argument("--out", required=True)
    bl.set_defaults(fn=cmd_blend)

    v = sub.add_parser("verify", help="check a package against the PyTorch reference")
    v.add_argument("model_dir")
    v.add_argument("--frames", type=int, default=36)
    v.add_argument("--checkpoint", default=None)
    v.add_argument("--provider", default="cpu")
    v.set_defaults(fn=cmd_verify)

    m = sub.add_parser("model-info", help="parameters, tokens and FLOPs of a preset")
    m.add_argument("--config", default="tiny")
    m.set_defaults(fn=cmd_model_info)
