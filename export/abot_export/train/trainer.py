"""The one training loop: stages P and I-III as data (``STAGES``: which
parameters train, which losses apply), AdamW + warm-up/cosine, EMA, grad
clip, bf16 on GPU, resumable safetensors checkpoints, JSONL metrics, DDP
through torchrun."""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass
from dataclasses import fields as dataclass_fields
from pathlib import Path

import torch
from torch import nn

from ..checkpoint import load_checkpoint, load_pi3, save_checkpoint
from ..config import ModelConfig
from ..model import ABotRecon, build_model
from . import losses as L
from .state import fresh_dir, load_optim_files, lr_at, optim_files, swap_in

log = logging.getLogger(__name__)

CONF_BRANCH = ("conf_decoder.", "conf_head.")
LENGTH_HEAD = ("refiner.phi_l.", "refiner.phi_s.")
POSE_PATH = ("camera_token", "camera_decoder.", "camera_head.", "pose_head.")
# names for groups of parameters, for ``trains`` / ``frozen`` (``train --train`` / ``--freeze``)
PARTS: dict[str, tuple[str, ...]] = {
    "all": ("",),
    "encoder": ("encoder.",),
    "pose-path": POSE_PATH,
    "refiner": ("refiner.",),
    "length-head": LENGTH_HEAD,
    "conf-branch": CONF_BRANCH,
}
# a loss term -> the TrainConfig field that weighs it
WEIGHTS = {
    "pose": "w_pose",
    "pts": "w_pts",
    "normal": "w_normal",
    "smooth": "w_smooth",
    "len": "w_len",
    "len_rel": "w_len_rel",
    "dir": "w_dir",
    "flow": "w_flow",
    "conf": "w_conf",
}


@dataclass(frozen=True)
class Stage:
    """A training stage as data: which parameters train (name prefixes; ``""``
    is every parameter), which of them stay fixed, which take the second
    learning rate, and which loss terms it may sum (each times its weight in
    ``TrainConfig``; a weight of 0 leaves its term out)."""

    name: str
    trains: tuple[str, ...]
    frozen: tuple[str, ...] = ()
    own_lr: tuple[str, ...] = ()  # on ``lr_refiner``
    losses: tuple[str, ...] = ()
    refine: bool = True  # forward through the refiner
    pairs: bool = False  # encode (frame, predecessor) pairs only: the motion probes' stage
    defaults: tuple[tuple[str, object], ...] = ()  # TrainConfig fields this stage starts from


STAGES: dict[str, Stage] = {
    # motion pretraining of the early-fusion encoder (see .motion)
    "P": Stage(
        "P",
        trains=("encoder.",),
        losses=("flow",),
        refine=False,
        pairs=True,
        defaults=(("w_flow", 1.0), ("clip_len", 4), ("batch", 8), ("lr", 5e-4), ("ema", 0.998)),
    ),
    # the paper's stages: I all but the refiner and the confidence branch,
    # II adds the refiner (its own lr), III the confidence branch alone
    "I": Stage(
        "I",
        trains=("",),
        frozen=("refiner.", *CONF_BRANCH),
        losses=("pose", "pts", "normal", "len", "len_rel", "dir", "flow"),
        refine=False,
    ),
    "II": Stage(
        "II",
        trains=("",),
        frozen=CONF_BRANCH,
        own_lr=("refiner.",),
        losses=("pose", "pts", "normal", "smooth", "len", "len_rel", "dir", "flow"),
    ),
    "III": Stage("III", trains=CONF_BRANCH, losses=("conf",)),
}


def prefixes(spec) -> tuple[str, ...]:
    """``"refiner,pose_head."`` or a sequence of names -> parameter-name
    prefixes: a name of PARTS stands for its prefixes, anything else is a prefix."""
    items = [x.strip() for x in spec.split(",")] if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for x in items:
        if x:
            out.extend(PARTS.get(x, (x,)))
    return tuple(out)


