import json

import pytest
import torch
from abot_export.checkpoint import load_checkpoint, load_pi3, pi3_key_shapes, save_checkpoint
from abot_export.config import PRESETS, ModelConfig, get_config
from abot_export.geometry import so3_exp, so3_log, svd_orthogonalize
from abot_export.info import model_info
from abot_export.model import ABotRecon, build_model

STEP_KEYS = ("points", "conf", "z", "rot_init", "rot", "trans", "dw", "T_prev_cur")


def _clip(cfg, S, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, S, 3, cfg.img_h, cfg.img_w, generator=g)


def _stream(model, imgs, start=0):
    state, outs = model.init_state(), []
    for i in range(start, imgs.shape[1]):
        o, state = model.step(imgs[:, i], state)
        outs.append(o)
    return outs, state


@pytest.fixture(scope="module")
def tiny():
    return build_model(get_config("tiny"), seed=0, init="unit")


def test_streaming_equals_sequence(tiny):
    cfg = tiny.cfg
    S = 3 * cfg.window
    imgs = _clip(cfg, S)
    with torch.no_grad():
        seq = tiny.forward_sequence(imgs)
    outs, _ = _stream(tiny, imgs)
    worst = {}
    for i, o in enumerate(outs):
        for k in STEP_KEYS:
            if k in ("points", "conf", "z"):
                ref = seq[k][:, i]
            elif i == 0:
                assert o[k] is None
                continue
            else:
                ref = seq[k][:, i - 1]
            worst[k] = max(worst.get(k, 0.0), (o[k] - ref).abs().max().item())
    assert set(worst) == set(STEP_KEYS)
    assert max(worst.values()) <= 1e-4, worst
    # the signals are real numbers, not values shrunk to ~0 by the init
    assert seq["dw"].abs().mean() > 1e-3 and seq["trans"].abs().mean() > 1e-2


def test_window_gather_equals_block_causal_mask(tiny):
    imgs = _clip(tiny.cfg, 15, seed=2)
    with torch.no_grad():
        a = tiny.forward_sequence(imgs, attn_impl="window")
        b = tiny.forward_sequence(imgs, attn_impl="mask")
    for k in ("points", "z", "T_prev_cur", "dw"):
        assert (a[k] - b[k]).abs().max() <= 1e-5, k
    with pytest.raises(ValueError, match="attn_impl"):
        tiny.forward_sequence(imgs[:, :2], attn_impl="dense")


def test_locality_nothing_leaks_beyond_receptive_field():
    # Frame i attends frames i-K+1..i at every temporal layer; the cached KV of
    # those frames carries what they attended, so influence reaches back
    # receptive_field frames (K-1 per temporal layer, plus the refiner's K).
    cfg = get_config("tiny").with_(window=4)
    model = build_model(cfg, seed=0, init="unit")
    rf = cfg.receptive_field
    S = rf + 6
    imgs = _clip(cfg, S, seed=3)
    i = S - 1
    full, _ = _stream(model, imgs)
    late, _ = _stream(model, imgs, start=i - rf)
    for k in ("points", "z", "T_prev_cur", "dw"):
        assert (full[i][k] - late[-1][k]).abs().max() <= 1e-5, k
    # ...and the window is real: changing a frame inside it changes frame i.
    pert = imgs.clone()
    pert[:, i - cfg.window + 1] = torch.rand_like(pert[:, 0])
    moved, _ = _stream(model, pert)
    assert (moved[-1]["T_prev_cur"] - full[i]["T_prev_cur"]).abs().max() > 1e-4


def test_state_holds_exactly_k_minus_1_frames(tiny):
    cfg = tiny.cfg
    K = cfg.window
    imgs = _clip(cfg, 2, seed=4)
    state = tiny.init_state()
    for n in range(10 * K):
        _, state = tiny.step(imgs[:, n % 2], state)
        assert state.cached_frames() == min(n + 1, K - 1)
    assert len(state.kv) == cfg.n_temporal_layers
    for k, v in state.kv:
        assert tuple(k.shape) == (1, K - 1, cfg.dec_heads, cfg.tokens_per_frame, cfg.dec_head_dim)
        assert k.shape == v.shape
    assert tuple(state.f_hist.shape) == (1, K - 1, cfg.refiner_dim)
    assert state.n_frames == 10 * K


