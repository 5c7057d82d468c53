import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from abot_edge import PackageError, load_package
from abot_export.verify import verify_package

ROOT = Path(__file__).resolve().parents[2]


def test_verify_tiny_fp32_over_3k_frames(tiny_package):
    report = verify_package(tiny_package, frames=36)
    assert report["ok"], report
    err = report["max_abs_error"]
    assert err["pose"] <= 1e-4 and err["dw"] <= 1e-4 and err["trajectory"] <= 1e-3
    assert report["frames"] == 36 > report["window"]


def test_manifest_contents(tiny_package):
    m = json.loads((tiny_package / "manifest.json").read_text())
    assert m["schema_version"] == 2 and m["precision"] == "fp32" and m["window"] == 12
    assert set(m["graphs"]) == {"encoder", "decoder_step", "dense_head", "refiner"}
    kv = m["graphs"]["decoder_step"]["inputs"]["kv_cache"]["shape"]
    assert kv == [12, 2, 2, 2, 121, 32]  # slot-major: [K, Lg, 2, heads, T, dh]
    assert all(len(h) == 64 for h in m["files"].values())
    assert m["source"] == {"kind": "random-init", "seed": 7, "init": "unit"}
    assert m["flops_per_frame"]["total"] == sum(g["flops"] for g in m["graphs"].values())


@pytest.fixture
def pkg_copy(tiny_package, tmp_path):
    dst = tmp_path / "pkg"
    shutil.copytree(tiny_package, dst)
    return dst


def _edit_manifest(pkg, fn):
    p = pkg / "manifest.json"
    m = json.loads(p.read_text())
    fn(m)
    p.write_text(json.dumps(m))


def test_corrupted_graph_is_rejected(pkg_copy):
    f = pkg_copy / "decoder_step.onnx"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(
        PackageError, match=r"checksum mismatch for 'decoder_step.onnx': expected sha256 [0-9a-f]{64}, found"
    ):
        load_package(pkg_copy)


def test_missing_file_is_rejected(pkg_copy):
    (pkg_copy / "refiner.onnx").unlink()
    with pytest.raises(PackageError, match="'refiner.onnx' listed in manifest.json is missing"):
        load_package(pkg_copy)


def test_an_older_package_is_refused_with_how_to_re_export(pkg_copy):
    _edit_manifest(pkg_copy, lambda m: m.update(schema_version=1))
    with pytest.raises(PackageError, match="re-export it: abot-edge export --checkpoint"):
        load_package(pkg_copy)


def test_every_refiner_graph_has_the_same_inputs_and_outputs(tiny_package):
    """A refiner without the length head still takes trans and gives ds = 0."""
    from abot_edge import StreamingReconstructor

    pkg = load_package(tiny_package)
    assert not pkg.config["refiner_scale"]
    assert set(pkg.graphs["refiner"].inputs) >= {"trans"} and pkg.graphs["refiner"].outputs["ds"] == [1, 1]
    with StreamingReconstructor(tiny_package, pose_only=True) as rec:
        rs = [rec.step(np.full((40, 60, 3), 80 + 20 * i, np.uint8)) for i in range(3)]
        assert all(r.ds is None for r in rs) and float(rec._ds[0, 0]) == 0.0


def test_unknown_schema_version_is_rejected(pkg_copy):
    _edit_manifest(pkg_copy, lambda m: m.update(schema_version=99))
    with pytest.raises(PackageError, match="unknown schema_version=99"):
        load_package(pkg_copy)


def test_path_outside_package_is_rejected(pkg_copy, tmp_path):
    (tmp_path / "evil.onnx").write_bytes(b"x")

    def point_out(m):
        m["graphs"]["encoder"]["file"] = "../evil.onnx"
        m["files"]["../evil.onnx"] = "0" * 64

    _edit_manifest(pkg_copy, point_out)
    with pytest.raises(PackageError, match="points outside the package"):
        load_package(pkg_copy)

    def absolute(m):
        m["graphs"]["encoder"]["file"] = "encoder.onnx"
        del m["files"]["../evil.onnx"]
        m["files"]["/etc/passwd"] = "0" * 64

    _edit_manifest(pkg_copy, absolute)
    with pytest.raises(PackageError, match="not a relative path"):
        load_package(pkg_copy)


def test_resolution_mismatch_is_rejected(pkg_copy):
    with pytest.raises(PackageError, match="package resolution is 112x196, but 280x504 was requested"):
        load_package(pkg_copy, resolution=(280, 504))
    _edit_manifest(pkg_copy, lambda m: m.update(resolution=[280, 504]))
    with pytest.raises(PackageError, match="does not match config"):
        load_package(pkg_copy)


def test_missing_manifest_says_how_to_export(tmp_path):
    with pytest.raises(PackageError, match="manifest.json missing; export one with"):
        load_package(tmp_path)