@dataclass(frozen=True)
class TrainConfig:
    stage: str = "I"
    steps: int = 1000
    lr: float = 3e-4  # peak; stage II: the rest of the model (the paper's 2e-5 at fine-tune scale)
    lr_refiner: float = 2.5e-4  # stage II: the new refiner (paper: 5e-5 vs 2e-5, the same 2.5x)
    lr_min: float = 1e-6
    warmup: int = 100
    weight_decay: float = 0.05
    clip_len: int = 12
    batch: int = 1  # clips per step per process
    gamma: float = 0.5
    w_pose: float = 1.0
    w_trans: float = 1.0
    w_rot: float = 1.0
    w_smooth: float = 0.1
    w_len: float = 0.0  # > 0: add the log step-length ratio of adjacent pairs (losses.step_length_loss)
    w_len_rel: float = 0.0  # > 0: add its wander inside the clip (losses.step_consistency_loss)
    w_dir: float = 0.0  # > 0: add the adjacent steps' direction error (losses.step_direction_loss)
    w_pts: float = 0.5
    w_normal: float = 0.1
    w_conf: float = 1.0
    w_flow: float = 0.0  # > 0: stage P's motion probes on the encoder tokens (an auxiliary loss after P)
    conf_tau: float = 0.1  # stage III: a pixel is 'confident' when its relative point error is below this
    conf_align: bool = False  # stage III: that error after one median depth scale per frame
    adjacent_only: bool = False  # the ablation without composition
    trains: tuple[str, ...] | None = None  # parameter prefixes that train instead of the stage's (e.g. the refiner)
    frozen: tuple[str, ...] = ()  # prefixes that stay fixed, besides the stage's own
    ema: float = 0.999
    grad_clip: float = 1.0
    seed: int = 0
    log_every: int = 10
    ckpt_every: int = 200
    bf16: bool = True  # on CUDA; on CPU only with cpu_bf16
    cpu_bf16: bool = False

    def __post_init__(self):
        if self.stage not in STAGES:
            raise ValueError(f"unknown stage={self.stage!r}; one of {tuple(STAGES)}")
        for f in ("trains", "frozen"):
            v = getattr(self, f)
            if v is not None and not isinstance(v, tuple):
                object.__setattr__(self, f, prefixes(v))
        st = STAGES[self.stage]
        if not any(getattr(self, WEIGHTS[t]) > 0 for t in st.losses):
            raise ValueError(f"stage {self.stage}: every loss it sums {st.losses} has weight 0; nothing would train")
        off = [t for t in ("len", "len_rel", "dir", "flow") if getattr(self, WEIGHTS[t]) > 0 and t not in st.losses]
        if off:
            raise ValueError(f"stage {self.stage} sums no {off} loss; set its weight to 0 or pick another stage")

    @classmethod
    def for_stage(cls, stage: str, **fields) -> TrainConfig:
        """The stage's own defaults (e.g. stage P's clips of 4, 8 a step),
        then ``fields``; unknown names are an error."""
        if stage not in STAGES:
            raise ValueError(f"unknown stage={stage!r}; one of {tuple(STAGES)}")
        known = {f.name for f in dataclass_fields(cls)}
        bad = sorted(set(fields) - known)
        if bad:
            raise ValueError(f"unknown training options {bad}")
        return cls(stage=stage, **{**dict(STAGES[stage].defaults), **fields})

    @property
    def spec(self) -> Stage:
        return STAGES[self.stage]

    def weight(self, term: str) -> float:
        return float(getattr(self, WEIGHTS[term])) if term in self.spec.losses else 0.0