def test_documented_output_shapes(tiny):
    cfg = tiny.cfg
    B, S, H, W = 2, 3, cfg.img_h, cfg.img_w
    with torch.no_grad():
        out = tiny.forward_sequence(torch.rand(B, S, 3, H, W))
    expect = {
        "points": (B, S, H, W, 3),
        "conf": (B, S, H, W),
        "z": (B, S, cfg.camera_dim),
        "patches": (B, S, cfg.n_patches, cfg.enc_dim),
        "rot_init": (B, S - 1, 3, 3),
        "trans_init": (B, S - 1, 3),
        "trans": (B, S - 1, 3),
        "dw": (B, S - 1, 3),
        "ds": (B, S - 1, 1),
        "rot": (B, S - 1, 3, 3),
        "T_prev_cur": (B, S - 1, 4, 4),
    }
    assert {k: tuple(v.shape) for k, v in out.items()} == expect
    eye = torch.eye(3).expand(B, S - 1, 3, 3)
    assert (out["rot"] @ out["rot"].transpose(-1, -2) - eye).abs().max() < 1e-5
    assert (out["points"][..., 2] > 0).all()  # z = exp(.)


def _reference_shapes(shared_dir):
    path = shared_dir / "reference" / "pi3_state_dict_shapes.json"
    if not path.is_file():
        pytest.skip(f"{path} not available")
    return {k: tuple(v) for k, v in json.loads(path.read_text()).items()}


def test_large_matches_paper_sizes_and_pi3_names(shared_dir):
    cfg = get_config("large")
    with torch.device("meta"):
        model = ABotRecon(cfg)
    n_all = sum(p.numel() for p in model.parameters())
    n_ref = sum(p.numel() for p in model.refiner.parameters())
    assert abs((n_all - n_ref) - 996e6) / 996e6 <= 0.03, n_all - n_ref
    assert abs(n_ref - 4.75e6) / 4.75e6 <= 0.10, n_ref
    ref = _reference_shapes(shared_dir)
    assert sum(torch.Size(s).numel() for s in ref.values()) == 958_696_738
    # our Pi3 description reproduces the real checkpoint's list exactly...
    assert pi3_key_shapes(cfg) == ref
    # ...and every Pi3 tensor has a home of the same shape in our model
    own = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    bad = {k: (s, own.get(k)) for k, s in ref.items() if own.get(k) != s}
    assert not bad, list(bad.items())[:5]
    fresh = sorted({k.split(".")[0] for k in own if k not in ref})
    assert fresh == ["camera_token", "pose_head", "refiner"]


def test_pi3_style_checkpoint_tiny_round_trip(tmp_path, tiny):
    from safetensors.torch import save_file

    shapes = pi3_key_shapes(tiny.cfg)
    g = torch.Generator().manual_seed(5)
    state = {k: torch.randn(s, generator=g) for k, s in shapes.items()}
    path = tmp_path / "pi3_tiny.safetensors"
    save_file(state, str(path))
    model = build_model(tiny.cfg, seed=1)
    report = load_pi3(model, path).summary()
    assert report["n_unexpected"] == 0 and report["n_shape_mismatch"] == 0
    assert report["n_loaded"] == len(shapes)
    assert report["fresh_modules"] == ["camera_token", "pose_head", "refiner"]
    assert torch.equal(model.state_dict()["decoder.1.attn.q_norm.weight"], state["decoder.1.attn.q_norm.weight"])
    # a key that does not fit is reported, not silently dropped
    state["point_head.proj.weight"] = torch.zeros(5, 5)
    state["something_else"] = torch.zeros(1)
    save_file(state, str(path))
    r2 = load_pi3(build_model(tiny.cfg), path).summary()
    assert r2["unexpected"] == ["something_else"]
    assert r2["shape_mismatch"][0]["key"] == "point_head.proj.weight"


def test_own_checkpoint_round_trip(tmp_path, tiny):
    path = save_checkpoint(tiny, tmp_path / "ckpt.safetensors", extra={"step": 3})
    model, extra = load_checkpoint(path)
    assert extra == {"step": 3} and model.cfg == tiny.cfg
    for k, v in tiny.state_dict().items():
        assert torch.equal(v, model.state_dict()[k]), k
    assert json.loads(path.with_suffix(".json").read_text())["name"] == "tiny"
    with pytest.raises(ValueError, match="pickle"):
        load_checkpoint(tmp_path / "ckpt.json")