def test_fp16_package_verifies_within_stated_tolerance(tmp_path):
    from abot_export.config import get_config
    from abot_export.model import build_model
    from abot_export.onnx_export import TOLERANCE, export_package

    model = build_model(get_config("tiny"), seed=7, init="unit")
    export_package(model, tmp_path / "fp16", "fp16", source={"kind": "random-init", "seed": 7, "init": "unit"})
    report = verify_package(tmp_path / "fp16", frames=24)
    assert report["ok"], report
    assert report["tolerance"] == TOLERANCE["fp16"]
    # fp16 is genuinely lower precision than fp32 (the conversion happened)
    assert report["max_abs_error"]["pose"] > 1e-5
    assert np.isfinite(list(report["max_abs_error"].values())).all()


def test_verify_scales_translation_and_point_errors_with_their_magnitude():
    """verify's rule for translations and points: absolute under a unit,
    relative to the vector's length above it; a component error is judged
    against the whole point, not the component (a far point's x carries the
    error of its depth)."""
    from abot_export.verify import rel_err

    t = np.array([0.01, -0.02, 0.05])
    assert rel_err(t + 3e-3, t) == pytest.approx(3e-3 / (np.linalg.norm(t) + 1))  # ~absolute
    far = np.array([[0.5, 0.2, 118.0]])
    noisy = far + np.array([[0.06, 0.06, 0.3]])  # fp16's ulp at 118 is 0.06
    assert rel_err(noisy, far) == pytest.approx(0.3 / (np.linalg.norm(far) + 1)) and rel_err(noisy, far) < 3e-3
    assert (np.abs(noisy - far) / (np.abs(far) + 1)).max() > 3e-2  # per component it would read 0.04
    assert rel_err(far * 1.02, far) > 1e-2  # a 2% error at any range still fails fp16's 1e-2


def test_int8_package_is_quantized_and_verifies_within_stated_tolerance(tmp_path, tiny_package):
    """``export --precision int8``: the MatMul weights of the chosen graphs
    stored as int8 (those graphs shrink, DynamicQuantizeLinear /
    MatMulInteger in them; by default the encoder and the dense head, the
    decoder step stays fp32), and the trained default checkpoint's int8
    package follows the PyTorch reference within the int8 tolerance (random
    weights quantize far worse: tiny with unit init is off by 0.13 in pose, so
    only the structure is checked there)."""
    import onnx
    from abot_export.checkpoint import file_sha256, load_checkpoint
    from abot_export.config import get_config
    from abot_export.model import build_model
    from abot_export.onnx_export import INT8_GRAPHS, TOLERANCE, export_package

    model = build_model(get_config("tiny"), seed=7, init="unit")
    src = {"kind": "random-init", "seed": 7, "init": "unit"}
    ops = lambda d, g: {n.op_type for n in onnx.load(str(d / f"{g}.onnx")).graph.node}  # noqa: E731
    size = lambda d, g: (d / f"{g}.onnx").stat().st_size  # noqa: E731
    m = export_package(model, tmp_path / "tiny8", "int8", source=src)
    assert m["int8_graphs"] == list(INT8_GRAPHS) == ["encoder", "dense_head"]
    for g in INT8_GRAPHS:
        assert {"DynamicQuantizeLinear", "MatMulInteger"} <= ops(tmp_path / "tiny8", g), g
        assert size(tmp_path / "tiny8", g) < 0.7 * size(tiny_package, g), g
    assert "MatMulInteger" not in ops(tmp_path / "tiny8", "decoder_step")
    assert size(tmp_path / "tiny8", "decoder_step") == size(tiny_package, "decoder_step")
    m = export_package(model, tmp_path / "tiny8d", "int8", source=src, int8_graphs=("decoder_step",))
    assert m["int8_graphs"] == ["decoder_step"] and "MatMulInteger" in ops(tmp_path / "tiny8d", "decoder_step")
    assert size(tmp_path / "tiny8d", "decoder_step") < 0.6 * size(tiny_package, "decoder_step")  # tiny: 0.53
    assert "MatMulInteger" not in ops(tmp_path / "tiny8d", "encoder")
    with pytest.raises(ValueError, match="pose_head"):
        export_package(model, tmp_path / "bad", "int8", source=src, int8_graphs=("encoder", "pose_head"))
    ckpt = ROOT / "models" / "default.safetensors"
    if not ckpt.is_file():
        pytest.skip("no default checkpoint")
    trained, _ = load_checkpoint(ckpt)
    src = {"kind": "checkpoint", "file": ckpt.name, "sha256": file_sha256(ckpt)}
    export_package(trained, tmp_path / "default8", "int8", source=src)
    report = verify_package(tmp_path / "default8", frames=36, checkpoint=str(ckpt))
    assert report["ok"], report
    assert report["tolerance"] == TOLERANCE["int8"] and report["precision"] == "int8"
    assert report["max_abs_error"]["pose"] > 1e-5  # quantized: not fp32's result (fp32: ~1e-7)


