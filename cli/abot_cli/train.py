"""``train``: the simulated camera and real recordings (export extra)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from abot_edge.errors import AbotEdgeError

from .common import _need_export


def cmd_train(args) -> int:
    _need_export()
    import torch
    from abot_export.train.data import make_clips
    from abot_export.train.trainer import TrainConfig, fit

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.init and args.init_pi3:
        raise AbotEdgeError("pass at most one of --init CKPT and --init-pi3 FILE")
    if not (args.data == "sim" or args.data.startswith("sim:")):
        raise AbotEdgeError(
            f"--data {args.data!r}: the simulated clips are sim[:SEED_BASE]; real recordings go in --real DIR"
        )
    seed_base = int(args.data.split(":", 1)[1]) if ":" in args.data else 0
    out = Path(args.out)
    resume = (out / "last" / "state.json").is_file()
    if args.reinit and not args.init:
        raise AbotEdgeError("--reinit needs --init CKPT (it re-initialises part of a trained model)")
    reinit_groups = [g for g in (args.reinit or "").split(",") if g]
    if args.extend and not args.init:
        raise AbotEdgeError("--extend needs --init CKPT (it grows a trained model into --config)")
    if args.stage == "P":
        return _train_motion(args, out, resume, seed_base)
    model, info = _train_model(args, resume, args.init_pi3, reinit_groups)
    if resume:
        from abot_export.checkpoint import load_checkpoint

        model, _ = load_checkpoint(out / "last" / "model.safetensors")
    elif args.units and args.units != model.cfg.units:
        # e.g. a relative-unit checkpoint fine-tuned to metres: the checkpoint
        # (and so the package's manifest) says which unit its outputs are in
        info["units"] = {"from": model.cfg.units, "to": args.units}
        model.cfg = model.cfg.with_(units=args.units)
    try:
        tc = TrainConfig(
            stage=args.stage,
            steps=args.steps,
            lr=args.lr,
            lr_refiner=args.lr_refiner,
            clip_len=args.clip_len or 12,
            batch=args.batch,
            warmup=args.warmup,
            seed=args.seed,
            ckpt_every=args.ckpt_every,
            adjacent_only=args.adjacent_only,
            refiner_only=args.refiner_only or args.length_only,
            length_only=args.length_only,
            cpu_bf16=args.cpu_bf16,
            weight_decay=args.weight_decay,
            w_pose=args.w_pose,
            w_len=args.w_len,
            w_len_rel=args.w_len_rel,
            conf_tau=args.conf_tau,
            conf_align=args.conf_align,
            w_flow=args.w_flow,
            ema=args.ema,
        )
    except ValueError as e:
        raise AbotEdgeError(f"train: {e}") from None
    torch.manual_seed(args.seed + int(os.environ.get("RANK", 0)))
    if int(os.environ.get("WORLD_SIZE", 1)) > 1:
        import torch.distributed as dist

        dist.init_process_group("nccl" if args.device == "cuda" else "gloo")
    data = make_clips(
        args.mix,
        model.cfg.img_w,
        model.cfg.img_h,
        tc.clip_len,
        seed_base=seed_base,
        interval=_interval(args.interval),
        fps=args.sim_fps,
        rng_seed=args.seed + 7919 * int(os.environ.get("RANK", 0)),
        **_sim_extras(args),
    )
    data = _with_real(args, data, model.cfg, tc.clip_len)
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps({"args": vars(args) | {"fn": None}, "init": info}, indent=1, default=str))
    probe_init = _probe_beside(args.init)
    tr = fit(model, tc, data, out, resume=resume, device=args.device, probe_init=probe_init, stop_at=args.stop_at)
    print(json.dumps({"out": str(out), "step": tr.step, "stage": args.stage}))
    return 0


def _sim_extras(args) -> dict:
    """The simulated clips' field of view and stopping share from ``train``'s flags."""
    kw = {"hold": args.hold}
    if args.fov:
        try:
            lo, hi = (float(v) for v in args.fov.split(","))
        except ValueError:
            raise AbotEdgeError(f"--fov {args.fov!r}: expected LO,HI in degrees, e.g. 45,100") from None
        if not 10 <= lo <= hi < 170:
            raise AbotEdgeError(f"--fov {args.fov!r}: need 10 <= LO <= HI < 170 degrees")
        kw["fov"] = (lo, hi)
    return kw


def _with_real(args, sim, cfg, clip_len: int):
    """``sim`` alone, or mixed with ``--real`` recordings and augmented (``--augment``)."""
    if not args.real and args.augment <= 0:
        return sim
    from abot_export.train.real import Augment, Mixed, RealClips

    aug = Augment(args.augment) if args.augment > 0 else None
    rank = int(os.environ.get("RANK", 0))
    real = None
    if args.real:
        try:
            real = RealClips(
                args.real,
                cfg.img_w,
                cfg.img_h,
                clip_len,
                interval=_interval(args.real_interval or args.interval),
                own_interval=args.real_interval is not None,
                base_fps=args.sim_fps,
                rng_seed=args.seed + 31 + rank,
                hold=args.hold,
                augment=aug,
            )
        except ValueError as e:
            raise AbotEdgeError(f"--real: {e}") from None
    return Mixed(sim, real, args.real_share, rng_seed=args.seed + rank, augment=aug)


def _probe_beside(init: str | None) -> Path | None:
    """Stage P's probes of an --init checkpoint: DIR/probe.safetensors, or beside the given file."""
    if not init:
        return None
    p = Path(init)
    return p / "probe.safetensors" if p.is_dir() else p.with_name("probe.safetensors")


