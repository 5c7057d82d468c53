import subprocess
import sys


def test_import_abot_edge_pulls_no_heavy_deps():
    code = (
        "import sys, abot_edge, abot_cli, abot_devices;"
        "bad = [m for m in ('torch', 'depthai', 'serial', 'abot_export') if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"import abot_edge pulled in: {out.stdout.strip()}"


def test_cli_help_lists_commands():
    out = subprocess.run([sys.executable, "-m", "abot_cli", "--help"], capture_output=True, text=True, check=True)
    for cmd in ("run", "export", "verify", "model-info", "demo"):
        assert cmd in out.stdout


def test_model_info_cli_runs():
    import json

    out = subprocess.run(
        [sys.executable, "-m", "abot_cli", "model-info", "--config", "tiny"],
        capture_output=True,
        text=True,
        check=True,
    )
    info = json.loads(out.stdout)
    assert info["params"]["total"] > 0 and info["flops"]["per_frame"] > 0


def test_train_cli_bounded(tmp_path):
    import json

    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "abot_cli",
            "train",
            "--config",
            "tiny",
            "--steps",
            "2",
            "--clip-len",
            "4",
            "--warmup",
            "1",
            "--ckpt-every",
            "1",
            "--out",
            str(tmp_path / "t"),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(out.stdout.strip().splitlines()[-1])["step"] == 2
    assert (tmp_path / "t" / "last" / "ema.safetensors").is_file()
    assert (tmp_path / "t" / "metrics.jsonl").read_text().strip()