def test_config_presets_and_errors():
    assert set(PRESETS) == {"tiny", "small", "base", "edge", "edge-coarse", "edge-corr", "edge-scale", "large"}
    assert ModelConfig.from_dict(PRESETS["small"].to_dict()) == PRESETS["small"]
    with pytest.raises(ValueError, match="unknown config"):
        get_config("huge")
    with pytest.raises(ValueError, match="multiples"):
        ModelConfig(img_h=100)
    with pytest.raises(ValueError, match="unknown config keys"):
        ModelConfig.from_dict({"nope": 1})
    with pytest.raises(ValueError, match="refiner_scale"):
        ModelConfig(use_refiner=False, refiner_scale=True)


def test_model_info_tiny_counts_and_flops():
    info = model_info(get_config("tiny"))
    with torch.device("meta"):
        n = sum(p.numel() for p in ABotRecon(get_config("tiny")).parameters())
    assert info["params"]["total"] == n
    f = info["flops"]
    assert f["per_frame"] == f["encoder"] + f["decoder_step"] + f["dense_head"] + f["refiner"]
    assert f["decoder_step"] > f["encoder"] > 0
    assert info["tokens_per_frame"] == 5 + 4 + 8 * 14


def test_rope_is_rotate_half_per_half_and_depends_on_relative_position():
    """The graph's RoPE (one product with a signed permutation) is the
    CroCo/Pi3 rotate-half on each half of the head, bit for bit, and the
    score of a query and a key depends only on their offset in the grid."""
    from abot_export.layers import apply_rope, rope_rotation, rope_tables

    dh, gh, gw, ns = 32, 3, 5, 2
    tables, R = rope_tables(gh, gw, ns, dh, 100.0), rope_rotation(dh)
    assert tables.shape == (2, ns + gh * gw, dh) and R.shape == (dh, dh)
    assert (R.abs().sum(0) == 1).all() and (R.abs().sum(1) == 1).all()  # a signed permutation
    x = torch.randn(2, 3, ns + gh * gw, dh, generator=torch.Generator().manual_seed(0))

    def rotate_half(t):
        a, b = t.chunk(2, dim=-1)
        return torch.cat([-b, a], dim=-1)

    cos, sin = tables
    halves = zip(x.chunk(2, -1), cos.chunk(2, -1), sin.chunk(2, -1), strict=True)
    want = [h * c + rotate_half(h) * s for h, c, s in halves]
    assert torch.equal(apply_rope(x, (tables, R)), torch.cat(want, dim=-1))
    # <rope(q) at p, rope(k) at p'> is a function of p - p': patches (0,0)-(1,2) and (1,1)-(2,3)
    q, k = torch.randn(dh, dtype=torch.float64), torch.randn(dh, dtype=torch.float64)
    t64 = (tables.double(), R.double())

    def score(pq, pk):
        i, j = ns + pq[0] * gw + pq[1], ns + pk[0] * gw + pk[1]
        rq = apply_rope(q[None].expand(ns + gh * gw, dh), t64)[i]
        rk = apply_rope(k[None].expand(ns + gh * gw, dh), t64)[j]
        return float(rq @ rk)

    assert score((0, 0), (1, 2)) == pytest.approx(score((1, 1), (2, 3)), abs=1e-6)
    assert abs(score((0, 0), (1, 2)) - score((0, 0), (2, 0))) > 1e-3


def test_so3_helpers():
    g = torch.Generator().manual_seed(0)
    w = torch.randn(50, 3, generator=g, dtype=torch.float64)
    R = so3_exp(w)
    assert (R @ R.transpose(-1, -2) - torch.eye(3, dtype=torch.float64)).abs().max() < 1e-12
    w_small = w * 1e-6
    assert (so3_log(so3_exp(w_small)) - w_small).abs().max() < 1e-12
    wn = w / w.norm(dim=-1, keepdim=True) * 1.3
    assert (so3_log(so3_exp(wn)) - wn).abs().max() < 1e-9
    assert (svd_orthogonalize(R.reshape(50, 9) * 3.0) - R).abs().max() < 1e-9