def _interval(spec: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in spec.split(","))
    except ValueError:
        raise AbotEdgeError(f"--interval {spec!r}: expected A,B (frame strides, e.g. 1,3)") from None
    if not 1 <= a <= b:
        raise AbotEdgeError(f"--interval {spec!r}: need 1 <= A <= B")
    return a, b


def _train_model(args, resume: bool, init_pi3, reinit_groups):
    """The model ``train`` starts from (``--init`` unless resuming), with
    ``--extend`` / ``--reinit`` applied; a checkpoint that does not fit is a clear error."""
    from abot_export.config import get_config
    from abot_export.train.trainer import make_model

    try:
        return make_model(
            get_config(args.config), None if resume else args.init, init_pi3, args.seed, reinit_groups, args.extend
        )
    except ValueError as e:
        raise AbotEdgeError(str(e)) from None


def _train_motion(args, out: Path, resume: bool, seed_base: int) -> int:
    """``train --stage P``: motion pretraining of the early-fusion encoder (see abot_export.train.motion)."""
    from abot_export.train.data import make_clips
    from abot_export.train.motion import MotionConfig, fit_motion

    if args.init_pi3 or args.reinit or args.adjacent_only:
        raise AbotEdgeError("--stage P takes --init CKPT at most (no --init-pi3, --reinit, --adjacent-only)")
    model, info = _train_model(args, resume, None, None)
    mc = MotionConfig(
        steps=args.steps,
        lr=args.lr,
        warmup=args.warmup,
        weight_decay=args.weight_decay,
        clips=args.batch if args.batch > 1 else MotionConfig.clips,
        clip_len=args.clip_len or MotionConfig.clip_len,
        ckpt_every=args.ckpt_every,
    )
    import torch

    torch.manual_seed(args.seed)
    data = make_clips(
        args.mix,
        model.cfg.img_w,
        model.cfg.img_h,
        mc.clip_len,
        seed_base=seed_base,
        rng_seed=args.seed,
        interval=_interval(args.interval),
        fps=args.sim_fps,
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps({"args": vars(args) | {"fn": None}, "init": info}, indent=1, default=str))
    try:
        probe_init = _probe_beside(args.init)
        step = fit_motion(model, mc, data, out, stop_at=args.stop_at, probe_init=probe_init)
    except ValueError as e:
        raise AbotEdgeError(str(e)) from None
    print(json.dumps({"out": str(out), "step": step, "stage": "P"}))
    return 0