def trainable(model: ABotRecon, tc: TrainConfig) -> dict[str, list[nn.Parameter]]:
    """Parameter groups of ``tc``'s stage (``main`` and, for the stage's
    ``own_lr`` prefixes, ``refiner``): what the stage trains (or ``tc.trains``)
    less what it and ``tc.frozen`` keep fixed. Sets ``requires_grad``."""
    st = tc.spec
    trains = st.trains if tc.trains is None else tc.trains
    frozen = st.frozen + tc.frozen if tc.trains is None else tc.frozen
    groups: dict[str, list[nn.Parameter]] = {"main": [], "refiner": []}
    for name, p in model.named_parameters():
        use = name.startswith(trains) and not name.startswith(frozen)
        p.requires_grad_(use)
        if use:
            groups["refiner" if st.own_lr and name.startswith(st.own_lr) else "main"].append(p)
    groups = {k: v for k, v in groups.items() if v}
    if not groups:
        raise ValueError(
            f"stage {tc.stage}: no parameter of {model.cfg.name!r} trains (trains {trains}, frozen {frozen}); "
            f"a part this config lacks (e.g. length-head without refiner_scale)?"
        )
    if tc.weight("flow") > 0 and not any(
        n.startswith("encoder.") and p.requires_grad for n, p in model.named_parameters()
    ):
        raise ValueError("the motion probes (w_flow > 0) train the encoder, which this run keeps fixed")
    return groups


def _cat_clips(clips: list[dict]) -> dict[str, torch.Tensor]:
    return {k: torch.cat([c[k] for c in clips], dim=0) for k in clips[0]}


def compute_losses(model: ABotRecon, batch: dict, tc: TrainConfig, probe=None) -> dict[str, torch.Tensor]:
    """The loss terms of ``tc``'s stage on one batch and their weighted sum
    (``loss``); terms outside the sum are logged (detached) where cheap."""
    from .motion import probe_losses

    st = tc.spec
    cfg = model.cfg
    if st.pairs:  # encode frames 1..S-1 of each clip with their predecessors; only the probes read them
        images = batch["images"]
        tokens = model.encode(images[:, 1:].flatten(0, 1), images_prev=images[:, :-1].flatten(0, 1))
        aux = probe_losses(probe, tokens, batch, cfg.patch)
        res = {f"probe_{k}": v.detach() for k, v in aux.items() if k != "loss"}
        res["flow"] = aux["loss"]
        res["loss"] = tc.weight("flow") * aux["loss"]
        return res
    out = model.forward_sequence(batch["images"], refine=st.refine)
    pts_gt = L.points_from_depth(batch["depth"], batch["K"])
    valid = (batch["depth"] > 0).float()
    pts_gt, T_gt, scale = L.normalise_clip(pts_gt, valid, batch["T_world_cam"])
    T_rel = out["T_prev_cur"].double()
    pts = out["points"].float()
    if cfg.units == "metric":
        # the model answers in metres; the losses compare in the clip's unit,
        # so a drive's metre-long steps and a room's centimetres weigh alike
        T_rel = L.scale_translation(T_rel, 1.0 / scale.double())
        pts = pts / scale.float()[:, None, None, None, None]
    w = {t: tc.weight(t) for t in WEIGHTS}
    res = L.pose_loss(T_rel, T_gt, cfg.window, tc.gamma, tc.w_trans, tc.w_rot, tc.adjacent_only)
    res["pts"] = L.point_loss(pts, pts_gt, valid)
    res["normal"] = L.normal_loss(pts, pts_gt, valid)
    res["smooth"] = L.smooth_loss(out["dw"].float())
    # logged always; part of the graph only when part of the loss
    res["len"] = L.step_length_loss(T_rel if w["len"] > 0 else T_rel.detach(), T_gt)
    res["len_rel"] = L.step_consistency_loss(T_rel if w["len_rel"] > 0 else T_rel.detach(), T_gt)
    res["dir"] = L.step_direction_loss(T_rel if w["dir"] > 0 else T_rel.detach(), T_gt)
    # collapse detector: how much the per-frame pose descriptor moves within a
    # clip, relative to its size (a pose path that ignores the images reads ~0)
    z = out["z"].detach().float()
    res["z_rel_std"] = (z.std(dim=1).mean() / z.abs().mean().clamp_min(1e-12)).detach()
    if w["flow"] > 0:  # frame 0 of a clip is fused with itself: no motion to read
        aux = probe_losses(probe, out["patches"][:, 1:].flatten(0, 1), batch, cfg.patch)
        res.update({f"probe_{k}": v.detach() for k, v in aux.items() if k != "loss"})
        res["flow"] = aux["loss"]
    if w["conf"] > 0:
        res["conf"] = L.conf_loss(out["conf"].float(), pts.detach(), pts_gt, valid, tc.conf_tau, tc.conf_align)
    res["loss"] = sum(wt * res[t].float() for t, wt in w.items() if wt > 0)
    return res


