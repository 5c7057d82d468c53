"""Recipes: a model's whole training as a TOML file, run as one resumable command."""

import json
from pathlib import Path

import pytest
from abot_cli import main
from abot_cli.recipe import run_recipe
from abot_cli.recipe_file import load_recipe, train_table
from abot_cli.train import RUN_DEFAULTS
from abot_edge.errors import AbotEdgeError
from abot_export.checkpoint import save_checkpoint
from abot_export.config import get_config
from abot_export.model import build_model
from abot_export.train.trainer import TrainConfig

ROOT = Path(__file__).resolve().parents[2]


def test_the_default_recipe_names_only_options_that_exist():
    """Every key of the shipped recipe's tables is an option of `train`, `blend`
    or `export`, and its training table makes a valid TrainConfig."""
    r = load_recipe(ROOT / "recipes" / "default.toml", {"data": "/data"})
    tc_fields = {k for k in TrainConfig.__dataclass_fields__}
    for name, table in r["train"].items():
        assert set(table) <= set(RUN_DEFAULTS) | tc_fields | {"stage", "steps"}, name
        tc = TrainConfig.for_stage(table["stage"], **{k: v for k, v in table.items() if k in tc_fields - {"stage"}})
        assert tc.steps == table["steps"]
    assert all(t["real"][0] == "/data/sevenscenes@0:800" for t in r["train"].values())  # {data} filled
    assert r["package"]["checkpoint"] in {*r["train"], "blend"} and set(r["package"]) <= {
        "checkpoint",
        "step_smooth",
        "map_conf",
    }
    # the parts a run trains or freezes are names the trainer knows
    from abot_export.train.trainer import PARTS

    assert all(set(t.get("trains", [])) | set(t.get("frozen", [])) <= set(PARTS) for t in r["train"].values())
    assert train_table(str(ROOT / "recipes" / "default.toml") + ":real")["stage"] == "II"


def test_recipe_errors_say_what_to_do(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[trian.x]\nsteps = 1\n")
    with pytest.raises(AbotEdgeError, match="unknown tables"):
        load_recipe(bad)
    bad.write_text('[train.x]\nreal = ["{nowhere}/a"]\n')
    with pytest.raises(AbotEdgeError, match="--set nowhere="):
        load_recipe(bad)
    bad.write_text('[train.x]\nsteps = 1\nreal = ["{data}/a"]\n')
    with pytest.raises(AbotEdgeError, match="recordings not found"):
        run_recipe(bad, tmp_path / "o", {"data": str(tmp_path / "missing")})


@pytest.mark.slow  # ~60 s: two exports, a validation and a training run of the tiny model
def test_a_recipe_trains_blends_validates_and_packages_then_resumes(tmp_path, sevenscenes_folder):
    """start -> stage II -> blend -> validate on a real-layout folder -> the
    package with its metric check; run again, nothing trains twice."""
    cfg = get_config("tiny").with_(window=4, units="metric")
    start = tmp_path / "start.safetensors"
    save_checkpoint(build_model(cfg, seed=0), start, extra={"stage": "II"})
    real, _ = sevenscenes_folder(tmp_path / "seven", n=12)
    recipe = tmp_path / "r.toml"
    recipe.write_text(
        f"""
[vars]
data = "{tmp_path}"
[start]
checkpoint = "{start}"
[train.ft]
init = "start"
stage = "II"
steps = 2
warmup = 1
clip_len = 4
lr = 1e-4
real = ["{{data}}/seven@0:8"]
real_share = 0.5
[blend]
start = "start"
tuned = "ft"
alpha = 0.5
[validate]
seven_val = "{{data}}/seven@4:12"
[package]
checkpoint = "blend"
map_conf = 0.2
"""
    )
    out = tmp_path / "out"
    import torch

    threads = torch.get_num_threads()
    assert main(["recipe", str(recipe), "--out", str(out), "--threads", "1"]) == 0
    assert torch.get_num_threads() == threads  # the run's threads do not outlive it
    summary = json.loads((out / "recipe.json").read_text())
    assert json.loads((out / "ft" / "last" / "state.json").read_text())["step"] == 2
    man = json.loads((out / "package" / "manifest.json").read_text())
    assert man["metric_check"] is not None and man["metric_check"] == summary["metric_check"]
    assert man["map_conf"] == 0.2
    val = json.loads((out / "validation_real.json").read_text())
    assert [r["name"] for r in val["recordings"]] == ["seven_val"]
    # resumed: the finished steps are not redone
    done = [out / "ft" / "last" / "ema.safetensors", out / "validation_real.json", out / "package" / "manifest.json"]
    mtimes = {p: p.stat().st_mtime_ns for p in done}
    run_recipe(recipe, out, threads=1, log=lambda m: None)
    assert all(p.stat().st_mtime_ns == t for p, t in mtimes.items())
