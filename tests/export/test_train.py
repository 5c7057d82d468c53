import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from abot_export.config import get_config
from abot_export.geometry import make_T, so3_exp
from abot_export.model import build_model
from abot_export.train import losses as L
from abot_export.train.data import MIXES, STREAMS, SimClips, collate, make_clips, sample_clip
from abot_export.train.trainer import TrainConfig, Trainer, trainable

CFG = get_config("tiny").with_(window=4)


def _rand_T(g, n, scale=0.2):
    w = torch.randn(n, 3, generator=g, dtype=torch.float64) * scale
    t = torch.randn(n, 3, generator=g, dtype=torch.float64) * scale
    return make_T(so3_exp(w), t)


def test_exact_chain_has_zero_pose_loss():
    g = torch.Generator().manual_seed(0)
    rel = _rand_T(g, 7)[None]  # [1, 7, 4, 4]
    world = [torch.eye(4, dtype=torch.float64)]
    for k in range(7):
        world.append(world[-1] @ rel[0, k])
    T_world = torch.stack(world)[None]
    res = L.pose_loss(rel, T_world, K=4)
    assert res["pose"].item() < 1e-6, res


def test_composed_pairs_match_explicit_products():
    g = torch.Generator().manual_seed(1)
    rel = _rand_T(g, 6)[None]
    T, i, j = L.compose_pairs(rel, K=4)
    assert len(i) == sum(min(3, 6 - a) for a in range(6))  # pairs with gap <= K-1
    for n in range(len(i)):
        want = torch.eye(4, dtype=torch.float64)
        for k in range(int(i[n]), int(j[n])):
            want = want @ rel[0, k]
        assert torch.allclose(T[0, n], want, atol=1e-12)


def test_known_rotation_error_gives_known_geodesic():
    world = torch.eye(4, dtype=torch.float64).repeat(1, 2, 1, 1)
    err = make_T(so3_exp(torch.tensor([[0.0, 0.0, 0.1]], dtype=torch.float64)), torch.zeros(1, 3, dtype=torch.float64))
    res = L.pose_loss(err[None], world, K=2, w_trans=0.0)
    assert abs(res["pose"].item() - 0.1) < 1e-6
    assert abs(res["pose_rot_deg"].item() - np.degrees(0.1)) < 1e-4