class Trainer:
    def __init__(self, model: ABotRecon, tc: TrainConfig, out_dir: str | Path, device: str = "cpu", probe_init=None):
        """``probe_init``: stage P's ``probe.safetensors`` to start the
        auxiliary motion probes from (``tc.w_flow > 0``; fresh otherwise)."""
        self.tc, self.device = tc, torch.device(device)
        self.out = Path(out_dir)
        self.rank = int(os.environ.get("RANK", 0))
        self.world = int(os.environ.get("WORLD_SIZE", 1))
        self.model = model.to(self.device).train()
        groups = trainable(self.model, tc)
        self.probe = None
        if tc.weight("flow") > 0:
            from .motion import MotionProbe

            cfg = model.cfg
            if not cfg.stem_prev:
                raise ValueError(
                    f"the motion probes need an early-fusion config (stem_prev=True, e.g. --config edge); "
                    f"{cfg.name!r} encodes each frame alone, so the motion is not observable in its patch tokens"
                )
            self.probe = MotionProbe(cfg.enc_dim, cfg.grid_h, cfg.grid_w).to(self.device)
            if probe_init is not None and Path(probe_init).is_file():
                from safetensors.torch import load_file

                self.probe.load_state_dict(load_file(str(probe_init)))
            groups.setdefault("main", []).extend(self.probe.parameters())
        self.group_names = list(groups)
        peaks = {"main": tc.lr, "refiner": tc.lr_refiner}
        self.peaks = [peaks[g] for g in self.group_names]
        self.opt = torch.optim.AdamW(
            [{"params": groups[g], "lr": peaks[g]} for g in self.group_names],
            weight_decay=tc.weight_decay,
            betas=(0.9, 0.95),
        )
        self.ema = {n: p.detach().clone() for n, p in self.model.named_parameters()}
        self.step = 0
        self.ddp = None
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            self.ddp = DistributedDataParallel(self.model, find_unused_parameters=True)

    # ---------------------------------------------------------------- step
    def train_step(self, batches: list[dict]) -> dict[str, float]:
        """One optimiser step over ``batches`` (clips of this process); the
        loss is the mean over clips (and, through DDP, over processes)."""
        tc = self.tc
        for g, peak in zip(self.opt.param_groups, self.peaks, strict=True):
            g["lr"] = lr_at(self.step, tc, peak)
        self.opt.zero_grad(set_to_none=True)
        logs: dict[str, float] = {}
        use_bf16 = tc.bf16 and (self.device.type == "cuda" or tc.cpu_bf16)
        net = self.ddp or self.model
        if tc.spec.pairs:  # one forward over all clips' pairs
            batches = [_cat_clips(batches)]
        for b in batches:
            b = {k: v.to(self.device) for k, v in b.items()}
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=use_bf16):
                res = compute_losses(_DDPModelView(self.ddp) if self.ddp else net, b, tc, self.probe)
            (res["loss"] / len(batches)).backward()
            for k, v in res.items():
                logs[k] = logs.get(k, 0.0) + float(v.detach()) / len(batches)
        params = [p for g in self.opt.param_groups for p in g["params"]]
        logs["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(params, tc.grad_clip))
        self.opt.step()
        with torch.no_grad():
            for n, p in self.model.named_parameters():
                if p.requires_grad:
                    self.ema[n].lerp_(p.detach(), 1 - tc.ema)
        self.step += 1
        logs["lr"] = self.opt.param_groups[0]["lr"]
        logs["step"] = self.step
        return logs

    # ---------------------------------------------------------- checkpoint
    def ema_model(self) -> ABotRecon:
        m = build_model(self.model.cfg)
        sd = self.model.state_dict()
        sd.update({n: v.detach().cpu() for n, v in self.ema.items()})
        m.load_state_dict(sd)
        return m

    def save(self, data_state: dict | None = None, tag: str = "last") -> Path:
        """``DIR/tag/``: model.safetensors (raw), ema.safetensors (EMA; what
        export uses), optim.safetensors (Adam moments), state.json (step,
        RNG, data sampler, configs). Written to a temp dir, then renamed."""
        from safetensors.torch import save_file

        if self.rank != 0:
            return self.out / tag
        d = self.out / tag
        tmp = fresh_dir(self.out / f".{tag}.tmp")
        extra = {"step": self.step, "stage": self.tc.stage}
        save_checkpoint(self.model, tmp / "model.safetensors", extra=extra)
        save_checkpoint(self.ema_model(), tmp / "ema.safetensors", extra={**extra, "ema": self.tc.ema})
        opt_t, opt_meta = optim_files(self.opt)
        save_file(opt_t, str(tmp / "optim.safetensors"))
        state = {
            "step": self.step,
            "train_config": asdict(self.tc),
            "model_config": self.model.cfg.to_dict(),
            "optimizer": opt_meta,
            "data": data_state or {},
            "groups": self.group_names,
        }
        (tmp / "state.json").write_text(json.dumps(state, indent=1))
        if self.probe is not None:
            save_file(
                {k: v.detach().cpu().contiguous() for k, v in self.probe.state_dict().items()},
                str(tmp / "probe.safetensors"),
            )
        swap_in(tmp, d)
        return d

    def load(self, ckpt_dir: str | Path) -> dict:
        from safetensors.torch import load_file

        d = Path(ckpt_dir)
        state = json.loads((d / "state.json").read_text())
        model, _ = load_checkpoint(d / "model.safetensors")
        self.model.load_state_dict(model.state_dict())
        ema, _ = load_checkpoint(d / "ema.safetensors")
        self.ema = {n: p.detach().clone().to(self.device) for n, p in ema.named_parameters()}
        t = load_file(str(d / "optim.safetensors"))
        if self.probe is not None and (d / "probe.safetensors").is_file():
            self.probe.load_state_dict(load_file(str(d / "probe.safetensors")))
        load_optim_files(self.opt, state["optimizer"], t)
        self.step = state["step"]
        return state.get("data", {})


class _DDPModelView:
    """Looks like the model for compute_losses, but runs forward through the
    DDP wrapper (its hooks must see the forward to all-reduce gradients)."""

    def __init__(self, ddp):
        self._ddp = ddp
        self.cfg = ddp.module.cfg

    def forward_sequence(self, images, refine=True):
        return self._ddp(images, refine=refine)


REINIT_GROUPS = {
    # the pose path: camera token -> camera decoder -> phi_desc -> pose head -> fc_rot / fc_t
    "pose": POSE_PATH,
    "refiner": ("refiner.",),
}


def reinit(model: ABotRecon, groups: list[str], seed: int) -> list[str]:
    """Give the named parameter groups a fresh training init (the rest keeps
    its weights): e.g. a pose path that collapsed on top of a trunk that learned."""
    prefixes = tuple(p for g in groups for p in REINIT_GROUPS[g])
    fresh = build_model(model.cfg, seed=seed).state_dict()
    state = model.state_dict()
    names = [k for k in state if k.startswith(prefixes)]
    model.load_state_dict({**state, **{k: fresh[k] for k in names}})
    return names


def extend(model: ABotRecon, cfg: ModelConfig, seed: int) -> tuple[ABotRecon, list[str]]:
    """``model``'s weights in a model of ``cfg`` that adds modules to it (e.g. a
    new stem, ``edge-coarse`` -> ``edge-corr``): every tensor of ``model``
    carries over with its shape, the added ones keep ``cfg``'s training init
    (built so that they change nothing until trained). Units carry over."""
    cfg = cfg.with_(units=model.cfg.units)
    grown = build_model(cfg, seed=seed)
    old, new = model.state_dict(), grown.state_dict()
    lost = sorted(set(old) - set(new))
    bad = [k for k in old if k in new and old[k].shape != new[k].shape]
    if lost or bad:
        raise ValueError(
            f"config {cfg.name!r} does not extend {model.cfg.name!r}: "
            f"tensors it lacks {lost[:5]}, of other shapes {bad[:5]}"
        )
    grown.load_state_dict({**new, **old})
    return grown, sorted(set(new) - set(old))


def make_model(
    cfg: ModelConfig,
    init: str | None,
    init_pi3: str | None,
    seed: int,
    reinit_groups: list[str] | None = None,
    extend_to: bool = False,
) -> tuple[ABotRecon, dict]:
    """The model to train: ``cfg`` from scratch (or Pi3 weights), or the
    ``init`` checkpoint (its own config; with ``extend_to``, grown to ``cfg``)."""
    if init:
        p = Path(init)
        model, extra = load_checkpoint(p / "ema.safetensors" if p.is_dir() else p)
        if extend_to and cfg != model.cfg.with_(units=cfg.units):
            model, added = extend(model, cfg, seed)
            extra["extended"] = {"to": cfg.name, "new_tensors": added}
        if reinit_groups:
            extra["reinit"] = {"groups": reinit_groups, "tensors": len(reinit(model, reinit_groups, seed))}
        return model, {"init": str(init), **extra}
    model = build_model(cfg, seed=seed)
    info = {}
    if init_pi3:
        info["pi3"] = load_pi3(model, init_pi3).summary()
    return model, info


def fit(
    model: ABotRecon,
    tc: TrainConfig,
    data,
    out_dir: str | Path,
    resume: bool = True,
    progress: bool = True,
    device: str = "cpu",
    probe_init=None,
    stop_at: int | None = None,
) -> Trainer:
    """Train for ``tc.steps`` steps, or until ``stop_at`` on the same schedule
    (resuming from ``out_dir/last`` when there);
    ``data.next_clip()`` supplies clips. Metrics go to ``out_dir/metrics.jsonl``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tr = Trainer(model, tc, out, device=device, probe_init=probe_init)
    if resume and (out / "last" / "state.json").is_file():
        ds = tr.load(out / "last")
        if hasattr(data, "load_state") and ds:
            data.load_state(ds)
        log.info("resumed at step %d", tr.step)
    bar = None
    if progress and tr.rank == 0:
        try:
            from tqdm import tqdm

            bar = tqdm(total=tc.steps, initial=tr.step, desc=f"train stage {tc.stage}", unit="step")
        except ImportError:
            bar = None
    t0 = time.perf_counter()
    with open(out / "metrics.jsonl", "a") as mlog:
        end = tc.steps if stop_at is None else min(tc.steps, stop_at)
        while tr.step < end:
            logs = tr.train_step([data.next_clip() for _ in range(tc.batch)])
            logs["elapsed_s"] = round(time.perf_counter() - t0, 1)
            if tr.rank == 0 and (tr.step % tc.log_every == 0 or tr.step == tc.steps):
                mlog.write(json.dumps(logs) + "\n")
                mlog.flush()
            if bar is not None:
                bar.update(1)
                rot = logs.get("pose_rot_deg", logs.get("probe_rot_err_deg", float("nan")))
                bar.set_postfix(loss=f"{logs['loss']:.3f}", rot=f"{rot:.2f}", refresh=False)
            if tr.step % tc.ckpt_every == 0 or tr.step == end:
                tr.save(data.state() if hasattr(data, "state") else None)
    if bar is not None:
        bar.close()
    return tr
