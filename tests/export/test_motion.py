"""Stage P (motion pretraining of the early-fusion encoder): targets, probe, resume, hand-over to stage I."""

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from abot_export.checkpoint import load_checkpoint
from abot_export.config import get_config
from abot_export.geometry import make_T, so3_exp
from abot_export.model import build_model
from abot_export.train.data import SimClips
from abot_export.train.motion import MotionProbe, flow_targets, motion_losses, pose_targets
from abot_export.train.trainer import TrainConfig, _cat_clips, fit, make_model

CFG = get_config("tiny").with_(stem_prev=True, window=4)


def _two_frames(T_prev_cur: torch.Tensor, depth: torch.Tensor, f=100.0):
    H, W = depth.shape
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=torch.float64)
    T_world = torch.stack([torch.eye(4, dtype=torch.float64), T_prev_cur])[None]  # camera 0 = world
    return depth[None, None].expand(1, 2, H, W).clone(), K[None, None].expand(1, 2, 3, 3), T_world, K


def test_pure_rotation_flow_is_the_homography_whatever_the_depth():
    H, W = 28, 42
    R = so3_exp(torch.tensor([0.01, -0.02, 0.005], dtype=torch.float64))
    T = make_T(R, torch.zeros(3, dtype=torch.float64))
    g = torch.Generator().manual_seed(0)
    depth = 1 + 5 * torch.rand(H, W, generator=g, dtype=torch.float64)
    depth[:5] = 0  # sky: at infinity
    d, Ks, Tw, K = _two_frames(T, depth)
    flow, w = flow_targets(d, Ks, Tw, patch=14, sub=14)  # 1-pixel cells
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    p = torch.stack([u, v, torch.ones_like(u)], -1).double()  # [H, W, 3]
    q = p @ (K @ R @ torch.linalg.inv(K)).T
    want = (q[..., :2] / q[..., 2:] - p[..., :2]) / 14  # [H, W, 2]
    got = flow[0].view(2, 3, 14, 14, 2).permute(0, 2, 1, 3, 4).reshape(H, W, 2)
    assert torch.allclose(got.double(), want, atol=1e-5)
    assert torch.all(w == 1)


def test_translation_flow_scales_with_inverse_depth_and_sky_stays_put():
    H, W = 28, 28
    T = make_T(torch.eye(3, dtype=torch.float64), torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64))
    depth = torch.full((H, W), 2.0, dtype=torch.float64)
    depth[:, 14:] = 4.0
    depth[:14, :14] = 0.0  # sky patch
    d, Ks, Tw, _ = _two_frames(T, depth)
    flow, w = flow_targets(d, Ks, Tw, patch=14, sub=2)
    fx = flow[0, ..., 0] * 14  # pixels, [P, 4]
    assert torch.allclose(fx[0], torch.zeros(4), atol=1e-6)  # sky: no parallax
    assert torch.allclose(fx[2], torch.full((4,), 100 * 0.1 / 2.0), atol=1e-4)  # f * tx / z
    assert torch.allclose(fx[1], torch.full((4,), 100 * 0.1 / 4.0), atol=1e-4)
    assert torch.allclose(flow[0, ..., 1], torch.zeros(4, 4), atol=1e-6)
    w_gt, t_gt = pose_targets(d.float(), Tw)
    assert torch.allclose(w_gt, torch.zeros(1, 3), atol=1e-6)
    mean_depth = float(depth[depth > 0].mean())
    assert torch.allclose(t_gt[0], torch.tensor([0.1 / mean_depth, 0, 0]).float(), atol=1e-6)