@pytest.mark.parametrize("coarse,corr", [(False, 0), (True, 0), (True, 2)], ids=["fine", "coarse", "corr"])
def test_early_fusion_stem_streaming_equals_sequence(coarse, corr):
    cfg = get_config("tiny").with_(stem_prev=True, stem_coarse=coarse, stem_corr=corr, window=4)
    model = build_model(cfg, seed=2, init="unit")
    imgs = _clip(cfg, 9, seed=6)
    with torch.no_grad():
        seq = model.forward_sequence(imgs)
    outs, _ = _stream(model, imgs)
    for i in range(1, 9):
        assert (outs[i]["T_prev_cur"] - seq["T_prev_cur"][:, i - 1]).abs().max() <= 1e-4
        assert (outs[i]["points"] - seq["points"][:, i]).abs().max() <= 1e-4
    # the stem really sees the previous frame
    moved = imgs.clone()
    moved[:, 3] = torch.rand_like(moved[:, 3])
    with torch.no_grad():
        seq2 = model.forward_sequence(moved)
    assert (seq2["points"][:, 4] - seq["points"][:, 4]).abs().max() > 1e-3


def test_preset_parameter_counts_are_what_the_presets_say():
    from abot_export.config import PARAM_COUNTS

    assert set(PARAM_COUNTS) == set(PRESETS)
    for name, cfg in PRESETS.items():
        with torch.device("meta"):
            m = ABotRecon(cfg)
        total = sum(p.numel() for p in m.parameters())
        assert (total, total - sum(p.numel() for p in m.refiner.parameters())) == PARAM_COUNTS[name], name


def test_untrained_refiner_is_the_identity():
    """Training init: dw = 0 exactly, so a stage-I package's refiner leaves the pose alone."""
    cfg = get_config("tiny")
    model = build_model(cfg, seed=3)
    imgs = _clip(cfg, 5)
    with torch.no_grad():
        a = model.forward_sequence(imgs, refine=True)
        b = model.forward_sequence(imgs, refine=False)
    assert torch.equal(a["dw"], torch.zeros_like(a["dw"]))
    assert torch.equal(a["T_prev_cur"], b["T_prev_cur"])


def test_coarse_stem_is_live_on_the_fine_grid():
    cfg = get_config("tiny").with_(stem_prev=True, stem_coarse=True, window=4)
    model = build_model(cfg, seed=2, init="unit")
    imgs = _clip(cfg, 3, seed=4)
    x, prev = imgs[:, 2], imgs[:, 1]
    with torch.no_grad():  # zeroing the coarse branch changes the tokens; the grid is the fine one
        a = model.encode(x, images_prev=prev)
        model.encoder.patch_embed.coarse.weight.zero_()
        model.encoder.patch_embed.coarse.bias.zero_()
        b = model.encode(x, images_prev=prev)
    assert a.shape == (1, cfg.n_patches, cfg.enc_dim) and (a - b).abs().max() > 1e-3
    with pytest.raises(ValueError, match="stem_coarse"):
        get_config("tiny").with_(stem_coarse=True)


