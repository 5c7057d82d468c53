"""``train``: the simulated camera and real recordings (export extra)."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, fields
from pathlib import Path

from abot_edge.errors import AbotEdgeError

from .common import _need_export

# train's options that are not TrainConfig fields, with their defaults
RUN_DEFAULTS: dict = {
    "config": "edge",
    "data": "sim",
    "init": None,
    "init_pi3": None,
    "mix": "synthetic",
    "sim_fps": 15.0,
    "interval": "1,3",
    "units": None,
    "real": [],
    "real_share": 0.5,
    "real_interval": None,
    "augment": 0.0,
    "roll": 0.0,
    "fov": None,
    "hold": 0.0,
    "reinit": None,
    "extend": False,
    "threads": None,
    "device": "cpu",
    "stop_at": None,
}


def train(out: str | Path, *, steps: int, stage: str = "I", progress: bool = True, **options) -> dict:
    """``abot-edge train`` as a function: one stage of training into ``out``
    (resumed from ``out/last`` when there). ``options``: RUN_DEFAULTS' names
    (data, initial weights, real recordings, augmentation) and TrainConfig's
    fields (learning rates, loss weights, ``trains`` / ``frozen`` parts);
    the stage's own defaults fill the rest. -> ``{"out", "step", "stage"}``."""
    _need_export()
    import torch
    from abot_export.train.trainer import TrainConfig

    bad = sorted(set(options) - set(RUN_DEFAULTS) - {f.name for f in fields(TrainConfig)} - {"stage", "steps"})
    if bad:
        raise AbotEdgeError(f"train: unknown options {bad}")
    o = {**RUN_DEFAULTS, **options}
    tc_fields = {k: v for k, v in options.items() if k in {f.name for f in fields(TrainConfig)}}
    threads = torch.get_num_threads()
    if o["threads"]:
        torch.set_num_threads(o["threads"])
    try:
        return _train(out, steps, stage, progress, o, tc_fields)
    finally:
        torch.set_num_threads(threads)  # a caller's (e.g. a recipe's next step's) threads as they were


def _train(out, steps: int, stage: str, progress: bool, o: dict, tc_fields: dict) -> dict:
    import torch
    from abot_export.train.data import make_clips
    from abot_export.train.trainer import TrainConfig, fit

    if o["init"] and o["init_pi3"]:
        raise AbotEdgeError("pass at most one of --init CKPT and --init-pi3 FILE")
    data = o["data"]
    if not (data == "sim" or data.startswith("sim:")):
        raise AbotEdgeError(
            f"--data {data!r}: the simulated clips are sim[:SEED_BASE]; real recordings go in --real DIR"
        )
    seed_base = int(data.split(":", 1)[1]) if ":" in data else 0
    out = Path(out)
    resume = (out / "last" / "state.json").is_file()
    if o["reinit"] and not o["init"]:
        raise AbotEdgeError("--reinit needs --init CKPT (it re-initialises part of a trained model)")
    if o["extend"] and not o["init"]:
        raise AbotEdgeError("--extend needs --init CKPT (it grows a trained model into --config)")
    if stage == "P" and (o["init_pi3"] or o["reinit"]):
        raise AbotEdgeError("--stage P takes --init CKPT at most (no --init-pi3, --reinit)")
    try:
        tc = TrainConfig.for_stage(stage, steps=steps, **tc_fields)
    except ValueError as e:
        raise AbotEdgeError(f"train: {e}") from None
    reinit_groups = [g for g in (o["reinit"] or "").split(",") if g]
    model, info = _train_model(o, resume, reinit_groups, tc.seed)
    if resume:
        from abot_export.checkpoint import load_checkpoint

        model, _ = load_checkpoint(out / "last" / "model.safetensors")
    elif o["units"] and o["units"] != model.cfg.units:
        # e.g. a relative-unit checkpoint fine-tuned to metres: the checkpoint
        # (and so the package's manifest) says which unit its outputs are in
        info["units"] = {"from": model.cfg.units, "to": o["units"]}
        model.cfg = model.cfg.with_(units=o["units"])
    torch.manual_seed(tc.seed + int(os.environ.get("RANK", 0)))
    if int(os.environ.get("WORLD_SIZE", 1)) > 1:
        import torch.distributed as dist

        dist.init_process_group("nccl" if o["device"] == "cuda" else "gloo")
    clip_source = make_clips(
        o["mix"],
        model.cfg.img_w,
        model.cfg.img_h,
        tc.clip_len,
        seed_base=seed_base,
        interval=_interval(o["interval"]),
        fps=o["sim_fps"],
        rng_seed=tc.seed + 7919 * int(os.environ.get("RANK", 0)),
        **_sim_extras(o),
    )
    clip_source = _with_real(o, clip_source, model.cfg, tc.clip_len, tc.seed)
    out.mkdir(parents=True, exist_ok=True)
    run = {"stage": stage, "steps": steps, "options": o, "train_config": asdict(tc), "init": info}
    (out / "run.json").write_text(json.dumps(run, indent=1, default=str))
    try:
        tr = fit(
            model,
            tc,
            clip_source,
            out,
            resume=resume,
            progress=progress,
            device=o["device"],
            probe_init=_probe_beside(o["init"]),
            stop_at=o["stop_at"],
        )
    except ValueError as e:
        raise AbotEdgeError(f"train: {e}") from None
    return {"out": str(out), "step": tr.step, "stage": stage}