def test_flow_targets_explain_the_rendered_frames():
    """Warping the previous rendered frame with the target flow matches the current frame far better than no flow."""
    data = SimClips(CFG.img_w, CFG.img_h, 3, seed_base=11)
    b = data.next_clip()
    flow, w = flow_targets(b["depth"], b["K"], b["T_world_cam"], CFG.patch, sub=CFG.patch)
    img = b["images"][0]
    H, W, gh, gw, p = CFG.img_h, CFG.img_w, CFG.grid_h, CFG.grid_w, CFG.patch
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    for s in (1, 2):
        f = flow[s - 1].view(gh, gw, p, p, 2).permute(0, 2, 1, 3, 4).reshape(H, W, 2) * p
        ok = w[s - 1].view(gh, gw, p, p).permute(0, 2, 1, 3).reshape(H, W) > 0
        x, y = u + f[..., 0], v + f[..., 1]
        ok &= (x > 1) & (x < W - 1) & (y > 1) & (y < H - 1)  # lands inside the previous frame
        assert ok.float().mean() > 0.8
        grid = torch.stack([x / W * 2 - 1, y / H * 2 - 1], -1)[None].float()
        warped = F.grid_sample(img[s - 1][None], grid, align_corners=False)[0]
        err, err0 = (warped - img[s]).abs().mean(0)[ok].mean(), (img[s - 1] - img[s]).abs().mean(0)[ok].mean()
        assert err < 0.6 * err0, (s, float(err), float(err0))  # measured: 0.47-0.51


def test_probe_learns_motion_on_a_fixed_batch():
    torch.manual_seed(0)
    model = build_model(CFG, seed=0).train()
    probe = MotionProbe(CFG.enc_dim, CFG.grid_h, CFG.grid_w)
    data = SimClips(CFG.img_w, CFG.img_h, 3, seed_base=5)
    batch = _cat_clips([data.next_clip() for _ in range(2)])
    opt = torch.optim.Adam(list(model.encoder.parameters()) + list(probe.parameters()), lr=2e-3)
    first = motion_losses(model, probe, batch)
    assert abs(float(first["flow_epe_px"]) - float(first["flow_zero_px"])) < 1e-4  # flow readout starts at zero
    for _ in range(40):
        res = motion_losses(model, probe, batch)
        opt.zero_grad()
        res["loss"].backward()
        opt.step()
    res = motion_losses(model, probe, batch)
    assert float(res["loss"]) < 0.5 * float(first["loss"])
    assert float(res["flow_epe_px"]) < 0.9 * float(res["flow_zero_px"])  # measured 0.80


def test_stage_p_trains_only_the_encoder_resumes_and_hands_over(tmp_path):
    model = build_model(CFG, seed=0)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    data = SimClips(CFG.img_w, CFG.img_h, 3, seed_base=7)
    tc = TrainConfig.for_stage("P", steps=3, batch=2, clip_len=3, warmup=1, ckpt_every=5, log_every=1)
    assert (tc.lr, tc.w_flow) == (5e-4, 1.0)  # the stage's own defaults
    assert fit(model, tc, data, tmp_path, progress=False, stop_at=2).step == 2  # checkpointed at the stop
    after = model.state_dict()
    changed = {k for k in after if not torch.equal(after[k], before[k])}
    assert changed and all(k.startswith("encoder.") for k in changed), sorted(changed)[:5]
    # resume continues the count and the same data stream
    model2 = build_model(CFG, seed=1)
    data2 = SimClips(CFG.img_w, CFG.img_h, 3, seed_base=7)
    assert fit(model2, tc, data2, tmp_path, progress=False).step == 3
    logs = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logs] == [1, 2, 3]
    assert all(np.isfinite(r["loss"]) and r["probe_flow_zero_px"] > 0 for r in logs)
    state = json.loads((tmp_path / "last" / "state.json").read_text())
    assert state["step"] == 3 and state["data"]["k"] >= 1
    # stage I starts from the EMA encoder, with every other module as initialised
    init, info = make_model(CFG, str(tmp_path / "last"), None, 0)
    ema, _ = load_checkpoint(tmp_path / "last" / "ema.safetensors")
    assert torch.equal(init.encoder.patch_embed.proj.weight, ema.encoder.patch_embed.proj.weight)
    assert torch.equal(init.camera_token, before["camera_token"])
    assert info["step"] == 3 and info["stage"] == "P"


