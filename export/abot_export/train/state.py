"""The training loop's plumbing: the learning-rate schedule, optimizer state as safetensors + JSON, and
checkpoint folders that a crash never leaves half-written."""

from __future__ import annotations

import math
from pathlib import Path

import torch


def lr_at(step: int, tc, peak: float) -> float:
    if step < tc.warmup:
        return peak * (step + 1) / tc.warmup
    p = min(1.0, (step - tc.warmup) / max(1, tc.steps - tc.warmup))
    return tc.lr_min + 0.5 * (peak - tc.lr_min) * (1 + math.cos(math.pi * p))


def optim_files(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """An optimizer's state as safetensors tensors (``"{param}.{key}"`` + the
    torch RNG) and JSON metadata (param groups, non-tensor state)."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {"torch_rng": torch.get_rng_state()}
    meta: dict = {"param_groups": [dict(g) for g in sd["param_groups"]], "state": {}}
    for pid, st in sd["state"].items():
        meta["state"][str(pid)] = {k: v for k, v in st.items() if not torch.is_tensor(v)}
        tensors.update({f"{pid}.{k}": v.detach().cpu().contiguous() for k, v in st.items() if torch.is_tensor(v)})
    return tensors, meta


def load_optim_files(opt: torch.optim.Optimizer, meta: dict, tensors: dict[str, torch.Tensor]) -> None:
    """Inverse of ``optim_files`` (also restores the torch RNG)."""
    sd = {"param_groups": meta["param_groups"], "state": {}}
    for pid, st in meta["state"].items():
        sd["state"][int(pid)] = {**st, **{k.split(".", 1)[1]: v for k, v in tensors.items() if k.startswith(f"{pid}.")}}
    opt.load_state_dict(sd)
    torch.set_rng_state(tensors["torch_rng"])


def fresh_dir(tmp: Path) -> Path:
    """An empty directory to write a checkpoint into before ``swap_in``."""
    if tmp.exists():
        for f in tmp.iterdir():
            f.unlink()
    tmp.mkdir(parents=True, exist_ok=True)
    return tmp


def swap_in(tmp: Path, d: Path) -> None:
    """Replace checkpoint dir ``d`` by ``tmp`` (the previous one kept as ``.NAME.old``):
    a crash at any point leaves a complete checkpoint."""
    if d.exists():
        old = d.with_name(f".{d.name}.old")
        if old.exists():
            for f in old.iterdir():
                f.unlink()
            old.rmdir()
        d.rename(old)
    tmp.rename(d)