@pytest.mark.parametrize(
    "corr", [pytest.param(0, marks=pytest.mark.slow), 2], ids=["coarse", "coarse+corr"]
)  # the coarse stem alone: its pool and conv are in coarse+corr too
def test_coarse_stem_package_verifies(tmp_path, corr):
    """The coarse fused stem (pool + pad + strided conv) and the correlation
    stem (shifted slices, softmax) export and stream like PyTorch."""
    from abot_export.config import get_config
    from abot_export.model import build_model
    from abot_export.onnx_export import export_package

    cfg = get_config("tiny").with_(stem_prev=True, stem_coarse=True, stem_corr=corr, window=4)
    model = build_model(cfg, seed=5, init="unit")
    export_package(model, tmp_path / "coarse", "fp32", source={"kind": "random-init", "seed": 5, "init": "unit"})
    report = verify_package(tmp_path / "coarse", frames=10)
    assert report["ok"], report


def test_scale_refiner_package_verifies_and_scales_the_step(tmp_path):
    """A refiner that corrects the step's length: the graph takes the initial
    translation and gives ds; the SDK scales the step by exp(ds) like PyTorch."""
    import torch
    from abot_edge import StreamingReconstructor
    from abot_edge.package import load_package
    from abot_export.checkpoint import file_sha256, save_checkpoint
    from abot_export.config import get_config
    from abot_export.model import build_model
    from abot_export.onnx_export import export_package

    cfg = get_config("tiny").with_(window=4, refiner_scale=True)
    model = build_model(cfg, seed=5, init="unit")
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for lin in (model.refiner.phi_s[-1], model.refiner.phi_l[-1]):
            lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * 3.0)
    ckpt = tmp_path / "scale.safetensors"
    save_checkpoint(model, ckpt)
    export_package(model, tmp_path / "scale", "fp32", source={"kind": "checkpoint", "sha256": file_sha256(ckpt)})
    pkg = load_package(tmp_path / "scale")
    assert "trans" in pkg.graphs["refiner"].inputs and pkg.graphs["refiner"].outputs["ds"] == [1, 1]
    report = verify_package(tmp_path / "scale", frames=10, checkpoint=str(ckpt))
    assert report["ok"], report["max_abs_error"]
    rec = StreamingReconstructor(tmp_path / "scale", pose_only=True)
    rng = np.random.default_rng(0)
    res = [rec.step(rng.integers(0, 255, (cfg.img_h, cfg.img_w, 3), np.uint8)) for _ in range(5)]
    assert res[0].ds is None and all(r.ds is not None for r in res[1:])
    assert max(abs(r.ds) for r in res[1:]) > 0.05


@pytest.mark.slow
def test_export_large_random_init(tmp_path):
    """~1B parameters on this 2-core machine (minutes, ~10 GB RAM)."""
    from abot_export.config import get_config
    from abot_export.model import build_model
    from abot_export.onnx_export import export_package

    model = build_model(get_config("large"), seed=0, init="unit")
    m = export_package(model, tmp_path / "large", "fp32", source={"kind": "random-init", "seed": 0, "init": "unit"})
    assert any(g["external_data"] for g in m["graphs"].values())
    pkg = load_package(tmp_path / "large")
    assert pkg.height == 280 and pkg.width == 504


def test_shipped_default_model_verifies_against_its_checkpoint():
    """The shipped package names its checkpoint by sha256 (manifest ``source``);
    that checkpoint ships beside it (``models/default.safetensors``), its
    config is the manifest's, and the graphs match it."""
    from pathlib import Path

    from abot_edge.package import sha256_file
    from abot_export.checkpoint import load_checkpoint

    root = Path(__file__).resolve().parents[2]
    pkg = root / "models" / "default"
    ckpt = root / "models" / "default.safetensors"
    if not (pkg / "manifest.json").is_file():
        pytest.skip("no default model shipped")
    m = json.loads((pkg / "manifest.json").read_text())
    assert ckpt.is_file(), "the default package's checkpoint must ship beside it (models/default.safetensors)"
    assert sha256_file(ckpt) == m["source"]["sha256"]
    model, _ = load_checkpoint(ckpt)
    assert model.cfg.to_dict() == m["config"]
    report = verify_package(pkg, frames=14, checkpoint=str(ckpt))
    assert report["ok"], report
    if m["config"].get("refiner_scale"):
        assert "ds" in m["graphs"]["refiner"]["outputs"] and report["max_abs_error"]["ds"] <= m["tolerance"]["dw"]