def train_options(args) -> dict:
    """``train``'s flags as ``train()``'s options: a ``--recipe`` table first,
    then every flag given on the command line (a flag left out is None)."""
    opts: dict = {}
    if args.recipe:
        from .recipe_file import train_table

        opts.update(train_table(args.recipe))
    given = {k: v for k, v in vars(args).items() if v is not None and k not in ("cmd", "fn", "verbose", "recipe")}
    if given.get("real") == []:
        given.pop("real")
    opts.update(given)
    for k in ("steps", "out"):
        if k not in opts:
            raise AbotEdgeError(f"train: --{k} is required (on the command line or in the recipe)")
    if opts.get("init") and not Path(opts["init"]).exists():
        raise AbotEdgeError(
            f"--init {opts['init']!r} not found (in a recipe, init may name the recipe's own checkpoints: "
            "run it with `abot-edge recipe`, or pass --init FILE)"
        )
    return opts


def cmd_train(args) -> int:
    opts = train_options(args)
    out = opts.pop("out")
    print(json.dumps(train(out, **opts)))
    return 0


def _sim_extras(o: dict) -> dict:
    """The simulated clips' field of view and stopping share from ``train``'s options."""
    kw = {"hold": o["hold"]}
    fov = o["fov"]
    if fov:
        try:
            lo, hi = (float(v) for v in str(fov).split(","))
        except ValueError:
            raise AbotEdgeError(f"--fov {fov!r}: expected LO,HI in degrees, e.g. 45,100") from None
        if not 10 <= lo <= hi < 170:
            raise AbotEdgeError(f"--fov {fov!r}: need 10 <= LO <= HI < 170 degrees")
        kw["fov"] = (lo, hi)
    return kw


def _with_real(o: dict, sim, cfg, clip_len: int, seed: int):
    """``sim`` alone, or mixed with ``real`` recordings and augmented (``augment``)."""
    if not o["real"] and o["augment"] <= 0 and o["roll"] <= 0:
        return sim
    from abot_export.train.real import Augment, Mixed, RealClips, RollAugment

    aug = Augment(o["augment"]) if o["augment"] > 0 else None
    rank = int(os.environ.get("RANK", 0))
    real = None
    if o["real"]:
        try:
            real = RealClips(
                list(o["real"]),
                cfg.img_w,
                cfg.img_h,
                clip_len,
                interval=_interval(o["real_interval"] or o["interval"]),
                own_interval=o["real_interval"] is not None,
                base_fps=o["sim_fps"],
                rng_seed=seed + 31 + rank,
                hold=o["hold"],
                augment=aug,
            )
        except ValueError as e:
            raise AbotEdgeError(f"--real: {e}") from None
    roll = RollAugment(0.5, o["roll"]) if o["roll"] > 0 else None
    return Mixed(sim, real, o["real_share"], rng_seed=seed + rank, augment=aug, roll=roll)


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


