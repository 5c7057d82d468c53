"""``recipe``: a model's whole training as one file (TOML): where it starts,
its training stages, a weight-space blend, the real validation and the
package, run as one resumable command (export extra)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from abot_edge.errors import AbotEdgeError

from .common import _need_export
from .recipe_file import load_recipe


def _start(spec: dict, dest: Path) -> Path:
    """The recipe's starting checkpoint: a file (``checkpoint``) or a file in
    this clone's git history (``git = "COMMIT:PATH"``), copied to ``dest``."""
    if "checkpoint" in spec:
        p = Path(spec["checkpoint"])
        if not p.is_file():
            raise AbotEdgeError(f"recipe [start]: checkpoint {str(p)!r} not found")
        return p
    if dest.is_file():
        return dest
    commit, _, path = spec["git"].partition(":")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        r = subprocess.run(["git", "show", f"{commit}:{path}"], stdout=f, stderr=subprocess.PIPE)
    if r.returncode != 0:
        tmp.unlink(missing_ok=True)
        raise AbotEdgeError(
            f"recipe [start]: {spec['git']!r} is not in this clone's git history ({r.stderr.decode().strip()}); "
            "clone without --depth, or give [start] checkpoint = FILE"
        )
    tmp.rename(dest)
    return dest


def _need_dirs(recipe: dict) -> None:
    """Every recording the recipe trains or validates on exists, before hours of training."""
    specs = [s for t in recipe.get("train", {}).values() for s in t.get("real", [])]
    specs += list(recipe.get("validate", {}).values())
    missing = sorted({s.split("@")[0] for s in specs if not Path(s.split("@")[0]).exists()})
    if missing:
        raise AbotEdgeError(f"recipe: recordings not found: {missing} (--set data=DIR names the real excerpts)")


def run_recipe(
    path: str | Path, out: str | Path, overrides: dict | None = None, threads: int | None = None, log=print
) -> dict:
    """Every step of the recipe at ``path`` into ``out`` (resumed where it
    stopped): start -> each [train.NAME] in order -> [blend] -> a candidate
    package -> [validate] -> the package with its metric check in
    ``out/package``. -> a summary (also ``out/recipe.json``)."""
    _need_export()
    from abot_eval.realval import markdown, validate
    from abot_export.checkpoint import blend_checkpoints

    from .model import export_model
    from .train import train

    out = Path(out)
    recipe = load_recipe(path, overrides, out)
    _need_dirs(recipe)
    ckpts: dict[str, Path] = {}
    if "start" in recipe:
        ckpts["start"] = _start(recipe["start"], out / "start" / "ema.safetensors")
        log(f"abot-edge recipe: start {ckpts['start']}")
    for name, table in recipe.get("train", {}).items():
        opts = dict(table)
        if opts.get("init") in ckpts:
            opts["init"] = str(ckpts[opts["init"]])
        if threads:
            opts.setdefault("threads", threads)
        if "steps" not in opts:
            raise AbotEdgeError(f"recipe [train.{name}]: steps is required")
        log(f"abot-edge recipe: train {name} (stage {opts.get('stage', 'I')}, {opts['steps']} steps)")
        train(out / name, **opts)
        ckpts[name] = out / name / "last" / "ema.safetensors"
    if "blend" in recipe:
        b = recipe["blend"]
        dest = out / "blend" / "ema.safetensors"
        if not dest.is_file():
            try:
                blend_checkpoints(ckpts[b["start"]], ckpts[b["tuned"]], float(b["alpha"]), dest)
            except KeyError as e:
                raise AbotEdgeError(
                    f"recipe [blend]: {e} is none of the recipe's checkpoints {sorted(ckpts)}"
                ) from None
        ckpts["blend"] = dest
        log(f"abot-edge recipe: blend {b['alpha']} -> {dest}")
    pkg = dict(recipe.get("package", {}))
    which = pkg.pop("checkpoint", None) or (list(ckpts)[-1] if ckpts else None)
    if which not in ckpts:
        raise AbotEdgeError(f"recipe [package]: checkpoint {which!r} is none of the recipe's {sorted(ckpts)}")
    ckpt = str(ckpts[which])
    summary = {"recipe": str(path), "checkpoints": {k: str(v) for k, v in ckpts.items()}, "checkpoint": ckpt}
    check = None
    if recipe.get("validate"):
        check = out / "validation_real.json"
        if not check.is_file():
            log("abot-edge recipe: validate a candidate package on the real recordings")
            cand = export_model(out / "candidate", checkpoint=ckpt, **pkg)
            res = validate(out / "candidate", list(recipe["validate"].items()))
            res["markdown"] = markdown(res)
            tmp = check.with_suffix(".tmp")
            tmp.write_text(json.dumps(res, indent=1, default=float))
            tmp.rename(check)
            summary["candidate_sha256"] = cand.get("source", {}).get("sha256")
        summary["validation"] = str(check)
    # the package is exported again only when what it is made of changed
    from abot_export.checkpoint import file_sha256

    inputs = {"checkpoint_sha256": file_sha256(ckpt), "validation_sha256": file_sha256(check) if check else None, **pkg}
    prev = json.loads((out / "recipe.json").read_text()) if (out / "recipe.json").is_file() else {}
    man_path = out / "package" / "manifest.json"
    if prev.get("package_inputs") == inputs and man_path.is_file():
        manifest = json.loads(man_path.read_text())
    else:
        manifest = export_model(out / "package", checkpoint=ckpt, metric_check=str(check) if check else None, **pkg)
    summary["package"] = str(out / "package")
    summary["package_inputs"] = inputs
    summary["metric_check"] = manifest.get("metric_check")
    (out / "recipe.json").write_text(json.dumps(summary, indent=1, default=str))
    log(f"abot-edge recipe: the package is {out / 'package'} (checkpoint {ckpt})")
    return summary


def _overrides(items: list[str]) -> dict:
    o = {}
    for it in items:
        k, eq, v = it.partition("=")
        if not eq or not k:
            raise AbotEdgeError(f"--set {it!r}: expected NAME=VALUE, e.g. data=/data/real")
        o[k] = v
    return o


def cmd_recipe(args) -> int:
    res = run_recipe(
        args.recipe,
        args.out,
        _overrides(args.set),
        threads=args.threads,
        log=lambda m: print(m, file=sys.stderr),
    )
    print(json.dumps(res, default=str))
    return 0


def add_commands(sub) -> None:
    r = sub.add_parser(
        "recipe",
        help="a model's whole training from a recipe file: start, stages, blend, validation, package (export extra)",
    )
    r.add_argument("recipe", help="the recipe (TOML), e.g. recipes/default.toml")
    r.add_argument("--out", required=True, help="folder for every step's output (run again to resume)")
    r.add_argument(
        "--set", action="append", default=[], metavar="NAME=VALUE", help="a recipe variable, e.g. data=/data/real"
    )
    r.add_argument("--threads", type=int, default=None, help="torch threads per training step")
    r.set_defaults(fn=cmd_recipe)