def _rel_and_world(seed: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` random relative steps ``[1, n, 4, 4]`` and the camera-to-world poses they chain into ``[1, n+1, 4, 4]``."""
    rel = _rand_T(torch.Generator().manual_seed(seed), n)[None]
    world = [torch.eye(4, dtype=torch.float64)]
    for k in range(n):
        world.append(world[-1] @ rel[0, k])
    return rel, torch.stack(world)[None]


def test_step_length_loss_is_the_log_ratio_of_adjacent_steps_and_ignores_direction():
    rel, T_world = _rel_and_world(3, 5)
    assert L.step_length_loss(rel, T_world, eps=0.0).item() < 1e-9
    # every step twice as long: |log 2| whatever the scene's scale
    long = rel.clone()
    long[..., :3, 3] *= 2.0
    assert abs(L.step_length_loss(long, T_world, eps=0.0).item() - np.log(2.0)) < 1e-9
    # the same lengths in another direction cost nothing (pose_loss scores direction)
    turned = rel.clone()
    turned[..., :3, 3] = -rel[..., :3, 3]
    assert L.step_length_loss(turned, T_world, eps=0.0).item() < 1e-9
    # a still frame: eps keeps the term finite
    still = T_world.clone()
    still[:, 2:] = T_world[:, 1:2]
    assert np.isfinite(L.step_length_loss(rel, still).item())
    # it pulls a short step longer: the gradient on each translation points against it
    short = rel.clone()
    short[..., :3, 3] *= 0.5
    short.requires_grad_(True)
    L.step_length_loss(short, T_world).backward()
    along = (short.grad[0, :, :3, 3] * short.detach()[0, :, :3, 3]).sum(-1)
    assert (along < 0).all(), along


def test_step_consistency_loss_forgives_one_scale_per_clip_not_a_wandering_one():
    rel, T_world = _rel_and_world(4, 6)
    long = rel.clone()
    long[..., :3, 3] *= 3.0  # the whole clip 3x: Sim(3) forgives it
    assert L.step_consistency_loss(long, T_world, eps=0.0).item() < 1e-9
    assert L.step_length_loss(long, T_world, eps=0.0).item() > 1.0
    wander = rel.clone()
    f = torch.tensor([1.0, 2.0, 1.0, 2.0, 1.0, 2.0], dtype=torch.float64)
    wander[0, :, :3, 3] *= f[:, None]  # alternating 1x / 2x: half a log 2 off the mean each step
    assert abs(L.step_consistency_loss(wander, T_world, eps=0.0).item() - 0.5 * np.log(2.0)) < 1e-9


def test_step_direction_loss_scores_the_angle_not_the_length_and_skips_still_frames():
    rel, T_world = _rel_and_world(5, 6)
    assert L.step_direction_loss(rel, T_world, eps=0.0).item() < 1e-9
    # any length, the same direction: nothing to learn here (step_length_loss scores it)
    long = rel.clone()
    long[..., :3, 3] *= 5.0
    assert L.step_direction_loss(long, T_world, eps=0.0).item() < 1e-9
    # every step backwards: 1 - cos(180 deg) = 2; sideways (a right angle): 1
    back = rel.clone()
    back[..., :3, 3] = -rel[..., :3, 3]
    assert abs(L.step_direction_loss(back, T_world, eps=0.0).item() - 2.0) < 1e-9
    side = rel.clone()
    t = rel[..., :3, 3]
    side[..., :3, 3] = torch.linalg.cross(t, torch.randn_like(t))
    assert abs(L.step_direction_loss(side, T_world, eps=0.0).item() - 1.0) < 1e-9
    # a still frame (true step 0) weighs nothing: turning its prediction around changes nothing
    still = T_world.clone()
    still = torch.cat([T_world[:, :3], T_world[:, 2:3], T_world[:, 3:-1]], dim=1)  # frame 3 = frame 2
    a = L.step_direction_loss(rel, still).item()
    flipped = rel.clone()
    flipped[0, 2, :3, 3] *= -1
    assert abs(L.step_direction_loss(flipped, still).item() - a) < 1e-9
    # it turns a sideways step towards the truth: the gradient step lowers the loss
    side.requires_grad_(True)
    L.step_direction_loss(side, T_world, eps=0.0).backward()
    moved = side.detach() - 1e-3 * side.grad
    assert L.step_direction_loss(moved, T_world, eps=0.0).item() < 1.0


def test_gap_weights_mean_one_and_grow_with_gap():
    i, j = L.pair_index(20, 12)
    w = L.gap_weights(j - i, 0.5)
    assert abs(w.mean().item() - 1) < 1e-6
    gaps = (j - i).float()
    assert torch.allclose(w / w[gaps == 1][0], gaps**0.5, atol=1e-5)
    with pytest.raises(ValueError):
        L.gap_weights(j - i, 1.5)


def test_normals_and_points_from_depth():
    depth = torch.full((1, 1, 6, 8), 2.0)
    K = torch.tensor([[[[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]]]])
    pts = L.points_from_depth(depth, K)
    assert torch.allclose(pts[..., 2], depth)
    n = L.normals(pts)
    assert torch.allclose(n[..., 2].abs(), torch.ones_like(n[..., 2]), atol=1e-5)  # a fronto-parallel plane
    valid = torch.ones_like(depth)
    assert L.point_loss(pts, pts, valid) == 0 and L.normal_loss(pts, pts, valid) < 1e-6


def test_samplers():
    rng = np.random.default_rng(0)
    fwd = sample_clip(100, 10, "forward", (2, 4), rng)
    assert len(set(np.diff(fwd))) == 1 and 2 <= np.diff(fwd)[0] <= 4 and max(fwd) < 100
    ad = sample_clip(20, 10, "adaptive", (1, 8), rng)  # bound shrinks to fit
    assert np.all(np.diff(ad) > 0) and max(ad) < 20
    ad2 = sample_clip(200, 10, "adaptive", (1, 8), rng, per_step=True)
    assert np.all(np.diff(ad2) >= 1) and np.all(np.diff(ad2) <= 8)
    fb = sample_clip(10, 40, "foldback", (1, 3), rng)  # long clip from a short sequence
    assert len(fb) == 40 and min(fb) >= 0 and max(fb) <= 9
    assert np.all(np.abs(np.diff(fb)) <= 3) and np.any(np.diff(fb) > 0) and np.any(np.diff(fb) < 0)
    with pytest.raises(ValueError, match="foldback"):
        sample_clip(10, 40, "forward", (1, 3), rng)


@pytest.fixture(scope="module")
def clips():
    data = SimClips(CFG.img_w, CFG.img_h, clip_len=5, seed_base=50, seqs_live=2, frames_per_seq=40)
    return [data.next_clip() for _ in range(2)]


def test_drive_paired_mix_alternates_its_streams_and_resumes_the_same_clips():
    kw = dict(seed_base=70, seqs_live=1, frames_per_seq=12)
    data = make_clips("drive-paired", 56, 32, 3, **kw)
    first = [data.next_clip() for _ in range(3)]
    # clip n from stream n mod 2: a drive, then a clip of the synthetic mix
    assert [s.mix for s in data.streams] == [MIXES[m] for m in STREAMS["drive-paired"]]
    assert [s.k for s in data.streams] == [1, 1] and data.streams[0].mix == (("street", "drive"),)
    st = data.state()
    want = [data.next_clip()["images"] for _ in range(3)]
    again = make_clips("drive-paired", 56, 32, 3, **kw)
    again.load_state(st)
    assert all(torch.equal(a["images"], w) for a, w in zip([again.next_clip() for _ in range(3)], want, strict=True))
    assert not torch.equal(first[0]["images"], first[1]["images"])
    with pytest.raises(ValueError, match="unknown mix"):
        make_clips("drivez", 56, 32, 3)


def test_one_step_decreases_loss_on_fixed_batch(tmp_path, clips):
    from abot_export.train.trainer import compute_losses

    torch.manual_seed(0)
    model = build_model(CFG, seed=0)
    tc = TrainConfig(stage="I", steps=10, lr=1e-3, warmup=1)
    tr = Trainer(model, tc, tmp_path)
    with torch.no_grad():
        before = compute_losses(model, clips[0], tc)["loss"].item()
    for _ in range(3):
        tr.train_step([clips[0]])
    with torch.no_grad():
        after = compute_losses(model, clips[0], tc)["loss"].item()
    assert after < before


def test_resume_reproduces_next_step_bit_exactly(tmp_path, clips):
    tc = TrainConfig(stage="II", steps=10, lr=1e-3, warmup=1)
    torch.manual_seed(0)
    a = Trainer(build_model(CFG, seed=0), tc, tmp_path / "a")
    a.train_step([clips[0]])
    a.save({"note": "x"})
    a.train_step([clips[1]])
    b = Trainer(build_model(CFG, seed=123), tc, tmp_path / "b")
    assert b.load(tmp_path / "a" / "last") == {"note": "x"}
    b.train_step([clips[1]])
    for (n, p), (_, q) in zip(a.model.named_parameters(), b.model.named_parameters(), strict=True):
        assert torch.equal(p, q), n
    for n in a.ema:
        assert torch.equal(a.ema[n], b.ema[n]), n


def test_stage_three_changes_only_the_conf_branch(tmp_path, clips):
    model = build_model(CFG, seed=0)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    tr = Trainer(model, TrainConfig(stage="III", steps=5, lr=1e-3, warmup=1), tmp_path)
    tr.train_step([clips[0]])
    changed = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert changed and all(n.startswith(("conf_decoder.", "conf_head.")) for n in changed)
    groups = trainable(build_model(CFG), TrainConfig(stage="II"))
    assert set(groups) == {"main", "refiner"}


def test_a_stage_narrowed_to_parts_trains_only_them(tmp_path, clips):
    """``trains`` / ``frozen`` (train --train / --freeze): the refiner alone,
    its step-length head alone, the stage less the pose path; a part the
    config lacks and a probe loss on a frozen encoder are clear errors."""

    def changed_by(tc):
        model = build_model(CFG.with_(refiner_scale=True), seed=0)
        before = {n: p.detach().clone() for n, p in model.named_parameters()}
        tr = Trainer(model, tc, tmp_path / str(len(list(tmp_path.iterdir()))))
        for _ in range(2):
            tr.train_step([clips[0]])
        return tr, {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}

    base = dict(stage="II", steps=5, lr=1e-3, lr_refiner=1e-3, warmup=1, w_len_rel=1.0)
    tr, changed = changed_by(TrainConfig(**base, trains="refiner"))
    assert tr.group_names == ["refiner"]
    assert any(n.startswith("refiner.phi_s.") for n in changed)
    assert changed and all(n.startswith("refiner.") for n in changed)
    _, changed = changed_by(TrainConfig(**base, trains="length-head"))
    assert changed and all(n.startswith(("refiner.phi_l.", "refiner.phi_s.")) for n in changed)
    _, changed = changed_by(TrainConfig(**base, frozen="pose-path,refiner"))
    assert any(n.startswith("encoder.") for n in changed) and any(n.startswith("point_head.") for n in changed)
    assert not any(n.startswith(("pose_head.", "camera_decoder.", "camera_token", "refiner.")) for n in changed)
    assert not any(n.startswith(("conf_decoder.", "conf_head.")) for n in changed)  # the stage's own frozen part
    with pytest.raises(ValueError, match="no parameter"):
        trainable(build_model(CFG), TrainConfig(**base, trains="length-head"))
    with pytest.raises(ValueError, match="keeps fixed"):
        trainable(build_model(CFG), TrainConfig(**{**base, "w_flow": 0.1}, trains="refiner"))
    with pytest.raises(ValueError, match="sums no"):
        TrainConfig(stage="III", w_len=0.2)
    with pytest.raises(ValueError, match="unknown training options"):
        TrainConfig.for_stage("II", refiner_only=True)


def test_two_process_ddp_equals_single_process_doubled_batch(tmp_path, clips):
    batch = tmp_path / "clips.pt"
    torch.save(clips, batch)
    script = tmp_path / "ddp.py"
    script.write_text(
        textwrap.dedent(f"""
        import os, sys, torch, torch.distributed as dist
        from abot_export.config import get_config
        from abot_export.model import build_model
        from abot_export.train.trainer import TrainConfig, Trainer
        from safetensors.torch import save_file
        cfg = get_config("tiny").with_(window=4)
        clips = torch.load({str(batch)!r}, weights_only=False)
        tc = TrainConfig(stage="II", steps=5, lr=1e-3, warmup=1)
        if os.environ.get("WORLD_SIZE", "1") != "1":
            dist.init_process_group("gloo")
            rank = dist.get_rank()
            tr = Trainer(build_model(cfg, seed=0), tc, sys.argv[1])
            tr.train_step([clips[rank]])
            if rank == 0:
                save_file({{k: v.contiguous() for k, v in tr.model.state_dict().items()}}, sys.argv[2])
            dist.destroy_process_group()
        else:
            tr = Trainer(build_model(cfg, seed=0), tc, sys.argv[1])
            tr.train_step(clips)
            save_file({{k: v.contiguous() for k, v in tr.model.state_dict().items()}}, sys.argv[2])
    """)
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc-per-node=2",
            "--master-port=29533",
            str(script),
            str(tmp_path / "d"),
            str(tmp_path / "ddp.safetensors"),
        ],
        check=True,
        env=env,
        capture_output=True,
    )
    subprocess.run(
        [sys.executable, str(script), str(tmp_path / "s"), str(tmp_path / "single.safetensors")],
        check=True,
        env=env,
        capture_output=True,
    )
    from safetensors.torch import load_file

    a, b = load_file(str(tmp_path / "ddp.safetensors")), load_file(str(tmp_path / "single.safetensors"))
    worst = max((a[k] - b[k]).abs().max().item() for k in a)
    assert worst < 1e-6, worst
    init = build_model(CFG, seed=0).state_dict()
    assert any(not torch.equal(a[k], init[k]) for k in a)  # the step did something


def test_training_checkpoint_exports_and_verifies(tmp_path, clips):
    from abot_cli import main

    tr = Trainer(build_model(CFG, seed=0), TrainConfig(stage="II", steps=5, lr=1e-3, warmup=1), tmp_path / "t")
    tr.train_step([clips[0]])
    d = tr.save()
    pkg = tmp_path / "pkg"
    argv = ["export", "--checkpoint", str(d / "ema.safetensors"), "--out", str(pkg), "--map-conf", "0.25"]
    assert main([*argv, "--step-smooth", "0.3"]) == 0
    m = json.loads((pkg / "manifest.json").read_text())
    assert m["source"]["kind"] == "checkpoint" and len(m["source"]["sha256"]) == 64
    assert m["map_conf"] == 0.25  # run's --conf default for this package
    assert m["step_smooth_s"] == 0.3  # and its --step-smooth default
    assert "refiner" in m["graphs"]  # stage II trained it
    assert main(["verify", str(pkg), "--frames", "10", "--checkpoint", str(d / "ema.safetensors")]) == 0


def test_stage_one_checkpoint_exports_without_its_untrained_refiner(tmp_path, clips):
    from abot_cli import main

    tr = Trainer(build_model(CFG, seed=0), TrainConfig(stage="I", steps=5, lr=1e-3, warmup=1), tmp_path / "t")
    tr.train_step([clips[0]])
    ckpt = str(tr.save() / "ema.safetensors")
    pkg = tmp_path / "pkg"
    assert main(["export", "--checkpoint", ckpt, "--out", str(pkg)]) == 0
    m = json.loads((pkg / "manifest.json").read_text())
    assert "refiner" not in m["graphs"] and m["source"]["refiner"] == "left out"
    assert m["config"]["use_refiner"] is False
    assert main(["verify", str(pkg), "--frames", "10", "--checkpoint", ckpt]) == 0
    kept = tmp_path / "kept"
    assert main(["export", "--checkpoint", ckpt, "--refiner", "keep", "--out", str(kept)]) == 0
    assert "refiner" in json.loads((kept / "manifest.json").read_text())["graphs"]


def test_collate_shapes(clips):
    c = clips[0]
    assert c["images"].shape == (1, 5, 3, CFG.img_h, CFG.img_w) and c["images"].max() <= 1
    assert c["depth"].shape == (1, 5, CFG.img_h, CFG.img_w) and c["T_world_cam"].dtype == torch.float64
    assert collate  # re-exported for dataset authors


def test_reinit_replaces_only_the_pose_path_and_logs_collapse(tmp_path, clips):
    from abot_export.checkpoint import save_checkpoint
    from abot_export.train.trainer import REINIT_GROUPS, compute_losses, make_model

    trained = build_model(CFG, seed=1)
    with torch.no_grad():
        for p in trained.parameters():
            p.add_(0.01)  # anything a fresh init is not
    save_checkpoint(trained, tmp_path / "ckpt.safetensors")
    model, info = make_model(CFG, str(tmp_path / "ckpt.safetensors"), None, seed=5, reinit_groups=["pose"])
    fresh, old = build_model(CFG, seed=5).state_dict(), trained.state_dict()
    prefixes = REINIT_GROUPS["pose"]
    n_pose = 0
    for k, v in model.state_dict().items():
        if k.startswith(prefixes):
            n_pose += 1
            assert torch.equal(v, fresh[k]), k
        else:
            assert torch.equal(v, old[k]), k
    assert n_pose == info["reinit"]["tensors"] > 10
    res = compute_losses(model, clips[0], TrainConfig())
    # the collapse detector: a fresh pose path reads ~0.1 here (measured); one that ignores its images ~0
    assert 0.02 < float(res["z_rel_std"]) < 10


def test_normalise_clip_mean_depth_one_and_sky_only_clip_kept_in_metres():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(2, 3, 8, 10, 3, generator=g) + torch.tensor([0.0, 0.0, 2.0])
    valid = torch.ones(2, 3, 8, 10)
    valid[1] = 0  # the second clip sees only sky
    T = _rand_T(g, 6).view(2, 3, 4, 4)
    p, Tn, scale = L.normalise_clip(pts, valid, T)
    assert abs(float((p[0, ..., 2]).mean()) - 1.0) < 1e-5
    assert float(scale[1]) == 1.0 and torch.allclose(Tn[1], T[1])


def test_metric_model_is_scored_in_the_clip_unit(clips):
    """A metric model whose outputs are a relative model's times the clip's
    scale gets the same losses; the same outputs read as relative do not."""
    from abot_export.train.trainer import compute_losses

    batch = clips[0]
    rel = build_model(CFG, seed=0).eval()
    pts_gt = L.points_from_depth(batch["depth"], batch["K"])
    _, _, scale = L.normalise_clip(pts_gt, (batch["depth"] > 0).float(), batch["T_world_cam"])
    assert float(scale) > 1.5  # a clip whose metres differ from its unit

    class Metres(torch.nn.Module):
        def __init__(self, inner, units):
            super().__init__()
            self.inner, self.cfg = inner, inner.cfg.with_(units=units)

        def forward_sequence(self, images, refine=True):
            out = dict(self.inner.forward_sequence(images, refine=refine))
            out["T_prev_cur"] = L.scale_translation(out["T_prev_cur"], scale.to(out["T_prev_cur"].dtype))
            out["points"] = out["points"] * scale.float()[:, None, None, None, None]
            return out

    tc = TrainConfig(stage="I", steps=1)
    with torch.no_grad():
        a = compute_losses(rel, batch, tc)
        b = compute_losses(Metres(rel, "metric"), batch, tc)
        c = compute_losses(Metres(rel, "relative"), batch, tc)
    for k in ("pose", "pts", "normal", "loss"):
        assert torch.allclose(a[k].float(), b[k].float(), rtol=1e-5, atol=1e-7), k
    assert c["pts"] > 2 * a["pts"]


def test_units_is_part_of_the_config_and_checked():
    assert CFG.units == "relative"
    assert CFG.with_(units="metric").to_dict()["units"] == "metric"
    assert get_config("tiny").__class__.from_dict({**CFG.to_dict(), "units": "metric"}).units == "metric"
    with pytest.raises(ValueError, match="units"):
        CFG.with_(units="feet")


def test_conf_target_with_a_per_frame_scale_ignores_the_frames_metric_scale():
    """A prediction that is the truth at twice the scale in one frame and the
    truth in the other: unaligned, only the second frame is a positive;
    aligned per frame, both are, and an invalid pixel never is."""
    g = torch.rand(1, 2, 4, 5, 3) + torch.tensor([0.0, 0.0, 2.0])
    pred = g.clone()
    pred[:, 0] *= 2.0
    valid = torch.ones(1, 2, 4, 5)
    valid[0, 1, 0, 0] = 0
    sure = torch.full((1, 2, 4, 5), 12.0)  # logits: 'confident' everywhere
    sure[0, 1, 0, 0] = -12.0
    aligned = L.conf_loss(sure, pred, g, valid, 0.1, align=True)
    plain = L.conf_loss(sure, pred, g, valid, 0.1)
    assert aligned < 1e-3 < 0.3 < plain  # half the pixels are wrongly 'sure' unaligned
    assert L.conf_loss(sure, g, g, valid, 0.1) == pytest.approx(aligned.item(), abs=1e-6)


def test_train_cli_grows_a_scale_refiner_and_trains_it_alone(tmp_path, monkeypatch, capsys):
    """`train --config edge-scale --extend --train refiner --mix with-real-varied`:
    the checkpoint grows the length head, the trainer is told to train the
    refiner alone on the mix with recorded and varied-speed trajectories; a
    loss the stage does not sum is a clear error."""
    import abot_export.train.trainer as trainer
    from abot_cli import main
    from abot_export.checkpoint import save_checkpoint
    from abot_export.train.data import MIXES

    save_checkpoint(build_model(get_config("tiny").with_(window=4), seed=0), tmp_path / "m.safetensors")
    seen = {}

    def fake_fit(model, tc, data, out, **kw):
        seen.update(model=model, tc=tc, data=data)
        return type("T", (), {"step": 0})()

    monkeypatch.setattr(trainer, "fit", fake_fit)
    base = ["train", "--init", str(tmp_path / "m.safetensors"), "--steps", "2", "--out", str(tmp_path / "r")]
    # tiny + refiner_scale is not a preset: the test registers one for --config to name
    from abot_export import config

    monkeypatch.setitem(config.PRESETS, "tiny-scale", get_config("tiny").with_(window=4, refiner_scale=True))
    args = [
        *base,
        "--config",
        "tiny-scale",
        "--extend",
        "--stage",
        "II",
        "--train",
        "refiner",
        "--mix",
        "with-real-varied",
    ]
    assert main([*args, "--lr-refiner", "1e-4"]) == 0
    assert seen["tc"].trains == ("refiner.",) and seen["model"].cfg.refiner_scale and seen["tc"].lr_refiner == 1e-4
    assert seen["data"].mix == MIXES["with-real-varied"]
    assert ("street", "drive-varied") in seen["data"].mix and ("street", "drive") in seen["data"].mix
    assert main([*base, "--stage", "III", "--w-len", "0.2"]) == 2
    assert "sums no" in capsys.readouterr().err


def test_real_clips_fit_frames_depth_and_intrinsics_as_the_sdk_does(tmp_path, sevenscenes_folder):
    """A 4:3 recording fitted to a 56x32 input (cover: scale, centre-crop):
    the image equals the SDK's fit of the same frame, and the fitted depth
    and intrinsics still lift pixels onto the same 3-D points."""
    from abot_edge.preprocess import fit_to
    from abot_export.train.real import RealClips

    root, cam = sevenscenes_folder(tmp_path / "s")
    rc = RealClips([f"{root}@0:12"], 56, 32, clip_len=4, interval=(1, 1), base_fps=30.0, rng_seed=1)
    clip = rc.next_clip()
    assert clip["images"].shape == (1, 4, 3, 32, 56) and clip["depth"].shape == (1, 4, 32, 56)
    f = rc.seqs[0].frame(0)
    sdk = fit_to(f["image"].astype(np.float32) / 255.0, 32, 56, "cover")
    np.testing.assert_allclose(rc._frame(0, 0)["image"] / 255.0, sdk, atol=1 / 255)
    # the fitted (K, depth) pair and the original one place the centre pixel's point alike
    fr = rc._frame(0, 0)
    K, d = fr["K"], fr["depth"]
    u, v = 28, 16
    X = np.linalg.inv(K) @ [u + 0.5, v + 0.5, 1.0] * d[v, u]
    p = cam.K @ (X / X[2])
    d0 = f["depth"][int(p[1]), int(p[0])]
    assert abs(X[2] - d0) < 0.05 * d0
    # poses are the recording's own
    T = rc.seqs[0].poses
    assert any(np.allclose(clip["T_world_cam"][0, 0].numpy(), T[i]) for i in range(12))


def test_mixed_stream_draws_its_share_and_resumes_exactly(tmp_path, sevenscenes_folder):
    from abot_export.train.real import Augment, Mixed, RealClips

    root, _ = sevenscenes_folder(tmp_path / "s")

    def make():
        sim = SimClips(56, 32, 3, seed_base=80, seqs_live=1, frames_per_seq=10, fov=(50, 90), hold=0.5)
        real = RealClips([str(root)], 56, 32, 3, rng_seed=2, hold=0.5, augment=Augment(1.0))
        return Mixed(sim, real, 0.5, rng_seed=3, augment=Augment(1.0))

    data = make()
    [data.next_clip() for _ in range(6)]
    assert data.counts["real"] > 0 and data.counts["sim"] > 0
    st = json.loads(json.dumps(data.state()))  # what a checkpoint's state.json holds
    want = [data.next_clip()["images"] for _ in range(4)]
    again = make()
    again.load_state(st)
    got = [again.next_clip()["images"] for _ in range(4)]
    assert all(torch.equal(a, w) for a, w in zip(got, want, strict=True))


def test_augment_changes_a_clip_consistently_and_hold_repeats_frames(rng):
    from abot_export.train.data import apply_hold
    from abot_export.train.real import Augment

    frames = [np.full((16, 24, 3), 100 + 10 * k, np.uint8) for k in range(3)]
    out = Augment(1.0)(frames, np.random.default_rng(4))
    assert all(o.shape == f.shape and o.dtype == np.uint8 for o, f in zip(out, frames, strict=True))
    assert any(not np.array_equal(o, f) for o, f in zip(out, frames, strict=True))
    assert Augment(0.0)(frames, rng) is frames
    held = apply_hold(list(range(10)), np.random.default_rng(0), 1.0)
    assert len(held) == 10 and held != list(range(10))
    assert held == sorted(held) and len(set(held)) < 10  # a stop: a frame repeats, time never runs back
    assert apply_hold(list(range(10)), rng, 0.0) == list(range(10))


def _warp_error(clip, i, j) -> float:
    """Frame i sampled at frame j's pixels lifted by j's depth and moved by the
    clip's relative pose: the mean photometric error (0-1 gray)."""
    img = clip["images"][0].mean(1).numpy()  # [S, H, W]
    d, K, T = clip["depth"][0][j].numpy(), clip["K"][0].double().numpy(), clip["T_world_cam"][0].numpy()
    H, W = d.shape
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    X = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K[j]).T * d[..., None]
    T_ij = np.linalg.inv(T[i]) @ T[j]
    p = (X @ T_ij[:3, :3].T + T_ij[:3, 3]) @ K[i].T
    z = p[..., 2]
    ok = (d > 0) & (z > 0.05)
    uu, vv = p[..., 0] / np.where(ok, z, 1) - 0.5, p[..., 1] / np.where(ok, z, 1) - 0.5
    ok &= (uu >= 0) & (uu < W - 1) & (vv >= 0) & (vv < H - 1)
    import cv2

    warped = cv2.remap(img[i].astype(np.float32), uu.astype(np.float32), vv.astype(np.float32), cv2.INTER_LINEAR)
    return float(np.abs(warped - img[j])[ok].mean())


def test_roll_augmentation_turns_images_depth_and_poses_alike():
    """A simulated clip turned about the optical axis (RollAugment): frame i
    warped into frame j by the turned depth and poses matches as well as the
    untouched clip does, and far better than the turned images with the
    untouched poses; the relative poses gain the roll drawn and the focal
    the zoom that hides the borders."""
    from abot_export.train.real import RollAugment

    clip = SimClips(224, 126, 4, seed_base=90, seqs_live=1, frames_per_seq=12, interval=(1, 1)).next_clip()
    turned = RollAugment(1.0, 5.0)(clip, np.random.default_rng(1))
    pairs = [(0, 1), (1, 2), (2, 3)]
    plain = np.mean([_warp_error(clip, i, j) for i, j in pairs])
    good = np.mean([_warp_error(turned, i, j) for i, j in pairs])
    wrong = np.mean([_warp_error({**turned, "T_world_cam": clip["T_world_cam"]}, i, j) for i, j in pairs])
    assert good < 1.2 * plain and wrong > 1.6 * good, (plain, good, wrong)  # measured 0.0175, 0.0136, 0.0367
    zoom = float(turned["K"][0, 0, 0, 0] / clip["K"][0, 0, 0, 0])
    assert 1.0 < zoom < 1.5 and torch.allclose(turned["K"][0, :, 0, 2], clip["K"][0, :, 0, 2])
    rolls = []
    for T in (clip["T_world_cam"][0], turned["T_world_cam"][0]):
        R = [(torch.linalg.inv(T[k]) @ T[k + 1])[:3, :3].numpy() for k in range(3)]
        rolls.append([np.arctan2(r[1, 0], r[0, 0]) for r in R])
    assert np.degrees(np.abs(np.subtract(rolls[1], rolls[0]))).max() > 0.5
    assert RollAugment(0.0, 3.0)(clip, np.random.default_rng(1)) is clip
    with pytest.raises(ValueError, match="roll"):
        RollAugment(0.5, 0.0)


def test_sim_field_of_view_is_drawn_per_sequence_from_its_seed():
    a = SimClips(56, 32, 3, seed_base=90, seqs_live=2, frames_per_seq=8, fov=(45, 100))
    b = SimClips(56, 32, 3, seed_base=90, seqs_live=2, frames_per_seq=8, fov=(45, 100))
    a.next_clip(), b.next_clip()
    fa = [s.cam.K[0, 0] for s, _, _ in a.live]
    assert fa == [s.cam.K[0, 0] for s, _, _ in b.live] and fa[0] != fa[1]
    hfov = [2 * np.degrees(np.arctan(28 / f)) for f in fa]
    assert all(45 <= h <= 100 for h in hfov)


def test_train_cli_mixes_real_recordings(tmp_path, monkeypatch, capsys, sevenscenes_folder):
    import abot_export.train.trainer as trainer
    from abot_cli import main
    from abot_export.checkpoint import save_checkpoint
    from abot_export.train.real import Mixed

    root, _ = sevenscenes_folder(tmp_path / "s")
    save_checkpoint(build_model(CFG, seed=0), tmp_path / "m.safetensors")
    seen = {}
    monkeypatch.setattr(
        trainer, "fit", lambda model, tc, data, out, **kw: seen.update(data=data) or type("T", (), {"step": 0})()
    )
    base = ["train", "--init", str(tmp_path / "m.safetensors"), "--steps", "2", "--out", str(tmp_path / "r")]
    assert main([*base, "--real", f"{root}@0:10", "--real-share", "0.3", "--augment", "0.5", "--fov", "50,90"]) == 0
    d = seen["data"]
    assert isinstance(d, Mixed) and d.share == 0.3 and d.sim.fov == (50.0, 90.0)
    assert len(d.real.seqs[0]) == 10
    assert main([*base, "--fov", "90,50"]) == 2
    assert main([*base, "--real", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert "--fov" in err and "not a folder" in err


def test_blend_interpolates_weights_and_refuses_other_configs(tmp_path, capsys):
    from abot_cli import main
    from abot_export.checkpoint import load_checkpoint, save_checkpoint

    a, b = build_model(CFG, seed=0), build_model(CFG, seed=1)
    save_checkpoint(a, tmp_path / "a.safetensors")
    save_checkpoint(b, tmp_path / "b.safetensors")
    out = tmp_path / "m.safetensors"
    assert (
        main(
            [
                "blend",
                str(tmp_path / "a.safetensors"),
                str(tmp_path / "b.safetensors"),
                "--alpha",
                "0.25",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    m, extra = load_checkpoint(out)
    sa, sb, sm = a.state_dict(), b.state_dict(), m.state_dict()
    k = next(k for k, v in sa.items() if v.is_floating_point() and not torch.equal(v, sb[k]))
    assert torch.allclose(sm[k], 0.75 * sa[k] + 0.25 * sb[k], atol=1e-6)
    assert extra["blend"]["alpha"] == 0.25 and len(extra["blend"]["start"]) == 64
    save_checkpoint(build_model(get_config("tiny"), seed=0), tmp_path / "c.safetensors")
    assert main(["blend", str(tmp_path / "a.safetensors"), str(tmp_path / "c.safetensors"), "--out", str(out)]) == 2
    assert "configs differ" in capsys.readouterr().err