def add_commands(sub) -> None:
    t = sub.add_parser("train", help="train on the simulated camera and real recordings (needs the export extra)")
    t.add_argument("--config", default="edge")
    t.add_argument("--data", default="sim", help="sim[:SEED_BASE]")
    t.add_argument(
        "--stage",
        default="I",
        choices=["P", "I", "II", "III"],
        help="P: motion pretraining of the early-fusion encoder (flow + pose probes); I-III: the paper's stages",
    )
    t.add_argument("--steps", type=int, required=True, help="total steps (a resumed run continues to this)")
    t.add_argument(
        "--stop-at",
        type=int,
        default=None,
        help="checkpoint and stop at this step, on the --steps schedule (resume later)",
    )
    t.add_argument("--out", required=True)
    t.add_argument("--init", default=None, help="our checkpoint (file or training dir) to start from")
    t.add_argument("--init-pi3", default=None, help="Pi3 checkpoint (.safetensors / .pth)")
    t.add_argument("--lr", type=float, default=3e-4)
    t.add_argument("--warmup", type=int, default=100)
    t.add_argument("--clip-len", type=int, default=None, help="frames per clip (default 12; stage P: 4)")
    t.add_argument("--batch", type=int, default=1, help="clips per step (stage P: default 8)")
    t.add_argument(
        "--sim-fps", type=float, default=15.0, help="simulated camera frame rate (higher: smaller motions per frame)"
    )
    t.add_argument("--interval", default="1,3", help="A,B: frame strides inside a clip (a curriculum: 1,1 first)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--ckpt-every", type=int, default=100)
    t.add_argument("--threads", type=int, default=None)
    t.add_argument("--device", default="cpu")
    t.add_argument(
        "--mix",
        default="synthetic",
        choices=[
            "synthetic",
            "with-real",
            "drives",
            "drive-heavy",
            "drive-paired",
            "varied",
            "varied-heavy",
            "with-real-varied",
        ],
        help="simulated trajectories: synthetic walks/drives/orbits, + recorded ones (TUM fr1/xyz, EuRoC V1_02), "
        "street drives only, synthetic with 3x the drives, or a street drive and a synthetic clip in turn "
        "(with --batch 2: one of each in every step); varied / varied-heavy: synthetic / 3x drives, the drives "
        "with speeds that change and stop; with-real-varied: with-real plus as many varied drives as constant ones "
        "(stage P draws its clips from the mix too)",
    )
    t.add_argument(
        "--units",
        default=None,
        choices=["relative", "metric"],
        help="output unit: the clip's mean depth (relative) or metres (metric); default: the --init's, else relative",
    )
    t.add_argument(
        "--real",
        action="append",
        default=[],
        metavar="DIR[@A:B]",
        help="a recorded posed sequence in a dataset layout (7-Scenes, TartanAir, EuRoC, KITTI, TUM RGB-D) to "
        "train on, frames A..B-1 (repeatable; keep a validation split out)",
    )
    t.add_argument("--real-share", type=float, default=0.5, help="with --real: the share of clips drawn from them")
    t.add_argument(
        "--real-interval",
        default=None,
        help="A,B: strides in each recording's own frames (default: --interval scaled by the recording's rate "
        "over --sim-fps)",
    )
    t.add_argument(
        "--augment",
        type=float,
        default=0.0,
        help="probability of photometric sim-to-real augmentation per clip (exposure, gamma, white balance, "
        "noise, blur, JPEG, vignetting, grey)",
    )
    t.add_argument("--fov", default=None, help="LO,HI: the simulated camera's horizontal field of view in degrees")
    t.add_argument("--hold", type=float, default=0.0, help="probability that the camera stops inside a clip")
    t.add_argument("--adjacent-only", action="store_true", help="ablation: adjacent-pair pose loss only")
    t.add_argument(
        "--length-only",
        action="store_true",
        help="stage II: train only the refiner's step-length head (the rotation refiner and the rest frozen)",
    )
    t.add_argument("--lr-refiner", type=float, default=2.5e-4, help="stage II: the refiner's peak learning rate")
    t.add_argument(
        "--refiner-only",
        action="store_true",
        help="stage II: train the refiner alone, the rest frozen (e.g. a refiner grown with --extend)",
    )
    t.add_argument("--cpu-bf16", action="store_true")
    t.add_argument("--weight-decay", type=float, default=0.05, help="AdamW decoupled weight decay")
    t.add_argument("--w-pose", type=float, default=1.0, help="weight of the pose loss against points and normals")
    t.add_argument(
        "--w-len",
        type=float,
        default=0.0,
        help="stages I-II: weight of a log step-length loss (each adjacent step's relative length error)",
    )
    t.add_argument(
        "--w-len-rel",
        type=float,
        default=0.0,
        help="stages I-II: weight of the step-length ratio's wander inside a clip (its log less the clip's mean: "
        "the scale drift Sim(3)-aligned RPE_t sees, not the clip's own scale)",
    )
    t.add_argument(
        "--conf-tau",
        type=float,
        default=0.1,
        help="stage III: the confidence target is 'relative point error below this' (a weak model: raise it)",
    )
    t.add_argument(
        "--conf-align",
        action="store_true",
        help="stage III: score that error after one median depth scale per frame (as heldout does)",
    )
    t.add_argument(
        "--ema", type=float, default=0.999, help="EMA decay of the exported weights (short fine-tunes: 0.99)"
    )
    t.add_argument(
        "--w-flow",
        type=float,
        default=0.0,
        help="stages I-II: keep stage P's flow/pose probes on the encoder as an auxiliary loss of this weight",
    )
    t.add_argument(
        "--reinit", default=None, help="with --init: fresh weights for these groups (comma list of pose, refiner)"
    )
    t.add_argument(
        "--extend",
        action="store_true",
        help="with --init: grow the checkpoint into --config (a preset that adds modules, e.g. edge-coarse -> "
        "edge-corr); its tensors carry over, the new ones start at an init that changes nothing",
    )
    t.set_defaults(fn=cmd_train)