def test_corr_stem_finds_a_known_shift():
    """At its random training init the correlation stem already matches: a
    pair shifted by (4, 2) px peaks at that displacement in (nearly) every
    patch, and its soft-argmax flow points the same way."""
    import torch.nn.functional as F

    cfg = get_config("tiny").with_(stem_prev=True, stem_corr=3)
    stem = build_model(cfg, seed=0).encoder.patch_embed.corr
    g = torch.Generator().manual_seed(0)
    tex = F.avg_pool2d(torch.randn(1, 3, 140, 240, generator=g), 3, 1, 1)  # matchable detail
    H, W = cfg.img_h, cfg.img_w
    prev, cur = tex[:, :, :H, :W], tex[:, :, 2 : 2 + H, 4 : 4 + W]  # cur(p) = prev(p + (4, 2))
    captured = {}
    stem.proj.register_forward_hook(lambda m, i, o: captured.update(x=i[0]))
    with torch.no_grad():
        stem(cur, prev)
    x = captured["x"][0]  # [(2r+1)^2 + 2, gh, gw]
    r, n = 3, 7
    corr, flow = x[: n * n, 1:-1, 1:-1], x[n * n :, 1:-1, 1:-1]  # interior patches (no padding in view)
    want = (1 + r) * n + (2 + r)  # dy = 1, dx = 2 at half resolution
    assert (corr.argmax(0) == want).float().mean() > 0.9
    assert (flow[0] > 0.4).all() and (flow[1] > 0.15).all() and (flow[1] < flow[0]).all()
    # no match -> no peak: an unrelated frame spreads the soft-argmax toward zero
    with torch.no_grad():
        stem(cur, torch.randn(1, 3, H, W, generator=g))
    assert captured["x"][0, n * n :].abs().mean() < 0.5 * flow.abs().mean()
    # the row-band matmul + gather is the definition: shifted products summed over channels
    with torch.no_grad():
        stem(cur, prev)
        fc, fp = stem.features(cur), F.pad(stem.features(prev), (r, r, r, r))
        h, w = fc.shape[-2:]
        direct = torch.cat(
            [
                (fc * fp[:, :, r + dy : r + dy + h, r + dx : r + dx + w]).sum(1, keepdim=True)
                for dy in range(-r, r + 1)
                for dx in range(-r, r + 1)
            ],
            1,
        )
    assert torch.allclose(captured["x"][:, : n * n], F.avg_pool2d(direct, cfg.patch // 2), atol=1e-6)
    with pytest.raises(ValueError, match="feature grid"):  # another image size: a clear error, not a gather's
        stem(cur[..., :-14], prev[..., :-14])


def test_extend_grows_a_checkpoint_without_changing_it(tmp_path):
    """edge-coarse -> edge-corr style growth: same outputs until trained; units carry over."""
    from abot_export.checkpoint import save_checkpoint
    from abot_export.train.trainer import make_model

    base = get_config("tiny").with_(stem_prev=True, stem_coarse=True, window=4, units="metric")
    model = build_model(base, seed=3)
    save_checkpoint(model, tmp_path / "m.safetensors")
    grown_cfg = base.with_(stem_corr=2, units="relative")
    grown, info = make_model(grown_cfg, str(tmp_path / "m.safetensors"), None, 0, extend_to=True)
    assert grown.cfg.stem_corr == 2 and grown.cfg.units == "metric"
    assert info["extended"]["new_tensors"] and all(".corr." in k for k in info["extended"]["new_tensors"])
    imgs = _clip(base, 4, seed=1)
    with torch.no_grad():
        a, b = model.forward_sequence(imgs), grown.forward_sequence(imgs)
    assert torch.equal(a["T_prev_cur"], b["T_prev_cur"]) and torch.equal(a["points"], b["points"])
    with pytest.raises(ValueError, match="does not extend"):  # dropping a module is not growth
        make_model(base.with_(stem_coarse=False), str(tmp_path / "m.safetensors"), None, 0, extend_to=True)


def test_scale_refiner_grows_without_change_then_streams_like_the_clip(tmp_path):
    """refiner_scale: grown from a checkpoint it changes nothing until trained;
    trained (random last layers here) it scales each step by exp(ds), |ds| <=
    SCALE_MAX, the same in the streaming and the clip forward."""
    from abot_export.checkpoint import save_checkpoint
    from abot_export.model import SCALE_MAX
    from abot_export.train.trainer import make_model

    base = get_config("tiny").with_(window=4, units="metric")
    model = build_model(base, seed=3)
    save_checkpoint(model, tmp_path / "m.safetensors")
    grown, info = make_model(base.with_(refiner_scale=True), str(tmp_path / "m.safetensors"), None, 0, extend_to=True)
    assert sorted({k.split(".")[1] for k in info["extended"]["new_tensors"]}) == ["phi_l", "phi_s"]
    imgs = _clip(base, 7, seed=2)
    with torch.no_grad():
        a, b = model.forward_sequence(imgs), grown.forward_sequence(imgs)
    assert torch.equal(a["T_prev_cur"], b["T_prev_cur"]) and torch.equal(b["ds"], torch.zeros_like(b["ds"]))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for lin in (grown.refiner.phi_s[-1], grown.refiner.phi_l[-1]):
            lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * 3.0)
        seq = grown.forward_sequence(imgs)
    ds = seq["ds"][..., 0]
    assert ds.abs().max() > 0.05 and ds.abs().max() <= SCALE_MAX
    ratio = seq["trans"].norm(dim=-1) / seq["trans_init"].norm(dim=-1)
    assert torch.allclose(ratio, torch.exp(ds), rtol=1e-5)
    outs, _ = _stream(grown, imgs)
    for i in range(1, imgs.shape[1]):
        assert torch.allclose(outs[i]["ds"][0], seq["ds"][0, i - 1], atol=1e-5), i
        assert torch.allclose(outs[i]["T_prev_cur"][0], seq["T_prev_cur"][0, i - 1], atol=1e-5), i
    with pytest.raises(ValueError, match="initial translation"):
        grown.refiner.pair_feature(seq["z"].new_zeros(1, 4 * base.camera_dim), outs[0]["hidden"], outs[0]["hidden"])