def _train_model(o: dict, resume: bool, reinit_groups, seed: int):
    """The model ``train`` starts from (``init`` unless resuming), with
    ``extend`` / ``reinit`` applied; a checkpoint that does not fit is a clear error."""
    from abot_export.config import get_config
    from abot_export.train.trainer import make_model

    try:
        return make_model(
            get_config(o["config"]), None if resume else o["init"], o["init_pi3"], seed, reinit_groups, o["extend"]
        )
    except ValueError as e:
        raise AbotEdgeError(str(e)) from None


def add_commands(sub) -> None:
    # defaults live in RUN_DEFAULTS, TrainConfig and the stage (trainer.STAGES);
    # a flag left out is None here, so that a --recipe table can set it
    t = sub.add_parser("train", help="train on the simulated camera and real recordings (needs the export extra)")
    t.add_argument(
        "--recipe",
        default=None,
        metavar="FILE[:NAME]",
        help="a recipe (TOML, e.g. recipes/default.toml) whose [train.NAME] table gives the options; flags override it",
    )
    t.add_argument("--config", default=None, help="model preset (default edge)")
    t.add_argument("--data", default=None, help="sim[:SEED_BASE]")
    t.add_argument(
        "--stage",
        default=None,
        choices=["P", "I", "II", "III"],
        help="P: motion pretraining of the early-fusion encoder (flow + pose probes); I-III: the paper's stages "
        "(default I)",
    )
    t.add_argument("--steps", type=int, default=None, help="total steps (a resumed run continues to this)")
    t.add_argument(
        "--stop-at", type=int, default=None, help="checkpoint and stop at this step, on the --steps schedule"
    )
    t.add_argument("--out", default=None, help="training folder (checkpoints in OUT/last, metrics.jsonl)")
    t.add_argument("--init", default=None, help="our checkpoint (file or training dir) to start from")
    t.add_argument("--init-pi3", default=None, help="Pi3 checkpoint (.safetensors / .pth)")
    t.add_argument("--lr", type=float, default=None, help="peak learning rate (default 3e-4; stage P 5e-4)")
    t.add_argument("--lr-refiner", type=float, default=None, help="stage II: the refiner's peak learning rate")
    t.add_argument("--warmup", type=int, default=None)
    t.add_argument("--clip-len", type=int, default=None, help="frames per clip (default 12; stage P: 4)")
    t.add_argument("--batch", type=int, default=None, help="clips per step (default 1; stage P: 8)")
    t.add_argument(
        "--sim-fps", type=float, default=None, help="simulated camera frame rate (default 15; higher: smaller steps)"
    )
    t.add_argument("--interval", default=None, help="A,B: frame strides inside a clip (default 1,3)")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--ckpt-every", type=int, default=None)
    t.add_argument("--threads", type=int, default=None)
    t.add_argument("--device", default=None, help="cpu (default) or cuda")
    t.add_argument(
        "--mix",
        default=None,
        choices=[
            "synthetic",
            "with-real",
            "drives",
            "drive-heavy",
            "drive-paired",
            "varied",
            "varied-heavy",
            "with-real-varied",
            "with-real-varied-slow",
            "with-real-varied-scan",
            "with-real-varied-scan-heavy",
        ],
        help="simulated trajectories: synthetic walks/drives/orbits (default), + recorded ones (TUM fr1/xyz, EuRoC "
        "V1_02), street drives only, synthetic with 3x the drives, or a street drive and a synthetic clip in turn "
        "(with --batch 2: one of each in every step); varied / varied-heavy: synthetic / 3x drives, the drives "
        "with speeds that change and stop; with-real-varied: with-real plus as many varied drives as constant ones; "
        "with-real-varied-slow: that and handheld captures at real handheld speeds (0.1-0.8 m/s); "
        "with-real-varied-scan: with-real-varied and cameras that scan a place (moving sideways while they look "
        "at a point, as real handheld recordings do); with-real-varied-scan-heavy: a third of the simulated clips "
        "scanning",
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
        default=None,
        metavar="DIR[@A:B[:S]]",
        help="a recorded posed sequence in a dataset layout (7-Scenes, TartanAir, EuRoC, KITTI, TUM RGB-D) to "
        "train on, frames A..B-1 (every S-th of them; repeatable; keep a validation split out)",
    )
    t.add_argument("--real-share", type=float, default=None, help="with --real: the share of clips drawn from them")
    t.add_argument(
        "--real-interval",
        default=None,
        help="A,B: strides in each recording's own frames (default: --interval scaled by the recording's rate "
        "over --sim-fps)",
    )
    t.add_argument(
        "--augment",
        type=float,
        default=None,
        help="probability of photometric sim-to-real augmentation per clip (exposure, gamma, white balance, "
        "noise, blur, JPEG, vignetting, grey)",
    )
    t.add_argument(
        "--roll",
        type=float,
        default=None,
        metavar="DEG",
        help="turn half of the clips (simulated and real) about the optical axis, a random walk of DEG per frame "
        "(images, depth and poses alike; the model hardly sees roll otherwise: docs/training_log.md)",
    )
    t.add_argument("--fov", default=None, help="LO,HI: the simulated camera's horizontal field of view in degrees")
    t.add_argument("--hold", type=float, default=None, help="probability that the camera stops inside a clip")
    t.add_argument(
        "--train",
        dest="trains",
        default=None,
        metavar="PARTS",
        help="train only these parts instead of the stage's (comma list of encoder, pose-path, refiner, "
        "length-head, conf-branch or parameter-name prefixes)",
    )
    t.add_argument(
        "--freeze", dest="frozen", default=None, metavar="PARTS", help="keep these parts fixed (as --train names them)"
    )
    t.add_argument("--adjacent-only", action="store_true", default=None, help="ablation: adjacent-pair pose loss only")
    t.add_argument("--cpu-bf16", action="store_true", default=None)
    t.add_argument("--weight-decay", type=float, default=None, help="AdamW decoupled weight decay")
    t.add_argument("--w-pose", type=float, default=None, help="weight of the pose loss against points and normals")
    t.add_argument(
        "--w-len",
        type=float,
        default=None,
        help="stages I-II: weight of a log step-length loss (each adjacent step's relative length error)",
    )
    t.add_argument(
        "--w-len-rel",
        type=float,
        default=None,
        help="stages I-II: weight of the step-length ratio's wander inside a clip (its log less the clip's mean: "
        "the scale drift Sim(3)-aligned RPE_t sees, not the clip's own scale)",
    )
    t.add_argument(
        "--w-dir",
        type=float,
        default=None,
        help="stages I-II: weight of the step-direction loss (1 - cos between each adjacent step's predicted and true "
        "translation; scale-free, so sideways handheld steps weigh as much as a street's)",
    )
    t.add_argument(
        "--conf-tau",
        type=float,
        default=None,
        help="stage III: the confidence target is 'relative point error below this' (a weak model: raise it)",
    )
    t.add_argument(
        "--conf-align",
        action="store_true",
        default=None,
        help="stage III: score that error after one median depth scale per frame (as heldout does)",
    )
    t.add_argument("--ema", type=float, default=None, help="EMA decay of the exported weights (short fine-tunes: 0.99)")
    t.add_argument(
        "--w-flow",
        type=float,
        default=None,
        help="stages I-II: keep stage P's flow/pose probes on the encoder as an auxiliary loss of this weight",
    )
    t.add_argument(
        "--reinit", default=None, help="with --init: fresh weights for these groups (comma list of pose, refiner)"
    )
    t.add_argument(
        "--extend",
        action="store_true",
        default=None,
        help="with --init: grow the checkpoint into --config (a preset that adds modules, e.g. edge-coarse -> "
        "edge-corr); its tensors carry over, the new ones start at an init that changes nothing",
    )
    t.set_defaults(fn=cmd_train)