def test_stage_p_refuses_a_config_without_early_fusion(tmp_path):
    cfg = get_config("tiny")
    with pytest.raises(ValueError, match="early-fusion"):
        fit(build_model(cfg, seed=0), TrainConfig.for_stage("P", steps=1), SimClips(cfg.img_w, cfg.img_h, 3), tmp_path)
    with pytest.raises(ValueError, match="has weight 0"):
        TrainConfig(stage="P")


def test_stage_one_keeps_the_probes_as_an_auxiliary_loss(tmp_path):
    from abot_export.train.trainer import TrainConfig, fit

    data = SimClips(CFG.img_w, CFG.img_h, 3, seed_base=9)
    p_dir = tmp_path / "p"
    tc_p = TrainConfig.for_stage("P", steps=1, batch=1, clip_len=3, warmup=1)
    fit(build_model(CFG, seed=0), tc_p, data, p_dir, progress=False)
    model, _ = make_model(CFG, str(p_dir / "last"), None, 0)
    tc = TrainConfig(stage="I", steps=2, lr=1e-3, warmup=1, clip_len=3, w_flow=0.1, log_every=1, ckpt_every=1)
    clips = SimClips(CFG.img_w, CFG.img_h, 3, seed_base=10)
    probe_file = p_dir / "last" / "probe.safetensors"
    tr = fit(model, tc, clips, tmp_path / "i", progress=False, probe_init=probe_file)
    from safetensors.torch import load_file

    start = load_file(str(probe_file))
    now = tr.probe.state_dict()
    assert any(not torch.equal(now[k], start[k]) for k in start)  # the probes train with the model
    logs = [json.loads(line) for line in (tmp_path / "i" / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["probe_flow_epe_px"]) and r["probe_flow_zero_px"] > 0 for r in logs)
    saved = load_file(str(tmp_path / "i" / "last" / "probe.safetensors"))
    assert all(torch.equal(saved[k], now[k]) for k in now)
    # resumed, the probes come back from the run's own checkpoint
    tc3 = TrainConfig(**{**tc.__dict__, "steps": 3})
    tr3 = fit(make_model(CFG, None, None, 0)[0], tc3, clips, tmp_path / "i", progress=False)
    assert tr3.step == 3 and tr3.probe is not None


def test_a_faster_simulated_camera_moves_less_per_frame():
    """--sim-fps: the small-motion curriculum; the same trajectory sampled 3x as often moves ~1/3 per frame."""
    steps = {}
    for fps in (15.0, 45.0):
        clips = SimClips(CFG.img_w, CFG.img_h, 3, seed_base=21, interval=(1, 1), fps=fps, rng_seed=0)
        b = clips.next_clip()
        steps[fps] = float(
            torch.linalg.norm(b["T_world_cam"][0, 1:, :3, 3] - b["T_world_cam"][0, :-1, :3, 3], dim=-1).mean()
        )
    assert 0.2 < steps[45.0] / steps[15.0] < 0.5, steps


def test_stage_p_cli_draws_the_mix_it_is_given(tmp_path, monkeypatch):
    """``train --stage P --mix M``: the motion pretraining's clips come from M
    (e.g. varied-speed drives for the street flow), at the given rate
    and strides."""
    import abot_export.train.trainer as trainer
    from abot_cli import main
    from abot_export.train.data import MIXES

    seen = {}

    def fake_fit(model, tc, data, out, **kw):
        seen.update(data=data, tc=tc)
        return type("T", (), {"step": 0})()

    monkeypatch.setattr(trainer, "fit", fake_fit)
    args = ["train", "--config", "edge", "--stage", "P", "--steps", "3", "--mix", "varied-heavy"]
    args += ["--sim-fps", "30", "--interval", "1,4", "--data", "sim:7", "--out", str(tmp_path / "p")]
    assert main(args) == 0
    data = seen["data"]
    assert data.mix == MIXES["varied-heavy"] and data.mix != MIXES["synthetic"]
    assert data.interval == (1, 4) and data.fps == 30.0 and data.seed_base == 7
    tc = seen["tc"]
    assert tc.steps == 3 and tc.stage == "P" and (tc.batch, tc.clip_len, tc.w_flow) == (8, 4, 1.0)
